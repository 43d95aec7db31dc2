"""What may change between invocations of one run directory, and devices that fail clearly.

A run directory's identity is its ``result`` keys: changing one is refused, naming the key. ``execution`` and
``report`` keys may change silently, ``rounding`` keys with one warning; the stored ``config.toml`` then shows
the latest invocation's values (``fdrl.pipeline.prepare_run_dir``). ``run.device = cuda`` without a GPU stops
every command that trains with one line before anything is written (``fdrl.devices.resolve_device``).
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fdrl.cli import main
from fdrl.config import EFFECTS, Config, config_changes, key_specs, load_config, to_toml, valid_keys
from fdrl.devices import resolve_device
from fdrl.errors import ConfigError
from fdrl.io import read_json
from fdrl.layout import RunLayout
from fdrl.pipeline import prepare_run_dir
from fdrl.progress import RecordingProgress

CUDA_ERROR = "run.device = cuda but torch sees no CUDA GPU; use --device cpu or auto"


def snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def smoke(*overrides: str) -> Config:
    return load_config("smoke", list(overrides))


def one_line_error(rc: int, err: str) -> str:
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def no_cuda(monkeypatch):
    """This machine as one without a GPU (also where the suite runs on one)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


# ----------------------------------------------------------------------------- prepare_run_dir


def test_unchanged_config_resumes_and_touches_nothing(tmp_path):
    layout = prepare_run_dir(smoke(), tmp_path / "run")
    before = snapshot(layout.root)
    progress = RecordingProgress()
    assert prepare_run_dir(smoke(), tmp_path / "run", progress) == layout
    assert snapshot(layout.root) == before and progress.messages == []
    assert not (layout.root / "stages" / "invocations.json").exists()


def test_stored_config_is_compared_by_value_not_text(tmp_path):
    """A hand-written config.toml that sets the same values (other order, formatting, comments, keys left at their
    defaults) is the same run."""
    layout = RunLayout(tmp_path / "run")
    layout.root.mkdir()
    layout.config.write_text('# by hand\n[rl]\ntotal_steps = 2_000\n[run]\ntasks = ["reach-v3"]\n')
    config = load_config(None, ["run.tasks=reach-v3", "rl.total_steps=2000"])
    text = layout.config.read_text()
    prepare_run_dir(config, layout.root)
    assert layout.config.read_text() == text


@pytest.mark.parametrize("change", ["federation.client_timeout_s=30.5", "rl.checkpoint_every=500",
                                    "federation.client_cpus=2", "report.ci_method=bootstrap",
                                    "federation.embedded_workers=2", "run.executor=ray", "run.address=auto",
                                    "run.task_retries=0"])
def test_execution_and_report_keys_change_silently_and_the_stored_config_shows_them(tmp_path, change):
    base = ("representation.compile=off",)  # (embedded_workers is bit-identical only with an eager step)
    layout = prepare_run_dir(smoke(*base), tmp_path / "run")
    progress = RecordingProgress()
    prepare_run_dir(smoke(*base, change), layout.root, progress)
    assert progress.messages == []
    stored = load_config(file=layout.config)
    assert to_toml(stored) == to_toml(smoke(*base, change))
    key, _, value = change.partition("=")
    (invocation,) = read_json(layout.root / "stages" / "invocations.json")
    assert list(invocation["changed"]) == [key]
    assert str(invocation["changed"][key]["new"]) == value
    # and back again: still the same run, the record grows
    prepare_run_dir(smoke(*base), layout.root, progress)
    assert progress.messages == [] and len(read_json(layout.root / "stages" / "invocations.json")) == 2
    assert to_toml(load_config(file=layout.config)) == to_toml(smoke(*base))


@pytest.mark.parametrize(("change", "key"), [
    ("run.device=cpu", "run.device"), ("run.torch_threads=2", "run.torch_threads"),
    ("representation.compile=off", "representation.compile"),
    ("federation.embedded_workers=2", "federation.embedded_workers"),  # compile = auto: per stack, so rounding
    ("federation.engine=flower", "federation.engine"),
])
def test_rounding_keys_change_with_one_warning(tmp_path, change, key):
    layout = prepare_run_dir(smoke(), tmp_path / "run")
    progress = RecordingProgress()
    prepare_run_dir(smoke(change), layout.root, progress)
    (message,) = progress.messages
    assert message.startswith("warning: ") and key in message and "rounding" in message
    assert "\n" not in message
    assert to_toml(load_config(file=layout.config)) == to_toml(smoke(change))
    (invocation,) = read_json(layout.root / "stages" / "invocations.json")
    assert invocation["changed"][key]["effect"] == "rounding"


@pytest.mark.parametrize("change", ["rl.parallel_methods=1", "run.executor=ray"])
def test_parallel_methods_and_executor_are_rounding_only_when_threads_follow_the_machine(change):
    assert [c.effect for c in config_changes(smoke(), smoke(change))] == ["execution"]
    threads0 = "run.torch_threads=0"
    assert [c.effect for c in config_changes(smoke(threads0), smoke(threads0, change))] == ["rounding"]


@pytest.mark.parametrize(("change", "shown"), [
    ("rl.eval_episodes=3", "rl.eval_episodes = 1 -> 3"),
    ("run.tasks=reach-v3", 'run.tasks = ["reach-v3", "drawer-close-v3", "window-open-v3"] -> ["reach-v3"]'),
    ("representation.learning_rate=0.001", "representation.learning_rate = 0.0001 -> 0.001"),
    ("rl.precision=bf16", 'rl.precision = "fp32" -> "bf16"'),
])
def test_result_key_change_is_refused_naming_the_key_and_writes_nothing(tmp_path, change, shown):
    layout = prepare_run_dir(smoke(), tmp_path / "run")
    before = snapshot(layout.root)
    new = smoke(change)
    with pytest.raises(ConfigError) as info:
        prepare_run_dir(new, layout.root)
    message = str(info.value)
    assert shown in message, message
    assert "rerun with the same options to resume, or choose a new --out" in message and "\n" not in message
    assert snapshot(layout.root) == before


def test_several_result_keys_are_named_with_a_count(tmp_path):
    layout = prepare_run_dir(smoke(), tmp_path / "run")
    new = smoke("run.seed=1", "rl.seeds=2", "rl.gamma=0.9", "rl.tau=0.01", "rl.eval_every=100",
                "federation.embedded_workers=2")
    shown = r"run\.seed = 0 -> 1; rl\.seeds = 1 -> 2; rl\.gamma = 0\.99 -> 0\.9; and 2 more\)"
    with pytest.raises(ConfigError, match=shown):
        prepare_run_dir(new, layout.root)


def test_a_mixed_change_with_a_result_key_is_refused_whole(tmp_path):
    layout = prepare_run_dir(smoke(), tmp_path / "run")
    before = snapshot(layout.root)
    with pytest.raises(ConfigError, match="rl.seeds"):
        prepare_run_dir(smoke("rl.checkpoint_every=7", "rl.seeds=5"), layout.root)
    assert snapshot(layout.root) == before


def test_every_key_has_an_effect_and_the_known_ones_are_classified():
    changes = _effects()
    assert set(changes) == set(valid_keys()) and set(changes.values()) <= set(EFFECTS)
    assert changes["rl.eval_episodes"] == changes["rl.precision"] == changes["run.methods"] == "result"
    assert changes["run.device"] == changes["run.torch_threads"] == changes["representation.compile"] == "rounding"
    for key in ("federation.client_timeout_s", "federation.client_cpus", "rl.checkpoint_every",
                "rl.parallel_methods", "federation.embedded_workers", "federation.engine", "run.executor",
                "run.address", "run.task_retries"):
        assert changes[key] == "execution", key
    assert all(v == "report" for k, v in changes.items() if k.startswith("report."))


def _effects() -> dict[str, str]:
    return {key: spec.effect for key, spec in key_specs().items()}


# ----------------------------------------------------------------------------- through the command


def test_cli_options_on_an_existing_run_apply_on_top_of_its_config(tmp_path, capsys):
    """`fdrl collect --out R --set KEY=VALUE` without --preset: the run's own config plus the change."""
    out = tmp_path / "run"
    assert main(["collect", "--preset", "smoke", "--set", "run.tasks=reach-v3", "--set", "run.episode_steps=20",
                 "--out", str(out)]) == 0
    data = snapshot(out / "data")
    capsys.readouterr()

    assert main(["collect", "--out", str(out), "--set", "federation.client_timeout_s=42"]) == 0
    captured = capsys.readouterr()
    assert "nothing to do" in captured.out and captured.err == ""
    assert load_config(file=out / "config.toml").federation.client_timeout_s == 42.0

    assert main(["collect", "--out", str(out), "--set", "run.torch_threads=2"]) == 0
    err = capsys.readouterr().err
    assert err.startswith("warning: run.torch_threads = 1 -> 2") and len(err.strip().splitlines()) == 1

    before = snapshot(out)
    line = one_line_error(main(["collect", "--out", str(out), "--set", "rl.eval_episodes=3"]), capsys.readouterr().err)
    assert "rl.eval_episodes = 1 -> 3" in line and "choose a new --out" in line
    assert snapshot(out) == before and snapshot(out / "data") == data


@pytest.mark.parametrize("args", [
    ["run", "--preset", "smoke", "--set", "run.device=cuda"],
    ["run", "--preset", "smoke", "--device", "cuda"],
    ["pretrain", "--preset", "smoke", "--device", "cuda"],
    ["pretrain", "--preset", "smoke", "--set", "run.device=cuda", "--method", "fedavg"],
    ["train", "--preset", "smoke", "--device", "cuda", "--method", "raw"],
    ["pretrain", "--preset", "smoke", "--engine", "flower", "--device", "cuda"],
])
def test_cuda_without_a_gpu_is_one_line_before_anything_is_written(no_cuda, tmp_path, capsys, args):
    out = tmp_path / "run"
    line = one_line_error(main([*args, "--out", str(out)]), capsys.readouterr().err)
    assert line == f"error: {CUDA_ERROR}"
    assert not out.exists()


def test_cuda_in_an_existing_run_config_stops_before_collection(no_cuda, tmp_path, capsys):
    """A run directory made on a GPU machine, resumed on one without: one line, no dataset collected."""
    layout = prepare_run_dir(smoke("run.device=cuda"), tmp_path / "run")
    before = snapshot(layout.root)
    for command in (["pretrain"], ["run"], ["train", "--method", "raw"]):
        line = one_line_error(main([*command, "--out", str(layout.root)]), capsys.readouterr().err)
        assert line == f"error: {CUDA_ERROR}"
    assert snapshot(layout.root) == before and not layout.data.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_real_command_with_cuda_on_a_cpu_machine(tmp_path):
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "fdrl.cli", "run", "--preset", "smoke", "--set", "run.device=cuda",
                             "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip() == f"error: {CUDA_ERROR}" and "Traceback" not in result.stdout
    assert not out.exists()


# ----------------------------------------------------------------------------- the device is honoured


def test_resolve_device(no_cuda, monkeypatch):
    assert resolve_device("cpu") == resolve_device("auto") == torch.device("cpu")
    with pytest.raises(ConfigError, match="use --device cpu or auto"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == resolve_device("cuda") == torch.device("cuda")


class _StopError(Exception):
    pass


def test_stages_use_the_configured_device(no_cuda, monkeypatch, tmp_path):
    from fdrl import execution
    from fdrl.federation import stage as federation_stage
    from fdrl.rl import stage as rl_stage

    seen = {}

    def capture(name):
        def record(*args, **kwargs):
            seen[name] = next(a for a in args if isinstance(a, (str, torch.device)) and str(a) in ("cpu", "cuda"))
            raise _StopError
        return record

    monkeypatch.setattr(federation_stage, "run_embedded", lambda config, layout, method, device, progress: capture(
        "pretrain")(method, device))
    monkeypatch.setattr(rl_stage, "build_td3", lambda config, layout, method, agents, device, *rest: capture("train")(
        device))
    monkeypatch.setattr(execution, "train_methods", lambda train, config, layout, methods, device, progress: capture(
        "train_all")(device))
    config = smoke("run.device=cpu")
    layout = prepare_run_dir(config, tmp_path / "run")
    for name, call in [("pretrain", lambda: federation_stage.pretrain_encoders(config, layout, "fdrl")),
                       ("train", lambda: rl_stage.train_agents(config, layout, "raw")),
                       ("train_all", lambda: execution.run_training(config, layout, ["raw"]))]:
        with pytest.raises(_StopError):
            call()
        assert str(seen[name]) == "cpu", name
    cuda = smoke("run.device=cuda")
    for call in (lambda: federation_stage.pretrain_encoders(cuda, layout, "fdrl"),
                 lambda: rl_stage.train_agents(cuda, layout, "raw"),
                 lambda: execution.run_training(cuda, layout, ["raw"]), lambda: execution.run_all(cuda, layout)):
        with pytest.raises(ConfigError, match="torch sees no CUDA GPU"):
            call()
    assert not layout.data.exists()  # (run_all checks before collecting)


def test_networks_are_on_the_configured_cpu(no_cuda, tmp_path):
    from fdrl.rl.stage import build_td3, make_agents

    config = smoke("run.device=cpu", "run.tasks=reach-v3")
    layout = RunLayout(tmp_path / "run")
    td3 = build_td3(config, layout, "raw", make_agents(config, layout, "raw")[:1], resolve_device(config.run.device))
    tensors = [t for t in vars(td3).values() if isinstance(t, torch.Tensor)]
    tensors += [p for m in vars(td3).values() if isinstance(m, torch.nn.Module) for p in m.parameters()]
    assert tensors and all(t.device.type == "cpu" for t in tensors)


# ----------------------------------------------------------------------------- the Flower engine's device


def _flower_message(config: Config, handler: str):
    from flwr.app import ConfigRecord, Message, Metadata, RecordDict

    from fdrl.federation.flower.messages import EXPORT

    metadata = Metadata(run_id=1, message_id="m1", src_node_id=0, dst_node_id=1, reply_to_message_id="", group_id="1",
                        created_at=0.0, ttl=60.0, message_type=EXPORT if handler == "export" else "train")
    record = ConfigRecord({"config-toml": to_toml(config), "method": "fdrl", "fdrl-round": 1})
    return Message(RecordDict({"config": record}), metadata=metadata)


def _flower_node(run_dir: Path):
    from flwr.app import Context, RecordDict

    return Context(run_id=1, node_id=1, node_config={"partition-id": 0, "num-partitions": 3, "run-dir": str(run_dir)},
                   state=RecordDict(), run_config={})


@pytest.mark.parametrize("handler", ["local_round", "export"])
def test_flower_clients_build_their_stack_on_the_resolved_device(no_cuda, monkeypatch, tmp_path, handler):
    """A Flower client's round and its export run on ``run.device`` resolved on its node (auto = cuda where the node
    has a GPU); cuda on a node without one is the one-line error before the client reads anything."""
    from fdrl.federation.flower import client_app

    seen = []

    def spy(config, seeds, device, compiled=False):
        seen.append(str(device))
        raise _StopError

    monkeypatch.setattr(client_app, "create_stack", spy)
    call = getattr(client_app, handler)
    with pytest.raises(ConfigError) as info:
        call(_flower_message(smoke("run.device=cuda"), handler), _flower_node(tmp_path))
    assert str(info.value) == CUDA_ERROR and seen == []
    for device in ("cpu", "auto"):
        with pytest.raises(_StopError):
            call(_flower_message(smoke(f"run.device={device}"), handler), _flower_node(tmp_path))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # a node with a GPU: auto and cuda take it
    for device in ("auto", "cuda", "cpu"):
        with pytest.raises(_StopError):
            call(_flower_message(smoke(f"run.device={device}"), handler), _flower_node(tmp_path))
    assert seen == ["cpu", "cpu", "cuda", "cuda", "cpu"]


def test_flower_simulation_requests_a_gpu_share_per_client_on_cuda():
    """``federation.client_gpus`` = 0 (auto) puts every client of a round on the machine's GPUs at once; the CPU
    requests none; Ray's init holds the machine's GPUs."""
    import math

    from fdrl.federation.flower.simulation import backend_config, client_gpu_share

    assert [client_gpu_share(n, g) for n, g in [(7, 1), (7, 2), (3, 1), (1, 1), (2, 4), (21, 2)]] == [
        0.1428, 0.25, 0.3333, 1.0, 1.0, 0.0909]
    for n in range(1, 30):
        for g in range(1, 5):
            share = client_gpu_share(n, g)  # n clients fit on g GPUs (Flower's pool: int(g / share) actors)
            assert int(g / share) >= n and share >= 1 / math.ceil(n / g) - 1e-4, (n, g)
    on_gpu = backend_config(smoke(), 7, "cuda", 1, 16)
    assert on_gpu["client_resources"] == {"num_cpus": 1, "num_gpus": 0.1428}
    assert (on_gpu["init_args"]["num_cpus"], on_gpu["init_args"]["num_gpus"]) == (16, 1)
    assert backend_config(smoke(), 7, "cuda:0", 2, 16)["client_resources"]["num_gpus"] == 0.25
    assert backend_config(smoke("federation.client_gpus=0.5"), 7, "cuda", 1, 16)["client_resources"]["num_gpus"] == 0.5
    on_cpu = backend_config(smoke("federation.client_gpus=0.5", "federation.client_cpus=4"), 7, "cpu", 1, 2)
    assert on_cpu["client_resources"] == {"num_cpus": 2, "num_gpus": 0.0}  # (capped at the machine's cores)
    assert on_cpu["init_args"]["num_gpus"] == 1
