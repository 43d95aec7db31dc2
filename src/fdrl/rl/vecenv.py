"""The K agents' environments, stepped in this process or in W worker processes over shared memory.

Each agent owns two environments: its training environment (seed ``AgentSpec.env_seed``) and its evaluation
environment (``AgentSpec.eval_seed``, made on first use: ``make_env`` costs seconds). Both implementations
give the same observations, rewards and flags for the same seeds and actions, bit for bit (MuJoCo is
deterministic and every environment is independent), so ``rl.env_workers`` changes speed, never results.

- ``InProcessEnvs``: the environments one after another in this process (``rl.env_workers`` = 1).
- ``WorkerEnvs``: W spawned processes, each owning a contiguous slice of the agents. Actions, observations,
  rewards and flags travel through one shared-memory block; the pipes carry only short commands. A
  worker that dies stops the run with a one-line ``EnvWorkerError`` (a rerun resumes from the last
  checkpoint); every worker dies with this process (``fdrl.workers.watch_parent``) and is reaped by ``close``.

Choose with ``make_envs``; ``env_workers`` resolves ``rl.env_workers`` = 0 (auto).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import traceback
from dataclasses import dataclass
from multiprocessing.connection import wait

import numpy as np

from fdrl.envs import ACTION_DIM, OBS_DIM, make_env
from fdrl.errors import TrainingError
from fdrl.workers import usable_cores, watch_parent

GROUPS = ("train", "eval")
"""Every agent's two environments: its training and its evaluation environment."""


class EnvWorkerError(TrainingError):
    """An environment worker process died or failed; the run stops (a rerun resumes from the last checkpoint)."""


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


class _Stepping:
    """``step`` as ``step_async`` then ``step_wait``: between the two the caller may compute (the trainer's update,
    ``rl.overlap_env_update``) while worker processes step; no other command may come between them."""

    _pending = None

    def step(self, group: str, actions: np.ndarray, active: np.ndarray | None = None) -> Step:
        """Step the ``active`` environments of ``group`` (all if None) with ``actions`` [K, ACTION_DIM] float32."""
        self.step_async(group, actions, active)
        return self.step_wait()


class _Envs:
    """Environments of K agents, two groups each; ``_step_one`` and friends are shared by both implementations."""

    def __init__(self, specs: dict[str, list[tuple[str, int]]], episode_steps: int) -> None:
        self.specs, self.episode_steps = specs, episode_steps
        self.envs: dict[str, list | None] = {"train": None, "eval": None}

    def _group(self, group: str, indices) -> list:
        if self.envs[group] is None:  # made on first use, the evaluation environments cost seconds each
            self.envs[group] = {k: make_env(*self.specs[group][k], self.episode_steps) for k in indices}
        return self.envs[group]

    def _reset_one(self, group: str, k: int, out: np.ndarray) -> None:
        out[:] = _obs(self.envs[group][k].reset()[0])

    def _step_one(self, group: str, k: int, action: np.ndarray, step: Step) -> None:
        o, r, terminated, truncated, info = self.envs[group][k].step(action)
        step.obs[k], step.reward[k] = _obs(o), r
        step.terminated[k], step.truncated[k] = bool(terminated), bool(truncated)
        step.success[k] = bool(info.get("success", 0.0))

    def _replay_one(self, group: str, k: int, resets: int, actions: np.ndarray | None, out: np.ndarray) -> None:
        env = self.envs[group][k]
        for _ in range(resets):
            out[:] = _obs(env.reset()[0])
        for action in actions if actions is not None else ():
            out[:] = _obs(env.step(action)[0])


class InProcessEnvs(_Stepping, _Envs):
    """The environments stepped one after another in this process."""

    def __init__(self, specs: dict[str, list[tuple[str, int]]], episode_steps: int) -> None:
        super().__init__(specs, episode_steps)
        self.K = len(specs["train"])
        self._group("train", range(self.K))

    workers = 1
    pids: list[int] = []

    def open(self, group: str) -> None:
        """Make ``group``'s environments now (else on first use)."""
        self._group(group, range(self.K))

    def reset(self, group: str, indices) -> np.ndarray:
        """Reset environments ``indices`` of ``group``: their first observations [len(indices), OBS_DIM]."""
        self._group(group, range(self.K))
        out = np.empty((len(indices), OBS_DIM), np.float32)
        for i, k in enumerate(indices):
            self._reset_one(group, int(k), out[i])
        return out

    def step_async(self, group: str, actions: np.ndarray, active: np.ndarray | None = None) -> None:
        """Start a step of the ``active`` environments of ``group`` (all if None) with ``actions`` [K, ACTION_DIM]
        float32; ``step_wait`` does it here (this process has no one to hand it to)."""
        self._pending = (group, actions.copy(), None if active is None else active.copy())

    def step_wait(self) -> Step:
        """The step ``step_async`` started."""
        group, actions, active = self._pending
        self._pending = None
        self._group(group, range(self.K))
        step = _empty_step(self.K)
        for k in range(self.K) if active is None else np.flatnonzero(active):
            self._step_one(group, int(k), actions[k], step)
        return step

    def replay(self, group: str, resets: list[int], actions: list[np.ndarray | None]) -> np.ndarray:
        """Bring environments back to a saved state: ``resets[k]`` more resets, then ``actions[k]`` [n, 4] steps.
        Returns the last observation of each (NaN where nothing was done)."""
        self._group(group, range(self.K))
        out = np.full((self.K, OBS_DIM), np.nan, np.float32)
        for k in range(self.K):
            self._replay_one(group, k, resets[k], actions[k], out[k])
        return out

    def close(self) -> None:
        self.envs = {"train": None, "eval": None}


def _empty_step(K: int) -> Step:
    return Step(np.zeros((K, OBS_DIM), np.float32), np.zeros(K), np.zeros(K, bool), np.zeros(K, bool),
                np.zeros(K, bool))


# ---------------------------------------------------------------------- worker processes

def _layout(K: int) -> dict[str, tuple[int, tuple[int, ...], np.dtype]]:
    """Offsets, shapes and dtypes of the shared block's arrays (every offset a multiple of 8)."""
    fields = {"actions": ((K, ACTION_DIM), np.float32), "obs": ((K, OBS_DIM), np.float32),
              "reward": ((K,), np.float64), "terminated": ((K,), np.bool_), "truncated": ((K,), np.bool_),
              "success": ((K,), np.bool_), "active": ((K,), np.bool_)}
    out, offset = {}, 0
    for name, (shape, dtype) in fields.items():
        out[name] = (offset, shape, np.dtype(dtype))
        offset += -(-int(np.prod(shape)) * np.dtype(dtype).itemsize // 8) * 8
    out["_size"] = (offset, (), np.dtype(np.uint8))
    return out


def _views(raw, K: int) -> dict[str, np.ndarray]:
    buffer = np.frombuffer(raw, dtype=np.uint8)
    return {name: buffer[offset:offset + int(np.prod(shape)) * dtype.itemsize].view(dtype).reshape(shape)
            for name, (offset, shape, dtype) in _layout(K).items() if name != "_size"}


def _worker(conn, raw, K: int, indices: list[int], specs: dict, episode_steps: int, parent: int) -> None:
    """One worker's loop: owns the environments of agents ``indices``; answers each command with ("ok", x)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle; it closes us
    watch_parent(parent)
    shared = _views(raw, K)
    envs = _Envs(specs, episode_steps)
    step = Step(shared["obs"], shared["reward"], shared["terminated"], shared["truncated"], shared["success"])
    try:
        envs._group("train", indices)
        conn.send(("ok", None))
        while True:
            command, *args = conn.recv()
            if command == "close":
                conn.send(("ok", None))
                return
            group = args[0]
            envs._group(group, indices)
            if command == "step":
                for k in indices:
                    if shared["active"][k]:
                        envs._step_one(group, k, shared["actions"][k].copy(), step)
                conn.send(("ok", None))
            elif command == "reset":
                for k in args[1]:
                    envs._reset_one(group, k, shared["obs"][k])
                conn.send(("ok", None))
            elif command == "replay":
                resets, actions = args[1], args[2]
                out = {k: np.full(OBS_DIM, np.nan, np.float32) for k in resets}
                for k in resets:
                    envs._replay_one(group, k, resets[k], actions[k], out[k])
                conn.send(("ok", out))
            else:
                raise ValueError(f"unknown command {command!r}")
    except (EOFError, KeyboardInterrupt):
        return
    except BaseException as error:  # noqa: BLE001  (reported to the main process, which raises it)
        with contextlib.suppress(OSError):
            conn.send(("error", f"{type(error).__name__}: {error}", traceback.format_exc()))


class WorkerEnvs(_Stepping):
    """The environments of K agents in ``workers`` spawned processes, agents split into contiguous slices."""

    def __init__(self, specs: dict[str, list[tuple[str, int]]], episode_steps: int, workers: int) -> None:
        self.K = K = len(specs["train"])
        self.workers = workers
        context = multiprocessing.get_context("spawn")
        self._raw = context.RawArray("B", _layout(K)["_size"][0])
        self.shared = _views(self._raw, K)
        self.slices = [list(map(int, s)) for s in np.array_split(np.arange(K), workers)]
        self.processes, self.conns = [], []
        self.step_count = 0
        try:
            for i, indices in enumerate(self.slices):
                parent_end, child_end = context.Pipe()
                process = context.Process(target=_worker, name=f"fdrl-env-worker-{i}", daemon=True,
                                          args=(child_end, self._raw, K, indices, specs, episode_steps, os.getpid()))
                process.start()
                child_end.close()  # so that a dead worker's pipe reads as closed here
                self.processes.append(process)
                self.conns.append(parent_end)
            self._gather(range(workers), "start")
        except BaseException:
            self.close()
            raise

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.processes]

    def _send(self, i: int, message: tuple) -> None:
        try:
            self.conns[i].send(message)
        except (BrokenPipeError, ConnectionResetError, EOFError):
            self._died(i, message[0])

    def _died(self, i: int, what: str):
        process = self.processes[i]
        process.join(timeout=1.0)
        code = process.exitcode
        how = f"was killed by signal {-code}" if code is not None and code < 0 else f"exited with code {code}"
        slice_ = self.slices[i]
        raise EnvWorkerError(f"environment worker {i} of {self.workers} (pid {process.pid}, agents {slice_[0]}-"
                             f"{slice_[-1]}) {how} during {what}; the run stops here: rerun the same command to "
                             f"resume from the last checkpoint")

    def _gather(self, workers, what: str) -> list:
        """Each worker's reply, in the order of ``workers``; a worker that dies or fails raises ``EnvWorkerError``."""
        pending, replies = set(workers), {}
        by_object = {}
        for i in pending:
            by_object[self.conns[i]] = i
            by_object[self.processes[i].sentinel] = i
        while pending:
            ready = wait([self.conns[i] for i in pending] + [self.processes[i].sentinel for i in pending])
            for obj in ready:
                i = by_object[obj]
                if i not in pending:
                    continue
                conn = self.conns[i]
                if conn.poll():
                    try:
                        reply = conn.recv()
                    except (EOFError, ConnectionResetError):
                        self._died(i, what)
                    if reply[0] == "error":
                        raise EnvWorkerError(f"environment worker {i} failed during {what}: {reply[1]}")
                    replies[i] = reply[1]
                    pending.discard(i)
                elif not self.processes[i].is_alive():
                    self._died(i, what)
        return [replies[i] for i in workers]

    def _workers_of(self, indices) -> dict[int, list[int]]:
        out: dict[int, list[int]] = {}
        for i, slice_ in enumerate(self.slices):
            mine = [int(k) for k in indices if slice_[0] <= k <= slice_[-1]]
            if mine:
                out[i] = mine
        return out

    def open(self, group: str) -> None:
        """Make ``group``'s environments now, in every worker at once (else on first use)."""
        for i in range(self.workers):
            self._send(i, ("reset", group, []))
        self._gather(range(self.workers), f"making the {group} environments")

    def reset(self, group: str, indices) -> np.ndarray:
        by_worker = self._workers_of(indices)
        for i, mine in by_worker.items():
            self._send(i, ("reset", group, mine))
        self._gather(list(by_worker), f"a reset of the {group} environments")
        return self.shared["obs"][np.asarray(indices, dtype=np.int64)].copy()

    def step_async(self, group: str, actions: np.ndarray, active: np.ndarray | None = None) -> None:
        """Hand the step to the workers and return at once (``step_wait`` collects it)."""
        shared = self.shared
        shared["actions"][:] = actions
        shared["active"][:] = True if active is None else active
        busy = list(self._workers_of(np.flatnonzero(shared["active"])))
        for i in busy:
            self._send(i, ("step", group))
        self._pending = (group, busy)

    def step_wait(self) -> Step:
        group, busy = self._pending
        self._pending = None
        self._gather(busy, f"a step of the {group} environments")
        shared = self.shared
        return Step(shared["obs"].copy(), shared["reward"].copy(), shared["terminated"].copy(),
                    shared["truncated"].copy(), shared["success"].copy())

    def replay(self, group: str, resets: list[int], actions: list[np.ndarray | None]) -> np.ndarray:
        by_worker = self._workers_of(range(self.K))
        for i, mine in by_worker.items():
            self._send(i, ("replay", group, {k: resets[k] for k in mine}, {k: actions[k] for k in mine}))
        out = np.full((self.K, OBS_DIM), np.nan, np.float32)
        for reply in self._gather(list(by_worker), f"the replay of the {group} environments"):
            for k, obs in reply.items():
                out[k] = obs
        return out

    def close(self) -> None:
        """Stop every worker (asked first, then killed) and reap it; safe to call twice."""
        for i, process in enumerate(self.processes):
            if process.is_alive():
                with contextlib.suppress(OSError):
                    self.conns[i].send(("close",))
        for process in self.processes:
            process.join(timeout=5.0)
            if process.is_alive():
                process.kill()
                process.join(timeout=5.0)
        for conn in self.conns:
            conn.close()
        self.processes, self.conns = [], []


def make_envs(specs: dict[str, list[tuple[str, int]]], episode_steps: int, workers: int):
    """``InProcessEnvs`` for ``workers`` <= 1, else ``WorkerEnvs`` with that many processes."""
    return InProcessEnvs(specs, episode_steps) if workers <= 1 else WorkerEnvs(specs, episode_steps, workers)
