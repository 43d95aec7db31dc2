"""The train stage: every (task, seed) agent of one method as ONE batched TD3 trainer.

Writes ``layout.rl(method, task, seed)/results.csv`` per agent, a checkpoint of the whole batch in
``rl/<method>/checkpoint.safetensors`` every ``rl.checkpoint_every`` steps (a killed run resumes from
it), TensorBoard scalars under ``tensorboard/rl/<method>/<task>/seed<k>`` and the marker
``stages/train-<method>.done`` when complete.
"""

from __future__ import annotations

from pathlib import Path

import torch

from fdrl.config import METHODS, PRETRAIN_METHODS, Config, downstream_tasks
from fdrl.data import Transitions
from fdrl.devices import resolve_device
from fdrl.errors import ConfigError, DataError
from fdrl.io import write_text
from fdrl.layout import RunLayout, encoder_seed, rl_seeds
from fdrl.live import log_hyperparameters
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.rl.embeddings import StackedRepresentation, load_frozen, standardise_embeddings
from fdrl.rl.local import OfflineData, load_train_splits
from fdrl.rl.networks import agent_generators
from fdrl.rl.td3 import BatchedTD3
from fdrl.rl.train import AgentSpec, BatchedTrainer, agent_seed


def make_agents(config: Config, layout: RunLayout, method: str) -> list[AgentSpec]:
    """The agents of ``method``: every downstream task (``rl.tasks``, default all of ``run.tasks``) times its RL
    seeds (``fdrl.layout.rl_seeds``: ``rl.seeds`` of them from ``rl.first_seed``)."""
    return [AgentSpec(method, task, k, agent_seed(config.run.seed, task, k), layout.rl(method, task, k),
                      layout.tensorboard / "rl" / f"{method}/{task}/seed{k}")
            for task in downstream_tasks(config) for k in rl_seeds(config)]


def offline_readers(config: Config, method: str) -> list[str]:
    """What in ``method``'s train stage reads its tasks' offline datasets (empty: nothing does)."""
    readers = ["the local baseline (its representation trains on it)"] if method == "local" else []
    if config.rl.replay_offline:
        readers.append("rl.replay_offline (the replay buffers start with it)")
    if config.rl.standardise_embeddings and method in PRETRAIN_METHODS:
        readers.append("rl.standardise_embeddings (the embeddings' scale is measured on it)")
    return readers


def needs_offline_data(config: Config, method: str) -> bool:
    """Whether ``method``'s train stage reads its tasks' offline datasets: ``local`` trains its representation on
    them (section 4.2); with ``rl.replay_offline`` every method's replay buffers start with them; with
    ``rl.standardise_embeddings`` a pretrained method's embeddings are standardised over them."""
    return bool(offline_readers(config, method))


def offline_splits(config: Config, layout: RunLayout, method: str, agents: list[AgentSpec]
                   ) -> list[Transitions] | None:
    """The train split of each agent's task when ``method``'s train stage reads them (``needs_offline_data``),
    else None: the one read, shared by ``local``'s representation, ``rl.replay_offline``'s buffers and
    ``rl.standardise_embeddings``' statistics."""
    readers = offline_readers(config, method)
    if not readers:
        return None
    return load_train_splits(layout, [a.task for a in agents], " and ".join(readers))


def replay_prefill(config: Config, tables: list[Transitions] | None) -> list[Transitions] | None:
    """``rl.replay_offline``: the agents' offline train splits (``offline_splits``, the rows the encoders
    pretrained on), to write into their replay buffers before the first step; None when off."""
    return tables if config.rl.replay_offline else None


def offline_data(config: Config, layout: RunLayout, agents: list[AgentSpec], device: torch.device,
                 tables: list[Transitions] | None = None) -> OfflineData:
    """``local``'s offline datasets: the train split of each agent's task (``tables`` if given, else
    ``offline_splits``)."""
    if tables is None:
        tables = offline_splits(config, layout, "local", agents)
    return OfflineData(tables, config.representation.batch_size, config.rl.local_replay_fraction, device,
                       config.representation.observation_std_floor)


def build_td3(config: Config, layout: RunLayout | None, method: str, agents: list[AgentSpec],
              device: torch.device, offline: OfflineData | None = None,
              tables: list[Transitions] | None = None) -> BatchedTD3:
    """The batched TD3 of ``method``: pretrained encoders (frozen, or with ``rl.encoder_training = decoupled`` the
    initialisation of encoders trained on the replay by eq 1-8), a trainable local one, sale's, or raw states.

    RL seed k of a pretrained method loads ``layout.encoder(method, task, encoder_seed(config, k))``; with
    ``rl.standardise_embeddings`` its embeddings are standardised over its task's offline train split
    (``tables``, read by ``offline_splits`` if not given). ``local`` standardises observations with its offline
    data's statistics (``representation.observation_std_floor``, as pretraining; identity at the default 0),
    loading ``offline`` if not given.
    """
    seeds = [a.seed for a in agents]
    if method in ("raw", "sale"):  # sale: TD7's encoders train on the replay buffer (fdrl.rl.sale)
        return BatchedTD3(seeds, config.rl, None, device, sale=method == "sale")
    if method == "local":
        offline = offline_data(config, layout, agents, device) if offline is None else offline
        rep = StackedRepresentation(agent_generators(seeds, 4), config.representation)
        rep.obs_mean.copy_(offline.obs_mean)
        rep.obs_std.copy_(offline.obs_std)
        return BatchedTD3(seeds, config.rl, rep.to(device), device, config.representation)
    if method in PRETRAIN_METHODS:
        paths = [layout.encoder(method, a.task, encoder_seed(config, a.seed_index)) for a in agents]
        missing = [p for p in paths if not Path(p).is_file()]
        if missing:
            raise DataError(f"encoder file {missing[0]} does not exist; run `fdrl pretrain --method {method}` first")
        representation = load_frozen(paths, device)
        if config.rl.standardise_embeddings:
            tables = offline_splits(config, layout, method, agents) if tables is None else tables
            standardise_embeddings(representation, tables)
        decoupled = config.representation if config.rl.encoder_training == "decoupled" else None
        return BatchedTD3(seeds, config.rl, representation, device, decoupled=decoupled)
    raise ConfigError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")


def checkpoint_path(layout: RunLayout, method: str) -> Path:
    return layout.root / "rl" / method / "checkpoint.safetensors"


def train_agents(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """Train (or resume) every agent of ``method``; returns False if the method was already complete."""
    marker = layout.stage_marker(f"train-{method}")
    agents = make_agents(config, layout, method)
    if marker.is_file() and all((a.directory / "results.csv").is_file() for a in agents):
        return False  # (a deleted results.csv is rewritten from the final checkpoint, nothing retrained)
    device = resolve_device(config.run.device)
    tables = offline_splits(config, layout, method, agents)  # read once: every reader of the offline rows shares it
    offline = offline_data(config, layout, agents, device, tables) if method == "local" else None
    td3 = build_td3(config, layout, method, agents, device, offline, tables)
    checkpoint = checkpoint_path(layout, method)
    with BatchedTrainer(agents, config.rl, td3, config.run.episode_steps, checkpoint,
                        config.rl.terminate_on_success, offline,
                        replay_prefill(config, tables)) as trainer:  # closing reaps any env workers
        if checkpoint.is_file():
            trainer.load_checkpoint(checkpoint)
            progress.info(f"train {method}: resuming {len(agents)} agents at step {trainer.step}")
        # once every input (encoders, checkpoint) loaded: a stage that fails on bad input writes nothing
        log_hyperparameters(config, [a.tensorboard for a in agents if a.tensorboard is not None])
        trainer.run(progress, name=f"train {method}")
    write_text(marker, f"{len(agents)} agents x {config.rl.total_steps} steps\n")
    return True
