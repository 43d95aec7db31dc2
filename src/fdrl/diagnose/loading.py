"""What ``fdrl diagnose`` reads: one exported pair as callables, and every client's held-out split.

``load_embeddings`` is the only place the diagnosis opens an encoder file: it goes through the loader TD3 uses
(``fdrl.representation.model.load_representation``), so a new save format needs only this function re-pointed.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from fdrl.config import Config
from fdrl.data import Transitions, collect_client, dataset_complete, load_client_data
from fdrl.layout import RunLayout
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.representation.model import load_representation

DEFAULT_CACHE = Path.home() / ".cache" / "fdrl" / "datasets"
"""Where held-out data is collected when the run directory has no datasets (a committed study)."""


@dataclass(frozen=True)
class Embeddings:
    """One exported pair: ``z(obs [B, 39]) -> [B, D]``, ``z_sa(z [B, D], a [B, 4]) -> [B, D]``, and the encoder's
    parameters (E_theta's layers and its input standardisation) by name, for comparing clients."""

    z: Callable[[torch.Tensor], torch.Tensor]
    z_sa: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    encoder_params: dict[str, torch.Tensor]


def load_embeddings(layout: RunLayout, method: str, seed: int, client: str) -> Embeddings:
    """The frozen E_theta and F_phi that ``client``'s agents of pretraining seed ``seed`` read for ``method``."""
    rep = load_representation([layout.encoder(method, client, seed)])
    params = {f"encoder.{k}": v[0] for k, v in rep.encoder.state_dict().items()}
    params |= {"encoder.obs_mean": rep.obs_mean[0, 0], "encoder.obs_std": rep.obs_std[0, 0]}

    @torch.no_grad()
    def z(obs: torch.Tensor) -> torch.Tensor:
        return rep.z(obs[None])[0]

    @torch.no_grad()
    def z_sa(latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return rep.z_sa(latent[None], action[None])[0]

    return Embeddings(z, z_sa, params)


def data_cache(config: Config, root: Path) -> Path:
    """The cache directory of the datasets ``config`` collects: keyed by run.seed, episode length and [collect]."""
    key = json.dumps({"seed": config.run.seed, "episode_steps": config.run.episode_steps,
                      "collect": dict(vars(config.collect))}, sort_keys=True, default=str)
    return Path(root) / f"seed{config.run.seed}-{hashlib.sha256(key.encode()).hexdigest()[:12]}"


def held_out(config: Config, layout: RunLayout, tasks: Sequence[str], cache: Path | None = None,
             progress: Progress = NULL_PROGRESS) -> tuple[dict[str, Transitions], str]:
    """Each task's validation split, and where it came from: the run directory's ``data/`` where complete, else
    collected deterministically (run.seed, [collect]: the run's own datasets) into ``cache`` (default
    ``DEFAULT_CACHE``) and reused from there."""
    splits, sources = {}, set()
    for task in tasks:
        directory = layout.dataset(task)
        if dataset_complete(directory):
            sources.add("from the run directory's data/")
        else:
            directory = data_cache(config, cache or DEFAULT_CACHE) / task
            if not dataset_complete(directory):
                collect_client(task, config.collect, config.run.seed, directory, config.run.episode_steps, progress)
            shown = str(directory.parent).replace(str(Path.home()), "~", 1)
            sources.add(f"collected with run.seed = {config.run.seed} and the run's [collect] into {shown}")
        splits[task] = load_client_data(directory, task).validation
    return splits, "; ".join(sorted(sources))
