"""``fdrl diagnose`` over one run directory (or a committed study laid out as one, e.g. ``results/table2``).

For every pretrained (method, seed, client) with an exported encoder file it pushes the client's held-out
(validation) rows through the pair and computes ``fdrl.diagnose.metrics``; per (method, seed) it compares the
clients' encoders and reads the effective clients of every round from the round logs; every number gets a
verdict (``fdrl.diagnose.verdicts``). Centralized's clients are the tasks: its one pooled encoder is published to
every task's path and diagnosed on each task's states.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from fdrl.config import PRETRAIN_METHODS, Config, RepresentationSection
from fdrl.data import Transitions
from fdrl.diagnose import metrics, verdicts
from fdrl.diagnose.loading import Embeddings, held_out, load_embeddings
from fdrl.errors import DataError
from fdrl.evaluation.metrics import effective_clients_per_round
from fdrl.evaluation.results import Rounds, load_rounds
from fdrl.io import read_json
from fdrl.layout import RunLayout
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.representation.dynamics import wrong_action_count
from fdrl.representation.local_training import derangement

DATA_CHECK_TOLERANCE = 1e-4
"""Relative difference within which F_phi's held-out MSE ratio counts as the pretraining's own (``final_fit.json``):
the same encoder file on the same rows gives it to float rounding, other rows give another number."""

DERANGEMENT_SEED = 28
"""Seeds the wrong actions of the held-out rows (with run.seed and the task's index): every method and seed of a
task meets the same wrong actions."""


@dataclass
class Diagnosis:
    """What ``diagnose`` found: one row per (method, seed, client), one per (method, seed), every verdict."""

    clients: list[dict] = field(default_factory=list)
    seeds: list[dict] = field(default_factory=list)
    verdicts: list[dict] = field(default_factory=list)
    data_source: str = ""
    seconds: float = 0.0
    """Wall time of the whole diagnosis, ``data_seconds`` of it reading (or collecting) the held-out data."""
    data_seconds: float = 0.0


def pretrained(layout: RunLayout, names: Sequence[str] = PRETRAIN_METHODS) -> dict[tuple[str, int], list[str]]:
    """Every (name, seed) whose ``pretrain/<name>/seed<k>/encoders`` holds encoder files, with the tasks they serve;
    ``names``: the directories to look in (the pretraining methods of a run directory, or a study's arms)."""
    found = {}
    for name in names:
        for directory in layout.pretrain_method(name).glob("seed*"):
            match = re.fullmatch(r"seed(\d+)", directory.name)
            tasks = sorted(p.stem for p in (directory / "encoders").glob("*.safetensors"))
            if match and tasks:
                found[(name, int(match.group(1)))] = tasks
    return dict(sorted(found.items(), key=lambda kv: (list(names).index(kv[0][0]), kv[0][1])))


def _tensor(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)


def wrong_action_settings(config: Config) -> tuple[str, int]:
    """``representation.wrong_action_form`` and its number of wrong actions per sample (K; 1 for eq 7)."""
    return config.representation.wrong_action_form, wrong_action_count(config.representation)


@torch.no_grad()
def client_numbers(pair: Embeddings, split: Transitions, rep: RepresentationSection, wrong: np.ndarray,
                   form: str = "paper") -> dict[str, float]:
    """Every per-client number of one pair on one held-out split; ``wrong`` [K, B] the wrong actions' rows (K = 1
    for eq 7 as written, ``form`` paper; K for ``infonce``)."""
    s, s_next, a = _tensor(split.observations), _tensor(split.next_observations), _tensor(split.actions)
    z, z_next = pair.z(s), pair.z(s_next)
    z_pred = pair.z_sa(z, a)
    z_wrong = torch.stack([pair.z_sa(z, a[torch.as_tensor(rows)]) for rows in wrong])
    origin = z if rep.wrong_action_cosine == "displacement" else None
    held = metrics.wrong_action_heldout(z_pred, z_wrong, z_next, form, rep.contrastive_temperature,
                                        rep.contrastive_eps, origin)
    return (metrics.input_scale(s, z, z_pred) | metrics.within_task_spread(z)
            | metrics.dynamics_ratio(z, z_pred, z_next) | {f"wrong_action_{k}": v for k, v in held.items()})


def _round_client(rounds: Rounds, task: str) -> str | None:
    """The round logs' client of ``task``: itself, or the one pooled client of centralized."""
    if task in rounds.clients:
        return task
    return rounds.clients[0] if len(rounds.clients) == 1 else None


def _train_losses(rounds: Rounds, client: str | None) -> list[float]:
    """The round logs' wrong-action loss of ``client`` per round (the mean over its local epochs; NaN: not logged)."""
    series = rounds.losses.get(client or "", {}).get("wrong_action")
    return [] if series is None else [float(v) for v in series]


def _add(diagnosis: Diagnosis, method: str, seed: int, client: str, verdict: verdicts.Verdict) -> None:
    diagnosis.verdicts.append({"method": method, "seed": seed, "client": client, "check": verdict.check,
                               "status": verdict.status, "verdict": verdict.text, "threshold": verdict.threshold})


@dataclass(frozen=True)
class _SeedContext:
    """What every client row of one (method, seed) shares: the wrong-action form, its chance value and the logs."""

    form: str
    count: int
    chance: float
    label: str
    term: str
    rounds: Rounds
    fits: dict


def _seed_context(config: Config, layout: RunLayout, method: str, seed: int) -> _SeedContext:
    form, count = wrong_action_settings(config)
    chance = metrics.wrong_action_chance(form, count, config.representation.contrastive_eps if form == "paper" else 0)
    term = "eq 7" if form == "paper" else f"eq 7 as InfoNCE (K = {count})"
    fit_path = layout.final_fit(method, seed)
    fits = read_json(fit_path).get("clients", {}) if fit_path.is_file() else {}
    return _SeedContext(form, count, chance, verdicts.chance_name(form, count), term, load_rounds(layout, method, seed),
                        fits)


def _client_row(config: Config, ctx: _SeedContext, task: str, pair: Embeddings,
                split: Transitions) -> tuple[dict, list[verdicts.Verdict]]:
    """One (method, seed, client)'s numbers and verdicts."""
    task_index = list(config.run.tasks).index(task) if task in config.run.tasks else len(config.run.tasks)
    rng = np.random.default_rng([DERANGEMENT_SEED, config.run.seed, task_index])
    wrong = np.stack([derangement(len(split), rng) for _ in range(ctx.count)])
    row = {"client": task, "rows": len(split)}
    row |= client_numbers(pair, split, config.representation, wrong, ctx.form)
    rounds = ctx.rounds
    train = _train_losses(rounds, _round_client(rounds, task))
    since = metrics.chance_since(rounds.rounds, train, ctx.chance, verdicts.CHANCE_TOLERANCE) if train else None
    row |= {"wrong_action_form": ctx.form, "wrong_action_count": ctx.count, "wrong_action_chance": ctx.chance,
            "train_wrong_action_last": train[-1] if train else math.nan,
            "train_wrong_action_chance_since": since if since is not None else "",
            "final_fit_mse_ratio": float(ctx.fits.get(task, {}).get("after", {}).get("val_mse_ratio", math.nan))}
    last_round = rounds.rounds[-1] if rounds.rounds else None
    return row, [verdicts.scale_verdict(row["z_scale"], row["z_sa_scale"]),
                 verdicts.spread_verdict(row["z_std"], row["z_spread"]),
                 verdicts.dynamics_verdict(row["mse_ratio"]),
                 verdicts.wrong_action_verdict(row["wrong_action_loss"], ctx.chance, ctx.label, since, last_round,
                                               row["train_wrong_action_last"], ctx.term),
                 verdicts.ties_verdict(row["wrong_action_ties"], row["wrong_action_accuracy"])]


def _seed_row(config: Config, method: str, rounds: Rounds, differences: list[dict]) -> tuple[dict, list]:
    """One (method, seed)'s client-encoder comparison and effective clients, and their verdicts."""
    n_clients = len(rounds.clients) if rounds.clients else len(differences)
    eff = effective_clients_per_round(rounds.weights) if rounds.weights is not None else np.array([math.nan])
    distance = max((d["relative_distance"] for d in differences), default=math.nan)
    row = {"clients": n_clients, "rounds": len(rounds.rounds), "encoders": len(differences),
           "encoders_identical": max(int(d["identical"]) for d in differences) + 1,  # the largest identical group
           "encoder_max_relative_distance": distance,
           "encoder_max_abs_diff": max((d["max_abs_diff"] for d in differences), default=math.nan),
           "effective_clients_last": float(eff[-1]), "effective_clients_min": float(np.min(eff)),
           "effective_clients_max": float(np.max(eff))}
    return row, [verdicts.encoders_verdict(method, len(differences), row["encoders_identical"],
                                           0.0 if math.isnan(distance) else distance, config.federation.global_mix),
                 verdicts.weights_verdict(method, n_clients, row["effective_clients_last"],
                                          row["effective_clients_min"])]


def _diagnose_seed(config: Config, layout: RunLayout, name: str, method: str, seed: int, tasks: list[str],
                   splits: dict[str, Transitions], diagnosis: Diagnosis) -> None:
    """One (name, seed): ``name`` is the directory under pretrain/ (and the rows' method column), ``method`` the
    pretraining method behind it (the verdicts of centralized and fedavg differ)."""
    ctx = _seed_context(config, layout, name, seed)
    pairs = {task: load_embeddings(layout, name, seed, task) for task in tasks}
    differences = metrics.encoder_differences([p.encoder_params for p in pairs.values()])
    for task, difference in zip(tasks, differences, strict=True):
        row, found = _client_row(config, ctx, task, pairs[task], splits[task])
        diagnosis.clients.append({"method": name, "seed": seed, **row,
                                  **{f"encoder_{k}": v for k, v in difference.items()}})
        for verdict in found:
            _add(diagnosis, name, seed, task, verdict)
    row, found = _seed_row(config, method, ctx.rounds, differences)
    diagnosis.seeds.append({"method": name, "seed": seed, **row})
    for verdict in found:
        _add(diagnosis, name, seed, "all", verdict)


def diagnose(config: Config, layout: RunLayout, cache: Path | None = None, progress: Progress = NULL_PROGRESS,
             names: Mapping[str, str] | None = None) -> Diagnosis:
    """Diagnose every pretrained (method, seed, client) of the run directory; a one-line ``DataError`` if it has
    no exported encoders. Held-out data: ``fdrl.diagnose.loading.held_out`` (``cache`` for collected datasets).
    ``names``: directory under pretrain/ -> its method (default: each pretraining method under its own name; a
    study's arm: ``{arm: method}``, its rows named after the arm)."""
    start = time.perf_counter()
    names = dict(names) if names is not None else {m: m for m in PRETRAIN_METHODS}
    found = pretrained(layout, list(names))
    if not found:
        raise DataError(f"{layout.root} has no pretrained encoders (no pretrain/<method>/seed<k>/encoders/"
                        f"*.safetensors); run `fdrl pretrain --out {layout.root}` (or `fdrl run`) first")
    order = {t: i for i, t in enumerate(config.run.tasks)}
    found = {key: sorted(ts, key=lambda t: (order.get(t, len(order)), t)) for key, ts in found.items()}
    tasks = list(dict.fromkeys(t for ts in found.values() for t in ts))
    splits, source = held_out(config, layout, tasks, cache, progress)
    diagnosis = Diagnosis(data_source=source, data_seconds=time.perf_counter() - start)
    progress.start("diagnose", len(found))
    for (name, seed), name_tasks in found.items():
        _diagnose_seed(config, layout, name, names[name], seed, name_tasks, splits, diagnosis)
        progress.advance("diagnose")
    diagnosis.seconds = time.perf_counter() - start
    return diagnosis


def data_check(diagnosis: Diagnosis) -> tuple[int, int]:
    """(matches, of): clients whose held-out MSE ratio equals the one their ``final_fit.json`` recorded after the
    final fit (``DATA_CHECK_TOLERANCE``), of those that have one: fewer matches mean other held-out rows."""
    pairs = [(r["mse_ratio"], r["final_fit_mse_ratio"]) for r in diagnosis.clients
             if not math.isnan(r["final_fit_mse_ratio"])]
    return sum(abs(a - b) <= DATA_CHECK_TOLERANCE * abs(b) for a, b in pairs), len(pairs)
