"""The training loop on real MetaWorld: batched == single, resume after a kill, the train stage of all five methods,
the local baseline's offline representation data, rl.tasks and per-seed encoders."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal

import numpy as np
import pytest
import torch

from fdrl.config import METHODS, PRETRAIN_METHODS, load_config
from fdrl.data import load_client_data
from fdrl.errors import ConfigError, DataError, TrainingError
from fdrl.io import load_tensors
from fdrl.layout import RunLayout, encoder_seed
from fdrl.rl import stage
from fdrl.rl.embeddings import StackedRepresentation
from fdrl.rl.local import OfflineData
from fdrl.rl.networks import agent_generators
from fdrl.rl.td3 import BatchedTD3
from fdrl.rl.train import AgentSpec, BatchedTrainer

torch.set_num_threads(1)

TASKS = ["reach-v3", "drawer-close-v3"]
TINY = ["rl.hidden=32,32", "rl.batch_size=32", "rl.learning_starts=60", "rl.eval_every=100", "rl.eval_episodes=1",
        "run.episode_steps=50"]


def _config(steps: int, *extra: str):
    return load_config(None, [f"run.tasks={','.join(TASKS)}", "rl.seeds=1", f"rl.total_steps={steps}",
                              f"rl.checkpoint_every={steps}", *TINY, *extra])


SALE_SMALL = ("rl.sale_latent_dim=16", "rl.sale_encoder_hidden=16,16", "rl.encoder_refresh_every=25")
"""sale at test size: its encoders 16 wide, refreshed every 25 updates (several refreshes in a 200-step run)."""
DECOUPLED_SMALL = ("rl.encoder_training=decoupled", "representation.encoder_hidden=16,16",
                   "representation.dynamics_hidden=16,16", "rl.encoder_refresh_every=25")
"""rl.encoder_training = decoupled at test size: E_theta and F_phi 16 wide, refreshed every 25 updates."""
SMALL = {"sale": SALE_SMALL, "decoupled": DECOUPLED_SMALL}


def _trainer(cfg, agents, checkpoint=None, offline: OfflineData | None = None, prefill=None,
             sale: bool = False, decoupled: bool = False) -> BatchedTrainer:
    """A raw (or ``sale``) trainer, with ``decoupled`` a pretrained one (theta^0 of each agent's seed, trained by
    rl.encoder_training = decoupled), or with ``offline`` (the agents' offline tables) a local one; ``prefill``:
    rl.replay_offline's tables, one per agent."""
    if offline is None:
        seeds = [a.seed for a in agents]
        representation = StackedRepresentation.from_seeds(seeds, cfg.representation).freeze() if decoupled else None
        td3 = BatchedTD3(seeds, cfg.rl, representation, "cpu", sale=sale,
                         decoupled=cfg.representation if decoupled else None)
    else:
        td3 = stage.build_td3(cfg, None, "local", agents, torch.device("cpu"), offline)
    return BatchedTrainer(agents, cfg.rl, td3, cfg.run.episode_steps, checkpoint, offline=offline, prefill=prefill)


@pytest.fixture(scope="module")
def offline_tables(small_datasets):
    """The train splits of reach-v3 and of drawer-close-v3 (cut to 170 rows: the agents' tables differ in length)."""
    layout, _ = small_datasets
    reach = load_client_data(layout.dataset(TASKS[0]), TASKS[0]).train
    drawer = load_client_data(layout.dataset(TASKS[1]), TASKS[1]).train
    assert len(reach) > 170
    return {TASKS[0]: reach, TASKS[1]: drawer.take(np.arange(170))}


def _offline(cfg, tables, agents) -> OfflineData:
    return OfflineData([tables[a.task] for a in agents], cfg.representation.batch_size,
                       cfg.rl.local_replay_fraction)


def _state(trainer: BatchedTrainer) -> dict[str, torch.Tensor]:
    return trainer.td3.state_dict()


def _rows(path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _agents(tmp_path, tasks=TASKS) -> list[AgentSpec]:
    return [AgentSpec("raw", t, 0, 11 + i, tmp_path / t) for i, t in enumerate(tasks)]


@pytest.mark.parametrize("method", ["raw", "local", "sale", "decoupled"])
def test_two_batched_agents_equal_two_single_runs(tmp_path, offline_tables, method):
    """Local's agents have offline tables of different lengths (300 and 170 rows): padding changes nothing.
    decoupled with representation.output_norm = avg_l1: without a norm E_theta's output bias has a true gradient
    of 0 (eq 1-5 see z through differences and its variance, eq 6-8 not at all), so its gradient is rounding that
    Adam turns into steps of the learning rate, and the acting's float rounding (batched != single in the last
    bits) grows to 1e-3 in the encoders within 100 updates; with AvgL1Norm the bias has a gradient."""
    norm = ("representation.output_norm=avg_l1",) if method == "decoupled" else ()
    cfg = _config(200, *SMALL.get(method, ()), *norm)
    agents = _agents(tmp_path)
    local, sale, decoupled = method == "local", method == "sale", method == "decoupled"
    batched = _trainer(cfg, agents, offline=_offline(cfg, offline_tables, agents) if local else None, sale=sale,
                       decoupled=decoupled)
    batched.run()
    for k, agent in enumerate(agents):
        single = _trainer(cfg, [agent], offline=_offline(cfg, offline_tables, [agent]) if local else None,
                          sale=sale, decoupled=decoupled)
        single.run()
        for pb, ps in zip(batched.td3.actor.parameters(), single.td3.actor.parameters(), strict=True):
            assert torch.allclose(pb[k], ps[0], rtol=1e-4, atol=1e-5)
        for pb, ps in zip(batched.td3.critic.parameters(), single.td3.critic.parameters(), strict=True):
            assert torch.allclose(pb[[k, 2 + k]], ps[[0, 1]], rtol=1e-4, atol=1e-5)
        if local:
            for pb, ps in zip(batched.td3.representation.parameters(), single.td3.representation.parameters(),
                              strict=True):
                assert torch.allclose(pb[k], ps[0], rtol=1e-4, atol=1e-5)
            assert torch.allclose(batched.last_losses["representation_loss"][k],
                                  single.last_losses["representation_loss"][0], rtol=1e-4)
        if sale or decoupled:  # the encoders and both fixed copies
            for module in ("encoders", "fixed", "fixed_target"):
                for pb, ps in zip(getattr(batched.td3.own_encoders, module).parameters(),
                                  getattr(single.td3.own_encoders, module).parameters(), strict=True):
                    assert torch.allclose(pb[k], ps[0], rtol=1e-4, atol=1e-5), module
        assert np.allclose(batched.buffer.data["actions"][k].numpy(), single.buffer.data["actions"][0].numpy(),
                           atol=1e-4)
        assert [r[0] for r in batched.results[k]] == [100, 200]
        assert np.allclose(np.array(batched.results[k]), np.array(single.results[0]), atol=1e-3)


@pytest.mark.parametrize("method", ["raw", "local", "raw-replay-offline", "sale", "decoupled"])
def test_resume_after_interruption_gives_the_same_results(tmp_path, offline_tables, method):
    """raw-replay-offline: the buffer starts with 170 offline rows (rl.replay_offline), so step t is row 170 + t
    and the environments are rebuilt from rows shifted by 170. sale and decoupled: the checkpoint (update 20) falls
    between their refreshes (every 25 updates), so the fixed copies and the encoders' Adam come back from it (and
    decoupled's second replay batches are drawn as before the kill)."""
    cfg = _config(200, "rl.checkpoint_every=80", *SMALL.get(method, ()))
    prefill = [offline_tables[TASKS[1]]] if method == "raw-replay-offline" else None

    def trainer(directory, checkpoint=None):
        agents = _agents(directory, TASKS[1:])
        return _trainer(cfg, agents, checkpoint, _offline(cfg, offline_tables, agents) if method == "local" else None,
                        prefill, sale=method == "sale", decoupled=method == "decoupled")

    uninterrupted = trainer(tmp_path / "a")
    uninterrupted.run()

    checkpoint = tmp_path / "b" / "checkpoint.safetensors"
    killed = trainer(tmp_path / "b", checkpoint)
    killed.run(stop_at=130)  # last checkpoint at step 80, in the middle of an episode (50 steps each)
    assert killed.step == 130
    resumed = trainer(tmp_path / "b", checkpoint)
    resumed.load_checkpoint(checkpoint)
    assert resumed.step == 80 and resumed.td3.updates == 80 - 60
    if method == "local":  # local's representation optimiser (its Adam moments and steps) is in the checkpoint
        saved = load_tensors(checkpoint)
        assert float(saved["representation_optimizer.0.step"]) == 80 - 60
        moments = resumed.td3.representation_optimizer.state_dict()["state"][0]["exp_avg"]
        assert moments.abs().sum() > 0 and torch.equal(moments, saved["representation_optimizer.0.exp_avg"])
    if method == "decoupled":  # the encoders moved from theta^0 and their Adam state is the checkpoint's
        saved = load_tensors(checkpoint)
        assert float(saved["decoupled_optimizer.0.step"]) == 80 - 60
        initial = StackedRepresentation.from_seeds([resumed.agents[0].seed], cfg.representation).state_dict()
        name = "encoder.net.0.weight"
        assert not torch.equal(resumed.td3.decoupled.encoders.state_dict()[name], initial[name])
        assert torch.equal(resumed.td3.decoupled.fixed.state_dict()[name], initial[name])  # no refresh before 25
    if prefill is not None:  # the checkpoint names its offline rows: a trainer without them refuses it
        assert resumed.buffer.size == 170 + 80
        with pytest.raises(DataError, match="rl.replay_offline differs"):
            _trainer(cfg, _agents(tmp_path / "c", TASKS[1:]), checkpoint).load_checkpoint(checkpoint)
    resumed.run()
    assert resumed.results == uninterrupted.results
    want, got = _state(uninterrupted), _state(resumed)  # bit-identical: every network and Adam state
    assert want.keys() == got.keys() and [k for k in want if not torch.equal(want[k], got[k])] == []
    rows = _rows(tmp_path / "b" / TASKS[1] / "results.csv")
    assert [int(r["step"]) for r in rows] == [100, 200]


def _copy_datasets(source: RunLayout, layout: RunLayout, tasks) -> None:
    for task in tasks:
        shutil.copytree(source.dataset(task), layout.dataset(task))


@pytest.fixture(scope="module")
def encoder_run(tmp_path_factory, small_datasets):
    """A run directory holding random-initialised encoder files for every pretrained method (real files) and the
    offline dataset (local trains its representation on it)."""
    from tests.representation_reference import build_networks, save_modules

    cfg = _config(100, "run.tasks=reach-v3", "representation.encoder_hidden=16,16",
                  "representation.dynamics_hidden=16,16")
    layout = RunLayout(tmp_path_factory.mktemp("run"))
    for i, method in enumerate(PRETRAIN_METHODS):
        for task in cfg.run.tasks:
            torch.manual_seed(i)
            save_modules(layout.encoder(method, task, encoder_seed(cfg, 0)), *build_networks(cfg.representation))
    _copy_datasets(small_datasets[0], layout, cfg.run.tasks)
    return cfg, layout


@pytest.mark.parametrize("method", METHODS)
def test_train_stage_of_each_method_writes_its_results(encoder_run, method):
    cfg, layout = encoder_run
    assert stage.train_agents(cfg, layout, method) is True
    for task in cfg.run.tasks:
        rows = _rows(layout.rl(method, task, 0) / "results.csv")
        assert list(rows[0]) == ["method", "task", "seed", "step", "success", "return"]
        assert [(r["method"], r["task"], r["seed"], r["step"]) for r in rows] == [(method, task, "0", "100")]
        # one evaluation episode (TINY): success is 0 or 100 percent, not a fraction or a mean over steps
        assert float(rows[0]["success"]) in (0.0, 100.0) and np.isfinite(float(rows[0]["return"]))
    assert (layout.tensorboard / "rl" / method / TASKS[0] / "seed0").is_dir()
    assert stage.train_agents(cfg, layout, method) is False

    # the checkpoint's encoder: frozen methods keep the file's weights, local trains its own from scratch
    saved = load_tensors(stage.checkpoint_path(layout, method))
    if method in PRETRAIN_METHODS:
        original = load_tensors(layout.encoder(method, TASKS[0], encoder_seed(cfg, 0)))
        assert torch.equal(saved["representation.encoder.net.0.weight"][0], original["encoder.net.0.weight"])
    elif method == "local":
        agents = stage.make_agents(cfg, layout, method)
        fresh = StackedRepresentation(agent_generators([a.seed for a in agents], 4), cfg.representation)
        for name, value in fresh.named_parameters():
            assert not torch.equal(saved[f"representation.{name}"], value), name


def test_missing_encoder_file_names_the_pretrain_command(tmp_path):
    cfg = _config(100)
    with pytest.raises(DataError, match="fdrl pretrain --method fdrl"):
        stage.train_agents(cfg, RunLayout(tmp_path), "fdrl")


def test_missing_dataset_of_a_local_agent_names_the_collect_command(tmp_path):
    cfg = _config(100)
    with pytest.raises(DataError, match=r"reach-v3.*fdrl collect") as info:
        stage.train_agents(cfg, RunLayout(tmp_path), "local")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("per_seed", [True, False])
def test_rl_seed_k_loads_the_encoders_of_its_pretraining_seed(tmp_path, per_seed):
    """federation.pretrain_per_seed: RL seed k uses pretrain/<method>/seed<k>/encoders/<task>; else seed0's."""
    from tests.representation_reference import build_networks, save_modules

    cfg = _config(100, "rl.seeds=2", f"federation.pretrain_per_seed={str(per_seed).lower()}",
                  "representation.encoder_hidden=8,8", "representation.dynamics_hidden=8,8")
    layout = RunLayout(tmp_path)
    for seed in (0, 1) if per_seed else (0,):
        for i, task in enumerate(TASKS):
            torch.manual_seed(10 * seed + i)
            save_modules(layout.encoder("fedavg", task, seed), *build_networks(cfg.representation))
    agents = stage.make_agents(cfg, layout, "fedavg")
    assert [(a.task, a.seed_index) for a in agents] == [(t, k) for t in TASKS for k in (0, 1)]
    td3 = stage.build_td3(cfg, layout, "fedavg", agents, torch.device("cpu"))
    weights = td3.representation.encoder.linears[0].weight
    for k, agent in enumerate(agents):
        expected_seed = agent.seed_index if per_seed else 0
        file = load_tensors(layout.encoder("fedavg", agent.task, expected_seed))
        assert torch.equal(weights[k], file["encoder.net.0.weight"]), (agent.task, agent.seed_index)
    assert not torch.equal(weights[0], weights[1]) if per_seed else torch.equal(weights[0], weights[1])


def test_rl_tasks_trains_only_the_listed_tasks_agents(tmp_path):
    """rl.tasks = one client: only that task's agents train (run.tasks still lists both clients)."""
    cfg = _config(100, f"rl.tasks={TASKS[1]}")
    layout = RunLayout(tmp_path)
    assert [a.task for a in stage.make_agents(cfg, layout, "raw")] == [TASKS[1]]
    assert stage.train_agents(cfg, layout, "raw") is True
    assert [r["task"] for r in _rows(layout.rl("raw", TASKS[1], 0) / "results.csv")] == [TASKS[1]]
    assert not (layout.root / "rl" / "raw" / TASKS[0]).exists()
    from safetensors import safe_open

    with safe_open(str(stage.checkpoint_path(layout, "raw")), framework="pt") as fh:
        assert [a[1] for a in json.loads(fh.metadata()["state"])["agents"]] == [TASKS[1]]


# ----------------------------------------------------------------------------- local: its representation's data


def _rows_of(table, x: torch.Tensor, field: str) -> np.ndarray:
    """For each row of ``x`` [B, ...] the index of the equal row of ``table.<field>`` (-1 if none)."""
    values = np.asarray(getattr(table, field), np.float32).reshape(len(table), -1)
    rows = x.reshape(len(x), -1).numpy()
    equal = (values[None] == rows[:, None]).all(-1)
    return np.where(equal.any(1), equal.argmax(1), -1)


def _local_trainer(cfg, tmp_path, small_datasets) -> BatchedTrainer:
    """A local trainer of both tasks built as the train stage builds it, from the run directory's datasets."""
    layout = RunLayout(tmp_path / "run")
    _copy_datasets(small_datasets[0], layout, TASKS)
    agents = stage.make_agents(cfg, layout, "local")
    offline = stage.offline_data(cfg, layout, agents, torch.device("cpu"))
    td3 = stage.build_td3(cfg, layout, "local", agents, torch.device("cpu"), offline)
    return BatchedTrainer(agents, cfg.rl, td3, cfg.run.episode_steps, None, offline=offline)


def test_local_draws_its_representation_rows_from_the_offline_dataset(tmp_path, small_datasets):
    cfg = _config(70)  # 10 updates
    trainer = _local_trainer(cfg, tmp_path, small_datasets)
    assert trainer.td3.representation_optimizer.param_groups[0]["lr"] == cfg.representation.learning_rate == 1e-4
    assert trainer.td3.critic_optimizer.param_groups[0]["lr"] == cfg.rl.learning_rate == 3e-4
    tables = [load_client_data(small_datasets[0].dataset(a.task), a.task).train for a in trainer.agents]
    seen = []
    update = trainer.td3.update

    def recording(batch, noise, representation_batch=None):
        seen.append(representation_batch)
        return update(batch, noise, representation_batch)

    trainer.td3.update = recording
    trainer.run()
    assert len(seen) == 70 - 60 and all(b is not None for b in seen)
    for rb in seen:
        assert rb.first.observations.shape == (2, 128, 39) == rb.second.observations.shape  # representation.batch_size
        for k, table in enumerate(tables):  # every row is a row of the agent's own task's train split
            for part in (rb.first, rb.second):
                idx = _rows_of(table, part.observations[k], "observations")
                assert (idx >= 0).all()
                assert torch.equal(part.next_observations[k], torch.as_tensor(table.next_observations[idx]))
                assert torch.equal(part.actions[k], torch.as_tensor(table.actions[idx]))
                assert torch.equal(part.rewards[k], torch.as_tensor(table.rewards[idx]))
            wrong = rb.wrong[k].numpy()  # eq 7's wrong actions: a derangement within the batch
            assert sorted(wrong) == list(range(128)) and (wrong != np.arange(128)).all()
        assert not torch.equal(rb.first.observations, rb.second.observations)  # (t1, t2): independent batches

    # the indices drawn are within each agent's own dataset and gather exactly its rows
    draws = [trainer.offline.draw(k, rng, trainer.buffer.size) for k, rng in enumerate(trainer.rngs)]
    rb = trainer.offline.gather(draws, trainer.buffer)
    for k, (draw, table) in enumerate(zip(draws, tables, strict=True)):
        for idx, part in ((draw.first_offline, rb.first), (draw.second_offline, rb.second)):
            assert len(idx) == 128 and idx.min() >= 0 and idx.max() < len(table)
            assert torch.equal(part.observations[k], torch.as_tensor(table.observations[idx]))


def test_local_replay_fraction_mixes_the_stated_number_of_replay_rows(tmp_path, small_datasets):
    cfg = _config(70, "rl.local_replay_fraction=0.25")
    trainer = _local_trainer(cfg, tmp_path, small_datasets)
    trainer.run()  # fills the replay buffer (and checks the mixed batches train)
    assert np.isfinite(trainer.last_losses["representation_loss"].numpy()).all()
    tables = [load_client_data(small_datasets[0].dataset(a.task), a.task).train for a in trainer.agents]
    draws = [trainer.offline.draw(k, rng, trainer.buffer.size) for k, rng in enumerate(trainer.rngs)]
    rb = trainer.offline.gather(draws, trainer.buffer)
    replay = trainer.buffer.data
    for k, (draw, table) in enumerate(zip(draws, tables, strict=True)):
        for part, offline_idx, replay_idx in ((rb.first, draw.first_offline, draw.first_replay),
                                              (rb.second, draw.second_offline, draw.second_replay)):
            assert (len(offline_idx), len(replay_idx)) == (96, 32)  # round(0.25 * 128) rows from the replay buffer
            assert torch.equal(part.observations[k, :96], torch.as_tensor(table.observations[offline_idx]))
            assert torch.equal(part.observations[k, 96:], replay["observations"][k, replay_idx])
            assert torch.equal(part.actions[k, 96:], replay["actions"][k, replay_idx])
            assert (_rows_of(table, part.observations[k, 96:], "observations") == -1).all()  # not offline rows


class _Recorder:
    """A Progress that keeps every call (to check what the workers relayed)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def start(self, name, total) -> None:
        self.calls.append(("start", name, total))

    def advance(self, name, n=1) -> None:
        self.calls.append(("advance", name, n))

    def info(self, message) -> None:
        self.calls.append(("info", message))


def test_methods_trained_side_by_side_equal_one_after_another(tmp_path, small_datasets):
    from fdrl import execution, pipeline

    outputs = {}
    for workers in (1, 2):
        cfg = _config(100, "run.tasks=reach-v3", f"rl.parallel_methods={workers}")
        layout, progress = RunLayout(tmp_path / f"workers{workers}"), _Recorder()
        _copy_datasets(small_datasets[0], layout, cfg.run.tasks)
        results = execution.run_training(cfg, layout, ["raw", "local"], progress)
        assert [(m, did) for m, did, _ in results] == [("raw", True), ("local", True)]
        outputs[workers] = {m: ((layout.rl(m, "reach-v3", 0) / "results.csv").read_bytes(),
                                load_tensors(stage.checkpoint_path(layout, m))) for m in ("raw", "local")}
        # every method's progress reached this process, fully advanced
        for method in ("raw", "local"):
            assert ("start", f"train {method}", 100) in progress.calls
            assert sum(c[2] for c in progress.calls if c[:2] == ("advance", f"train {method}")) == 100
        assert set(pipeline.read_json(layout.root / "stages" / "timing.json")) == {"train/raw", "train/local"}
    for method in ("raw", "local"):
        (csv_1, state_1), (csv_2, state_2) = outputs[1][method], outputs[2][method]
        assert csv_1 == csv_2 and all(torch.equal(state_1[k], state_2[k]) for k in state_1)


def test_a_method_failing_in_a_worker_raises_its_one_line_error(tmp_path):
    from fdrl import execution

    cfg = _config(100, "run.tasks=reach-v3", "rl.parallel_methods=2")
    with pytest.raises(DataError, match="fdrl pretrain --method fdrl"):
        execution.run_training(cfg, RunLayout(tmp_path), ["raw", "fdrl"])


def _killed(config, layout, method, progress) -> bool:
    """A train stage whose worker process is SIGKILLed (as by the kernel out of memory)."""
    os.kill(os.getpid(), signal.SIGKILL)
    return True


def test_a_method_worker_that_dies_is_one_line_error_not_a_hang(tmp_path):
    from fdrl import execution
    from fdrl.progress import NULL_PROGRESS

    cfg = _config(100, "run.tasks=reach-v3", "rl.parallel_methods=2")
    with pytest.raises(TrainingError) as info:
        execution.train_methods(_killed, cfg, RunLayout(tmp_path), ["raw", "local"], "cpu", NULL_PROGRESS)
    message = str(info.value)
    assert message.startswith("a worker process died while training raw, local in 2 worker processes") and \
        "rerun the same command" in message and "\n" not in message, message


# ----------------------------------------------------------------------------- replay buffer wrap, episode ends


def test_the_replay_buffer_wraps_in_storage_order_and_round_trips():
    from fdrl.rl.buffer import StackedReplayBuffer

    buffer = StackedReplayBuffer(2, 3, 2, 2, "cpu")
    for t in range(5):  # capacity 3: steps 3 and 4 overwrite rows 0 and 1
        v = np.array([[t, t], [10 + t, 10 + t]], np.float32)
        buffer.add(v, v, v[:, 0], v + 100, np.zeros(2))
    assert (buffer.position, buffer.size) == (2, 3)
    assert buffer.data["observations"][:, :, 0].tolist() == [[3, 4, 2], [13, 14, 12]]
    assert buffer.sample(np.array([[2, 0], [1, 1]])).rewards.tolist() == [[2, 3], [14, 14]]
    restored = StackedReplayBuffer(2, 3, 2, 2, "cpu")
    restored.load_state_dict(buffer.state_dict())
    assert torch.equal(restored.table, buffer.table) and (restored.position, restored.size) == (2, 3)
    v = np.array([[5, 5], [15, 15]], np.float32)
    for b in (buffer, restored):
        b.add(v, v, v[:, 0], v, np.ones(2))
    assert torch.equal(restored.table, buffer.table) and restored.data["observations"][:, 2, 0].tolist() == [5, 15]


@pytest.mark.parametrize("prefilled", [0, 40])
def test_resume_across_the_replay_buffers_wrap_gives_the_same_results(tmp_path, offline_tables, prefilled):
    """rl.buffer_size 70 < 200 steps: the buffer has wrapped before the checkpoint at step 80 and again after
    (with rl.replay_offline's 40 offline rows first, step t is row (40 + t) mod 70)."""
    cfg = _config(200, "rl.checkpoint_every=80", "rl.buffer_size=70")
    prefill = [offline_tables[TASKS[1]].take(np.arange(prefilled))] if prefilled else None

    def trainer(directory, checkpoint=None):
        return _trainer(cfg, _agents(directory, TASKS[1:]), checkpoint, prefill=prefill)

    uninterrupted = trainer(tmp_path / "a")
    uninterrupted.run()
    assert (uninterrupted.buffer.capacity, uninterrupted.buffer.size, uninterrupted.buffer.position) == (
        70, 70, (prefilled + 200) % 70)
    checkpoint = tmp_path / "b" / "checkpoint.safetensors"
    trainer(tmp_path / "b", checkpoint).run(stop_at=130)
    resumed = trainer(tmp_path / "b", checkpoint)
    resumed.load_checkpoint(checkpoint)
    assert resumed.step == 80 and (resumed.buffer.size, resumed.buffer.position) == (70, (prefilled + 80) % 70)
    resumed.run()
    assert resumed.results == uninterrupted.results
    assert torch.equal(resumed.buffer.table, uninterrupted.buffer.table)
    want, got = _state(uninterrupted), _state(resumed)
    assert [k for k in want if not torch.equal(want[k], got[k])] == []


def test_replay_offline_writes_the_offline_rows_first_and_the_steps_after_them(tmp_path, offline_tables):
    """rl.replay_offline: rows [0, n) are the agent's offline table (rewards times rl.reward_scale, terminations as
    dones); the warm-up's transitions (uniform actions from the agent's own generator, so the same with or without
    the prefill) follow at rows n + t, and minibatches draw from all n + t rows."""
    cfg = _config(200, "rl.reward_scale=0.5")
    agents = _agents(tmp_path)
    tables = [offline_tables[TASKS[0]].take(np.arange(170)), offline_tables[TASKS[1]]]
    prefilled = _trainer(cfg, agents, prefill=tables)
    buffer = prefilled.buffer
    assert (prefilled.prefilled, buffer.size, buffer.position, buffer.capacity) == (170, 170, 170, 200 + 170)
    for k, table in enumerate(tables):
        np.testing.assert_array_equal(buffer.data["observations"][k, :170].numpy(), table.observations)
        np.testing.assert_array_equal(buffer.data["next_observations"][k, :170].numpy(), table.next_observations)
        np.testing.assert_array_equal(buffer.data["actions"][k, :170].numpy(), table.actions)
        np.testing.assert_array_equal(buffer.data["rewards"][k, :170].numpy(), np.float32(0.5) * table.rewards)
        np.testing.assert_array_equal(buffer.data["dones"][k, :170].numpy(), table.terminations.astype(np.float32))
    plain = _trainer(cfg, _agents(tmp_path / "plain"))
    for trainer in (prefilled, plain):
        trainer.run(stop_at=60)  # the warm-up (rl.learning_starts = 60): no update yet
    assert prefilled.buffer_row(0) == 170 and buffer.size == 230
    for field in ("observations", "actions", "rewards", "next_observations", "dones"):
        assert torch.equal(buffer.data[field][:, 170:230], plain.buffer.data[field][:, :60]), field
    indices, _ = prefilled.draw_minibatch()
    assert indices.min() >= 0 and indices.max() < 230 and (indices < 170).any()  # the offline rows are drawn


def test_replay_offline_refuses_tables_of_other_lengths_and_a_buffer_too_small(tmp_path, offline_tables):
    cfg = _config(200)
    agents = _agents(tmp_path)
    with pytest.raises(DataError, match=r"one length, but got 2 tables for 2 agents with lengths \[170, 3\d\d\]"):
        _trainer(cfg, agents, prefill=[offline_tables[t] for t in TASKS])
    small = _config(200, "rl.buffer_size=100")
    with pytest.raises(ConfigError, match="170 offline rows per agent, more than rl.buffer_size = 100"):
        _trainer(small, agents[1:], prefill=[offline_tables[TASKS[1]]])


def test_train_stage_with_replay_offline_reads_each_agents_dataset(tmp_path, small_datasets):
    """The stage writes each agent's own task's train split; without the dataset it names the collect command."""
    cfg = _config(100, "rl.replay_offline=true")
    assert stage.needs_offline_data(cfg, "raw") and not stage.needs_offline_data(_config(100), "raw")
    layout = RunLayout(tmp_path / "run")
    with pytest.raises(DataError, match=r"rl.replay_offline .*reach-v3.*fdrl collect"):
        stage.train_agents(cfg, layout, "raw")
    _copy_datasets(small_datasets[0], layout, TASKS)
    agents = stage.make_agents(cfg, layout, "raw")
    tables = stage.replay_prefill(cfg, stage.offline_splits(cfg, layout, "raw", agents))
    assert [len(t) for t in tables] == [len(load_client_data(layout.dataset(a.task), a.task).train) for a in agents]
    np.testing.assert_array_equal(tables[1].observations,
                                  load_client_data(layout.dataset(TASKS[1]), TASKS[1]).train.observations)
    assert stage.replay_prefill(_config(100), tables) is None
    assert stage.train_agents(cfg, layout, "raw") is True
    assert [r["step"] for r in _rows(layout.rl("raw", TASKS[0], 0) / "results.csv")] == ["100"]


def test_train_stage_of_local_with_replay_offline_reads_each_dataset_once(tmp_path, small_datasets, monkeypatch):
    """local's representation data and the replay prefill are the same tables, read from disk once per task."""
    import fdrl.data
    import fdrl.rl.local

    cfg = _config(100, "rl.replay_offline=true")
    layout = RunLayout(tmp_path / "run")
    _copy_datasets(small_datasets[0], layout, TASKS)
    reads, read = [], fdrl.data.load_client_data
    monkeypatch.setattr(fdrl.rl.local, "load_client_data", lambda path, task: reads.append(task) or read(path, task))
    seen = {}
    init = BatchedTrainer.__init__

    def spy(self, agents, rl, td3, episode_steps, checkpoint, terminate, offline, prefill):
        seen.update(offline=offline, prefill=prefill)
        init(self, agents, rl, td3, episode_steps, checkpoint, terminate, offline, prefill)

    monkeypatch.setattr(BatchedTrainer, "__init__", spy)
    assert stage.train_agents(cfg, layout, "local") is True
    assert sorted(reads) == sorted(TASKS)  # once each, not once for local and again for the prefill
    for k, task in enumerate(TASKS):
        prefill = seen["prefill"][k]
        np.testing.assert_array_equal(prefill.observations, read(layout.dataset(task), task).train.observations)
        offline_rows = seen["offline"].buffer.data["observations"][k, : len(prefill)].numpy()
        np.testing.assert_array_equal(offline_rows, prefill.observations)


@pytest.mark.parametrize("terminate", [True, False])
def test_terminate_on_success_ends_the_episode_at_its_first_success_and_rewards_are_stored_scaled(tmp_path,
                                                                                                 terminate):
    """The scripted reach expert drives the trainer's real environment; every raw reward and success is recorded
    at the environment. Stored rewards are rl.reward_scale x raw; with rl.terminate_on_success the first success
    is a terminal transition (done = 1) and the next step starts a new episode; without it, it is not."""
    from metaworld.policies import ENV_POLICY_MAP

    cfg = _config(100, "run.tasks=reach-v3", "rl.reward_scale=0.25", "run.episode_steps=150",
                  f"rl.terminate_on_success={str(terminate).lower()}")
    agents = _agents(tmp_path, ["reach-v3"])
    td3 = BatchedTD3([a.seed for a in agents], cfg.rl, None, "cpu")
    trainer = BatchedTrainer(agents, cfg.rl, td3, cfg.run.episode_steps, None,
                             terminate_on_success=cfg.rl.terminate_on_success)
    expert, env = ENV_POLICY_MAP["reach-v3"](), trainer.envs.vec.env.envs["train"][0]  # in-process: the real env
    seen: list[tuple[float, bool]] = []
    real_step = env.step

    def step(action):
        out = real_step(action)
        seen.append((float(out[1]), bool(out[4].get("success", 0.0))))
        return out

    env.step = step
    trainer._actions = lambda: np.clip(expert.get_action(trainer.obs[0]), -1, 1)[None].astype(np.float32)
    while not any(success for _, success in seen):
        assert len(seen) < 140, "the expert did not reach the goal within the episode"
        trainer.env_step()
    first = len(seen) - 1
    trainer.env_step()
    buffer = trainer.buffer
    stored = buffer.data["rewards"][0, : len(seen)].numpy()
    np.testing.assert_array_equal(stored, np.float32(0.25) * np.array([r for r, _ in seen], np.float32))
    dones = buffer.data["dones"][0, : len(seen)].tolist()
    assert dones == [0.0] * first + [float(terminate), 0.0]
    assert trainer.resets[0] == (2 if terminate else 1)  # a new episode began right after the first success
    after = buffer.data["observations"][0, first + 1].numpy()
    assert np.array_equal(after, buffer.data["next_observations"][0, first].numpy()) != terminate


def test_eval_stop_at_success_ends_each_evaluation_episode_at_its_first_success(tmp_path):
    """The reach expert acts in evaluation: the success rate is the same either way; with rl.eval_stop_at_success
    the episode stops at its first success and the return sums the rewards up to and including that step."""
    from metaworld.policies import ENV_POLICY_MAP

    outcomes = {}
    for stop in (False, True):
        cfg = _config(100, "run.tasks=reach-v3", "run.episode_steps=150",
                      f"rl.eval_stop_at_success={str(stop).lower()}")
        agents = _agents(tmp_path / str(stop), ["reach-v3"])
        trainer = BatchedTrainer(agents, cfg.rl, BatchedTD3([a.seed for a in agents], cfg.rl, None, "cpu"),
                                 cfg.run.episode_steps, None)
        expert, env = ENV_POLICY_MAP["reach-v3"](), trainer.envs.vec.env._group("eval")[0]  # in-process: the real env
        seen: list[tuple[float, bool]] = []
        real_step = env.step

        def step(action, real_step=real_step, seen=seen):
            out = real_step(action)
            seen.append((float(out[1]), bool(out[4].get("success", 0.0))))
            return out

        env.step = step
        trainer.td3.act = lambda obs, expert=expert: torch.as_tensor(
            np.clip(expert.get_action(obs[0, 0].numpy()), -1, 1)[None, None], dtype=torch.float32)
        success, returns = trainer.evaluate()
        trainer.close()
        outcomes[stop] = (float(success[0]), float(returns[0]), seen)
    (full_success, full_return, full), (stop_success, stop_return, stopped) = outcomes[False], outcomes[True]
    first = [s for _, s in full].index(True)
    assert full_success == stop_success == 100.0 and len(full) == 150 and len(stopped) == first + 1
    assert stopped == full[: first + 1]  # the same episode (same seed), cut after its first success
    assert stop_return == pytest.approx(sum(r for r, _ in full[: first + 1]), rel=1e-6)
    assert full_return == pytest.approx(sum(r for r, _ in full), rel=1e-6) and full_return > stop_return


def test_bf16_where_the_probe_shows_it_slower_is_one_line_in_the_runs_log(tmp_path, monkeypatch):
    """The library never prints: the note goes to the run's progress (the CLI shows it), once, before the steps."""
    from fdrl import devices
    from fdrl.progress import RecordingProgress

    monkeypatch.setattr(devices, "bf16_speedup", lambda device_type: 0.05)
    cfg = _config(2, "run.tasks=reach-v3", "rl.precision=bf16")
    progress = RecordingProgress()
    with _trainer(cfg, _agents(tmp_path, ["reach-v3"])) as trainer:
        trainer.run(progress, name="train raw")
    assert progress.messages == ["train raw: rl.precision = bf16 is 20.0x slower than fp32 on this cpu (a probe "
                                 "matmul; no native bf16); set rl.precision=fp32 or auto"]


def test_loss_window_means_by_hand():
    from fdrl.live import LossWindow

    window = LossWindow()
    window.add({"critic_loss": torch.tensor([1.0, 4.0])})
    window.add({"critic_loss": torch.tensor([3.0, 8.0]), "actor_loss": torch.tensor([-2.0, 5.0])})
    means = window.means()
    torch.testing.assert_close(means["critic_loss"], torch.tensor([2.0, 6.0]))  # (1+3)/2, (4+8)/2
    torch.testing.assert_close(means["actor_loss"], torch.tensor([-2.0, 5.0]))  # the actor's own count: 1 update
    assert window.means() == {}  # a new window starts empty


def test_tensorboard_gets_each_windows_mean_losses_and_steps_per_second(tmp_path, monkeypatch):
    """The logged ``loss/critic_loss`` is the mean of every update's critic loss since the last evaluation (not the
    last minibatch's value), per agent."""
    from fdrl.rl import train as train_module

    cfg = _config(200)
    agents = [AgentSpec("raw", t, 0, 11 + i, tmp_path / t, tmp_path / "tb" / t) for i, t in enumerate(TASKS)]
    logged, updates = [], []
    monkeypatch.setattr(train_module, "log_scalars", lambda directory, step, scalars: logged.append(
        (directory, step, dict(scalars))))
    with _trainer(cfg, agents) as trainer:
        update = trainer.td3.update

        def recording_update(*args):
            losses = update(*args)
            updates.append((trainer.step, losses["critic_loss"].clone()))
            return losses

        trainer.td3.update = recording_update
        trainer.run()
    assert {step for _, step, _ in logged} == {100, 200}
    for k, task in enumerate(TASKS):
        for step, previous in ((100, 0), (200, 100)):
            (scalars,) = [s for d, t, s in logged if t == step and d == tmp_path / "tb" / task]
            window = [v[k] for s, v in updates if previous < s <= step]
            assert len(window) == step - max(previous, cfg.rl.learning_starts)
            assert scalars["loss/critic_loss"] == pytest.approx(float(torch.stack(window).mean()), rel=1e-6)
            assert scalars["loss/critic_loss"] != pytest.approx(float(window[-1]), rel=1e-9)  # not the last one
            assert scalars["steps_per_second"] > 0 and "success" in scalars


def _representation(cfg, seeds=(3, 4)) -> StackedRepresentation:
    """A frozen stack of two random pairs whose z(s) sits far from the origin, ~100 of its within-task stds away
    (the study's encoders: docs/experiments/embedding-scale-2026-12-21.md)."""
    rep = StackedRepresentation(agent_generators(list(seeds), 4), cfg.representation).freeze()
    with torch.no_grad():
        rep.encoder.linears[-1].weight.mul_(1000.0)
        rep.encoder.linears[-1].bias.add_(torch.tensor([[300.0], [-40.0]]))
    return rep


def test_standardise_embeddings_gives_mean_0_std_1_over_each_agents_table_and_is_an_affine_map(offline_tables):
    """rl.standardise_embeddings: over agent k's own offline rows its z(s) and z(s, a) have mean 0 and std 1 per
    dimension; elsewhere (the other agent's rows) they are exactly (x - m) / s of the unscaled networks' outputs,
    with m, s from agent k's rows (F_phi still reads the unscaled z)."""
    from fdrl.rl.embeddings import standardise_embeddings

    cfg = _config(100, "representation.encoder_hidden=16,16", "representation.dynamics_hidden=16,16")
    tables = [offline_tables[TASKS[0]], offline_tables[TASKS[1]]]  # 2 agents, tables of different lengths
    scaled, raw = standardise_embeddings(_representation(cfg), tables), _representation(cfg)

    def outputs(rep, table):
        obs = torch.as_tensor(table.observations).expand(2, -1, -1)
        z = rep.z(obs)
        return z, rep.z_sa(z, torch.as_tensor(table.actions).expand(2, -1, -1))

    with torch.no_grad():
        for k, own in enumerate(tables):
            z, z_sa = outputs(scaled, own)
            raw_z, raw_z_sa = outputs(raw, own)
            assert raw_z[k].mean(0).abs().mean() > 10 * raw_z[k].std(0).mean()  # the offset before, gone after
            for x in (z[k], z_sa[k]):
                np.testing.assert_allclose(x.mean(0).numpy(), 0.0, atol=2e-3)
                np.testing.assert_allclose(x.std(0).numpy(), 1.0, rtol=2e-3)
            mean, std = raw_z[k].mean(0), raw_z[k].std(0)
            mean_sa, std_sa = raw_z_sa[k].mean(0), raw_z_sa[k].std(0)
            other = tables[1 - k]
            z, z_sa = outputs(scaled, other)
            raw_z, raw_z_sa = outputs(raw, other)
            np.testing.assert_allclose(z[k].numpy(), ((raw_z[k] - mean) / std).numpy(), atol=2e-3)
            np.testing.assert_allclose(z_sa[k].numpy(), ((raw_z_sa[k] - mean_sa) / std_sa).numpy(), atol=2e-3)


def test_standardise_embeddings_refuses_the_residual_form_and_a_wrong_number_of_tables(offline_tables):
    from fdrl.rl.embeddings import standardise_embeddings

    cfg = _config(100, "representation.dynamics_form=residual")
    rep = StackedRepresentation(agent_generators([1, 2], 4), cfg.representation)
    with pytest.raises(ConfigError, match="residual form .*rl.standardise_embeddings = false"):
        standardise_embeddings(rep, [offline_tables[TASKS[0]]] * 2)
    with pytest.raises(ValueError, match="one offline table per agent"):
        standardise_embeddings(_representation(_config(100)), [offline_tables[TASKS[0]]])


def test_train_stage_with_standardise_embeddings_scales_pretrained_methods_only(encoder_run, tmp_path):
    """A pretrained method's frozen z(s) is standardised over its task's train split; raw and local read no
    dataset for it; without the dataset a pretrained method names the option and the collect command."""
    cfg, layout = encoder_run
    on = load_config(None, [f"{k}={v}" for k, v in (("run.tasks", "reach-v3"), ("rl.seeds", 1),
                                                     ("rl.total_steps", 100), ("rl.checkpoint_every", 100),
                                                     ("representation.encoder_hidden", "16,16"),
                                                     ("representation.dynamics_hidden", "16,16"),
                                                     ("rl.standardise_embeddings", "true"))] + TINY)
    assert [stage.needs_offline_data(on, m) for m in ("fdrl", "raw", "local")] == [True, False, True]
    agents = stage.make_agents(on, layout, "fdrl")
    plain = stage.build_td3(cfg, layout, "fdrl", agents, torch.device("cpu"))
    scaled = stage.build_td3(on, layout, "fdrl", agents, torch.device("cpu"))
    train = load_client_data(layout.dataset("reach-v3"), "reach-v3").train
    with torch.no_grad():
        z = scaled.representation.z(torch.as_tensor(train.observations)[None])[0]
        z_plain = plain.representation.z(torch.as_tensor(train.observations)[None])[0]
    np.testing.assert_allclose(z.mean(0).numpy(), 0.0, atol=2e-3)
    np.testing.assert_allclose(z.std(0).numpy(), 1.0, rtol=2e-3)
    assert not torch.allclose(z, z_plain)
    assert stage.train_agents(on, RunLayout(tmp_path / "raw-run"), "raw") is True  # raw needs no dataset for it
    bare = RunLayout(tmp_path / "no-data")
    shutil.copytree(layout.pretraining("fdrl", 0), bare.pretraining("fdrl", 0))
    with pytest.raises(DataError, match=r"rl.standardise_embeddings .*reach-v3.*fdrl collect"):
        stage.train_agents(on, bare, "fdrl")
