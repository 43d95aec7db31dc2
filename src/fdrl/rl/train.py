"""Algorithm 2's training loop for K agents in lockstep: one environment each, one batched TD3 update per step.

Every agent owns its environments (training and evaluation), its replay rows and a numpy generator
from which all of its randomness is drawn (warm-up actions, exploration noise, minibatch indices,
target smoothing noise, and for ``local`` the offline rows, pairs and wrong actions of eq 1-8), so
agent k behaves exactly as it would alone with the same seed.

Checkpoints (one safetensors file for the batch) hold the networks, Adam states, replay buffers,
generator states and results; environments are restored by replaying their resets and the actions
of the current episode from the buffer (MuJoCo is deterministic), so a resumed run continues with
the same results as an uninterrupted one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fdrl.config import RLSection
from fdrl.envs import ACTION_DIM, OBS_DIM, make_env
from fdrl.errors import DataError, check_finite
from fdrl.io import atomic_path, write_text
from fdrl.live import log_scalars
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.rl.buffer import Batch, StackedReplayBuffer
from fdrl.rl.local import OfflineData, RepresentationBatch
from fdrl.rl.td3 import BatchedTD3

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


def write_results(agent: AgentSpec, rows: list[tuple[int, float, float]]) -> None:
    """Rewrite ``results.csv`` (method, task, seed, step, success, return), one row per evaluation."""
    lines = [",".join(RESULT_COLUMNS)]
    lines += [f"{agent.method},{agent.task},{agent.seed_index},{step},{success:g},{ret:.6g}"
              for step, success, ret in rows]
    write_text(agent.directory / "results.csv", "\n".join(lines) + "\n")


def _obs(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


class BatchedTrainer:
    """Trains ``agents`` with one ``BatchedTD3``; ``run`` steps to ``cfg.total_steps``.

    ``offline``: the agents' offline datasets, needed (and only used) when ``td3`` trains its representation
    (``local``, ``fdrl.rl.local``).
    """

    def __init__(self, agents: list[AgentSpec], cfg: RLSection, td3: BatchedTD3, episode_steps: int,
                 checkpoint: Path | None, terminate_on_success: bool = False,
                 offline: OfflineData | None = None) -> None:
        if td3.trains_representation and offline is None:
            raise ValueError("a trainer of a BatchedTD3 that trains its representation needs its offline data")
        self.agents, self.cfg, self.td3 = agents, cfg, td3
        self.offline = offline if td3.trains_representation else None
        self.episode_steps, self.checkpoint_path = episode_steps, checkpoint
        self.terminate_on_success = terminate_on_success
        K = len(agents)
        self.reward_scale = np.full(K, cfg.reward_scale, np.float32)  # per agent (the learning check varies it)
        self.buffer = StackedReplayBuffer(K, min(cfg.buffer_size, cfg.total_steps), OBS_DIM, ACTION_DIM, td3.device)
        self.rngs = [np.random.default_rng(a.seed) for a in agents]
        self.envs = [make_env(a.task, a.env_seed, episode_steps) for a in agents]
        self._eval_envs: list | None = None  # made on first use: make_env costs seconds (50 goal resets)
        self.step = 0
        self.resets = [0] * K
        self.evaluations = 0
        self.episode_start = [0] * K
        self.results: list[list[tuple[int, float, float]]] = [[] for _ in agents]
        self.last_losses: dict[str, torch.Tensor] = {}
        self.obs = np.stack([self._reset(k) for k in range(K)])

    def _reset(self, k: int) -> np.ndarray:
        self.resets[k] += 1
        self.episode_start[k] = self.step
        return _obs(self.envs[k].reset()[0])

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
        actions = self._actions()
        K = len(self.agents)
        next_obs = np.empty((K, OBS_DIM), np.float32)
        rewards, dones, ended = np.empty(K, np.float32), np.zeros(K, np.float32), np.zeros(K, bool)
        for k, env in enumerate(self.envs):
            o, r, terminated, truncated, info = env.step(actions[k])
            next_obs[k], rewards[k] = _obs(o), r
            success = bool(info.get("success", 0.0))
            terminal = terminated or (self.terminate_on_success and success)
            dones[k] = float(terminal)  # a truncation is not terminal: the TD target bootstraps from s'
            ended[k] = terminal or truncated
        self.buffer.add(self.obs, actions, rewards * self.reward_scale, next_obs, dones)
        self.step += 1
        self.obs = next_obs
        for k in np.flatnonzero(ended):
            self.obs[k] = self._reset(k)

    def sample_minibatch(self) -> tuple[Batch, torch.Tensor]:
        """Each agent's minibatch and target smoothing noise [K, B, 4], drawn from its own generator."""
        B = self.cfg.batch_size
        indices = np.stack([rng.integers(0, self.buffer.size, B) for rng in self.rngs])
        noise = np.stack([rng.standard_normal((B, ACTION_DIM), dtype=np.float32) for rng in self.rngs])
        noise = torch.as_tensor(noise * np.float32(self.cfg.target_noise), device=self.td3.device)
        return self.buffer.sample(indices), noise

    def sample_representation_batch(self) -> RepresentationBatch:
        """``local``: each agent's offline (and ``rl.local_replay_fraction`` replay) rows for eq 1-8, drawn from
        its own generator after its minibatch and noise."""
        draws = [self.offline.draw(k, rng, self.buffer.size) for k, rng in enumerate(self.rngs)]
        return self.offline.gather(draws, self.buffer)

    def train_step(self) -> None:
        """One batched TD3 update of every agent on its own minibatch (and, for ``local``, its offline rows)."""
        batch, noise = self.sample_minibatch()
        representation_batch = None if self.offline is None else self.sample_representation_batch()
        self.last_losses = self.td3.update(batch, noise, representation_batch)

    # ------------------------------------------------------------------ evaluation

    @property
    def eval_envs(self) -> list:
        """Each agent's evaluation environment (its own seed, separate from the training environment)."""
        if self._eval_envs is None:
            self._eval_envs = [make_env(a.task, a.eval_seed, self.episode_steps) for a in self.agents]
        return self._eval_envs

    def evaluate(self) -> tuple[np.ndarray, np.ndarray]:
        """``eval_episodes`` episodes of each agent's deterministic policy on its own evaluation environment.

        Returns success rate in percent and mean return per agent. An episode succeeds when
        ``info['success']`` is true at any step; it runs to truncation (or termination).
        """
        K, episodes, envs = len(self.agents), self.cfg.eval_episodes, self.eval_envs
        self.evaluations += 1
        successes, returns = np.zeros((K, episodes)), np.zeros((K, episodes))
        for e in range(episodes):
            obs = np.stack([_obs(env.reset()[0]) for env in envs])
            running = np.ones(K, bool)
            for _ in range(self.episode_steps):
                actions = self.td3.act(torch.as_tensor(obs, device=self.td3.device)[:, None])[:, 0].cpu().numpy()
                for k in np.flatnonzero(running):
                    o, r, terminated, truncated, info = envs[k].step(np.clip(actions[k], -1.0, 1.0))
                    obs[k] = _obs(o)
                    returns[k, e] += r
                    successes[k, e] = max(successes[k, e], float(bool(info.get("success", 0.0))))
                    running[k] = not (terminated or truncated)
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
        self.check_losses()
        success, returns = self.evaluate()
        for k, agent in enumerate(self.agents):
            self.results[k].append((self.step, float(success[k]), float(returns[k])))
            write_results(agent, self.results[k])
            if agent.tensorboard is not None:
                scalars = {"success": success[k], "return": returns[k]}
                scalars.update({n: float(v[k]) for n, v in self.last_losses.items()})
                log_scalars(agent.tensorboard, self.step, scalars)

    # ------------------------------------------------------------------ the loop

    def run(self, progress: Progress = NULL_PROGRESS, name: str = "train", stop_at: int | None = None) -> None:
        """Steps until ``cfg.total_steps``, evaluating and checkpointing; ``stop_at`` stops early without a
        checkpoint, as a killed run would (for tests of resumption)."""
        cfg = self.cfg
        end = cfg.total_steps if stop_at is None else min(stop_at, cfg.total_steps)
        progress.start(name, cfg.total_steps)
        progress.advance(name, self.step)
        while self.step < end:
            self.env_step()
            if self.step > cfg.learning_starts:
                self.train_step()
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
        state = {"step": self.step, "resets": self.resets, "episode_start": self.episode_start,
                 "evaluations": self.evaluations,
                 "rngs": [rng.bit_generator.state for rng in self.rngs], "results": self.results,
                 "agents": [[a.method, a.task, a.seed_index, a.seed] for a in self.agents]}
        with atomic_path(path) as tmp:
            save_file(tensors, str(tmp), metadata={"state": json.dumps(state)})

    def load_checkpoint(self, path: Path) -> None:
        """Restore everything ``save_checkpoint`` wrote and bring each environment back to its exact state."""
        from safetensors import safe_open

        from fdrl.io import load_tensors

        if self.step != 0 or self.evaluations != 0:
            raise RuntimeError("load_checkpoint restores a freshly constructed trainer only")
        tensors = load_tensors(path)
        with safe_open(str(path), framework="pt") as fh:
            state = json.loads((fh.metadata() or {})["state"])
        expected = [[a.method, a.task, a.seed_index, a.seed] for a in self.agents]
        if state["agents"] != expected:
            raise DataError(f"checkpoint {path} belongs to other agents ({state['agents']}); delete it to start over")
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
        for k in range(len(self.agents)):
            self.obs[k] = self._replay_environment(k, path)
            for _ in range(self.evaluations * self.cfg.eval_episodes):
                self.eval_envs[k].reset()

    def _replay_environment(self, k: int, path: Path) -> np.ndarray:
        """Rebuild agent k's training environment: the same number of resets, then this episode's actions."""
        agent, env = self.agents[k], self.envs[k]
        obs = self.obs[k]
        for _ in range(self.resets[k] - 1):  # the fresh trainer's environment has been reset once already
            obs = _obs(env.reset()[0])
        steps = self.step - self.episode_start[k]
        if steps > self.buffer.capacity:
            raise DataError(f"checkpoint {path}: the current episode is longer than the replay buffer; "
                            f"raise rl.buffer_size or start over")
        actions = self.buffer.data["actions"][k]
        for t in range(self.episode_start[k], self.step):
            obs = _obs(env.step(actions[t % self.buffer.capacity].cpu().numpy())[0])
        if steps and not np.allclose(obs, self.buffer.data["next_observations"][k, (self.step - 1) %
                                                                                 self.buffer.capacity].cpu().numpy()):
            raise DataError(f"checkpoint {path}: replaying {agent.task}'s episode did not reproduce its state; "
                            f"delete the checkpoint to start over")
        return obs
