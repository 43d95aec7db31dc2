"""The ``local`` end-to-end baseline (section 4.2): E_theta and F_phi trained with the policy, no federation.

Each agent's encoder and dynamics module have the pretrained methods' architecture but start from a fresh
initialisation. Section 4.2: "All baselines use the same offline datasets, downstream reinforcement learning
algorithm, network architectures, optimization hyperparameters, and random seeds", so the representation
losses see what pretraining saw. Who gets which gradient, per TD3 update:

- E_theta: the robotics priors and variance term (eq 1-5) on a minibatch of ``representation.batch_size``
  rows of the task's own offline dataset (the train split of ``data/<task>``, the files pretraining used),
  plus the critics' TD loss through z(s) and through z(s, a) = F_phi(z(s), a) in the critic input (replay
  minibatch).
- F_phi: eq 6-8 on the same offline rows with z(s) and z(s') detached (the paper's stop-gradient), plus the
  critics' TD loss.
- One Adam at ``representation.learning_rate`` (pretraining's optimiser settings) steps E_theta and F_phi with
  the gradient of TD loss + representation loss; the critic Adam (``rl.learning_rate``) steps the critics only.
- actor: the actor loss only, with z(s) detached; its gradient reaches the action through F_phi, but F_phi's
  parameters are not stepped by it (only the actor's gradients are computed).
- the TD target's z(s') and z(s', a~) use the current E_theta and F_phi without gradient (no target encoder).

Rows: pairs (t1, t2) of eq 2-4 come from a second, independently drawn batch (pretraining's
``pair_sampling = independent``); the wrong action of eq 7 of row i is the action of row wrong[i], a
derangement within the first batch. ``rl.local_replay_fraction`` = f moves round(f * batch) rows of each
batch from the offline dataset to the agent's replay buffer. Every index is drawn by ``draw`` from the agent's
own numpy generator (``BatchedTrainer``), so agent k batched equals agent k alone and a resumed run repeats
an uninterrupted one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from fdrl.config import RepresentationSection
from fdrl.data import Transitions, dataset_complete, load_client_data
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.errors import DataError
from fdrl.representation.dynamics import wrong_action_count
from fdrl.representation.local_training import derangement, observation_stats
from fdrl.representation.model import LossBatch, StackedRepresentation
from fdrl.rl.buffer import Batch, StackedReplayBuffer


class RepresentationBatch(NamedTuple):
    """The rows of one representation update of every agent: ``first`` (t1) and ``second`` (t2) batches
    [K, B, ...]; ``wrong`` [K, B]: row i's wrong action (eq 7) is ``first.actions[k, wrong[k, i]]``."""

    first: Batch
    second: Batch
    wrong: torch.Tensor


class Draw(NamedTuple):
    """One agent's indices for one update: offline and replay rows of the first and second batch, wrong actions."""

    first_offline: np.ndarray
    first_replay: np.ndarray
    second_offline: np.ndarray
    second_replay: np.ndarray
    wrong: np.ndarray


class OfflineData:
    """Every local agent's offline training split as one padded table ``[K, max_k n_k, 84]`` on the device.

    Agent k's rows are ``[0, lengths[k])``; it samples within its own length (uniform with replacement, as
    its replay minibatch), so the padding of other agents' tables never reaches it.
    """

    def __init__(self, tables: Sequence[Transitions], batch_size: int, replay_fraction: float,
                 device: torch.device | str = "cpu", std_floor: float = 0.0) -> None:
        self.lengths = np.array([len(t) for t in tables], np.int64)
        self.buffer = StackedReplayBuffer(len(tables), int(self.lengths.max()), OBS_DIM, ACTION_DIM, device)
        for k, t in enumerate(tables):
            self.buffer.write(k, t)
        self.buffer.size = self.buffer.capacity
        self.batch_size = batch_size
        self.replay_rows = int(round(replay_fraction * batch_size))
        self.offline_rows = batch_size - self.replay_rows
        stats = [observation_stats(t.observations, std_floor) for t in tables]
        self.obs_mean = torch.as_tensor(np.stack([m for m, _ in stats]))[:, None]  # [K, 1, 39]
        self.obs_std = torch.as_tensor(np.stack([s for _, s in stats]))[:, None]

    def draw(self, k: int, rng: np.random.Generator, replay_size: int) -> Draw:
        """Agent k's indices for one update, all from its own generator ``rng`` (``replay_size`` filled rows)."""
        n, off, rep = int(self.lengths[k]), self.offline_rows, self.replay_rows
        first_offline, first_replay = rng.integers(0, n, off), rng.integers(0, replay_size, rep)
        second_offline, second_replay = rng.integers(0, n, off), rng.integers(0, replay_size, rep)
        return Draw(first_offline, first_replay, second_offline, second_replay, derangement(self.batch_size, rng))

    def gather(self, draws: Sequence[Draw], replay: StackedReplayBuffer) -> RepresentationBatch:
        """The rows of ``draws`` (one per agent): offline rows first, then the replay rows of each batch."""

        def rows(offline: np.ndarray, replayed: np.ndarray) -> Batch:
            parts = [source.sample(idx) for source, idx in ((self.buffer, offline), (replay, replayed))
                     if idx.shape[1] > 0]
            return parts[0] if len(parts) == 1 else Batch(*(torch.cat(f, dim=1) for f in zip(*parts, strict=True)))

        first = rows(np.stack([d.first_offline for d in draws]), np.stack([d.first_replay for d in draws]))
        second = rows(np.stack([d.second_offline for d in draws]), np.stack([d.second_replay for d in draws]))
        wrong = torch.as_tensor(np.stack([d.wrong for d in draws]), device=self.buffer.device)
        return RepresentationBatch(first, second, wrong)


def load_train_splits(layout, tasks: Sequence[str], needed_by: str) -> list[Transitions]:
    """The train split of each of ``tasks`` (one per agent) from ``layout.dataset(task)``; a missing one is a
    ``DataError`` naming ``needed_by`` (what reads it) and the collect command."""
    cache: dict[str, Transitions] = {}
    for task in tasks:
        if task not in cache:
            if not dataset_complete(layout.dataset(task)):
                raise DataError(f"{needed_by} reads {task}'s offline dataset, but {layout.dataset(task)} holds none; "
                                f"run `fdrl collect` first")
            cache[task] = load_client_data(layout.dataset(task), task).train
    return [cache[t] for t in tasks]


def loss_batch(batch: RepresentationBatch, count: int = 1) -> LossBatch:
    """The ``LossBatch`` of ``batch``: the four state batches, a_t1, a_t2 and ``count`` blocks of wrong actions
    (row i's are those of rows w(i), w(w(i)), ... of the first batch, w = ``batch.wrong``; ``count`` = 1: eq 7)."""
    first, second = batch.first, batch.second
    states = torch.cat([first.observations, first.next_observations, second.observations,
                        second.next_observations], dim=1)
    rows = [batch.wrong]
    for _ in range(count - 1):
        rows.append(torch.gather(batch.wrong, 1, rows[-1]))
    wrong = torch.cat(rows, dim=1)
    wrong_actions = torch.gather(first.actions, 1, wrong[..., None].expand(-1, -1, ACTION_DIM))
    return LossBatch(states, torch.cat([first.actions, second.actions, wrong_actions], dim=1),
                     torch.cat([first.rewards, second.rewards], dim=1))


def representation_loss(representation: StackedRepresentation, cfg: RepresentationSection,
                        batch: RepresentationBatch, fused: bool = False
                        ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_state (eq 5: eq 1-4 + variance) + L_SA (eq 8: eq 6 + eq 7) of every agent ``[K]``, and each term (detached).

    ``StackedRepresentation.losses``: E_theta encodes the four state batches in one forward; F_phi sees z(s_t1)
    and z(s'_t1) detached (stop-gradient, unless ``dynamics_shapes_encoder``), so eq 6-8 train F_phi only and
    eq 1-5 train E_theta only. With ``dynamics_target = ema`` the target encoder first moves toward E_theta as
    it stands after the previous optimiser step (the same sequence as a move after each step, and the target is
    in the representation's state_dict, so in the checkpoint). ``fused``: F_phi's forwards as one
    (``StackedRepresentation.state_action_losses``; ``local`` keeps one per block, the rounding of its results).
    """
    if cfg.dynamics_target == "ema":
        representation.update_target(cfg.target_ema_tau)
    terms = representation.losses(loss_batch(batch, wrong_action_count(cfg)), cfg, fused=fused)
    total = terms["state_total"] + terms["state_action_total"]
    return total, {f"representation_{name}": value.detach() for name, value in terms.items()} | {
        "representation_loss": total.detach()}
