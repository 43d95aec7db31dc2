"""The files of ``fdrl diagnose``: ``diagnose.md`` (verdict summary, tables, thresholds) and its CSVs.

``diagnose.csv``: one row per (method, seed, client), every number; ``diagnose_seeds.csv``: one per (method,
seed); ``diagnose_verdicts.csv``: one per verdict (``VERDICT_COLUMNS``); ``diagnose_summary.csv``: the verdict
summary per (method, check) (``SUMMARY_COLUMNS``), which the run report shows.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

from fdrl.diagnose import verdicts
from fdrl.diagnose.run_dir import DATA_CHECK_TOLERANCE, DERANGEMENT_SEED, Diagnosis, data_check
from fdrl.evaluation.tables import markdown_table, to_csv
from fdrl.io import write_text

FILES = {"markdown": "diagnose.md", "clients": "diagnose.csv", "seeds": "diagnose_seeds.csv",
         "verdicts": "diagnose_verdicts.csv", "summary": "diagnose_summary.csv"}
VERDICT_COLUMNS = ("method", "seed", "client", "check", "status", "verdict", "threshold")
SUMMARY_COLUMNS = ("method", "check", "unhealthy", "ok", "n/a", "of", "verdicts", "example", "threshold")
SHORT = {"input scale": "scale", "within-task spread": "spread", "F_phi vs trivial": "F_phi",
         "wrong-action loss": "eq 7", "wrong-action ties": "ties"}


def _g(value: object, digits: int = 3) -> str:
    if isinstance(value, float):
        return "–" if math.isnan(value) else f"{value:.{digits}g}"
    return "–" if value in ("", None) else str(value)


def summary_rows(diagnosis: Diagnosis) -> list[dict]:
    """Per (method, check): how many verdicts are unhealthy, ok, n/a, and the first unhealthy one as an example."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for v in diagnosis.verdicts:
        groups.setdefault((v["method"], v["check"]), []).append(v)
    rows = []
    for (method, check), vs in groups.items():
        counts = Counter(v["status"] for v in vs)
        kinds = Counter(v["verdict"].split(":")[0] for v in vs)
        example = next((v for v in vs if v["status"] == "unhealthy"), vs[0])
        where = f"seed {example['seed']}" + ("" if example["client"] == "all" else f", {example['client']}")
        rows.append({"method": method, "check": check, "unhealthy": counts["unhealthy"], "ok": counts["ok"],
                     "n/a": counts["n/a"], "of": len(vs),
                     "verdicts": "; ".join(f"{kind} ({n})" for kind, n in kinds.most_common()),
                     "example": f"{example['verdict']} ({where})", "threshold": example["threshold"]})
    return rows


def _client_cells(diagnosis: Diagnosis) -> tuple[list[str], list[list[str]]]:
    bad: dict[tuple, list[str]] = {}
    for v in diagnosis.verdicts:
        if v["status"] == "unhealthy":
            bad.setdefault((v["method"], v["seed"], v["client"]), []).append(SHORT.get(v["check"], v["check"]))
    header = ["method", "seed", "client", "‖s‖", "‖z(s)‖ / ‖s‖", "‖z(s,a)‖ / ‖s‖", "z std (task)", "spread",
              "F_phi MSE / trivial", "eq 7 loss (chance)", "ties", "untied acc.", "rounds' loss at chance since",
              "encoder rel. dist.", "unhealthy"]
    body = [[r["method"], str(r["seed"]), r["client"], _g(r["state_norm"]), _g(r["z_scale"]), _g(r["z_sa_scale"]),
             _g(r["z_std"]), f"{r['z_spread']:.1%}", _g(r["mse_ratio"]),
             f"{r['wrong_action_loss']:.5f} ({r['wrong_action_chance']:.5f})", f"{r['wrong_action_ties']:.1%}",
             _g(r["wrong_action_accuracy"], 2), _g(r["train_wrong_action_chance_since"]),
             _g(r["encoder_relative_distance"]), ", ".join(bad.get((r["method"], r["seed"], r["client"]), [])) or "–"]
            for r in diagnosis.clients]
    return header, body


def _seed_cells(diagnosis: Diagnosis) -> tuple[list[str], list[list[str]]]:
    texts = {(v["method"], v["seed"], v["check"]): v["verdict"] for v in diagnosis.verdicts if v["client"] == "all"}
    header = ["method", "seed", "rounds", "encoders byte-identical", "max rel. dist.", "max abs Δθ",
              "effective clients (last, min-max)", "client encoders", "aggregation weights"]
    body = [[r["method"], str(r["seed"]), str(r["rounds"]), f"{r['encoders_identical']} of {r['encoders']}",
             _g(r["encoder_max_relative_distance"]), _g(r["encoder_max_abs_diff"]),
             f"{_g(r['effective_clients_last'])} ({_g(r['effective_clients_min'])}-{_g(r['effective_clients_max'])})",
             texts[(r["method"], r["seed"], "client encoders")], texts[(r["method"], r["seed"], "effective clients")]]
            for r in diagnosis.seeds]
    return header, body


def markdown(diagnosis: Diagnosis, root: Path) -> str:
    """The whole ``diagnose.md``."""
    summary = summary_rows(diagnosis)
    n = len(diagnosis.clients)
    matches, checked = data_check(diagnosis)
    check = (f"Check of the held-out data: F_phi's MSE ratio equals the one `final_fit.json` recorded after the final "
             f"fit (to {verdicts.tolerance_text(DATA_CHECK_TOLERANCE)} relative) on {matches} of the {checked} "
             "clients that have one"
             + ("." if matches == checked else ": the others were diagnosed on other rows than their pretraining's."))
    check = check if checked else "No `final_fit.json` to check the held-out data against."
    lines = [
        "# Representation health (`fdrl diagnose`)", "",
        f"Run directory `{root}`: {n} exported (method, seed, client) pairs, {len(diagnosis.seeds)} (method, seed). "
        f"Held-out data: each client's validation split, {diagnosis.data_source}; wrong actions: "
        f"derangements of the split's actions seeded ({DERANGEMENT_SEED}, run.seed, task index), the same for every "
        f"method. Wall time {diagnosis.seconds:.1f} s, {diagnosis.data_seconds:.1f} s of it reading or collecting the "
        "data. Centralized's clients are the tasks its one pooled encoder "
        "serves, each diagnosed on that task's states; its round-log losses are the pooled client's.", "", check, "",
        "## Verdicts", "",
        markdown_table((["method", "check", "unhealthy", "verdicts (count)", "example (first unhealthy)", "threshold"],
                        [[r["method"], r["check"], f"{r['unhealthy']} of {r['of']}", r["verdicts"], r["example"],
                          r["threshold"]] for r in summary])),
        "## Per client", "",
        "Norms are means over the held-out rows; z std: the mean per-dimension std of z(s) over the task's states; "
        "spread: z's RMS distance to its mean over the mean's norm; F_phi MSE / trivial: held-out eq 6 over that of "
        "z(s') ~ z(s); eq 7 loss: held-out, in the config's form (`representation.wrong_action_cosine`, "
        "`wrong_action_form`), beside its chance value; ties: pairs whose two cosines are equal in float32; untied "
        "acc.: how often the true action's cosine wins among the rest; rounds' loss at chance since: the round from "
        "which the round logs' (train) wrong-action loss stayed within the tolerance of chance; encoder rel. dist.: "
        "‖θ_i − mean θ‖ / ‖mean θ‖ over the seed's clients.", "",
        markdown_table(_client_cells(diagnosis)),
        "## Per seed", "",
        markdown_table(_seed_cells(diagnosis)),
        "## Thresholds (`fdrl.diagnose.verdicts`)", "",
        markdown_table((["name", "value", "why"], [[name, _g(getattr(verdicts, name)) if not isinstance(
            getattr(verdicts, name), tuple) else "-".join(map(str, getattr(verdicts, name))), why]
            for name, why in verdicts.THRESHOLDS.items()])),
    ]
    return "\n".join(lines)


def write_diagnosis(diagnosis: Diagnosis, out: Path, root: Path) -> dict[str, Path]:
    """Write the five files into ``out``; returns their paths by ``FILES`` key."""
    paths = {key: Path(out) / name for key, name in FILES.items()}
    write_text(paths["clients"], to_csv(diagnosis.clients))
    write_text(paths["seeds"], to_csv(diagnosis.seeds))
    write_text(paths["verdicts"], to_csv(diagnosis.verdicts, VERDICT_COLUMNS))
    write_text(paths["summary"], to_csv(summary_rows(diagnosis), SUMMARY_COLUMNS))
    write_text(paths["markdown"], markdown(diagnosis, root))
    return paths
