"""A study's chunks and where its results tree keeps them: the chunks a study config has (``plan``), each one's id,
dependencies and config, its manifest and the resolved config it ran with in RESULTS.

The study runner (``fdrl.study``) runs and exports the chunks; the study report (``fdrl.evaluation.study_report``)
reads the committed tree with the same description, without importing the runner.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fdrl.config import PRETRAIN_METHODS, Config, config_changes, downstream_tasks, set_value, to_toml
from fdrl.study_arms import Study, arm_config, as_study, study_sha256

FIRST_SEED_KEY = "rl.first_seed"
"""The key a split train chunk sets to its first RL seed index (agents ``first_seed .. first_seed + rl.seeds - 1``,
each with the seeds and encoders of that global index, ``fdrl.layout.rl_seeds``)."""


@dataclass(frozen=True)
class Chunk:
    """One unit of a study: an arm's pretraining, or one arm's agents (all its seeds, or ``seeds``) on one task."""

    method: str
    task: str | None = None
    arm: str = ""
    """the arm's name; empty = the method's own (a study without arms)."""
    seeds: tuple[int, int] | None = None
    """the RL seed indices ``[first, stop)`` of a split train chunk; None = all of ``rl.seeds``."""

    @property
    def name(self) -> str:
        return self.arm or self.method

    @property
    def kind(self) -> str:
        return "pretrain" if self.task is None else "train"

    @property
    def id(self) -> str:
        if self.task is None:
            return f"pretrain/{self.name}"
        if self.seeds is None:
            return f"train/{self.name}/{self.task}"
        first, stop = self.seeds
        part = f"seed{first}" if stop - first == 1 else f"seeds{first}-{stop - 1}"
        return f"train/{self.name}/{self.task}/{part}"

    @property
    def depends(self) -> tuple[str, ...]:
        """Chunks that must be committed first: a pretrained arm's train chunk needs its pretraining."""
        return (f"pretrain/{self.name}",) if self.task is not None and self.method in PRETRAIN_METHODS else ()

    def overrides(self) -> dict[str, list[str] | int]:
        """The config keys this chunk changes in its arm's config."""
        keys: dict[str, list[str] | int] = {"run.methods": [self.method]}
        if self.task is not None:
            keys["rl.tasks"] = [self.task]
        if self.seeds is not None:
            keys[FIRST_SEED_KEY] = self.seeds[0]
            keys["rl.seeds"] = self.seeds[1] - self.seeds[0]
        return keys


def seed_ranges(seeds: int, per_chunk: int) -> list[tuple[int, int] | None]:
    """The seed ranges of one arm's train chunks on one task: ``[None]`` (one chunk, every seed) unless
    ``per_chunk`` splits them into ``[first, stop)`` ranges of ``per_chunk`` seeds (the last one shorter)."""
    if per_chunk <= 0 or per_chunk >= seeds:
        return [None]
    return [(first, min(first + per_chunk, seeds)) for first in range(0, seeds, per_chunk)]


def plan(config: Config | Study) -> list[Chunk]:
    """Every chunk of the study ``config`` (a config: one arm per method), in the order they run."""
    study = as_study(config)

    def chunk(arm, task=None, seeds=None) -> Chunk:
        return Chunk(arm.method, task, arm.name if study.has_arms else "", seeds)

    pretrained = [a for a in study.arms if a.method in PRETRAIN_METHODS]
    free = [a for a in study.arms if a.method not in PRETRAIN_METHODS]  # raw, local, sale: nothing to wait for
    chunks = [chunk(a) for a in pretrained]
    ranges = seed_ranges(study.config.rl.seeds, study.seeds_per_chunk)
    for task in downstream_tasks(study.config):
        chunks += [chunk(a, task, r) for a in free + pretrained for r in ranges]
    return chunks


def chunk_config(config: Config | Study, chunk: Chunk) -> Config:
    """The chunk's arm's config with the chunk's overrides (``run.methods = [method]``, ``rl.tasks = [task]``, and
    a split chunk's seeds)."""
    study = as_study(config)
    out = arm_config(study, study.arm(chunk.name))
    for key, value in chunk.overrides().items():
        set_value(out, key, value)
    return out


def config_sha256(config: Config | Study) -> str:
    """The hash of a resolved config (of its ``config.toml`` text; a study with arms: and of its study file)."""
    study = as_study(config)
    return study_sha256(to_toml(study.config).encode(), study.text)


def chunk_config_path(results: Path, chunk: Chunk) -> Path:
    """The resolved config a committed chunk ran with (its run directory's ``config.toml``)."""
    return Path(results) / "chunks" / f"{chunk.id}.toml"


def protocol_differences(study: Config | Study, chunk: Chunk, ran_with: Config) -> list[str]:
    """The ``effect = result`` keys on which ``ran_with`` (a chunk's resolved config) differs from the study config
    with the chunk's overrides: empty when the chunk ran the study's protocol, whatever execution, rounding or
    report keys it had (e.g. keys that a later version added with their defaults). Both are read by this version."""
    return [c.key for c in config_changes(chunk_config(study, chunk), ran_with) if c.effect == "result"]


def manifest_path(results: Path, chunk: Chunk) -> Path:
    return Path(results) / "chunks" / f"{chunk.id}.json"
