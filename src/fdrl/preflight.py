"""Validation before work: every check that can be made from the config and the command alone, before any stage
starts (docs/reliability.md, "What is checked before a run starts").

``validate_run`` raises a one-line ``ConfigError`` naming the key and the fix, so that nothing is collected or written
for a run that would fail later. The CLI calls it before it writes the run directory; ``fdrl.execution.run_all``
calls it again for library callers.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from types import SimpleNamespace

from fdrl.config import METHODS, PRETRAIN_METHODS, Config, check_method, downstream_tasks
from fdrl.data import dataset_complete, split_episodes
from fdrl.devices import resolve_device
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.errors import ConfigError, DataError
from fdrl.layout import RunLayout
from fdrl.ray_executor import check_address, parse_address
from fdrl.representation.step import has_cpp_compiler
from fdrl.storage import check_uri_form, open_storage

COMMANDS = ("collect", "pretrain", "train", "run")
"""The commands that run stages (``validate_run``'s ``command``)."""


def datasets_collected(config: Config, layout: RunLayout) -> bool:
    """Whether every client's dataset is already in the run directory (``validate_run``'s ``collected``: then the
    stages check the rows those datasets hold)."""
    return all(dataset_complete(layout.dataset(task)) for task in config.run.tasks)


def validate_run(config: Config, command: str = "run", methods: Sequence[str] | None = None,
                 collected: bool = False) -> None:
    """Every check that can be made from ``config`` and the command alone, before any stage starts: a one-line
    ``ConfigError`` naming the key and the fix, so that nothing is collected (or written) for a run that would fail
    later. ``methods``: the methods the command pretrains or trains (default ``run.methods``; ``pretrain`` passes
    its one). The CLI calls it before it writes the run directory; ``run_all`` calls it again (library callers).

    Checks: the methods; ``run.device`` (for a command that trains); that the offline episodes split into train
    and validation (``fdrl.data.split_episodes``) and give a representation minibatch (eq 1-8) and, with
    ``rl.replay_offline``, fit the replay buffer; option pairs that cannot run (``rl.standardise_embeddings`` with
    the residual F_phi, a CUDA graph without CUDA, compiling without a C++ compiler, the Ray executor with the
    Flower engine); ``run.torch_threads`` against the machine; the memory the largest allocations need; and for
    ``run.executor = ray`` that ``run.address`` answers and ``run.storage`` can be written.
    """
    if command not in COMMANDS:
        raise ValueError(f"validate_run: command {command!r} is not one of {COMMANDS}")
    if methods is None:
        methods = [] if command == "collect" else list(config.run.methods)
    for method in methods:
        check_method(method, PRETRAIN_METHODS if command == "pretrain" else METHODS,
                     "pretraining" if command == "pretrain" else "training")
    pretrained = [m for m in methods if m in PRETRAIN_METHODS]
    _check_syntax_of_cluster_keys(config)
    if not collected:  # datasets already there may hold other counts: their stage checks the rows it reads
        _check_offline_rows(config, pretrained, methods)
    if command == "collect":
        return
    device = resolve_device(config.run.device)
    threads, cores = config.run.torch_threads, os.cpu_count() or 1
    if threads > cores:
        raise ConfigError(f"run.torch_threads = {threads} is more than the {cores} CPU cores of this machine; set "
                          f"it to 0 (all cores) or at most {cores}")
    _check_combinations(config, command, pretrained, methods, device.type)
    _check_memory(config, pretrained, methods)
    if config.run.executor == "ray":
        if config.federation.engine == "flower" and pretrained:
            raise ConfigError("run.executor = ray runs each pretraining as a Ray task; federation.engine = flower "
                              "would start a Ray of its own inside it: use --engine embedded with --executor ray")
        check_address(config.run.address)
        if config.run.storage:
            open_storage(config.run.storage)


def _check_syntax_of_cluster_keys(config: Config) -> None:
    """``run.address`` and ``run.storage`` well formed whatever the executor (no network is asked here)."""
    parse_address(config.run.address)
    if config.run.storage:
        check_uri_form(config.run.storage)


def _train_rows(config: Config) -> int:
    """Transitions of one client's training split: its training episodes (``split_episodes`` on the counts) times
    ``run.episode_steps`` (MetaWorld truncates every episode there; collection never ends one early)."""
    c = config.collect
    episodes = [SimpleNamespace(expert=False)] * c.random_episodes + [SimpleNamespace(expert=True)] * c.expert_episodes
    try:
        splits = split_episodes(episodes, c.validation_fraction, config.run.seed)
    except DataError:
        raise ConfigError(f"collect.random_episodes = {c.random_episodes} and collect.expert_episodes = "
                          f"{c.expert_episodes} do not split into train and validation episodes at "
                          f"collect.validation_fraction = {c.validation_fraction}; raise the episodes or lower the "
                          f"fraction") from None
    return len(splits["train"]) * config.run.episode_steps


def _check_offline_rows(config: Config, pretrained: Sequence[str], methods: Sequence[str]) -> None:
    rows = _train_rows(config)
    batch = config.representation.batch_size
    if (pretrained or "local" in methods) and rows < batch:
        raise ConfigError(f"representation.batch_size = {batch} is more than the {rows} training transitions of a "
                          f"client (training episodes x run.episode_steps); lower representation.batch_size or "
                          f"raise collect.random_episodes / collect.expert_episodes")
    if config.rl.replay_offline and methods and rows > config.rl.buffer_size:
        raise ConfigError(f"rl.replay_offline writes {rows} offline rows per agent, more than rl.buffer_size = "
                          f"{config.rl.buffer_size}; raise rl.buffer_size")


def _check_combinations(config: Config, command: str, pretrained: Sequence[str], methods: Sequence[str],
                        device: str) -> None:
    trains = command in ("train", "run")
    if trains and config.rl.standardise_embeddings and pretrained and \
            config.representation.dynamics_form == "residual":
        raise ConfigError("rl.standardise_embeddings folds the scaling into F_phi's layers, which the residual form "
                          "z + MLP([z, a]) cannot hold: set representation.dynamics_form = paper, or "
                          "rl.standardise_embeddings = false")
    if trains and config.rl.update_graph == "cudagraph" and device != "cuda":
        raise ConfigError(f"rl.update_graph = cudagraph needs a CUDA device, not {device}; use compile or off")
    needs_compiler = ((trains and config.rl.update_graph == "compile" and device == "cpu")
                      or (pretrained and config.representation.compile == "on"))
    if needs_compiler and not has_cpp_compiler():
        key = "rl.update_graph" if config.rl.update_graph == "compile" else "representation.compile"
        raise ConfigError(f"{key} compiles with torch.compile, which needs a C++ compiler (g++ or clang++, or CXX "
                          f"set); install one or set {key}=off")


def _mlp_params(sizes: Sequence[int]) -> int:
    return sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:], strict=False))


def _check_memory(config: Config, pretrained: Sequence[str], methods: Sequence[str]) -> None:
    """Refuse a config whose largest single allocations (float32) cannot fit in this machine's memory: one
    method's replay buffers, its TD3 networks with their targets, gradients, Adam moments and a minibatch's
    activations, one pretraining's stacked E_theta and F_phi (every client and seed) and their minibatches, or the
    report's bootstrap resamples. The message names every key of the product."""
    rep, rl = config.representation, config.rl
    agents = len(downstream_tasks(config)) * rl.seeds
    stacks = len(config.run.tasks) * rl.seeds
    trained, tasks = "rl.seeds x rl.tasks (or run.tasks)", "rl.seeds x run.tasks"
    needs: list[tuple[int, str]] = []
    if methods:
        capacity = min(rl.buffer_size, rl.total_steps + (_train_rows(config) if rl.replay_offline else 0))
        needs.append((4 * agents * capacity * (2 * OBS_DIM + ACTION_DIM + 3),
                      f"the replay buffers ({trained} x rl.buffer_size or rl.total_steps)"))
        width_in = OBS_DIM + 2 * rep.latent_dim
        params = _mlp_params([width_in, *rl.hidden, ACTION_DIM]) + 2 * _mlp_params([width_in + ACTION_DIM,
                                                                                   *rl.hidden, 1])
        needs.append((4 * agents * 5 * params, f"the TD3 networks ({trained} x rl.hidden, representation.latent_dim)"))
        needs.append((4 * agents * 6 * rl.batch_size * (width_in + ACTION_DIM + sum(rl.hidden)),
                      f"the TD3 minibatches ({trained} x rl.batch_size x rl.hidden)"))
    if pretrained or "local" in methods:
        params = (_mlp_params([OBS_DIM, *rep.encoder_hidden, rep.latent_dim])
                  + _mlp_params([rep.latent_dim + ACTION_DIM, *rep.dynamics_hidden, rep.latent_dim]))
        needs.append((4 * stacks * 4 * params, f"the representation networks ({tasks} x representation.encoder_hidden, "
                      "representation.dynamics_hidden, representation.latent_dim)"))
        widths = OBS_DIM + rep.latent_dim + sum(rep.encoder_hidden) + sum(rep.dynamics_hidden)
        needs.append((4 * stacks * 8 * rep.batch_size * widths,
                      f"the representation minibatches ({tasks} x representation.batch_size)"))
        needs.append((4 * stacks * 2 * rep.fingerprint_batch_size * widths,
                      f"the fingerprint batches ({tasks} x representation.fingerprint_batch_size)"))
    checkpoints = max(1, rl.total_steps // rl.eval_every)
    needs.append((8 * config.report.bootstrap_samples * rl.seeds * checkpoints,
                  "the bootstrap resamples (report.bootstrap_samples x rl.seeds x rl.total_steps / rl.eval_every)"))
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") if hasattr(os, "sysconf") else None
    need, what = max(needs)
    if memory and need > memory:
        raise ConfigError(f"{what} would need about {need / 2**30:.3g} GiB, more than the {memory / 2**30:.1f} GiB of "
                          f"this machine; lower one of those keys")
