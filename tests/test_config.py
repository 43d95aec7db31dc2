"""Typed config: paper defaults, presets, overrides and one-line errors."""

from __future__ import annotations

import pytest

from fdrl.config import (
    PAPER_METHODS,
    TASKS,
    Config,
    deviations,
    hyperparameters_markdown,
    key_specs,
    load_config,
    settings,
    to_toml,
    valid_keys,
)
from fdrl.errors import ConfigError

from .conftest import REPO


def test_paper_values_are_the_defaults():
    c = Config()
    assert len(c.run.tasks) == 7 and tuple(c.run.tasks) == TASKS
    assert tuple(c.run.methods) == PAPER_METHODS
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
    assert c.rl.actor_preactivation_penalty == 0.1  # ours: the paper preset sets TD3 as written (0)


@pytest.mark.parametrize("preset", ["smoke", "demo", "paper"])
def test_presets_load(preset):
    config = load_config(preset)
    assert set(config.run.tasks) <= set(TASKS)


PAPER_VALUES = [  # (key, value, the paper's words): every value the paper states
    ("run.tasks", list(TASKS), "4.1: button-press-topdown, door-open, drawer-open, drawer-close, reach, "
     "window-open, and window-close; N = 7 clients"),
    ("run.methods", list(PAPER_METHODS), "4.2: Centralized, FedAvg, Local End-to-End, Raw States Only (and ours)"),
    ("run.episode_steps", 500, "4.1: Each episode is capped at 500 environment steps"),
    ("representation.latent_dim", 16, "4.1: a latent embedding of dimensionality D = 16"),
    ("representation.encoder_hidden", [64, 64], "4.1: E_theta ... two hidden layers of 64 units and ReLU"),
    ("representation.dynamics_hidden", [64, 64], "4.1: F_phi is also a multilayer perceptron with two hidden "
     "layers of 64 units"),
    ("representation.learning_rate", 1e-4, "4.1: the Adam optimizer with a learning rate of 10^-4"),
    ("representation.batch_size", 128, "4.1: During local representation learning, a batch size of 128"),
    ("representation.local_epochs", 20, "4.1: Clients perform 20 local representation learning epochs per round"),
    ("representation.fingerprint_batches", 50, "4.1: averaging Gram-based fingerprints over 50 validation batches"),
    ("representation.fingerprint_batch_size", 64, "4.1: ... validation batches of size 64"),
    ("representation.final_dynamics_epochs", 0, "Algorithm 1: no step after the last round"),
    ("federation.rounds", 100, "4.1: representation models are aggregated over 100 federated rounds"),
    ("federation.similarity_normalisation", "none", "eq 12: exp(sim_i / T) on sim_i of eq 11"),
    ("rl.total_steps", 200_000, "4.1: each task is trained for 200,000 environment interaction steps"),
    ("rl.seeds", 3, "4.1: using three independent random seeds"),
    ("rl.hidden", [256, 256], "4.1: The actor network ... two hidden layers of 256 units"),
    ("rl.gamma", 0.99, "4.1: discount factor gamma = 0.99"),
    ("rl.tau", 0.005, "4.1: target smoothing coefficient tau = 0.005"),
    ("rl.policy_delay", 2, "4.1: policy delay of 2"),
    ("rl.batch_size", 256, "4.1: batch size 256"),
    ("rl.exploration_noise", 0.2, "4.1: Gaussian exploration noise with standard deviation 0.2"),
    ("rl.actor_preactivation_penalty", 0.0, "3.5: components ... follow standard TD3 practice"),
    ("report.stability_window", 0.7, "4.4: computed over the first 70% of evaluation checkpoints"),
]


def _value(config, key):
    section, _, name = key.partition(".")
    return getattr(getattr(config, section), name)


@pytest.mark.parametrize(("key", "value", "quote"), PAPER_VALUES, ids=[k for k, _, _ in PAPER_VALUES])
def test_paper_preset_has_every_value_the_paper_states(key, value, quote):
    assert _value(load_config("paper"), key) == value, quote


def test_paper_preset_is_the_paper_as_written():
    c = load_config("paper")
    assert deviations(c).differs == []
    assert c.federation.similarity_temperature == 0.01  # the paper gives no T: our choice for raw cosines
    assert c.rl.total_steps // c.rl.eval_every == 40  # inferred from Table 2
    header = (REPO / "configs" / "paper.toml").read_text().splitlines()[0]
    assert header.startswith("# The paper as written")


def test_deviations_list_exactly_the_keys_that_differ():
    base = {s.key for s in deviations(load_config("paper")).differs}
    assert base == set()
    c = load_config("paper", ["rl.actor_preactivation_penalty=0.1"])
    d = deviations(c)
    assert [(s.key, s.value, s.paper) for s in d.differs] == [("rl.actor_preactivation_penalty", 0.1, 0.0)]
    assert [s.key for s in d.method_differs] == ["rl.actor_preactivation_penalty"]
    window = deviations(load_config("paper", ["report.stability_window=0.5"]))
    assert [s.key for s in window.differs] == ["report.stability_window"] and window.method_differs == []
    defaults = {s.key for s in deviations(Config()).differs}
    assert {"rl.actor_preactivation_penalty", "representation.final_dynamics_epochs",
            "federation.similarity_normalisation"} <= defaults
    assert "rl.tasks" not in defaults  # empty = every task, as the paper
    assert "rl.tasks" in {s.key for s in deviations(load_config("paper", ["rl.tasks=reach-v3"])).differs}


def test_open_keys_are_the_keys_without_a_paper_value():
    d = deviations(load_config("paper"))
    open_keys = {s.key: s for s in d.open}
    assert open_keys["rl.eval_every"].source == "inferred"
    assert open_keys["federation.similarity_temperature"].value == 0.01
    assert "rl.gamma" not in open_keys and "rl.actor_preactivation_penalty" not in open_keys
    assert all(s.source in ("ours", "literature", "inferred") for s in d.open)
    assert not open_keys["federation.engine"].of_the_method


def test_paper_sources_are_paper_values_and_inferred_is_documented():
    for s in settings(Config()):
        if s.source == "paper":
            assert s.paper == s.value, s.key
    doc = hyperparameters_markdown()
    assert "**inferred**" in doc and "| `rl.eval_every` | `5000` | inferred |" in doc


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
    assert "paper7, mt10, mt50" in message and "\n" not in message


def test_downstream_tasks_must_be_clients():
    message = _message(["run.tasks=reach-v3,drawer-close-v3", "rl.tasks=drawer-open-v3"])
    assert "rl.tasks lists 'drawer-open-v3', which is not a client" in message and "\n" not in message
    assert "reach-v3, drawer-close-v3" in message  # names the clients it may choose from
    assert "twice" in _message(["run.tasks=reach-v3,drawer-close-v3", "rl.tasks=reach-v3,reach-v3"])
    from fdrl.config import downstream_tasks

    both = ["run.tasks=reach-v3,drawer-close-v3"]
    assert downstream_tasks(load_config(None, both)) == ["reach-v3", "drawer-close-v3"]  # empty = every client
    assert downstream_tasks(load_config(None, [*both, "rl.tasks=drawer-close-v3,reach-v3"])) == [
        "reach-v3", "drawer-close-v3"]  # in run.tasks order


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


def test_help_texts_hold_no_measurements_and_name_only_existing_docs():
    """Help texts give meaning and reason; numbers measured on one machine live in docs/ (with date and commit)."""
    import re

    measured = re.compile(r"measured|2-core|this box|quiet box|loaded box|\d(\.\d+)?x\b|\d+ ?ms\b|~?\d+(-\d+)? ?s\b")
    for s in key_specs().values():
        assert len(s.help) <= 150 and "\n" not in s.help, (s.key, "help is one line; the rest goes to details")
        for text in (s.help, s.details):
            assert not measured.search(text), (s.key, measured.search(text).group())
            for path in re.findall(r"\b((?:docs|benchmarks|configs)/[\w./-]*\w)", text):
                assert (REPO / path).exists(), (s.key, path)


@pytest.mark.parametrize(("override", "needle"), [
    ("rl.total_steps=-1", "config key rl.total_steps = -1 is below its minimum 1; set an integer >= 1"),
    ("rl.total_steps=5.0", "rl.total_steps must be an integer, got 5.0"),
    ("rl.total_steps=99999999999999999999", "does not fit in 64 bits"),
    ("rl.gamma=nan", "rl.gamma = nan is not a finite number; set a number in [0.0, 1.0]"),
    ("rl.exploration_noise=inf", "rl.exploration_noise = inf is not a finite number"),
    ("rl.gamma=true", "rl.gamma must be a number, got True"),
    ("federation.share_dynamics=1", "federation.share_dynamics must be true or false, got 1"),
    ("federation.share_dynamics=yes", "federation.share_dynamics must be true or false, got 'yes'"),
    ("run.seed=false", "run.seed must be an integer, got False"),
    ("rl.hidden=[64,true]", "rl.hidden must be a list of int"),
    ("rl.hidden=64,0", "config key rl.hidden = 0 is below its minimum 1"),
    ("run.device=cudaa", "run.device = 'cudaa' is not one of auto, cpu, cuda (did you mean cuda?)"),
    ("representation.compile=7", "representation.compile must be a string, got 7"),
    ("nosection.key=1", "unknown config key nosection.key"),
    ("rl=1", "unknown config key rl"),
])
def test_model_errors_are_one_line_naming_the_key_and_the_fix(override, needle):
    assert needle in _message([override])


def test_values_the_model_accepts():
    c = load_config("smoke", ["federation.share_dynamics=True", "rl.gamma=1", "representation.encoder_hidden=32,16",
                              "rl.tasks=[\"reach-v3\"]", "run.address=10.0.0.5:6379"])
    assert c.federation.share_dynamics is True and c.rl.gamma == 1.0 and isinstance(c.rl.gamma, float)
    assert c.representation.encoder_hidden == [32, 16] and c.rl.tasks == ["reach-v3"]
    assert c.run.address == "10.0.0.5:6379"
    flags = load_config("smoke", {"run.device": "cpu", "run.address": "auto", "rl.seeds": 2})  # the CLI's flags
    assert (flags.run.device, flags.run.address, flags.rl.seeds) == ("cpu", "auto", 2)


def test_assignment_is_validated():
    from fdrl.config import set_value

    c = Config()
    with pytest.raises(ValueError):
        c.rl.total_steps = -1
    with pytest.raises(ValueError):
        c.federation.share_dynamics = 1
    with pytest.raises(ConfigError, match=r"^config key rl.gamma = 2.0 is above its maximum 1.0; set a number <= 1.0$"):
        set_value(c, "rl.gamma", 2)
    with pytest.raises(ConfigError, match="did you mean rl.gamma"):
        set_value(c, "rl.gama", 0.5)
    set_value(c, "run.tasks", "reach-v3,door-open-v3")
    assert c.run.tasks == ["reach-v3", "door-open-v3"] and c.rl.gamma == 0.99


def test_key_specs_describe_every_key():
    specs = key_specs()
    assert list(specs) == valid_keys() and len(specs) == len(settings(Config()))
    assert {s.annotation for s in specs.values()} <= {int, float, str, bool, list[str], list[int]}
    steps = specs["rl.total_steps"]
    assert (steps.annotation, steps.default, steps.min, steps.max, steps.source) == (int, 200_000, 1, None, "paper")
    assert specs["run.device"].choices == ("auto", "cpu", "cuda") and specs["rl.gamma"].max == 1.0
    assert specs["rl.hidden"].annotation == list[int] and specs["rl.hidden"].default == [256, 256]
    assert all(isinstance(s.default, s.annotation if s.annotation in (int, float, str, bool) else list)
               for s in specs.values())
    for spec in specs.values():  # every default is valid: a config of the defaults loads key by key
        assert load_config(None, {spec.key: spec.default}) == Config()


def test_toml_of_every_default_reads_back():
    c = Config()
    assert load_config(text=to_toml(c)) == c
