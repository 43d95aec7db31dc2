"""The K agents' environments, stepped in this process or in W worker processes (gymnasium's ``AsyncVectorEnv``).

Each agent owns two environments: its training environment (seed ``AgentSpec.env_seed``) and its evaluation
environment (``AgentSpec.eval_seed``, made on first use: ``make_env`` costs seconds). The agents are split into W
contiguous slices; an ``AgentSlice`` holds one slice's environments as one gymnasium environment, and
``AgentEnvs`` steps the W slices: in this process for W = 1 (``rl.env_workers``), else as the sub-environments of
an ``AsyncVectorEnv`` (one spawned process each; a step's results come back in shared memory, only the actions go
through the pipes). Every agent's environment sees the same resets and actions either way and MuJoCo is
deterministic, so W changes speed, never results.

The vector env never resets by itself (``AutoresetMode.DISABLED``): the trainer resets finished episodes, and
counts the resets for resuming from a checkpoint (``replay``); gymnasium's default ``NEXT_STEP`` would spend the
step after a truncation on a reset the trainer did not ask for. A worker that dies stops the run with a one-line
``TrainingError`` (a rerun resumes from the last checkpoint); every worker dies with this process
(``fdrl.workers.watch_parent``) and is reaped by ``close``.

Choose W with ``env_workers``, which resolves ``rl.env_workers`` = 0 (auto).
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import time
from dataclasses import dataclass

import gymnasium
import numpy as np
from gymnasium import logger, spaces
from gymnasium.vector import AsyncVectorEnv, AutoresetMode

from fdrl.envs import ACTION_DIM, OBS_DIM, make_env
from fdrl.errors import TrainingError
from fdrl.workers import usable_cores, watch_parent

GROUPS = ("train", "eval")
"""Every agent's two environments: its training and its evaluation environment."""


def env_workers(setting: int, agents: int, device: str | object) -> int:
    """Environment worker processes for ``agents`` agents; 1 = step them in this process.

    ``setting`` is ``rl.env_workers``; 0 (auto) = in this process on a CPU, where ``rl.parallel_methods`` already
    gives every core a trainer, so workers would only compete for it (docs/scaling.md), and on a
    GPU one worker per usable core but the trainer's own (in this process when that leaves fewer than two).
    Never more workers than agents.
    """
    wanted = setting
    if wanted == 0:
        wanted = usable_cores() - 1 if str(device).startswith("cuda") else 1
        wanted = wanted if wanted >= 2 else 1
    return max(1, min(wanted, agents))


@dataclass
class Step:
    """One step of every active environment of a group (rows of inactive ones are left as they were)."""

    obs: np.ndarray         # [K, OBS_DIM] float32, s' (before any reset)
    reward: np.ndarray      # [K] float64, as the environment returned it
    terminated: np.ndarray  # [K] bool
    truncated: np.ndarray   # [K] bool
    success: np.ndarray     # [K] bool, info['success']


def _obs(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


class AgentSlice(gymnasium.Env):
    """The training and evaluation environments of agents ``indices`` as one gymnasium environment of ``width``
    rows (a slice shorter than ``width`` leaves its last rows unused, so that all slices share one space).

    An action is one float32 array [width, ACTION_DIM + 2]: per row its action, then 1 where the row steps, then
    the group (an index into ``GROUPS``, the same in every row). ``reset`` takes the group and the agents to reset
    as options. The observation holds the whole step, one float64 row per agent (float32 observations are exact
    in it): its latest observation in that group, then the step's reward, terminated, truncated and
    info['success'] (0 in rows that did not step), so that in workers all of it travels in shared memory.
    """

    def __init__(self, specs: dict[str, list[tuple[str, int]]], indices: list[int], width: int,
                 episode_steps: int) -> None:
        self.specs, self.indices, self.episode_steps, self.width = specs, indices, episode_steps, width
        self.observation_space = spaces.Box(-np.inf, np.inf, (width, OBS_DIM + 4), np.float64)
        self.action_space = spaces.Box(-np.inf, np.inf, (width, ACTION_DIM + 2), np.float32)
        self.envs: dict[str, list | None] = dict.fromkeys(GROUPS)
        self.obs = {group: np.zeros((width, OBS_DIM), np.float32) for group in GROUPS}

    def _group(self, group: str) -> list:
        if self.envs[group] is None:  # made on first use, the evaluation environments cost seconds each
            self.envs[group] = [make_env(*self.specs[group][k], self.episode_steps) for k in self.indices]
        return self.envs[group]

    def make_group(self, group: str) -> None:
        """Make ``group``'s environments now (else on first use)."""
        self._group(group)

    def reset(self, *, seed=None, options: dict) -> tuple[np.ndarray, dict]:
        """Reset the environments of ``options['group']`` whose agents are in ``options['agents']``."""
        group, agents = options["group"], options["agents"]
        envs, obs = self._group(group), self.obs[group]
        for row, k in enumerate(self.indices):
            if k in agents:
                obs[row] = _obs(envs[row].reset()[0])
        return np.concatenate([obs, np.zeros((self.width, 4))], axis=1), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Step the active rows of the action's group; the others' reward and flags are 0 and their obs as it was."""
        group = GROUPS[int(action[0, -1])]
        envs, obs = self._group(group), self.obs[group]
        out = np.zeros((self.width, 4))
        for row in np.flatnonzero(action[:len(envs), ACTION_DIM]):
            o, reward, terminated, truncated, info = envs[row].step(action[row, :ACTION_DIM])
            obs[row] = _obs(o)
            out[row] = reward, bool(terminated), bool(truncated), bool(info.get("success", 0.0))
        return np.concatenate([obs, out], axis=1), 0.0, False, False, {}

    def replay(self, group: str, resets: list[int], actions: list[np.ndarray | None]) -> np.ndarray:
        """``resets[k]`` more resets of agent k's environment, then the steps ``actions[k]`` [n, 4]; the last
        observation of each of this slice's agents [len(indices), OBS_DIM] (NaN where nothing was done)."""
        envs, out = self._group(group), np.full((len(self.indices), OBS_DIM), np.nan, np.float32)
        for row, k in enumerate(self.indices):
            for _ in range(resets[k]):
                out[row] = _obs(envs[row].reset()[0])
            for action in actions[k] if actions[k] is not None else ():
                out[row] = _obs(envs[row].step(action)[0])
        return out


def _slice_in_worker(parent: int, *args) -> AgentSlice:
    """``AsyncVectorEnv``'s thunk: an ``AgentSlice`` in a worker that dies with ``parent`` and leaves Ctrl-C to it
    (the main process closes the workers). ``AsyncVectorEnv`` also calls it once in ``parent``, for the spaces:
    the slice makes its environments on first use, so that costs nothing."""
    if os.getpid() != parent:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        watch_parent(parent)
    return AgentSlice(*args)


class _InProcess:
    """One ``AgentSlice`` stepped in this process, behind the part of ``AsyncVectorEnv``'s interface that
    ``AgentEnvs`` uses (batches of one slice)."""

    processes: list = []
    closed = False

    def __init__(self, env: AgentSlice) -> None:
        self.env = env

    def reset(self, *, options: dict) -> tuple[np.ndarray, dict]:
        options.pop("reset_mask")
        return self.env.reset(options=options)[0][None], {}

    def step_async(self, action: np.ndarray) -> None:
        self._action = action[0]  # stepped by step_wait: this process has no one to hand it to

    def step_wait(self) -> tuple:
        return self.env.step(self._action)[0][None], None, None, None, {}

    def call(self, name: str, *args) -> tuple:
        return (getattr(self.env, name)(*args),)

    def close(self) -> None:
        self.closed = True


@contextlib.contextmanager
def _quiet_gymnasium():
    """gymnasium logs a failed worker's traceback to stderr before raising its error; ours is one line instead."""
    level, logger.min_level = logger.min_level, logger.ERROR + 1
    try:
        yield
    finally:
        logger.min_level = level


class AgentEnvs:
    """The environments of K agents in ``workers`` slices: this process for 1, else an ``AsyncVectorEnv`` of
    ``workers`` spawned processes (``slices``: each one's agents, contiguous, sizes differing by at most one).

    ``step`` is ``step_async`` then ``step_wait``: between the two the caller may compute (the trainer's update,
    ``rl.overlap_env_update``) while worker processes step; no other command may come between them.
    """

    def __init__(self, specs: dict[str, list[tuple[str, int]]], episode_steps: int, workers: int) -> None:
        self.K, self.workers = len(specs["train"]), workers
        self.slices = [list(map(int, s)) for s in np.array_split(np.arange(self.K), workers)]
        self.width = width = len(self.slices[0])
        # agent k's row in the vector env's [workers, width] arrays, flattened
        self.rows = np.concatenate([i * width + np.arange(len(s)) for i, s in enumerate(self.slices)])
        self._pending: str | None = None  # the group of a step handed to the workers, not yet collected
        if workers == 1:
            self.vec = _InProcess(AgentSlice(specs, self.slices[0], width, episode_steps))
        else:
            thunks = [functools.partial(_slice_in_worker, os.getpid(), specs, s, width, episode_steps)
                      for s in self.slices]
            self.vec = AsyncVectorEnv(thunks, shared_memory=True, copy=False, context="spawn",
                                      autoreset_mode=AutoresetMode.DISABLED)
        try:
            self.make_group("train")
        except BaseException:
            self.close()
            raise

    @property
    def processes(self) -> list:
        return list(self.vec.processes)

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.processes]

    @contextlib.contextmanager
    def _guard(self, what: str):
        """Worker failures during ``what`` as one-line ``TrainingError``s (in this process errors pass as raised)."""
        if not self.processes:
            yield
            return
        try:
            with _quiet_gymnasium():
                yield
        except (EOFError, BrokenPipeError, ConnectionResetError):
            self._died(what)
        except Exception as error:  # raised in a worker, re-raised here by AsyncVectorEnv
            raise TrainingError(f"an environment worker failed during {what}: {type(error).__name__}: {error}; "
                                f"the run stops here") from error

    def _died(self, what: str):
        deadline = time.monotonic() + 2.0
        while not (dead := [i for i, p in enumerate(self.processes) if p.exitcode is not None]):
            if time.monotonic() > deadline:
                raise TrainingError(f"an environment worker stopped answering during {what}; the run stops here: "
                                    f"rerun the same command to resume from the last checkpoint")
            time.sleep(0.01)
        i, process = dead[0], self.processes[dead[0]]
        code = process.exitcode
        how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
        raise TrainingError(f"environment worker {i} of {self.workers} (pid {process.pid}, agents "
                            f"{self.slices[i][0]}-{self.slices[i][-1]}) {how} during {what}; the run stops here: "
                            f"rerun the same command to resume from the last checkpoint")

    def make_group(self, group: str) -> None:
        """Make ``group``'s environments now, in every worker at once (else on first use)."""
        with self._guard(f"making the {group} environments"):
            self.vec.call("make_group", group)

    def reset(self, group: str, indices) -> np.ndarray:
        """Reset environments ``indices`` of ``group``: their first observations [len(indices), OBS_DIM]."""
        rows = self.rows[np.asarray(indices, dtype=np.int64)]
        mask = np.zeros(self.workers, bool)
        mask[rows // self.width] = True
        if not mask.any():
            return np.empty((0, OBS_DIM), np.float32)
        with self._guard(f"a reset of the {group} environments"):
            out, _ = self.vec.reset(options={"reset_mask": mask, "group": group, "agents": {int(k) for k in indices}})
        return out.reshape(-1, OBS_DIM + 4)[rows, :OBS_DIM].astype(np.float32)

    def step(self, group: str, actions: np.ndarray, active: np.ndarray | None = None) -> Step:
        """Step the ``active`` environments of ``group`` (all if None) with ``actions`` [K, ACTION_DIM] float32."""
        self.step_async(group, actions, active)
        return self.step_wait()

    def step_async(self, group: str, actions: np.ndarray, active: np.ndarray | None = None) -> None:
        """Hand a step of ``group`` to the workers and return at once (``step_wait`` collects it)."""
        action = np.zeros((self.workers * self.width, ACTION_DIM + 2), np.float32)
        action[self.rows, :ACTION_DIM], action[self.rows, ACTION_DIM] = actions, True if active is None else active
        action[:, -1] = GROUPS.index(group)
        with self._guard(f"a step of the {group} environments"):
            self.vec.step_async(action.reshape(self.workers, self.width, -1))
        self._pending = group

    def step_wait(self) -> Step:
        """The step ``step_async`` started."""
        group = self._pending
        with self._guard(f"a step of the {group} environments"):
            out = self.vec.step_wait()[0]  # the rest is empty: the step is in the observation (AgentSlice)
        self._pending = None  # (not on an error: close then kills the workers rather than wait for them)
        out = out.reshape(-1, OBS_DIM + 4)[self.rows]
        flags = out[:, OBS_DIM + 1:] != 0
        return Step(out[:, :OBS_DIM].astype(np.float32), out[:, OBS_DIM].copy(), *flags.T.copy())

    def replay(self, group: str, resets: list[int], actions: list[np.ndarray | None]) -> np.ndarray:
        """Bring environments back to a saved state: ``resets[k]`` more resets, then ``actions[k]`` [n, 4] steps.
        Returns the last observation of each [K, OBS_DIM] (NaN where nothing was done)."""
        with self._guard(f"the replay of the {group} environments"):
            return np.concatenate(self.vec.call("replay", group, resets, actions))

    def close(self) -> None:
        """Stop every worker (asked; killed if one died or a step is in flight) and reap it; safe to call twice."""
        vec, processes = self.vec, self.processes
        if vec.closed:
            return
        try:
            if self._pending is None and all(p.is_alive() for p in processes):
                with _quiet_gymnasium():
                    vec.close()
        except (EOFError, OSError):
            pass
        finally:
            for process in processes:
                if process.is_alive():
                    process.kill()
                process.join()
            for pipe in getattr(vec, "parent_pipes", []):
                if pipe is not None:
                    pipe.close()
            vec.closed = True
