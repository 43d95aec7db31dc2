"""Typed config: paper defaults, presets, overrides and one-line errors."""

from __future__ import annotations

import pytest

from fdrl.config import METHODS, TASKS, Config, hyperparameters_markdown, load_config, to_toml, valid_keys
from fdrl.errors import ConfigError

from .conftest import REPO


def test_paper_values_are_the_defaults():
    c = Config()
    assert len(c.run.tasks) == 7 and tuple(c.run.tasks) == TASKS
    assert tuple(c.run.methods) == METHODS
    assert c.run.episode_steps == 500
    assert (c.federation.rounds, c.representation.local_epochs) == (100, 20)
    assert c.representation.encoder_hidden == [64, 64] and c.representation.latent_dim == 16
    assert c.representation.dynamics_hidden == [64, 64]
    assert (c.representation.learning_rate, c.representation.batch_size) == (1e-4, 128)
    assert (c.representation.fingerprint_batches, c.representation.fingerprint_batch_size) == (50, 64)
    assert c.rl.hidden == [256, 256] and (c.rl.gamma, c.rl.tau, c.rl.policy_delay) == (0.99, 0.005, 2)
    assert (c.rl.batch_size, c.rl.exploration_noise, c.rl.total_steps, c.rl.seeds) == (256, 0.2, 200_000, 3)
    assert c.rl.total_steps // c.rl.eval_every == 40  # Table 2: 28 checkpoints = 70% of 40
    assert c.report.stability_window == 0.7


@pytest.mark.parametrize("preset", ["smoke", "demo", "paper"])
def test_presets_load(preset):
    config = load_config(preset)
    assert set(config.run.tasks) <= set(TASKS)


def test_paper_preset_equals_defaults():
    assert to_toml(load_config("paper")) == to_toml(Config())


def test_override_sets_typed_values():
    c = load_config("smoke", ["rl.total_steps=50000", "run.tasks=reach-v3,door-open-v3", "federation.uniform_mix=0.25",
                              "federation.share_dynamics=true"])
    assert c.rl.total_steps == 50000 and isinstance(c.rl.total_steps, int)
    assert c.run.tasks == ["reach-v3", "door-open-v3"]
    assert c.federation.uniform_mix == 0.25 and c.federation.share_dynamics is True


def _message(overrides, preset="smoke"):
    with pytest.raises(ConfigError) as info:
        load_config(preset, overrides)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_unknown_key_suggests_nearest():
    assert "did you mean rl.total_steps" in _message(["rl.totl_steps=3"])
    assert "did you mean representation.batch_size" in _message(["representation.batch_sise=3"])


def test_wrong_type_and_range():
    assert "rl.total_steps must be an integer" in _message(["rl.total_steps=abc"])
    assert "federation.uniform_mix = 1.5 is above its maximum 1.0" in _message(["federation.uniform_mix=1.5"])
    assert "is not one of" in _message(["federation.engine=ray"])
    assert "is not key=value" in _message(["rl.total_steps"])


def test_unknown_task_lists_valid_ones():
    message = _message(["run.tasks=reach-v3,drawer-opn-v3"])
    assert "unknown task 'drawer-opn-v3'" in message and "did you mean drawer-open-v3" in message
    assert all(task in message for task in TASKS)


def test_unknown_method_and_preset():
    assert "unknown method 'fdlr'" in _message(["run.methods=fdlr"])
    with pytest.raises(ConfigError, match="unknown preset 'smok'.*did you mean smoke"):
        load_config("smok")


def test_toml_round_trip(tmp_path):
    c = load_config("demo", ["rl.learning_rate=0.001"])
    path = tmp_path / "config.toml"
    path.write_text(to_toml(c))
    assert to_toml(load_config(file=path)) == to_toml(c)


def test_hyperparameter_docs_in_sync():
    doc = (REPO / "docs" / "hyperparameters.md").read_text()
    assert doc == hyperparameters_markdown(), "regenerate: python -m fdrl.config > docs/hyperparameters.md"
    assert all(f"`{key}`" in doc for key in valid_keys())
