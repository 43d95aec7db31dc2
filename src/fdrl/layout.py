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

Which pretraining seeds a run has, and which one each RL seed's agents use: with ``federation.pretrain_per_seed``
(the default) RL seed k of a pretrained method uses representations pretrained with pretraining seed k, so a seed
covers the whole pipeline (initialisation, minibatch order, wrong-action permutations of the representation, then
TD3); all seeds of a method pretrain as one batched job. Without it one pretraining (seed 0) serves every RL seed:
the cheaper reading of the paper. The offline datasets are the same files for every seed (they come from the run
seed alone).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fdrl.config import Config, load_config, read_toml
from fdrl.errors import DataError


def pretrain_seeds(config: Config) -> list[int]:
    """The pretraining seed indices of the run (``pretrain/<method>/seed<k>/``): one per RL seed (``rl_seeds``), or
    just 0."""
    return list(rl_seeds(config)) if config.federation.pretrain_per_seed else [0]


def rl_seeds(config: Config) -> range:
    """The RL seed indices of the run: ``rl.first_seed`` .. ``rl.first_seed + rl.seeds - 1``."""
    return range(config.rl.first_seed, config.rl.first_seed + config.rl.seeds)


def encoder_seed(config: Config, rl_seed_index: int) -> int:
    """The pretraining seed whose encoders RL seed ``rl_seed_index`` uses."""
    return rl_seed_index if config.federation.pretrain_per_seed else 0


def _under_root(name: str, doc: str = "") -> property:
    """A ``RunLayout`` property: the path ``name`` directly inside the run directory."""
    return property(lambda layout: layout.root / name, doc=doc or f"``RUN_DIR/{name}``.")


@dataclass(frozen=True)
class RunLayout:
    """Paths inside one run directory."""

    root: Path
    config = _under_root("config.toml")
    data = _under_root("data")
    diagnose = _under_root("diagnose", "``fdrl diagnose``'s tables (``fdrl.diagnose.files``).")
    report = _under_root("report")
    tensorboard = _under_root("tensorboard")

    def dataset(self, task: str) -> Path:
        return self.data / task

    def pretrain_method(self, method: str) -> Path:
        """Every pretraining seed of ``method``."""
        return self.root / "pretrain" / method

    def pretraining(self, method: str, seed: int = 0) -> Path:
        """Pretraining seed ``seed`` of ``method`` (``pretrain_seeds``)."""
        return self.pretrain_method(method) / f"seed{seed}"

    def rounds(self, method: str, seed: int = 0) -> Path:
        return self.pretraining(method, seed) / "rounds"

    def encoder(self, method: str, task: str, seed: int = 0) -> Path:
        """The frozen E_theta and F_phi of pretraining seed ``seed`` that ``task``'s agents use for ``method``."""
        return self.pretraining(method, seed) / "encoders" / f"{task}.safetensors"

    def final_fit(self, method: str, seed: int = 0) -> Path:
        """Held-out F_phi diagnostics of every client before and after the final F_phi fit (JSON)."""
        return self.pretraining(method, seed) / "final_fit.json"

    def rl(self, method: str, task: str, seed: int) -> Path:
        return self.root / "rl" / method / task / f"seed{seed}"

    def stage_marker(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.done"


def open_run_dir(out: Path) -> tuple[Config, RunLayout]:
    """The config and layout of an existing run directory (for stages run on their own, and the reports)."""
    layout = RunLayout(Path(out))
    if not layout.config.is_file():
        raise DataError(f"{out} is not a run directory (no config.toml); create it with `fdrl collect` or `fdrl run`")
    read_toml(layout.config)
    return load_config(file=layout.config), layout
