"""A study in chunks: each chunk short enough to finish between failures of the machine, each in its own run
directory, each exported into a committed results tree as soon as it finishes (issue 13, Table 2).

A study is a set of arms (``fdrl.study_arms``), a method with its own settings each; a config without a
``[study]`` table has one arm per ``run.methods`` entry (Table 2). Its chunks (``fdrl.chunks.plan``):
``pretrain/<arm>`` (every pretraining seed of a pretrained arm, one batched job) and ``train/<arm>/<task>`` (the
arm's ``rl.seeds`` agents on one task; ``train/<arm>/<task>/seeds<a>-<b>`` with ``study.seeds_per_chunk``,
running ``rl.seeds = b - a + 1`` agents from ``FIRST_SEED_KEY = a``), the arms that need nothing first per task.
The layout of OUT and RESULTS, what a chunk collects and how two processes share them: ``docs/study.md``.
"""

from __future__ import annotations

import datetime
import fnmatch
import shutil
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from fdrl.chunks import Chunk, chunk_config, chunk_config_path, config_sha256, manifest_path, plan
from fdrl.config import PRETRAIN_METHODS, Config
from fdrl.devices import resolve_device
from fdrl.errors import ConfigError, DataError, did_you_mean
from fdrl.evaluation.report import package_versions
from fdrl.evaluation.results import read_results_csv
from fdrl.evaluation.study_report import write_study_readme
from fdrl.execution import run_pretraining, run_training
from fdrl.io import atomic_path, exclusive_lock, read_json, sha256_file, write_json
from fdrl.layout import RunLayout, pretrain_seeds, rl_seeds
from fdrl.pipeline import collect, prepare_run_dir
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.rl.stage import checkpoint_path, make_agents, needs_offline_data
from fdrl.rl.train import checkpoint_state
from fdrl.study_arms import STUDY_FILE, Study, as_study
from fdrl.workers import cpu_seconds, machine

REPO = Path(__file__).resolve().parents[2]
"""The source checkout this package runs from (its git commit goes into every manifest)."""

PRETRAIN_EXPORTS = ("seed*/rounds/round_*.json", "seed*/encoders/*.safetensors", "seed*/final_fit.json")
"""What a pretrain chunk exports, under ``pretrain/<method>/``: never state.npz, clients/ or datasets."""


def select(chunks: Sequence[Chunk], patterns: Sequence[str] | None) -> list[Chunk]:
    """The chunks whose id matches one of ``patterns`` (fnmatch, e.g. ``train/*/drawer-open-v3``), in plan
    order; all of them without patterns. A pattern that matches nothing is a one-line ``ConfigError``."""
    if not patterns:
        return list(chunks)
    ids = [c.id for c in chunks]
    for pattern in patterns:
        if not fnmatch.filter(ids, pattern):
            raise ConfigError(f"--only {pattern!r} matches no chunk of this study{did_you_mean(pattern, ids)}; "
                              "`fdrl study --list` lists them")
    return [c for c in chunks if any(fnmatch.fnmatchcase(c.id, p) for p in patterns)]


def chunk_dir(out: Path, chunk: Chunk) -> Path:
    return Path(out) / "chunks" / chunk.id


def chunk_status(out: Path, results: Path, chunk: Chunk) -> str:
    """``committed`` (its manifest is in RESULTS), ``started`` (its run directory exists) or ``to run``."""
    if manifest_path(results, chunk).is_file():
        return "committed"
    if (chunk_dir(out, chunk) / "config.toml").is_file():
        return "started"
    return "to run"


def chunk_progress(out: Path, config: Config | Study, chunk: Chunk) -> str:
    """How far a started chunk's run directory got, for ``fdrl study --list``; "" if it has not started.

    Pretrain: the federated rounds logged by its slowest seed. Train: the TD3 step its slowest agent was last
    evaluated at, and the step of the checkpoint a rerun resumes from (the run's results, not a clock).
    """
    layout = RunLayout(chunk_dir(out, chunk))
    if not layout.config.is_file():
        return ""
    config = chunk_config(config, chunk)
    if chunk.kind == "pretrain":
        rounds = min(len(list(layout.rounds(chunk.method, k).glob("round_*.json"))) for k in pretrain_seeds(config))
        return f"round {rounds} of {config.federation.rounds}"
    evaluated = []
    for seed in _seed_indices(config, chunk):
        path = layout.rl(chunk.method, chunk.task, seed) / "results.csv"
        rows = read_results_csv(path) if path.is_file() else []
        evaluated.append(rows[-1]["step"] if rows else 0)
    checkpoint = checkpoint_path(layout, chunk.method)
    resumes = f"checkpoint {checkpoint_state(checkpoint)['step']}" if checkpoint.is_file() else "no checkpoint"
    return f"step {min(evaluated)} of {config.rl.total_steps} ({resumes})"


# ----------------------------------------------------------------------------- provenance


def git_state(repo: Path = REPO) -> dict:
    """The commit the code runs on and whether its tracked code (src/, configs/, pyproject.toml) differs
    from it; ``None`` values outside a git checkout."""
    def git(*args: str) -> str | None:
        try:
            result = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.SubprocessError):
            return None
        return result.stdout if result.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = git("status", "--porcelain", "--", "src", "configs", "pyproject.toml")
    return {"commit": commit.strip(), "dirty": bool(status and status.strip())}


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------- one chunk


@dataclass(frozen=True)
class ChunkRun:
    """What ``run_study`` did with one chunk: ``ran`` (and exported) now, or skipped with the reason."""

    chunk: Chunk
    ran: bool
    reason: str = ""
    seconds: float = 0.0
    manifest: Path | None = None


def _seed_indices(config: Config, chunk: Chunk) -> range:
    """The RL seed indices a train chunk trains (its split range, or every seed of ``config``)."""
    return range(*chunk.seeds) if chunk.seeds is not None else rl_seeds(config)


def copy_pretraining(results: RunLayout, layout: RunLayout, method: str, arm: str = "") -> int:
    """Copy the committed pretraining outputs (encoders, round logs, final fit) of ``arm`` (default: the method's
    own) into a train chunk's run directory, under ``method``; files already there are kept. Returns how many
    files were copied."""
    source = results.pretrain_method(arm or method)
    copied = 0
    for pattern in PRETRAIN_EXPORTS:
        for path in sorted(source.glob(pattern)):
            target = layout.pretrain_method(method) / path.relative_to(source)
            if not target.is_file():
                _copy(path, target)
                copied += 1
    return copied


def _copy(source: Path, target: Path) -> None:
    with atomic_path(target) as tmp:
        shutil.copyfile(source, tmp)


def _results_path(rel: Path, chunk: Chunk) -> Path:
    """Where a chunk's file (relative to its run directory: ``pretrain/<method>/...``, ``rl/<method>/...``) goes in
    RESULTS: under the arm's name (the same path in a study without arms)."""
    parts = rel.parts
    return Path(parts[0], chunk.name, *parts[2:]) if parts[1] == chunk.method else rel


def _exports(config: Config, layout: RunLayout, chunk: Chunk) -> list[Path]:
    """The files of a finished chunk that go into RESULTS (relative to the run directory; ``_results_path`` says
    where); a missing one is a ``DataError``: the chunk is not complete."""
    root = layout.root
    if chunk.kind == "pretrain":
        base = layout.pretrain_method(chunk.method)
        files = sorted({p for pattern in PRETRAIN_EXPORTS for p in base.glob(pattern)})
        for seed in pretrain_seeds(config):
            expected = [layout.encoder(chunk.method, t, seed) for t in config.run.tasks]
            expected += [layout.rounds(chunk.method, seed) / f"round_{config.federation.rounds:04d}.json"]
            missing = [p for p in expected if not p.is_file()]
            if missing:
                raise DataError(f"chunk {chunk.id} finished without {missing[0].relative_to(root)}; the pretrain "
                                f"stage does not write pretraining seed {seed} (is per-seed pretraining in this "
                                f"version?)")
    else:
        files = [layout.rl(chunk.method, chunk.task, k) / "results.csv" for k in _seed_indices(config, chunk)]
        missing = [p for p in [*files, layout.stage_marker(f"train-{chunk.method}")] if not p.is_file()]
        if missing:
            raise DataError(f"chunk {chunk.id} finished without {missing[0].relative_to(root)}")
    return [p.relative_to(root) for p in files]


def run_chunk(config: Config, layout: RunLayout, chunk: Chunk, results: RunLayout,
              progress: Progress = NULL_PROGRESS) -> None:
    """Run (or resume) one chunk in its run directory with the pipeline's stages (``fdrl.execution``)."""
    if chunk.kind == "pretrain":
        collect(config, layout, progress)
        run_pretraining(config, layout, chunk.method, progress)
        return
    if chunk.method in PRETRAIN_METHODS:
        copy_pretraining(results, layout, chunk.method, chunk.arm)
    if needs_offline_data(config, chunk.method):  # (local: its own task's dataset, the rows pretraining saw)
        collect(config, layout, progress, tasks=[chunk.task])

    trained = sorted({a.task for a in make_agents(config, layout, chunk.method)})
    if trained != [chunk.task]:  # a train stage that ignores rl.tasks: right results, more time than planned
        progress.info(f"chunk {chunk.id}: this version's train stage trains {len(trained)} tasks, not only "
                      f"{chunk.task} (rl.tasks); only {chunk.task}'s results are exported")
    run_training(config, layout, [chunk.method], progress)


def export_chunk(config: Config, layout: RunLayout, chunk: Chunk, results: RunLayout, study_sha256: str,
                 provenance: dict) -> Path:
    """Copy a finished chunk's small outputs into RESULTS, then write its manifest (last: the manifest says the
    chunk is committed). Returns the manifest's path."""
    files = _exports(config, layout, chunk)
    for rel in files:
        _copy(layout.root / rel, results.root / _results_path(rel, chunk))
    _copy(layout.config, chunk_config_path(results.root, chunk))  # what it ran with (the report compares it)
    timing_path = layout.root / "stages" / "timing.json"
    manifest = {
        "chunk": chunk.id, "kind": chunk.kind, "method": chunk.method, "task": chunk.task,
        "depends": list(chunk.depends), "overrides": chunk.overrides(),
        "config_sha256": config_sha256(config), "study_config_sha256": study_sha256,
        "rl_seeds": config.rl.seeds, "pretrain_seeds": pretrain_seeds(config) if chunk.kind == "pretrain" else [],
        **({"arm": chunk.arm} if chunk.arm else {}),
        **({"seeds": list(range(*chunk.seeds))} if chunk.seeds is not None else {}),
        "files": {_results_path(rel, chunk).as_posix(): {"bytes": (layout.root / rel).stat().st_size,
                                                         "sha256": sha256_file(layout.root / rel)} for rel in files},
        "stage_timing_s": read_json(timing_path) if timing_path.is_file() else {},
        **provenance,
    }
    path = manifest_path(results.root, chunk)
    write_json(path, manifest)
    return path


def _attempts(layout: RunLayout) -> list[str]:
    path = layout.root / "study_attempts.json"
    return list(read_json(path)) if path.is_file() else []


# ----------------------------------------------------------------------------- the study


def run_study(config: Config | Study, out: Path, results: Path, only: Sequence[str] | None = None,
              progress: Progress = NULL_PROGRESS, on_chunk: Callable[[ChunkRun], None] | None = None,
              after_export: Callable[[Chunk], None] | None = None) -> list[ChunkRun]:
    """Run the study's chunks that RESULTS does not hold yet (of those ``only`` selects), in plan order, exporting
    each as soon as it finishes. ``after_export(chunk)`` runs while the results lock is held (the README and a
    commit go there); ``on_chunk`` gets every chunk's outcome. A killed chunk resumes in its run directory."""
    out, results = Path(out), Path(results)
    study = as_study(config)
    results_layout = prepare_run_dir(study.config, results)  # the study config; refuses another study's
    _keep_study_file(study, results)
    study_sha = config_sha256(study)
    chunks = select(plan(study), only)
    outcomes = []
    for chunk in chunks:
        outcome = _run_one(study, out, results_layout, chunk, study_sha, progress, write_study_readme, after_export)
        outcomes.append(outcome)
        if on_chunk is not None:
            on_chunk(outcome)
    return outcomes


def _keep_study_file(study: Study, results: Path) -> None:
    """Keep a study's file (its arms) as RESULTS/study.toml; a tree that holds another study's is refused."""
    path = results / STUDY_FILE
    if study.text is None:
        if path.is_file():
            raise ConfigError(f"{results} holds a study with arms ({STUDY_FILE}); run it with its study file, or "
                              "choose another --results")
        return
    if path.is_file() and path.read_bytes() != study.text:
        raise ConfigError(f"{results} holds another study ({STUDY_FILE} differs from the study file); rerun with "
                          "the same file to continue it, or choose another --results")
    if not path.is_file():
        with atomic_path(path) as tmp:
            tmp.write_bytes(study.text)


def _run_one(config, out, results_layout, chunk, study_sha, progress, write_readme, after_export) -> ChunkRun:
    results = results_layout.root
    if manifest_path(results, chunk).is_file():
        return ChunkRun(chunk, False, "committed")
    waiting = [d for d in chunk.depends if not (results / "chunks" / f"{d}.json").is_file()]
    if waiting:
        return ChunkRun(chunk, False, f"waits for {', '.join(waiting)} (not committed yet)")
    directory = chunk_dir(out, chunk)
    with exclusive_lock(directory.parent / f".{directory.name}.lock", blocking=False) as mine:
        if not mine:
            return ChunkRun(chunk, False, "running in another process")
        if manifest_path(results, chunk).is_file():  # another process finished it meanwhile
            return ChunkRun(chunk, False, "committed")
        cfg = chunk_config(config, chunk)
        layout = prepare_run_dir(cfg, directory)
        started = _utc_now()
        attempts = [*_attempts(layout), started]
        write_json(layout.root / "study_attempts.json", attempts)
        progress.info(f"chunk {chunk.id}: " + ("starting" if len(attempts) == 1
                                                 else f"resuming (attempt {len(attempts)})") + f" in {directory}")
        wall0, cpu0 = time.perf_counter(), cpu_seconds()
        run_chunk(cfg, layout, chunk, results_layout, progress)
        wall, cpu = time.perf_counter() - wall0, cpu_seconds() - cpu0
        provenance = {
            "git": git_state(), "versions": package_versions(), "machine": machine(),
            "device": _device(cfg), "started_utc": started, "finished_utc": _utc_now(),
            "first_started_utc": attempts[0], "attempts": len(attempts),
            "wall_s": wall, "cpu_s": cpu,
            "time_note": "wall_s and cpu_s: the attempt that finished the chunk (process + finished children); "
                         "earlier, killed attempts are not counted",
        }
        with exclusive_lock(Path(out) / ".results.lock"):
            path = export_chunk(cfg, layout, chunk, results_layout, study_sha, provenance)
            write_readme(results)
            if after_export is not None:
                after_export(chunk)
    return ChunkRun(chunk, True, "ran", wall, path)


def _device(config: Config) -> str:
    device = resolve_device(config.run.device)
    if device.type == "cuda":
        return f"cuda ({torch.cuda.get_device_name(device)})"
    return str(device)


def commit_results(results: Path, message: str) -> str | None:
    """``git add RESULTS && git commit -m MESSAGE -- RESULTS`` in the repository that holds RESULTS (only RESULTS
    is committed, whatever else is staged); the new commit, or None when nothing changed."""
    results = Path(results).resolve()

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(results), *args], capture_output=True, text=True, timeout=300)

    added = git("add", "--", ".")
    if added.returncode != 0:
        raise DataError(f"git add {results} failed: {added.stderr.strip().splitlines()[-1:]}")
    if git("diff", "--cached", "--quiet", "--", ".").returncode == 0:
        return None
    done = git("commit", "-q", "-m", message, "--", ".")
    if done.returncode != 0:
        raise DataError(f"git commit in {results} failed: {(done.stderr or done.stdout).strip()}")
    return git("rev-parse", "HEAD").stdout.strip()
