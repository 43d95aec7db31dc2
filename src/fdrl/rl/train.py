"""Algorithm 2's training loop for K agents in lockstep: one environment each, one batched TD3 update per step.

Every agent owns its environments (training and evaluation), its replay rows and a numpy generator
from which all of its randomness is drawn (warm-up actions, exploration noise, minibatch indices,
target smoothing noise, and for ``local`` the offline rows, pairs and wrong actions of eq 1-8), so
agent k behaves exactly as it would alone with the same seed. With ``rl.device_sampling`` the minibatch
indices and target noise come instead from the agent's counter-based stream on the device (``fdrl.rl.sampling``),
which keeps that property; with ``rl.update_graph`` the update runs compiled or as CUDA graphs (``fdrl.rl.graph``).

The environments are stepped in this process or, with ``rl.env_workers`` >= 2, in worker processes
(``fdrl.rl.vecenv``); either gives the same transitions and results. A trainer that made workers must be
closed (``close``, or use it as a context manager).

Checkpoints (one safetensors file for the batch) hold the networks, Adam states, replay buffers,
generator states and results; environments are restored by replaying their resets and the actions
of the current episode from the buffer (MuJoCo is deterministic), so a resumed run continues with
the same results as an uninterrupted one, with any number of environment workers.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fdrl.config import RLSection
from fdrl.data import Transitions
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.errors import ConfigError, DataError, check_finite
from fdrl.io import atomic_path, load_metadata, load_tensors, write_text
from fdrl.live import LossWindow, log_scalars
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.rl.buffer import Batch, StackedReplayBuffer
from fdrl.rl.encoder_training import replay_representation_batch
from fdrl.rl.graph import GraphedUpdate
from fdrl.rl.local import OfflineData, RepresentationBatch
from fdrl.rl.sampling import agent_keys, draws
from fdrl.rl.td3 import BatchedTD3
from fdrl.rl.vecenv import AgentEnvs, env_workers

RESULT_COLUMNS = ("method", "task", "seed", "step", "success", "return")


@dataclass(frozen=True)
class AgentSpec:
    """One (method, task, seed) agent: where its results go and the seeds of everything it draws."""

    method: str
    task: str
    seed_index: int
    seed: int
    directory: Path
    tensorboard: Path | None = None

    @property
    def env_seed(self) -> int:
        return int(np.random.SeedSequence([self.seed, 1]).generate_state(1)[0])

    @property
    def eval_seed(self) -> int:
        """The seed of the agent's separate evaluation environment."""
        return int(np.random.SeedSequence([self.seed, 2]).generate_state(1)[0])


def agent_seed(run_seed: int, task: str, seed_index: int) -> int:
    """The seed of RL seed ``seed_index`` on ``task``; the same for every method, so methods share seeds."""
    return int(np.random.SeedSequence([run_seed, seed_index, *task.encode()]).generate_state(1)[0])


def prefilled_rows(prefill: Sequence[Transitions] | None, agents: int, buffer_size: int) -> int:
    """The length of every agent's prefill table (0 without); a ``DataError`` unless one table per agent, all of
    one length (the agents share the buffer's write position), that fits in ``rl.buffer_size``."""
    if prefill is None:
        return 0
    lengths = sorted({len(t) for t in prefill})
    if len(prefill) != agents or len(lengths) != 1:
        raise DataError(f"rl.replay_offline writes one offline table per agent, all of one length, but got "
                        f"{len(prefill)} tables for {agents} agents with lengths {lengths}; collect every task "
                        f"with the same collect settings (fdrl collect)")
    if lengths[0] > buffer_size:
        raise ConfigError(f"rl.replay_offline writes {lengths[0]} offline rows per agent, more than rl.buffer_size "
                          f"= {buffer_size}; raise rl.buffer_size")
    return lengths[0]


def write_results(agent: AgentSpec, rows: list[tuple[int, float, float]]) -> None:
    """Rewrite ``results.csv`` (method, task, seed, step, success, return), one row per evaluation."""
    lines = [",".join(RESULT_COLUMNS)]
    lines += [f"{agent.method},{agent.task},{agent.seed_index},{step},{success:g},{ret:.6g}"
              for step, success, ret in rows]
    write_text(agent.directory / "results.csv", "\n".join(lines) + "\n")


def checkpoint_state(path: Path) -> dict:
    """The bookkeeping ``BatchedTrainer.save_checkpoint`` wrote into ``path``'s header (step, results, RNGs, ...)."""
    metadata = load_metadata(path)
    if "state" not in metadata:
        raise DataError(f"checkpoint {path} has no trainer state in its header; it is not an fdrl TD3 checkpoint, "
                        f"delete it to start over")
    return json.loads(metadata["state"])


class BatchedTrainer:
    """Trains ``agents`` with one ``BatchedTD3``; ``run`` steps to ``cfg.total_steps``.

    ``offline``: the agents' offline datasets, needed (and only used) when ``td3`` trains its representation
    (``local``, ``fdrl.rl.local``). ``prefill`` (``rl.replay_offline``): one offline table per agent, all of one
    length n, written into the replay buffers before the first step; environment step t is then row n + t.
    The environments run in ``env_workers(cfg.env_workers, K, td3.device)`` processes (1 = this one).
    """

    def __init__(self, agents: list[AgentSpec], cfg: RLSection, td3: BatchedTD3, episode_steps: int,
                 checkpoint: Path | None, terminate_on_success: bool = False,
                 offline: OfflineData | None = None, prefill: Sequence[Transitions] | None = None) -> None:
        if td3.trains_representation and offline is None:
            raise ValueError("a trainer of a BatchedTD3 that trains its representation needs its offline data")
        self.agents, self.cfg, self.td3 = agents, cfg, td3
        self.offline = offline if td3.trains_representation else None
        self.episode_steps, self.checkpoint_path = episode_steps, checkpoint
        self.terminate_on_success = terminate_on_success
        K = len(agents)
        self.reward_scale = np.full(K, cfg.reward_scale, np.float32)  # per agent (the learning check varies it)
        self.prefilled = prefilled_rows(prefill, K, cfg.buffer_size)  # offline rows before step 0 (replay_offline)
        self.buffer = StackedReplayBuffer(K, min(cfg.buffer_size, cfg.total_steps + self.prefilled), OBS_DIM,
                                          ACTION_DIM, td3.device)
        if prefill is not None:
            self.buffer.prefill(prefill, self.reward_scale)
        self.rngs = [np.random.default_rng(a.seed) for a in agents]
        # rl.device_sampling: minibatch indices and target noise from counter-based streams on the device
        self.keys = agent_keys([a.seed for a in agents], td3.device) if cfg.device_sampling else None
        # rl.update_graph: the update compiled or recorded into CUDA graphs (local and decoupled stay eager)
        self.graphed = (GraphedUpdate(td3, self.buffer, cfg.update_graph, cfg.device_sampling, [a.seed for a in agents])
                        if cfg.update_graph != "off" and not td3.needs_representation_batch else None)
        specs = {"train": [(a.task, a.env_seed) for a in agents], "eval": [(a.task, a.eval_seed) for a in agents]}
        self.envs = AgentEnvs(specs, episode_steps, env_workers(cfg.env_workers, K, td3.device))
        self.step = 0
        self._stepping: np.ndarray | None = None  # the actions of a step handed to the environments, not yet done
        self.overlapped_steps = 0  # steps started before the previous update ran (rl.overlap_env_update)
        self.resets = [0] * K
        self.evaluations = 0
        self.episode_start = [0] * K
        self.results: list[list[tuple[int, float, float]]] = [[] for _ in agents]
        self.last_losses: dict[str, torch.Tensor] = {}
        self.loss_window = LossWindow()  # every update's losses since the last evaluation (TensorBoard means)
        self._window_start = (time.perf_counter(), 0)  # wall clock and step at the window's start (steps/s)
        try:
            self.obs = self._reset(np.arange(K))
        except BaseException:
            self.close()
            raise

    def _reset(self, indices: np.ndarray) -> np.ndarray:
        """Reset the training environments of agents ``indices``: their first observations."""
        for k in indices:
            self.resets[k] += 1
            self.episode_start[k] = self.step
        return self.envs.reset("train", indices)

    def close(self) -> None:
        """Stop and reap the environment workers (if any); the trainer cannot step afterwards."""
        self.envs.close()

    def __enter__(self) -> BatchedTrainer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ one environment step of every agent

    def _actions(self) -> np.ndarray:
        """Uniform warm-up actions, then pi(s, z(s)) + N(0, sigma^2) clipped to [-1, 1] (lines 7-8)."""
        if self.step < self.cfg.learning_starts:
            return np.stack([rng.uniform(-1.0, 1.0, ACTION_DIM) for rng in self.rngs]).astype(np.float32)
        obs = torch.as_tensor(self.obs, device=self.td3.device)[:, None]
        mean = self.td3.act(obs)[:, 0].cpu().numpy()
        noise = np.stack([rng.normal(0.0, self.cfg.exploration_noise, ACTION_DIM) for rng in self.rngs])
        return np.clip(mean + noise, -1.0, 1.0).astype(np.float32)

    def env_step(self) -> None:
        """Act, step every environment, store the transitions (line 10), reset finished episodes."""
        self.start_env_step()
        self.finish_env_step()

    def start_env_step(self) -> None:
        """Act (lines 7-8) and hand the actions to the environments, without waiting for them."""
        self._stepping = self._actions()
        self.envs.step_async("train", self._stepping)

    def finish_env_step(self) -> None:
        """Wait for the step ``start_env_step`` began, store the transitions (line 10), reset finished episodes."""
        actions, self._stepping = self._stepping, None
        step = self.envs.step_wait()
        terminal = step.terminated | (self.terminate_on_success & step.success)
        dones = terminal.astype(np.float32)  # a truncation is not terminal: the TD target bootstraps from s'
        rewards = step.reward.astype(np.float32)
        self.buffer.add(self.obs, actions, rewards * self.reward_scale, step.obs, dones)
        self.step += 1
        self.obs = step.obs
        ended = np.flatnonzero(terminal | step.truncated)
        if len(ended):
            self.obs[ended] = self._reset(ended)

    def draw_minibatch(self) -> tuple[np.ndarray | torch.Tensor, torch.Tensor]:
        """Each agent's minibatch indices [K, B] and target smoothing noise [K, B, 4]: from its own generator, or
        (``rl.device_sampling``) from its counter-based stream at this update's number."""
        B, device = self.cfg.batch_size, self.td3.device
        if self.keys is not None:
            # filled on the device (no host copy, so no wait for it)
            counter = torch.full((), self.td3.updates, dtype=torch.int64, device=device)
            size = torch.full((), self.buffer.size, dtype=torch.int64, device=device)
            return draws(self.keys, counter, size, B, ACTION_DIM, self.cfg.target_noise)
        indices = np.stack([rng.integers(0, self.buffer.size, B) for rng in self.rngs])
        noise = np.stack([rng.standard_normal((B, ACTION_DIM), dtype=np.float32) for rng in self.rngs])
        return indices, torch.as_tensor(noise * np.float32(self.cfg.target_noise), device=device)

    def sample_minibatch(self) -> tuple[Batch, torch.Tensor]:
        """Each agent's minibatch and target smoothing noise [K, B, 4] (``draw_minibatch``)."""
        indices, noise = self.draw_minibatch()
        return self.buffer.sample(indices), noise

    def sample_representation_batch(self) -> RepresentationBatch:
        """``local``: each agent's offline (and ``rl.local_replay_fraction`` replay) rows for eq 1-8, drawn from
        its own generator after its minibatch and noise."""
        draws = [self.offline.draw(k, rng, self.buffer.size) for k, rng in enumerate(self.rngs)]
        return self.offline.gather(draws, self.buffer)

    def representation_rows(self, batch: Batch) -> RepresentationBatch | None:
        """The rows of the update's representation step: ``local``'s offline rows; for ``rl.encoder_training =
        decoupled`` replay pairs beside the minibatch ``batch`` (``replay_representation_batch``); else None."""
        if self.offline is not None:
            return self.sample_representation_batch()
        if self.td3.decoupled is not None:
            return replay_representation_batch(self.buffer, batch, self.rngs, self.td3.decoupled.cfg.pair_sampling)
        return None

    def gradient_step(self, meanwhile: Callable[[], None] | None = None) -> None:
        """One batched TD3 update of every agent on its own minibatch (and, for ``local``, its offline rows).

        ``meanwhile`` runs after the update's random draws and before its computation (``rl.overlap_env_update``:
        the next step's acting, so the generators are drawn from in the order of the plain loop)."""
        if self.graphed is not None:  # rl.update_graph: device-side draws happen inside the graph
            indices, noise = (None, None) if self.keys is not None else self.draw_minibatch()
            if meanwhile is not None:
                meanwhile()
            self.last_losses = self.graphed(indices, noise)
        else:
            batch, noise = self.sample_minibatch()
            representation_batch = self.representation_rows(batch)
            if meanwhile is not None:
                meanwhile()
            self.last_losses = self.td3.update(batch, noise, representation_batch)
        self.loss_window.add(self.last_losses)

    def overlaps_next_step(self, end: int) -> bool:
        """Whether the next environment step may start before this step's update (``rl.overlap_env_update``): the
        update leaves what acting reads alone (``BatchedTD3.next_update_changes_acting``: not a ``policy_delay``-th
        update, not ``local``, which trains its encoder every update, no refresh of fixed encoder copies), and no
        evaluation, checkpoint or end of the run comes between the two."""
        cfg = self.cfg
        return (cfg.overlap_env_update and not self.td3.next_update_changes_acting() and self.step < end
                and self.step % cfg.eval_every != 0 and self.step % cfg.checkpoint_every != 0)

    # ------------------------------------------------------------------ evaluation

    def evaluate(self) -> tuple[np.ndarray, np.ndarray]:
        """``eval_episodes`` episodes of each agent's deterministic policy on its own evaluation environment
        (its own seed, separate from the training environment; stepped where the training ones are).

        Returns success rate in percent and mean return per agent. An episode succeeds when
        ``info['success']`` is true at any step; it runs to truncation (or termination), or with
        ``rl.eval_stop_at_success`` to its first success (the return then sums the rewards up to that step).
        """
        K, episodes = len(self.agents), self.cfg.eval_episodes
        self.evaluations += 1
        successes, returns = np.zeros((K, episodes)), np.zeros((K, episodes))
        everyone = np.arange(K)
        for e in range(episodes):
            obs = self.envs.reset("eval", everyone)
            running = np.ones(K, bool)
            for _ in range(self.episode_steps):
                actions = self.td3.act(torch.as_tensor(obs, device=self.td3.device)[:, None])[:, 0].cpu().numpy()
                step = self.envs.step("eval", np.clip(actions, -1.0, 1.0), running)
                obs[running] = step.obs[running]
                returns[running, e] += step.reward[running]
                successes[running, e] = np.maximum(successes[running, e], step.success[running])
                running &= ~(step.terminated | step.truncated)
                if self.cfg.eval_stop_at_success:
                    running &= ~step.success.astype(bool)
                if not running.any():
                    break
        return 100.0 * successes.mean(axis=1), returns.mean(axis=1)

    def check_losses(self) -> None:
        """A NaN/inf loss stops the run (``TrainingError`` naming the agent and step) before it is saved."""
        for name, value in self.last_losses.items():
            for k, agent in enumerate(self.agents):
                check_finite(float(value[k]), what=name, where=f"{agent.method}/{agent.task}/seed{agent.seed_index} "
                             f"step {self.step}")

    def record_evaluation(self) -> None:
        """Evaluate, append each agent's results row, and log to TensorBoard: success, return, every loss term's
        mean over the updates since the last evaluation (``loss/<term>``) and the window's steps per second."""
        self.check_losses()
        started, first_step = self._window_start
        steps_per_second = (self.step - first_step) / max(time.perf_counter() - started, 1e-9)
        success, returns = self.evaluate()
        means = {name: value.cpu().numpy() for name, value in self.loss_window.means().items()}
        for k, agent in enumerate(self.agents):
            self.results[k].append((self.step, float(success[k]), float(returns[k])))
            write_results(agent, self.results[k])
            if agent.tensorboard is not None:
                scalars = {"success": success[k], "return": returns[k], "steps_per_second": steps_per_second}
                scalars.update({f"loss/{n}": float(v[k]) for n, v in means.items()})
                log_scalars(agent.tensorboard, self.step, scalars)
        self._window_start = (time.perf_counter(), self.step)

    # ------------------------------------------------------------------ the loop

    def step_and_update(self, end: int) -> None:
        """One step of every agent: the environment step (lines 7-10), then, after the warm-up, the update
        (lines 11-22), which starts the next environment step first where ``overlaps_next_step(end)``."""
        if self._stepping is None:  # (else the previous update started this step: rl.overlap_env_update)
            self.start_env_step()
        self.finish_env_step()
        if self.step > self.cfg.learning_starts:
            overlap = self.overlaps_next_step(end)
            self.overlapped_steps += overlap
            self.gradient_step(meanwhile=self.start_env_step if overlap else None)

    def run(self, progress: Progress = NULL_PROGRESS, name: str = "train", stop_at: int | None = None) -> None:
        """Steps until ``cfg.total_steps``, evaluating and checkpointing; ``stop_at`` stops early without a
        checkpoint, as a killed run would (for tests of resumption)."""
        cfg = self.cfg
        end = cfg.total_steps if stop_at is None else min(stop_at, cfg.total_steps)
        if self.td3.precision_note is not None:  # e.g. bf16 where a probe shows it slower (fdrl.devices)
            progress.info(f"{name}: {self.td3.precision_note}")
        progress.start(name, cfg.total_steps)
        progress.advance(name, self.step)
        while self.step < end:
            self.step_and_update(end)
            if self.step % cfg.eval_every == 0:
                self.record_evaluation()
            if self.checkpoint_path is not None and (self.step % cfg.checkpoint_every == 0
                                                     or self.step == cfg.total_steps):
                # the final checkpoint keeps the agents but not the replay buffers (GBs at the paper's size)
                self.check_losses()  # never overwrite the last good checkpoint with a diverged model
                self.save_checkpoint(self.checkpoint_path, with_buffer=self.step < cfg.total_steps)
            progress.advance(name)

    # ------------------------------------------------------------------ checkpoints

    def save_checkpoint(self, path: Path, with_buffer: bool = True) -> None:
        """Networks, optimisers, buffers, generators, environment bookkeeping and results, in one atomic file."""
        from safetensors.torch import save_file

        tensors = {**self.td3.state_dict(), **(self.buffer.state_dict() if with_buffer else {})}
        tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
        state = {"step": self.step, "prefilled": self.prefilled, "resets": self.resets,
                 "episode_start": self.episode_start, "evaluations": self.evaluations,
                 "rngs": [rng.bit_generator.state for rng in self.rngs], "results": self.results,
                 "agents": [[a.method, a.task, a.seed_index, a.seed] for a in self.agents]}
        with atomic_path(path) as tmp:
            save_file(tensors, str(tmp), metadata={"state": json.dumps(state)})

    def load_checkpoint(self, path: Path) -> None:
        """Restore everything ``save_checkpoint`` wrote and bring each environment back to its exact state."""
        if self.step != 0 or self.evaluations != 0:
            raise RuntimeError("load_checkpoint restores a freshly constructed trainer only")
        tensors = load_tensors(path)
        state = checkpoint_state(path)
        expected = [[a.method, a.task, a.seed_index, a.seed] for a in self.agents]
        if state["agents"] != expected:
            raise DataError(f"checkpoint {path} belongs to other agents ({state['agents']}); delete it to start over")
        if state.get("prefilled", 0) != self.prefilled:
            raise DataError(f"checkpoint {path} has {state.get('prefilled', 0)} offline rows before its first step, "
                            f"this trainer {self.prefilled} (rl.replay_offline differs); use the checkpoint's "
                            f"setting or delete it to start over")
        self.td3.load_state_dict(tensors)
        self.step, self.resets, self.episode_start = state["step"], state["resets"], state["episode_start"]
        if "buffer.position" not in tensors:
            if self.step < self.cfg.total_steps:
                raise DataError(f"checkpoint {path} has no replay buffer but the run is not complete; "
                                f"delete it to start over")
            self.results = [[tuple(row) for row in rows] for rows in state["results"]]
            for agent, rows in zip(self.agents, self.results, strict=True):
                write_results(agent, rows)
            return  # a completed run: nothing left to step
        self.buffer.load_state_dict(tensors)
        for rng, rng_state in zip(self.rngs, state["rngs"], strict=True):
            rng.bit_generator.state = rng_state
        self.results = [[tuple(row) for row in rows] for rows in state["results"]]
        self.evaluations = state["evaluations"]
        self.obs = self._replay_environments(path)
        K = len(self.agents)
        if self.evaluations:
            self.envs.replay("eval", [self.evaluations * self.cfg.eval_episodes] * K, [None] * K)

    def buffer_row(self, step: int) -> int:
        """The replay row that holds the transition of environment step ``step`` (counted from 0)."""
        return (self.prefilled + step) % self.buffer.capacity

    def _replay_environments(self, path: Path) -> np.ndarray:
        """Rebuild every agent's training environment: the same number of resets, then this episode's actions."""
        capacity, K = self.buffer.capacity, len(self.agents)
        episodes = []
        for k in range(K):
            if self.step - self.episode_start[k] > capacity:
                raise DataError(f"checkpoint {path}: the current episode is longer than the replay buffer; "
                                f"raise rl.buffer_size or start over")
            rows = [self.buffer_row(t) for t in range(self.episode_start[k], self.step)]
            episodes.append(self.buffer.data["actions"][k, rows].cpu().numpy() if rows else None)
        # the fresh trainer's environments have been reset once already
        replayed = self.envs.replay("train", [r - 1 for r in self.resets], episodes)
        obs = np.where(np.isnan(replayed).all(axis=1, keepdims=True), self.obs, replayed)
        for k in range(K):
            saved = self.buffer.data["next_observations"][k, self.buffer_row(self.step - 1)].cpu().numpy()
            if episodes[k] is not None and not np.allclose(obs[k], saved):
                raise DataError(f"checkpoint {path}: replaying {self.agents[k].task}'s episode did not reproduce "
                                f"its state; delete the checkpoint to start over")
        return obs.astype(np.float32)
