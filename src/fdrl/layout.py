"""The run directory: one documented layout that every stage reads and writes.

```
RUN_DIR/
  config.toml                         the resolved config of the latest invocation (its result keys fixed)
  data/<task>/                        one client: train/ and validation/ Minari datasets + manifest.json
  pretrain/<method>/seed<k>/          pretraining seed k (federation.pretrain_per_seed: one per RL seed, else seed0)
    rounds/round_0001.json ...        clients, similarity, weights, losses, diagnostics (section 4.5)
    state.npz                         global params + every client's state after the last completed round
    encoders/<task>.safetensors       the frozen E_theta and F_phi that task's agents of RL seed k use
    final_fit.json                    per client: held-out F_phi diagnostics before/after the final F_phi fit
    clients/<client>/                 Flower clients' own resume files
  rl/<method>/<task>/seed<k>/results.csv          method, task, seed, step, success, return
  rl/<method>/checkpoint.safetensors  every agent of the method: networks, Adam, buffers, RNGs, results
  diagnose/                           diagnose.md, diagnose*.csv: representation health (`fdrl diagnose`)
  report/                             index.md, index.html, summary.json, figures/*.png, tables/*.csv|md
  tensorboard/                        event files for `tensorboard --logdir RUN_DIR`
  stages/<stage>.done                 completion markers (pretrain-<method>, train-<method>, report)
  stages/timing.json                  wall time per stage
  stages/invocations.json             config keys an invocation changed (execution, report, rounding)
```
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunLayout:
    """Paths inside one run directory."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.toml"

    @property
    def data(self) -> Path:
        return self.root / "data"

    def dataset(self, task: str) -> Path:
        return self.data / task

    def pretrain_method(self, method: str) -> Path:
        """Every pretraining seed of ``method``."""
        return self.root / "pretrain" / method

    def pretrain(self, method: str, seed: int = 0) -> Path:
        """Pretraining seed ``seed`` of ``method`` (``fdrl.federation.seeds``)."""
        return self.pretrain_method(method) / f"seed{seed}"

    def rounds(self, method: str, seed: int = 0) -> Path:
        return self.pretrain(method, seed) / "rounds"

    def encoder(self, method: str, task: str, seed: int = 0) -> Path:
        """The frozen E_theta and F_phi of pretraining seed ``seed`` that ``task``'s agents use for ``method``."""
        return self.pretrain(method, seed) / "encoders" / f"{task}.safetensors"

    def final_fit(self, method: str, seed: int = 0) -> Path:
        """Held-out F_phi diagnostics of every client before and after the final F_phi fit (JSON)."""
        return self.pretrain(method, seed) / "final_fit.json"

    def rl(self, method: str, task: str, seed: int) -> Path:
        return self.root / "rl" / method / task / f"seed{seed}"

    @property
    def diagnose(self) -> Path:
        """``fdrl diagnose``'s tables (``fdrl.diagnose.files``)."""
        return self.root / "diagnose"

    @property
    def report(self) -> Path:
        return self.root / "report"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tensorboard"

    def stage_marker(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.done"
