"""A study's arms and the questions its report answers: the ``[study]`` table of a study config (issue 29).

A study config is a config file whose ordinary sections hold the protocol every arm shares and whose ``[study]``
table holds what differs between arms (its keys, with an example: ``docs/study.md``). An arm's config: the
defaults (or its ``preset``), then the shared sections, then its ``set``. A config without ``[study]`` is one arm
per ``run.methods`` entry, named after the method; the results tree keeps the study file as ``study.toml``.
"""

from __future__ import annotations

import copy
import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fdrl.config import CONFIG_DIR, Config, check_method, load_config, read_toml, set_value, to_toml
from fdrl.errors import ConfigError

STUDY_FILE = "study.toml"
"""The study file's bytes in a results tree (absent for a study without arms, e.g. results/table2)."""

ARM_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]*$")
SHARED_KEYS = ("run.tasks", "rl.tasks", "rl.seeds", "rl.total_steps", "rl.eval_every", "rl.eval_episodes")
"""Keys every arm must share: the protocol its numbers are compared under (an arm's ``set`` may not change them)."""
STUDY_KEYS = ("arms", "questions", "seeds_per_chunk", "alpha", "permutations", "power")


@dataclass(frozen=True)
class Arm:
    """One arm: a method with its own settings."""

    name: str
    method: str
    preset: str | None = None
    set: tuple[tuple[str, Any], ...] = ()
    role: str = ""

    @property
    def as_written(self) -> bool:
        """The paper's method as written (``preset = "paper"``): Table 2's row of its method applies to it."""
        return self.preset == "paper"


@dataclass(frozen=True)
class Question:
    """A question of the report: does ``arm`` differ from each of ``against``?"""

    title: str
    arm: str
    against: tuple[str, ...]


@dataclass
class Study:
    """A study: the shared protocol (``config``), its arms and its questions."""

    config: Config
    arms: tuple[Arm, ...]
    questions: tuple[Question, ...] = ()
    seeds_per_chunk: int = 0
    alpha: float = 0.05
    permutations: int = 9_999
    power: str = ""
    shared: dict = field(default_factory=dict)
    """the study file's sections other than ``[study]`` (what every arm's config gets after its preset)."""
    text: bytes | None = None
    """the study file's bytes; None for a plain config (one arm per method)."""

    @property
    def has_arms(self) -> bool:
        return self.text is not None

    def arm(self, name: str) -> Arm:
        for arm in self.arms:
            if arm.name == name:
                return arm
        raise ConfigError(f"the study has no arm {name!r}; its arms: {', '.join(a.name for a in self.arms)}")


def plain_study(config: Config) -> Study:
    """A config without arms as a study: one arm per ``run.methods`` entry, named after it (Table 2's layout)."""
    return Study(config, tuple(Arm(m, m) for m in config.run.methods))


def as_study(config: Config | Study) -> Study:
    return config if isinstance(config, Study) else plain_study(config)


def _apply(config: Config, mapping: dict[str, Any], origin: str) -> None:
    for section, body in mapping.items():
        if not isinstance(body, dict):
            raise ConfigError(f"{origin}: top-level key {section} must be a [section] table")
        for name, value in body.items():
            set_value(config, f"{section}.{name}", value)


def arm_config(study: Study, arm: Arm) -> Config:
    """The arm's resolved config: its preset (or the defaults), the shared sections, its ``set``; validated."""
    if not study.has_arms:
        return copy.deepcopy(study.config)
    config = load_config(arm.preset) if arm.preset else Config()
    origin = f"study arm {arm.name!r}"
    _apply(config, study.shared, origin)
    for key, value in arm.set:
        set_value(config, key, value)
    set_value(config, "run.methods", [arm.method])
    return load_config(text=to_toml(config))


def _arm(entry: Any, origin: str) -> Arm:
    if not isinstance(entry, dict) or "name" not in entry or "method" not in entry:
        raise ConfigError(f"{origin}: every [[study.arms]] needs name and method, e.g. name = \"raw\", "
                          f"method = \"raw\"")
    unknown = set(entry) - {"name", "method", "preset", "set", "role", "placeholder"}
    if unknown:
        raise ConfigError(f"{origin}: arm {entry['name']!r} has unknown field(s) {', '.join(sorted(unknown))}; "
                          "an arm has name, method, preset, set, role and placeholder")
    if entry.get("placeholder", False):
        raise ConfigError(f"{origin}: arm {entry['name']!r} is a placeholder ({entry.get('role', '')}); fill in its "
                          "set and delete `placeholder = true` before the study runs")
    name = str(entry["name"])
    if not ARM_NAME.match(name):
        raise ConfigError(f"{origin}: arm name {name!r} must be lower-case letters, digits, - and _ (it names "
                          "directories and chunk ids)")
    check_method(str(entry["method"]), stage=f"training (arm {name!r})")
    settings = entry.get("set", {})
    if not isinstance(settings, dict):
        raise ConfigError(f"{origin}: arm {name!r}'s set must be a table of \"section.key\" = value")
    return Arm(name, str(entry["method"]), entry.get("preset"), tuple(sorted(settings.items())),
               str(entry.get("role", "")))


def _question(entry: Any, names: set[str], origin: str) -> Question:
    if not isinstance(entry, dict) or not {"title", "arm", "against"} <= set(entry):
        raise ConfigError(f"{origin}: every [[study.questions]] needs title, arm and against (a list of arms)")
    against = entry["against"] if isinstance(entry["against"], list) else [entry["against"]]
    for name in [entry["arm"], *against]:
        if name not in names:
            raise ConfigError(f"{origin}: question {entry['title']!r} names arm {name!r}, which the study does not "
                              f"have ({', '.join(sorted(names))})")
    return Question(str(entry["title"]), str(entry["arm"]), tuple(str(a) for a in against))


def study_from_file(path: Path) -> Study:
    """The study in the config file ``path``: with ``[study]``, its arms; without, one arm per method."""
    mapping = read_toml(path)
    spec = mapping.pop("study", None)
    if spec is None:
        return plain_study(load_config(file=path))
    origin = str(path)
    if not isinstance(spec, dict) or not spec.get("arms"):
        raise ConfigError(f"{origin}: [study] needs at least one [[study.arms]]")
    unknown = set(spec) - set(STUDY_KEYS)
    if unknown:
        raise ConfigError(f"{origin}: [study] has unknown key(s) {', '.join(sorted(unknown))}; valid: "
                          f"{', '.join(STUDY_KEYS)}")
    arms = tuple(_arm(entry, origin) for entry in spec["arms"])
    names = [a.name for a in arms]
    if len(set(names)) != len(names):
        raise ConfigError(f"{origin}: two arms are named alike ({', '.join(names)}); arm names must be unique")
    base = Config()
    _apply(base, mapping, origin)
    set_value(base, "run.methods", sorted({a.method for a in arms}, key=[a.method for a in arms].index))
    base = load_config(text=to_toml(base))
    per_chunk = int(spec.get("seeds_per_chunk", 0))
    if per_chunk < 0:
        raise ConfigError(f"{origin}: study.seeds_per_chunk must be 0 (all seeds in one chunk) or positive")
    study = Study(base, arms, tuple(_question(q, set(names), origin) for q in spec.get("questions", [])),
                  per_chunk, float(spec.get("alpha", 0.05)), int(spec.get("permutations", 9_999)),
                  str(spec.get("power", "")), mapping, Path(path).read_bytes())
    for arm in arms:  # every arm resolves, and shares the protocol
        config = arm_config(study, arm)
        for key in SHARED_KEYS:
            section, _, name = key.partition(".")
            if getattr(getattr(config, section), name) != getattr(getattr(base, section), name):
                raise ConfigError(f"{origin}: arm {arm.name!r} changes {key}, which every arm shares (the protocol "
                                  "its numbers are compared under); set it in the shared sections")
    return study


def load_study(preset: str | None = None, overrides: list[str] | tuple[str, ...] = (),
               file: Path | None = None) -> Study:
    """The study of ``--preset`` or ``--config``; ``--set`` overrides only a study without arms (a study with arms
    is its committed file: edit it)."""
    if preset is not None and file is not None:
        raise ConfigError("give fdrl study either --preset or --config, not both")
    path = file if file is not None else (CONFIG_DIR / f"{preset}.toml" if preset is not None else None)
    if path is None or not Path(path).is_file() or "study" not in read_toml(Path(path)):
        return plain_study(load_config(preset, list(overrides), file=file))
    if overrides:
        raise ConfigError(f"{path} is a study with arms; its file is its protocol: edit it instead of --set")
    return study_from_file(Path(path))


def read_study(results: Path, config: Config) -> Study:
    """The study of a results tree: ``study.toml`` when it has arms, else ``config`` (its ``config.toml``)."""
    path = Path(results) / STUDY_FILE
    return study_from_file(path) if path.is_file() else plain_study(config)


def study_sha256(config_text: bytes, study_text: bytes | None) -> str:
    """The study's identity in chunk manifests: the shared config's bytes (and the study file's, with arms)."""
    digest = hashlib.sha256(config_text)
    if study_text is not None:
        digest.update(b"\n")
        digest.update(study_text)
    return digest.hexdigest()
