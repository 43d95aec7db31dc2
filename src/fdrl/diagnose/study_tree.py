"""``fdrl diagnose`` over a study: every pretrained arm, each with its own config, into ``diagnose/<arm>/``.

Two kinds of directory hold a study (``fdrl.study``):

- its committed results tree (``results/<study>/``: ``config.toml`` and, with arms, ``study.toml``): the arms are
  the study file's (``fdrl.study_arms``); an arm is diagnosed when its ``pretrain/<arm>`` chunk is committed (its
  manifest under ``chunks/``), from ``pretrain/<arm>/seed<k>/`` with the arm's config (``chunks.chunk_config``).
  The tree has no datasets: the held-out rows are collected deterministically from the arm's ``run.seed`` and
  ``[collect]`` (``fdrl.diagnose.loading.held_out``), the rows its pretraining held out;
- its work directory (``fdrl study --out``: ``chunks/pretrain/<arm>/`` run directories, no ``config.toml`` of its
  own): each pretrain chunk whose pretraining finished (its stage marker) is diagnosed as the run directory it is,
  from its own ``data/``.

Each arm's five files (``fdrl.diagnose.files``) go to ``OUT/<arm>/`` (default ``ROOT/diagnose/<arm>/``), their
rows named after the arm; the study README (``fdrl.evaluation.study_report``) shows them per arm.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fdrl.chunks import Chunk, chunk_config, manifest_path
from fdrl.config import PRETRAIN_METHODS, Config
from fdrl.diagnose.files import write_diagnosis
from fdrl.diagnose.run_dir import Diagnosis, diagnose
from fdrl.errors import DataError
from fdrl.layout import RunLayout, open_run_dir
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.study_arms import STUDY_FILE, read_study

DIAGNOSE_DIR = "diagnose"
"""``ROOT/diagnose/<arm>/``: one arm's ``fdrl diagnose`` files in a study (results tree or work directory)."""


@dataclass(frozen=True)
class ArmTarget:
    """One arm to diagnose: its config, the run directory that holds its pretraining, and the name of that
    pretraining's directory there (the arm in a results tree, its method in a chunk's run directory)."""

    arm: str
    method: str
    config: Config
    layout: RunLayout
    directory: str


@dataclass(frozen=True)
class ArmDiagnosis:
    target: ArmTarget
    diagnosis: Diagnosis
    paths: dict[str, Path]


def is_work_dir(root: Path) -> bool:
    """A study's work directory: pretrain chunks' run directories under ``chunks/pretrain/``, no config of its own."""
    root = Path(root)
    return not (root / "config.toml").is_file() and (root / "chunks" / "pretrain").is_dir()


def is_study(root: Path) -> bool:
    """``root`` is diagnosed per arm: a results tree with arms (``study.toml``) or a study's work directory."""
    return (Path(root) / STUDY_FILE).is_file() or is_work_dir(root)


def arm_targets(root: Path) -> tuple[list[ArmTarget], list[tuple[str, str]]]:
    """The arms of the study in ``root`` that can be diagnosed now, and ``(arm, why not)`` for the pretrained arms
    that cannot yet (their pretraining not committed, or not finished)."""
    root = Path(root)
    targets, waiting = [], []
    if is_work_dir(root):
        for directory in sorted(p for p in (root / "chunks" / "pretrain").iterdir() if (p / "config.toml").is_file()):
            config, layout = open_run_dir(directory)
            method = config.run.methods[0]
            if layout.stage_marker(f"pretrain-{method}").is_file():
                targets.append(ArmTarget(directory.name, method, config, layout, method))
            else:
                waiting.append((directory.name, "pretraining not finished"))
        return targets, waiting
    config, layout = open_run_dir(root)
    study = read_study(root, config)
    for arm in study.arms:
        if arm.method not in PRETRAIN_METHODS:
            continue
        chunk = Chunk(arm.method, None, arm.name if study.has_arms else "")
        if not manifest_path(root, chunk).is_file():
            waiting.append((arm.name, f"{chunk.id} not committed"))
            continue
        targets.append(ArmTarget(arm.name, arm.method, chunk_config(study, chunk), layout, chunk.name))
    return targets, waiting


def diagnose_study(root: Path, out: Path | None = None, cache: Path | None = None,
                   progress: Progress = NULL_PROGRESS) -> tuple[list[ArmDiagnosis], list[tuple[str, str]]]:
    """Diagnose every arm ``arm_targets`` finds, writing ``OUT/<arm>/`` (default ``ROOT/diagnose``); returns what
    was diagnosed and the arms left for later. None diagnosable: a one-line ``DataError``."""
    root = Path(root)
    targets, waiting = arm_targets(root)
    if not targets:
        why = "; ".join(f"{arm}: {reason}" for arm, reason in waiting) or "the study has no pretrained arm"
        raise DataError(f"{root} has no pretraining to diagnose yet ({why}); run `fdrl study` until a pretrain chunk "
                        "is committed")
    out = Path(out) if out is not None else root / DIAGNOSE_DIR
    done = []
    for target in targets:
        diagnosis = diagnose(target.config, target.layout, cache, progress, {target.directory: target.method})
        if target.directory != target.arm:  # a chunk's run directory: its rows under the arm's name
            for row in (*diagnosis.clients, *diagnosis.seeds, *diagnosis.verdicts):
                row["method"] = target.arm
        paths = write_diagnosis(diagnosis, out / target.arm, target.layout.root)
        done.append(ArmDiagnosis(target, diagnosis, paths))
    return done, waiting
