"""A study's chunks and where its results tree keeps them: the chunks a study config has (``plan``), each one's id,
dependencies and config, its manifest and the resolved config it ran with in RESULTS.

The study runner (``fdrl.study``) runs and exports the chunks; the study report (``fdrl.evaluation.study_report``)
reads the committed tree with the same description, without importing the runner.
"""

from __future__ import annotations

import copy
import hashlib
from dataclasses import dataclass
from pathlib import Path

from fdrl.config import PRETRAIN_METHODS, Config, config_changes, downstream_tasks, set_value, to_toml


@dataclass(frozen=True)
class Chunk:
    """One unit of a study: a method's pretraining, or one method's agents on one task."""

    method: str
    task: str | None = None

    @property
    def kind(self) -> str:
        return "pretrain" if self.task is None else "train"

    @property
    def id(self) -> str:
        return f"pretrain/{self.method}" if self.task is None else f"train/{self.method}/{self.task}"

    @property
    def depends(self) -> tuple[str, ...]:
        """Chunks that must be committed first: a pretrained method's train chunk needs its pretraining."""
        return (f"pretrain/{self.method}",) if self.task is not None and self.method in PRETRAIN_METHODS else ()

    def overrides(self) -> dict[str, list[str]]:
        """The config keys this chunk changes in the study config."""
        keys = {"run.methods": [self.method]}
        if self.task is not None:
            keys["rl.tasks"] = [self.task]
        return keys


def plan(config: Config) -> list[Chunk]:
    """Every chunk of the study ``config``, in the order they run."""
    chunks = [Chunk(m) for m in config.run.methods if m in PRETRAIN_METHODS]
    free = [m for m in config.run.methods if m not in PRETRAIN_METHODS]  # raw, local: nothing to wait for
    pretrained = [m for m in config.run.methods if m in PRETRAIN_METHODS]
    for task in downstream_tasks(config):
        chunks += [Chunk(m, task) for m in free + pretrained]
    return chunks


def chunk_config(config: Config, chunk: Chunk) -> Config:
    """The study config with the chunk's overrides (``run.methods = [method]``, ``rl.tasks = [task]``)."""
    out = copy.deepcopy(config)
    for key, value in chunk.overrides().items():
        set_value(out, key, value)
    return out


def config_sha256(config: Config) -> str:
    """The hash of a resolved config (of its ``config.toml`` text)."""
    return hashlib.sha256(to_toml(config).encode()).hexdigest()


def chunk_config_path(results: Path, chunk: Chunk) -> Path:
    """The resolved config a committed chunk ran with (its run directory's ``config.toml``)."""
    return Path(results) / "chunks" / f"{chunk.id}.toml"


def protocol_differences(study: Config, chunk: Chunk, ran_with: Config) -> list[str]:
    """The ``effect = result`` keys on which ``ran_with`` (a chunk's resolved config) differs from the study config
    with the chunk's overrides: empty when the chunk ran the study's protocol, whatever execution, rounding or
    report keys it had (e.g. keys that a later version added with their defaults). Both are read by this version."""
    return [c.key for c in config_changes(chunk_config(study, chunk), ran_with) if c.effect == "result"]


def manifest_path(results: Path, chunk: Chunk) -> Path:
    return Path(results) / "chunks" / f"{chunk.id}.json"
