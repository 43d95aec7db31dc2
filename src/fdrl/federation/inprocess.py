"""The embedded engine (default): every client of a round trained in one batched ``ClientStack``.

A stack row is a ``Member``, one client of one pretraining seed: with ``federation.pretrain_per_seed`` all
seeds of a method train as one batched job (the clients of every seed in one stack, or spread over the
workers), each seed its own federation with its own server state, round logs and encoders. Deterministic
for a seed, resumable after every round, and the fast path on one machine. It calls the same client
functions (``client.client_round``, ``client.finish_clients``) and server function
(``strategies.server_round``) as the Flower app. If the batched step raises, each client is retried alone
from its state before the round, so one failing client is excluded (and logged) instead of stopping the
run. With more than one worker (``federation.embedded_workers``; 0, the default, is one per usable core for
long CPU runs) the members are split over that many worker processes (one stack each, ``_Groups``), which only
pays off on otherwise idle cores; only there can a client group time out (``federation.client_timeout_s``) or die.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool
from operator import attrgetter

import numpy as np

from fdrl.config import Config
from fdrl.data import ClientData
from fdrl.errors import NonFiniteError
from fdrl.federation.client import client_round, create_stack, finish_clients, initial_global, to_numpy
from fdrl.federation.methods import client_ids, encoder_paths, load_client, publish_encoders, summary_dim
from fdrl.federation.protocol import ClientReply, Member, divergence_error
from fdrl.federation.records import ServerState, client_states, load_state, restore_clients, save_state, write_round
from fdrl.federation.strategies import server_round
from fdrl.federation.validation import ReplySpec
from fdrl.io import write_json
from fdrl.layout import RunLayout, pretrain_seeds
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.representation.step import planned_steps, use_compiled_step
from fdrl.workers import WorkerPool, usable_cores, worker_died


def robust_client_round(stack, group: Sequence[Member], data: Sequence[ClientData],
                        global_params: Mapping[int, dict[str, np.ndarray]], round_number: int, config: Config,
                        device: str, method: str) -> tuple[dict[Member, ClientReply], dict[Member, str]]:
    """``client_round`` over the whole stack; if it raises, each member alone, excluding those that raise.

    Returns the replies and ``member -> reason`` for the members that failed; a failed member keeps its
    state from before the round. Member i alone is bitwise identical to member i in the stack. A member
    whose loss becomes NaN or inf is not excluded: ``TrainingError`` (``divergence_error``) stops the run,
    as in the Flower app.
    """
    before = client_states(stack, list(group))
    try:
        replies = client_round(stack, group, data, global_params, round_number, config)
        return dict(zip(group, replies, strict=True)), {}
    except Exception:  # noqa: BLE001 - any client-side error: find which client raised
        pass
    replies, failures = {}, {}
    for i, member in enumerate(group):
        single = create_stack(config, [member.seed], device, stack.compiled)
        single.load_state_arrays(0, before[member])
        try:
            (replies[member],) = client_round(single, [member], [data[i]], global_params, round_number, config)
            stack.load_state_arrays(i, to_numpy(single.state_arrays(0)))
        except NonFiniteError as exc:
            raise divergence_error(method, member.client, round_number, exc.what, exc.value, exc.epoch,
                                   member.seed) from None
        except Exception as exc:  # noqa: BLE001
            failures[member] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            stack.load_state_arrays(i, before[member])
    return replies, failures


class ClientGroup:
    """Some members of the run in one ``ClientStack``, with their data; lives in this or a worker process."""

    def __init__(self, config: Config, layout: RunLayout, method: str, group: Sequence[Member], device: str,
                 states: Mapping[Member, dict[str, np.ndarray]] | None) -> None:
        self.config, self.layout, self.method, self.device = config, layout, method, device
        self.members = list(group)
        loaded: dict[str, ClientData] = {}  # a client's data is shared by its seeds
        for m in self.members:
            if m.client not in loaded:
                loaded[m.client] = load_client(config, layout, method, m.client)
        self.data = [loaded[m.client] for m in self.members]
        compiled = use_compiled_step(config, "embedded", [len(d.train) for d in self.data])
        self.stack = create_stack(config, [m.seed for m in self.members], device, compiled)
        if states:
            restore_clients(self.stack, self.members, states)

    @property
    def compiled(self) -> bool:
        """Whether this group trains with the compiled step (``representation.compile``)."""
        return self.stack.compiled

    def round(self, global_params: Mapping[int, dict[str, np.ndarray]], round_number: int):
        """One round of these members: replies, failures and their new states."""
        replies, failures = robust_client_round(self.stack, self.members, self.data, global_params, round_number,
                                                self.config, self.device, self.method)
        return replies, failures, client_states(self.stack, self.members)

    def finish(self, global_params: Mapping[int, dict[str, np.ndarray]]) -> dict[Member, dict]:
        """Eq 14, the final F_phi fit and the encoder files of these members; the fit's diagnostics."""
        fits = finish_clients(self.stack, self.members, self.data,
                              encoder_paths(self.layout, self.method, self.members), global_params, self.config)
        return dict(zip(self.members, fits, strict=True))


def worker_count(config: Config, rows: int, device: str) -> int:
    """Worker processes of a run: ``federation.embedded_workers``, or for 0 (auto) one per usable CPU core.

    ``rows`` is the number of members (clients x pretraining seeds). Auto starts workers (at most one per
    member) only on the CPU and only when each stack plans at least ``federation.auto_workers_min_steps``
    optimiser steps (estimated from the collect section), so short runs do not pay the workers' start. Any
    count gives bit-identical results: no operation mixes clients.
    """
    if config.federation.embedded_workers > 0:
        return min(config.federation.embedded_workers, rows)
    collect = config.collect
    episodes = collect.random_episodes + collect.expert_episodes
    train_rows = round(episodes * (1.0 - collect.validation_fraction)) * config.run.episode_steps
    short_run = planned_steps(config, [train_rows]) < config.federation.auto_workers_min_steps
    if short_run or not str(device).startswith("cpu"):
        return 1
    return max(1, min(usable_cores(), rows))


def split_members(group: Sequence[Member], workers: int) -> list[list[Member]]:
    """Contiguous, near-equal groups in stack order (``workers`` of them at most)."""
    bounds = np.array_split(np.arange(len(group)), min(workers, len(group)))
    return [[group[i] for i in part] for part in bounds]


def fresh_states(config: Config, group: Sequence[Member], device: str) -> dict[Member, dict[str, np.ndarray]]:
    """Every member's state before its first round (the clients of a seed start from its theta^0)."""
    fresh = {k: to_numpy(create_stack(config, [k], device).state_arrays(0)) for k in {m.seed for m in group}}
    return {m: fresh[m.seed] for m in group}


class _Groups:
    """The members of a run in client groups, each one ``ClientGroup`` held by a ``WorkerPool``: one group in this
    process (a pool of 0 workers), or one worker process per group (one torch thread each), which dies with this
    process. A round is submitted to a worker once it has started and loaded its data, so its timeout counts only
    the round; a worker past it, or dead, is killed and restarted from its members' states before the round."""

    def __init__(self, config: Config, layout: RunLayout, method: str, group: list[Member], device: str,
                 states: Mapping[Member, dict[str, np.ndarray]]) -> None:
        self.args, self.members = (config, layout, method, device), group
        self.before = dict(states)  # every member's state before the next round (a killed worker restarts from it)
        self.parts = split_members(group, worker_count(config, len(group), device))
        self.workers = 0 if len(self.parts) == 1 else 1
        self.pools: list[tuple[WorkerPool, Future]] = []  # each with its future of whether it compiles
        try:
            for part in self.parts:
                self.pools.append(self._pool(part))
        except BaseException:
            self.close()
            raise

    def _pool(self, part: list[Member]) -> tuple[WorkerPool, Future]:
        """A pool holding ``part``'s client group from its states in ``before``, started now."""
        config, layout, method, device = self.args
        pool = WorkerPool(self.workers, config.run.torch_threads or 1, ClientGroup,
                          (config, layout, method, part, device, {m: self.before[m] for m in part}))
        return pool, pool.submit(attrgetter("compiled"))

    def describe(self) -> str:
        where = "one batched stack in this process" if self.workers == 0 else f"{len(self.pools)} worker processes"
        compiled = all(self._get(i, ready, "starting") for i, (_, ready) in enumerate(self.pools))
        return f"{where}, {'compiled' if compiled else 'eager'} training step"

    def _get(self, i: int, future: Future, doing: str):
        """``future``'s result; group ``i``'s worker dead meanwhile is a one-line ``TrainingError``."""
        try:
            return future.result()
        except BrokenProcessPool as exc:
            clients = ", ".join(f"{m.client} (seed {m.seed})" for m in self.parts[i])
            raise worker_died(f"{doing} {self.args[2]}'s clients {clients}") from exc

    def _submit(self, i: int, *args, task=ClientGroup.round) -> Future:
        """Group ``i``'s ``task`` (its round); a worker that died since the last round gives a future holding
        BrokenProcessPool (whether its pool noticed the death before this submit or after), so the round excludes
        its members."""
        try:
            pool, ready = self.pools[i]
            ready.result()
            return pool.submit(task, *args)
        except BrokenProcessPool as exc:
            dead: Future = Future()
            dead.set_exception(exc)
            return dead

    def _result(self, i: int, future: Future, deadline: float, timeout_s: float):
        """Group ``i``'s (replies, failures, states); a worker past the deadline or dead is left out and restarted."""
        try:
            return future.result(timeout=max(0.0, deadline - time.monotonic()))
        except FutureTimeout:
            reason = f"no reply within federation.client_timeout_s={timeout_s:g} s"
        except BrokenProcessPool:
            reason = "its worker process died"
        self.pools[i][0].kill()
        self.pools[i][0].close()
        self.pools[i] = self._pool(self.parts[i])
        return {}, dict.fromkeys(self.parts[i], reason), {m: self.before[m] for m in self.parts[i]}

    def round(self, global_params, round_number: int, timeout_s: float):
        """Every member's round: replies, failures and new states (also kept as the next round's ``before``)."""
        futures = [self._submit(i, global_params, round_number) for i in range(len(self.pools))]
        deadline = time.monotonic() + timeout_s
        replies, failures, states = {}, {}, {}
        for i, future in enumerate(futures):
            group_replies, group_failures, group_states = self._result(i, future, deadline, timeout_s)
            replies |= group_replies
            failures |= group_failures
            states |= group_states
        self.before = states
        return replies, failures, states

    def finish(self, global_params) -> dict[Member, dict]:
        fits: dict[Member, dict] = {}
        futures = [self._submit(i, global_params, task=ClientGroup.finish) for i in range(len(self.pools))]
        for i, future in enumerate(futures):
            fits |= self._get(i, future, "fitting the final dynamics of")
        return fits

    def close(self) -> None:
        for pool, _ in self.pools:
            pool.close()


def run_embedded(config: Config, layout: RunLayout, method: str, device: str = "cpu",
                 progress: Progress = NULL_PROGRESS, seeds: Sequence[int] | None = None) -> None:
    """Run (or resume) ``method``'s rounds for pretraining ``seeds`` (default: ``seeds.pretrain_seeds``) and
    write every client's encoder file and each seed's ``final_fit.json``.

    All seeds train in one batched job. Seeds whose saved states stand at different rounds (a run killed
    between two seeds' checkpoints) first catch up, the lowest first, then continue together: no round is
    redone and none skipped, so the results equal an uninterrupted run's.
    """
    seeds = list(pretrain_seeds(config) if seeds is None else seeds)
    clients = client_ids(config, method)
    rounds = config.federation.rounds
    servers = {k: load_state(layout, method, k) or ServerState(0, initial_global(config, device, k)) for k in seeds}
    name = f"pretrain {method}"
    progress.start(name, rounds * len(seeds))
    progress.advance(name, sum(s.round for s in servers.values()))
    groups: _Groups | None = None
    try:
        while pending := {k: s.round for k, s in servers.items() if s.round < rounds}:
            low = min(pending.values())
            cohort = [k for k in seeds if pending.get(k) == low]
            stop = min((r for r in pending.values() if r > low), default=rounds)
            if groups is not None:
                groups.close()
            groups = _open(config, layout, method, cohort, clients, servers, device)
            progress.info(f"{name}: {len(cohort)} seed(s) x {len(clients)} client(s), {groups.describe()}")
            _train_rounds(config, layout, method, cohort, clients, servers, groups, low + 1, stop, progress)
        if groups is None or len(groups.members) != len(seeds) * len(clients):
            if groups is not None:
                groups.close()
            groups = _open(config, layout, method, seeds, clients, servers, device)
        fits = groups.finish({k: servers[k].global_params for k in seeds})
    finally:
        if groups is not None:
            groups.close()
    for k in seeds:
        publish_encoders(config, layout, method, k)
        write_json(layout.final_fit(method, k), {
            "epochs": config.representation.final_dynamics_epochs,
            "clients": {c: fits[Member(k, c)] for c in clients}})


def _open(config: Config, layout: RunLayout, method: str, seeds: list[int], clients: list[str],
          servers: dict[int, ServerState], device: str) -> _Groups:
    group = [Member(k, c) for k in seeds for c in clients]
    saved = {m: servers[m.seed].clients[m.client] for m in group if m.client in servers[m.seed].clients}
    fresh = fresh_states(config, [m for m in group if m not in saved], device)
    return _Groups(config, layout, method, group, device, fresh | saved)


def _train_rounds(config: Config, layout: RunLayout, method: str, seeds: list[int], clients: list[str],
                  servers: dict[int, ServerState], groups: _Groups, first: int, last: int,
                  progress: Progress) -> None:
    """Rounds ``first..last`` of pretraining ``seeds``: every member in one batched job, then each seed's server
    round (eq 9-13), round log and resume state."""
    spec = ReplySpec.from_params(servers[seeds[0]].global_params, summary_dim(config),
                                 config.federation.update_norm_bound)
    for round_number in range(first, last + 1):
        global_params = {k: servers[k].global_params for k in seeds}
        replies, failures, states = groups.round(global_params, round_number, config.federation.client_timeout_s)
        for k in seeds:
            outcome = server_round(method, round_number, clients,
                                   [replies[Member(k, c)] for c in clients if Member(k, c) in replies],
                                   {m.client: why for m, why in failures.items() if m.seed == k},
                                   servers[k].global_params, spec, config.federation)
            outcome.log["seed"] = k
            write_round(layout, method, outcome.log, k)
            servers[k] = ServerState(round_number, outcome.global_params,
                                     {c: states[Member(k, c)] for c in clients})
            save_state(layout, method, servers[k], k)
        progress.advance(f"pretrain {method}", len(seeds))
