"""The training loop on a CUDA device (skipped without one; benchmarks/device_check.sh runs these on a GPU machine):
batched == single agents, resume bit-identical, bf16 updates, env workers equal in-process stepping."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fdrl.config import load_config
from fdrl.rl.td3 import BatchedTD3
from fdrl.rl.train import AgentSpec, BatchedTrainer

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
    extra = (f"rl.precision={precision}", "rl.checkpoint_every=80")
    with _trainer(tmp_path / "a", None, None, *extra) as uninterrupted:
        uninterrupted.run()
    checkpoint = tmp_path / "b" / "checkpoint.safetensors"
    with _trainer(tmp_path / "b", None, checkpoint, *extra) as killed:
        killed.run(stop_at=130)
    with _trainer(tmp_path / "b", None, checkpoint, *extra) as resumed:
        resumed.load_checkpoint(checkpoint)
        assert resumed.step == 80
        resumed.run()
    assert resumed.results == uninterrupted.results
    want, got = _state(uninterrupted), _state(resumed)
    assert want.keys() == got.keys() and [k for k in want if not torch.equal(want[k], got[k])] == []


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
