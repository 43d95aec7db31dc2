"""The pretrain stage: run a method's federated (or pooled) rounds with the configured engine.

``fdrl.pipeline.pretrain_stage`` calls ``pretrain_encoders``. It is complete when ``stages/pretrain-<method>.done``
exists; until then a rerun resumes every pretraining seed from its last completed round
(``pretrain/<method>/seed<k>/state.npz``).
"""

from __future__ import annotations

import time

from fdrl.config import PRETRAIN_METHODS, Config, check_method
from fdrl.devices import resolve_device
from fdrl.federation.inprocess import run_embedded
from fdrl.io import write_json
from fdrl.layout import RunLayout, pretrain_seeds
from fdrl.live import log_hyperparameters
from fdrl.progress import NULL_PROGRESS, Progress


def marker(layout: RunLayout, method: str):
    return layout.stage_marker(f"pretrain-{method}")


def pretrain_encoders(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """Pretrain ``method`` (fdrl, fedavg or centralized); False if it was already complete."""
    check_method(method, PRETRAIN_METHODS, "pretraining")
    done = marker(layout, method)
    if done.is_file() and all(layout.encoder(method, task, k).is_file()
                              for task in config.run.tasks for k in pretrain_seeds(config)):
        return False  # (a deleted encoder file is written again from the saved state, rounds not redone)
    start = time.perf_counter()
    device = str(resolve_device(config.run.device))  # (cuda without a GPU: one ConfigError before any round)
    engine = config.federation.engine
    if engine == "flower":  # (flwr, an optional dependency: imported only for this engine)
        from fdrl.federation.flower.simulation import run_simulation

        run_simulation(config, layout, method, progress)
    else:
        run_embedded(config, layout, method, device, progress)
    seconds = time.perf_counter() - start
    # after the rounds: a pretraining that fails (bad data) leaves the run directory as it was
    log_hyperparameters(config, [layout.tensorboard / "pretrain" / method / f"seed{k}" for k in pretrain_seeds(config)])
    write_json(done, {"method": method, "engine": engine, "rounds": config.federation.rounds,
                      "clients": len(config.run.tasks), "seeds": pretrain_seeds(config), "seconds": seconds})
    return True
