"""Local representation learning of N clients at once (Algorithm 1, lines 3-6; section 3.4.1).

One step of one client: a minibatch (s_t1, a_t1, r_t1, s'_t1) and a second, independently sampled one
(s_t2, ...) for the pairs of eq 2-4; E_theta encodes all four state batches in one forward; L_state
(eq 5) trains theta; F_phi predicts z_hat(s, a) and z_hat(s, a~) from the detached z(s) (stop-gradient),
against the detached z(s'), and L_SA (eq 8) trains phi. Both take one Adam step (learning rate 1e-4).

``ClientStack`` runs this for N clients as one batched network step (client i = row i of every
tensor). Client i's parameters, losses and summaries are bit-for-bit those of a stack of 1 holding
client i alone with the same seed and data, so the embedded runner (all clients in one stack) and the
Flower engine (one client per process) agree exactly. Clients with fewer minibatches per epoch skip
the trailing steps of the largest client (a mask on Adam). Adam moments persist across rounds (the
paper is silent; our documented choice). ``centralized`` pretraining is a stack of 1 on pooled data.

Speed: one ``model.StackedRepresentation`` (one ``baddbmm`` per layer over the stack), its ``losses`` (eq 1-8),
autograd and a row-masked Adam (``step.client_stack_step``); ``compiled=True`` (``representation.compile``) runs the
same function under ``torch.compile``, equal to the eager reference to float rounding (no operation mixes clients).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fdrl.config import RepresentationSection
from fdrl.data import Transitions, permutation_batches
from fdrl.envs import OBS_DIM
from fdrl.errors import DataError, check_finite
from fdrl.representation.dynamics import wrong_action_count, wrong_action_margin
from fdrl.representation.fingerprint import client_summary
from fdrl.representation.model import LOSS_TERMS, StackedRepresentation, save_representation
from fdrl.representation.step import AdamState, client_stack_step, compiled_client_stack_step

# ----------------------------------------------------------------------------- sampling


def derangement(n: int, rng: np.random.Generator) -> np.ndarray:
    """A random permutation of range(n) without fixed points (one cycle through a shuffled order)."""
    order = rng.permutation(n)
    out = np.empty(n, np.int64)
    out[order] = np.roll(order, -1)
    return out


def cycle_powers(cycle: np.ndarray, count: int) -> list[np.ndarray]:
    """sigma, sigma^2, ..., sigma^count of the cycles ``cycle`` [..., B] (row-wise, ``derangement``'s B-cycles).

    Row i's wrong actions are those of rows sigma(i), ..., sigma^K(i) (``wrong_action_form = infonce``): for a
    B-cycle and K < B these are K distinct rows, none of them i.
    """
    powers = [cycle]
    for _ in range(count - 1):
        powers.append(np.take_along_axis(cycle, powers[-1], axis=-1))
    return powers


@dataclass
class EpochPlan:
    """Row indices of one epoch of one client: ``first``/``second`` [S, B] batches, ``wrong`` [S, B]."""

    first: np.ndarray  # batch t1 of each step
    second: np.ndarray  # batch t2 of each step (eq 2-4 pairs row k of first with row k of second)
    wrong: np.ndarray  # position within the batch whose action is a~ (eq 7), a derangement per step


def epoch_plan(n: int, batch_size: int, rng: np.random.Generator, pair_sampling: str) -> EpochPlan:
    """One epoch over n transitions: a random permutation cut into batches, plus the pairs and wrong actions.

    ``independent``: the second batch of each step comes from an independent permutation (Botteghi et
    al. 2021); ``permutation``: it is the first batch under a derangement.
    """
    if n < batch_size:
        raise DataError(f"a client has {n} training transitions, fewer than representation.batch_size="
                        f"{batch_size}; collect more episodes or lower representation.batch_size")
    first = np.stack(permutation_batches(n, batch_size, rng))
    if pair_sampling == "independent":
        second = np.stack(permutation_batches(n, batch_size, rng))
    else:
        second = np.stack([row[derangement(batch_size, rng)] for row in first])
    wrong = np.stack([derangement(batch_size, rng) for _ in range(len(first))])
    return EpochPlan(first, second, wrong)


def observation_stats(observations: np.ndarray, std_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-dim mean and std of a client's observations, the std floored at ``std_floor``; identity if 0.

    A floor keeps near-constant dims (e.g. reach's puck quaternion) from being blown up into noise.
    """
    if std_floor <= 0:
        return np.zeros(OBS_DIM, np.float32), np.ones(OBS_DIM, np.float32)
    obs = observations.astype(np.float64)
    return obs.mean(0).astype(np.float32), np.maximum(obs.std(0), std_floor).astype(np.float32)


# ----------------------------------------------------------------------------- validation and summaries


def _tensor(x: np.ndarray, device: torch.device | str) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=device)


@torch.no_grad()
def validation_diagnostics(rep: StackedRepresentation, transitions: Transitions, rng: np.random.Generator
                           ) -> dict[str, float]:
    """How well F_phi of the one-member ``rep`` predicts on held-out data (DESIGN: report both numbers).

    ``val_mse_ratio``: E||z_hat(s,a) - z(s')||^2 / E||z(s) - z(s')||^2 (below 1: F beats the trivial
    predictor z(s)); ``val_wrong_action_accuracy``: fraction of samples where cos(z_hat(s,a), z(s')) >
    cos(z_hat(s,a~), z(s')) for a~ a derangement of the actions; plus eq 6 and the mean std of z's dims.
    """
    device = rep.obs_mean.device
    obs, nxt, act = (_tensor(x, device)[None] for x in (transitions.observations, transitions.next_observations,
                                                          transitions.actions))
    z, z_next = rep.z(obs), rep.z(nxt)
    z_pred = rep.z_sa(z, act)[0]
    z_wrong = rep.z_sa(z, act[:, torch.as_tensor(derangement(act.shape[1], rng), device=device)])[0]
    z, z_next = z[0], z_next[0]
    mse = (z_pred - z_next).square().sum(-1).mean()
    trivial = (z - z_next).square().sum(-1).mean()
    accuracy = (wrong_action_margin(z_pred, z_wrong, z_next) > 0).float().mean()
    return {
        "val_dynamics": float(mse),
        "val_trivial_dynamics": float(trivial),
        "val_mse_ratio": float(mse / trivial) if float(trivial) > 0 else float("inf"),
        "val_wrong_action_accuracy": float(accuracy),
        "val_z_std": float(z.std(0).mean()),
    }


@torch.no_grad()
def fingerprint_summary(rep: StackedRepresentation, transitions: Transitions, cfg: RepresentationSection,
                        rng: np.random.Generator) -> np.ndarray:
    """Client summary e_i (section 4.1) of the one-member ``rep``: mean Gram fingerprint of z(s, a) over random
    validation batches.

    ``cfg.fingerprint_batches`` batches of ``cfg.fingerprint_batch_size`` rows, each drawn without
    replacement (with replacement if the split is smaller than a batch).
    """
    n, size = len(transitions), cfg.fingerprint_batch_size
    rows = np.stack([rng.choice(n, size, replace=n < size) for _ in range(cfg.fingerprint_batches)])
    device = rep.obs_mean.device
    obs, act = (_tensor(x[rows.ravel()], device)[None] for x in (transitions.observations, transitions.actions))
    z_sa = rep.z_sa(rep.z(obs), act)[0]
    return client_summary(z_sa.cpu().numpy().reshape(cfg.fingerprint_batches, size, -1))


# ----------------------------------------------------------------------------- the stack


class ClientStack:
    """N clients' representation (one ``StackedRepresentation``) and Adam states as stacked tensors (client i =
    index i); with ``dynamics_target = ema`` also their target encoders (local state: never sent)."""

    def __init__(self, cfg: RepresentationSection, representation: StackedRepresentation, adam: AdamState,
                 device: torch.device | str = "cpu", compiled: bool = False):
        self.cfg = cfg
        self.compiled = compiled  # train with step.compiled_client_stack_step instead of the eager step
        self.representation = representation.requires_grad_(False)
        named = [(f"encoder.{k}", v) for k, v in representation.encoder.named_parameters()]
        named += [(f"dynamics.{k}", v) for k, v in representation.dynamics.named_parameters()]
        self.names = [k for k, _ in named]  # encoder.net.0.weight, ..., dynamics.net.4.bias
        self.params = [v for _, v in named]  # [N, ...] each
        self.by_name = dict(named)
        target = representation.target_encoder
        self.target = [] if target is None else list(target.parameters())  # EMA target encoder's tensors
        self.target_names = [] if target is None else [f"target_encoder.{k}" for k, _ in target.named_parameters()]
        self.adam = adam
        self.stats_set = np.zeros(len(representation), bool)
        self.device = torch.device(device)

    @classmethod
    def create(cls, cfg: RepresentationSection, seeds: list[int], device: str | torch.device = "cpu",
               compiled: bool = False) -> ClientStack:
        """Client i initialised exactly as a lone client with ``seeds[i]`` (PyTorch's default init under that seed).

        ``compiled``: train with the compiled step (``step.client_stack_step``; equal to eager to float rounding).
        """
        rep = StackedRepresentation.from_seeds(seeds, cfg).to(device)
        return cls(cfg, rep, AdamState.zeros([*rep.encoder.parameters(), *rep.dynamics.parameters()]), device,
                   compiled)

    def __len__(self) -> int:
        return len(self.representation)

    # ------------------------------------------------------------------ parameters and state

    def get_params(self, i: int) -> dict[str, np.ndarray]:
        """Client i's parameters by name: ``encoder.net.0.weight``, ..., ``dynamics.net.4.bias`` (copies)."""
        return {name: p[i].detach().cpu().numpy().copy() for name, p in zip(self.names, self.params, strict=True)}

    def set_params(self, i: int, params: dict[str, np.ndarray]) -> None:
        """Overwrite some or all of client i's parameters (e.g. only ``encoder.*`` after aggregation)."""
        targets = self.by_name | dict(zip(self.target_names, self.target, strict=True))
        with torch.no_grad():
            for name, value in params.items():
                target = targets.get(name)
                if target is None:
                    raise DataError(f"unknown representation parameter {name!r}; expected names like "
                                    f"{self.names[0]}")
                value = np.asarray(value, dtype=np.float32)
                if value.shape != tuple(target.shape[1:]):
                    raise DataError(f"parameter {name} has shape {value.shape}, expected {tuple(target.shape[1:])}; "
                                    f"the sender uses another architecture")
                target[i] = _tensor(value, self.device)

    @property
    def _size(self) -> int:
        """Parameters per client: the length of the flat Adam moment vectors of ``state_arrays``."""
        return sum(p[0].numel() for p in self.params)

    def state_arrays(self, i: int) -> dict[str, np.ndarray]:
        """Everything client i keeps across rounds: parameters, Adam moments and step, input standardisation, and
        the EMA target encoder (``target_encoder.*``, with ``dynamics_target = ema``).

        The moments are flat vectors [P], the parameters one after another in ``names`` order.
        """
        def flat(tensors: list[torch.Tensor]) -> np.ndarray:
            return torch.cat([t[i].reshape(-1) for t in tensors]).cpu().numpy()

        rep = self.representation
        return self.get_params(i) | {
            "adam.exp_avg": flat(self.adam.exp_avg),
            "adam.exp_avg_sq": flat(self.adam.exp_avg_sq),
            "adam.step": np.array([self.adam.steps[i]], np.int64),
            "encoder.obs_mean": rep.obs_mean[i, 0].cpu().numpy().copy(),
            "encoder.obs_std": rep.obs_std[i, 0].cpu().numpy().copy(),
            "stats_set": np.array([self.stats_set[i]]),
        } | {name: t[i].detach().cpu().numpy().copy() for name, t in zip(self.target_names, self.target, strict=True)}

    def load_state_arrays(self, i: int, arrays: dict[str, np.ndarray]) -> None:
        """Restore what ``state_arrays(i)`` returned (exactly)."""
        missing = {"adam.exp_avg", "adam.exp_avg_sq", "adam.step", "encoder.obs_mean", "encoder.obs_std",
                   "stats_set", *self.target_names} - set(arrays)
        if missing:
            raise DataError(f"client state lacks {', '.join(sorted(missing))}; it was not written by "
                            f"ClientStack.state_arrays with this representation.dynamics_target, start the client "
                            f"afresh")
        self.set_params(i, {k: v for k, v in arrays.items() if k in self.by_name or k in self.target_names})
        for name, targets in (("adam.exp_avg", self.adam.exp_avg), ("adam.exp_avg_sq", self.adam.exp_avg_sq)):
            if arrays[name].shape != (self._size,):
                raise DataError(f"client state {name} has shape {arrays[name].shape}, expected "
                                f"({self._size},); it comes from another architecture")
            parts = torch.split(_tensor(arrays[name], self.device), [t[0].numel() for t in targets])
            for target, part in zip(targets, parts, strict=True):
                target[i] = part.view(target.shape[1:])
        self.adam.steps[i] = int(arrays["adam.step"][0])
        with torch.no_grad():
            self.representation.obs_mean[i, 0] = _tensor(arrays["encoder.obs_mean"], self.device)
            self.representation.obs_std[i, 0] = _tensor(arrays["encoder.obs_std"], self.device)
        self.stats_set[i] = bool(arrays["stats_set"][0])

    def member(self, i: int) -> StackedRepresentation:
        """Client i as a representation of one member holding copies of its tensors."""
        return self.representation.select([i])

    def export(self, i: int, path: Path | str) -> None:
        """Write client i's E_theta and F_phi as an encoder file (``model.save_representation``)."""
        save_representation(path, self.representation, i)

    # ------------------------------------------------------------------ training

    def _client_tables(self, data: list[Transitions]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[int]]:
        """All clients' rows in one table: states [2T, 39] (s then s', raw: ``z`` standardises), actions [T, 4],
        rewards [T]; sets each client's input standardisation on first sight of its data."""
        if len(data) != len(self):
            raise DataError(f"train_round got data for {len(data)} clients, the stack holds {len(self)}")
        rep = self.representation
        for i, d in enumerate(data):
            if self.cfg.observation_std_floor > 0 and not self.stats_set[i]:
                mean, std = observation_stats(d.observations, self.cfg.observation_std_floor)
                with torch.no_grad():
                    rep.obs_mean[i, 0], rep.obs_std[i, 0] = _tensor(mean, self.device), _tensor(std, self.device)
                self.stats_set[i] = True
        states = _tensor(np.concatenate([d.observations for d in data] + [d.next_observations for d in data]),
                         self.device)
        actions = _tensor(np.concatenate([d.actions for d in data]), self.device)
        rewards = _tensor(np.concatenate([d.rewards for d in data]), self.device)
        offsets = np.cumsum([0] + [len(d) for d in data])[:-1].tolist()
        return states, actions, rewards, offsets

    def _epoch_indices(self, plans: list[EpochPlan], offsets: list[int], total: int
                       ) -> tuple[list[torch.Tensor], np.ndarray]:
        """Row indices of one epoch of every client, padded to the longest: into the state table [S, N, 4B],
        the action table [S, N, (2 + W) B] (W wrong actions per row), the reward table [S, N, 2B]; and the step mask
        [S, N]."""
        steps, count = max(len(p.first) for p in plans), wrong_action_count(self.cfg)
        mask = np.zeros((steps, len(plans)), bool)
        s_idx, a_idx, r_idx = [], [], []
        for i, (plan, off) in enumerate(zip(plans, offsets, strict=True)):
            mask[:len(plan.first), i] = True
            pad = np.zeros(steps - len(plan.first), np.int64)  # masked steps reuse batch 0; never applied
            first, second = (np.concatenate([x, x[pad]]) + off for x in (plan.first, plan.second))
            wrong = np.concatenate([plan.wrong, plan.wrong[pad]])
            first_wrong = [np.take_along_axis(first, w, axis=1) for w in cycle_powers(wrong, count)]
            s_idx.append(np.concatenate([first, first + total, second, second + total], axis=1))
            a_idx.append(np.concatenate([first, second, *first_wrong], axis=1))
            r_idx.append(np.concatenate([first, second], axis=1))
        return [torch.as_tensor(np.stack(x, axis=1), device=self.device) for x in (s_idx, a_idx, r_idx)], mask

    @torch.no_grad()
    def _step(self, tables: tuple[torch.Tensor, ...], indices: list[torch.Tensor], step: int,
              scalars: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """One training step of every client; the losses [N, K]. ``scalars``: the epoch's Adam step sizes, bias
        corrections and step mask [S, N] on the device (rows where the mask is False skip the step)."""
        step_size, bc2_sqrt, keep = (x[step] for x in scalars)
        fn = compiled_client_stack_step() if self.compiled else client_stack_step
        return fn(self.representation, self.params, self.target, self.adam.exp_avg, self.adam.exp_avg_sq, step_size,
                  bc2_sqrt, keep, tables, tuple(idx[step] for idx in indices), self.cfg, self.adam.betas,
                  self.adam.eps)

    def train_round(self, data: list[Transitions], epochs: int, seeds: list[int]) -> list[list[dict[str, float]]]:
        """``epochs`` passes over each client's training split; per client, per epoch, the mean of each loss term.

        ``seeds[i]`` drives client i's minibatch order, pairs and wrong actions for this round.
        """
        states, actions, rewards, offsets = self._client_tables(data)
        rngs = [np.random.default_rng(s) for s in seeds]
        history: list[list[dict[str, float]]] = [[] for _ in data]
        for epoch in range(epochs):
            plans = [epoch_plan(len(d), self.cfg.batch_size, rng, self.cfg.pair_sampling)
                     for d, rng in zip(data, rngs, strict=True)]
            indices, mask = self._epoch_indices(plans, offsets, len(actions))
            scalars = (*self.adam.scalars(self.cfg.learning_rate, mask, self.device),
                       torch.as_tensor(mask, device=self.device))
            step_losses = [self._step((states, actions, rewards), indices, step, scalars) for step in range(len(mask))]
            table = torch.stack(step_losses).cpu().numpy().astype(np.float64)  # [S, N, K]
            for i, plan in enumerate(plans):
                means = table[:len(plan.first), i].mean(axis=0)
                record = {k: float(v) for k, v in zip(LOSS_TERMS, means, strict=True)}
                for key in ("state_total", "state_action_total"):
                    check_finite(record[key], what=f"representation loss {key}", where=f"client {i}, epoch {epoch}",
                                 epoch=epoch)
                history[i].append(record)
        return history

    # ------------------------------------------------------------------ evaluation

    def validation_diagnostics(self, validation: list[Transitions], seeds: list[int]) -> list[dict[str, float]]:
        """``validation_diagnostics`` of each client on its validation split (one dict per client)."""
        return [validation_diagnostics(self.member(i), v, np.random.default_rng(s))
                for i, (v, s) in enumerate(zip(validation, seeds, strict=True))]

    def summaries(self, validation: list[Transitions], seeds: list[int]) -> np.ndarray:
        """[N, m] client summaries e_i: mean Gram fingerprints of z(s, a) on each validation split."""
        return np.stack([fingerprint_summary(self.member(i), v, self.cfg, np.random.default_rng(s))
                         for i, (v, s) in enumerate(zip(validation, seeds, strict=True))])
