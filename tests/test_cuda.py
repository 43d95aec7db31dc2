"""The training loop on a CUDA device (skipped without one; benchmarks/device_check.sh runs these on a GPU machine):
batched == single agents, resume bit-identical, bf16 updates, env workers equal in-process stepping (and overlapped with
the update, rl.overlap_env_update); the update as CUDA graphs (rl.update_graph = cudagraph: the eager kernels replayed,
bit for bit) and compiled (compile: inductor with CUDA graphs, to float rounding) with device-side draws
(rl.device_sampling); pretraining on the device, also through the Flower engine (its clients on run.device = cuda
equal the embedded engine's on cuda)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fdrl.config import load_config
from fdrl.rl.td3 import BatchedTD3
from fdrl.rl.train import AgentSpec, BatchedTrainer
from tests import test_update_graph as graph_tests

pytestmark = pytest.mark.cuda

TASKS = ["reach-v3", "drawer-close-v3"]
TINY = ["rl.hidden=32,32", "rl.batch_size=32", "rl.learning_starts=60", "rl.eval_every=100", "rl.eval_episodes=1",
        "run.episode_steps=50", "rl.seeds=1", "rl.total_steps=200", "rl.checkpoint_every=200"]


def _trainer(directory, agents=None, checkpoint=None, *extra: str) -> BatchedTrainer:
    cfg = load_config(None, [*TINY, *extra])
    agents = agents or [AgentSpec("raw", t, 0, 11 + i, directory / t) for i, t in enumerate(TASKS)]
    td3 = BatchedTD3([a.seed for a in agents], cfg.rl, None, torch.device("cuda"))
    return BatchedTrainer(agents, cfg.rl, td3, cfg.run.episode_steps, checkpoint)


def _state(trainer: BatchedTrainer) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu() for k, v in trainer.td3.state_dict().items()}


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_batched_agents_equal_single_runs_on_cuda(tmp_path, precision):
    with _trainer(tmp_path / "batched", None, None, f"rl.precision={precision}") as batched:
        assert batched.td3.device.type == "cuda"
        batched.run()
    tolerance = {"fp32": (1e-4, 1e-5), "bf16": (2e-2, 1e-3)}[precision]
    for k, agent in enumerate(batched.agents):
        with _trainer(tmp_path / "single", [agent], None, f"rl.precision={precision}") as single:
            single.run()
        for pb, ps in zip(batched.td3.actor.parameters(), single.td3.actor.parameters(), strict=True):
            assert torch.allclose(pb[k], ps[0], *tolerance)
        assert np.allclose(np.array(batched.results[k]), np.array(single.results[0]), atol=1e-3 if precision == "fp32"
                           else 5.0)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_resume_on_cuda_is_bit_identical(tmp_path, precision):
    graph_tests.assert_resume_is_bit_identical(tmp_path, f"rl.precision={precision}", device="cuda")


def test_bf16_updates_on_cuda_track_fp32_and_stay_finite(tmp_path):
    """The same 200 steps in fp32 and bf16 on the device: finite losses, and the bf16 actor near the fp32 one."""
    trained = {}
    for precision in ("fp32", "bf16"):
        with _trainer(tmp_path / precision, None, None, f"rl.precision={precision}") as trainer:
            trainer.run()
            assert all(torch.isfinite(v).all() for v in trainer.last_losses.values())
            trained[precision] = [p.detach().float() for p in trainer.td3.actor.parameters()]
    for p32, p16 in zip(trained["fp32"], trained["bf16"], strict=True):
        assert (p32 - p16).norm() <= 0.05 * p32.norm() + 1e-3


def test_env_workers_with_a_cuda_trainer_equal_in_process(tmp_path):
    runs = {}
    for workers in (1, 2):
        with _trainer(tmp_path / str(workers), None, None, f"rl.env_workers={workers}") as trainer:
            trainer.run()
            runs[workers] = trainer.results, _state(trainer)
    assert runs[1][0] == runs[2][0]
    assert [k for k in runs[1][1] if not torch.equal(runs[1][1][k], runs[2][1][k])] == []


@pytest.mark.parametrize("graph", ["off", "cudagraph"])
def test_overlapping_env_steps_with_cuda_updates_changes_nothing(tmp_path, graph):
    """rl.overlap_env_update on the device (the update's kernels queued, then the workers step): bit for bit the
    results and networks of the plain loop, eager and as CUDA graphs with device draws."""
    runs = {}
    for overlap in ("false", "true"):
        with _trainer(tmp_path / overlap, None, None, "rl.env_workers=2", f"rl.overlap_env_update={overlap}",
                      f"rl.update_graph={graph}", f"rl.device_sampling={str(graph != 'off').lower()}") as trainer:
            trainer.run()
            runs[overlap] = trainer.results, _state(trainer), trainer.overlapped_steps
    assert runs["false"][2] == 0 and runs["true"][2] == 70
    assert runs["false"][0] == runs["true"][0]
    assert [k for k in runs["false"][1] if not torch.equal(runs["false"][1][k], runs["true"][1][k])] == []


# ---------------------------------------------------------------------- rl.update_graph, rl.device_sampling


@pytest.mark.parametrize(("mode", "precision"), [("cudagraph", "fp32"), ("cudagraph", "bf16"), ("compile", "fp32")])
@pytest.mark.parametrize("representation", [False, True])
def test_graphed_update_equals_the_eager_update_on_cuda(mode, precision, representation):
    """cudagraph replays the eager kernels: bit for bit; compile (inductor) to float rounding."""
    if mode == "compile" and representation:
        pytest.skip("one compiled shape is enough (device time)")
    td3, buffer, other, graphed = graph_tests.updaters([3, 4], precision, "cuda", representation, mode)
    graph_tests.run_updates(td3, buffer, graphed, 6, (1e-4, 1e-5) if mode == "compile" else (0.0, 0.0))
    want, got = _cpu(td3.state_dict()), _cpu(other.state_dict())
    if mode == "cudagraph":
        assert [k for k in want if not torch.equal(want[k], got[k])] == []
    else:
        assert [k for k in want if not torch.allclose(want[k], got[k], rtol=1e-4, atol=1e-5)] == []


def _cpu(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu() for k, v in state.items()}


@pytest.mark.parametrize("mode", ["cudagraph", "compile"])
def test_graphed_device_sampled_batched_agents_equal_single_runs_on_cuda(tmp_path, mode):
    extra = (f"rl.update_graph={mode}", "rl.device_sampling=true")
    with graph_tests._trainer(tmp_path / "batched", None, None, *extra, device="cuda") as batched:
        batched.run()
        assert batched.graphed is not None and batched.td3.device.type == "cuda"
    single = extra if mode == "cudagraph" else extra[1:]  # lone agents compiled would be another shape to compile
    graph_tests.assert_batched_equals_single(tmp_path, batched, *single, device="cuda", tolerance=(1e-3, 1e-4))


@pytest.mark.parametrize(("mode", "precision"), [("cudagraph", "fp32"), ("cudagraph", "bf16"), ("compile", "fp32")])
def test_graphed_resume_is_bit_identical_on_cuda(tmp_path, mode, precision):
    graph_tests.assert_resume_is_bit_identical(tmp_path, f"rl.update_graph={mode}", "rl.device_sampling=true",
                                               f"rl.precision={precision}", device="cuda")


def test_device_draws_on_cuda_equal_the_cpus():
    """Integer hashing is exact: the same indices on every device; the noise to float rounding (log, cos)."""
    from fdrl.rl.sampling import agent_keys, draws

    out = {d: draws(agent_keys([1, 2], d), torch.tensor(9, device=d), torch.tensor(777, device=d), 256, 4, 0.2)
           for d in ("cpu", "cuda")}
    assert torch.equal(out["cpu"][0], out["cuda"][0].cpu())
    assert torch.allclose(out["cpu"][1], out["cuda"][1].cpu(), rtol=1e-5, atol=1e-6)


def test_pretraining_round_on_cuda_equals_the_cpus_to_rounding():
    from fdrl.config import CollectSection, RepresentationSection
    from fdrl.data import collect_episodes, episodes_to_transitions
    from fdrl.representation.local_training import ClientStack

    episodes = collect_episodes("reach-v3", CollectSection(random_episodes=2, expert_episodes=2), 0, episode_steps=60)
    train = episodes_to_transitions(episodes, [0, 1, 2])
    data = [train, train.take(np.arange(100))]  # unequal clients: masked steps on the device too
    states = {}
    for device in ("cpu", "cuda"):
        stack = ClientStack.create(RepresentationSection(batch_size=32), [1, 2], device)
        history = stack.train_round(data, 2, [5, 6])
        assert all(np.isfinite(r["state_total"]) for h in history for r in h)
        states[device] = [stack.state_arrays(i) for i in range(2)]
    for cpu, cuda in zip(states["cpu"], states["cuda"], strict=True):
        for name in cpu:
            assert np.allclose(cpu[name], cuda[name], rtol=1e-3, atol=1e-4), name


def test_flower_pretraining_on_cuda_equals_the_embedded_engine_on_cuda(small_datasets, tmp_path):
    """Two clients, one pretraining seed, two rounds on the device through each engine: the Flower simulation's
    clients (a GPU share each) train one stack each, the embedded engine both in one batched stack, so the two agree to
    float rounding (on the CPU bit for bit: tests/test_federation_engines.py)."""
    pytest.importorskip("flwr")  # (not in the device's image: carry its wheels to run this there)
    pytest.importorskip("ray")
    from fdrl.federation.stage import pretrain_encoders
    from fdrl.io import read_json
    from tests.test_federation_engines import encoder_files, global_params, make_run, round_files

    data, _ = small_datasets
    runs = {}
    for engine in ("embedded", "flower"):
        config, layout = make_run(data.data, tmp_path / engine, f"federation.engine={engine}", "run.device=cuda",
                                  "rl.seeds=1", tasks=TASKS)
        assert pretrain_encoders(config, layout, "fdrl") is True
        runs[engine] = layout
    flower, embedded = runs["flower"], runs["embedded"]
    assert sorted(round_files(flower, "fdrl")) == sorted(round_files(embedded, "fdrl")) != []
    assert sorted(encoder_files(flower, "fdrl")) == sorted(encoder_files(embedded, "fdrl"))
    got, want = global_params(flower, "fdrl"), global_params(embedded, "fdrl")
    assert sorted(got) == sorted(want)
    assert [k for k in want if not np.allclose(got[k], want[k], rtol=1e-3, atol=1e-4)] == []
    for r in (1, 2):
        logs = [read_json(layout.rounds("fdrl") / f"round_{r:04d}.json") for layout in (flower, embedded)]
        assert logs[0]["participants"] == logs[1]["participants"] == TASKS
        assert np.allclose(logs[0]["weights"], logs[1]["weights"], rtol=1e-3, atol=1e-4)
