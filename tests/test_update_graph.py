"""rl.update_graph and rl.device_sampling on the CPU: the counter-based draws (by hand, per agent, distribution), the
update as one function of tensors (equal to BatchedTD3.update bit for bit when run eagerly), device-sampled batched
agents equal lone ones and resume bit-identically, and (marked slow and compile: one compile of ~1-2 min on this
busy box, shared by the tests) the compiled update equals the eager one to float rounding, batched = lone agents,
and a compiled run resumes bit-identically. tests/test_cuda.py runs the same on a GPU, with CUDA graphs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fdrl.config import load_config
from fdrl.errors import ConfigError
from fdrl.representation.step import has_cpp_compiler
from fdrl.rl.buffer import StackedReplayBuffer
from fdrl.rl.embeddings import StackedRepresentation
from fdrl.rl.graph import Draws, GraphedUpdate, step
from fdrl.rl.networks import agent_generators
from fdrl.rl.sampling import agent_keys, draws, mix32
from fdrl.rl.td3 import BatchedTD3
from fdrl.rl.train import AgentSpec, BatchedTrainer

torch.set_num_threads(1)

TASKS = ["reach-v3", "drawer-close-v3"]
TINY = ["rl.hidden=32,32", "rl.batch_size=16", "rl.learning_starts=60", "rl.eval_every=100", "rl.eval_episodes=1",
        "run.episode_steps=50", "rl.seeds=1", "rl.total_steps=160", "rl.checkpoint_every=160"]


def _mix32_by_hand(x: int) -> int:
    for _ in range(2):
        x = ((x ^ (x >> 16)) * 0x45D9F3B) % 2**32
    return x ^ (x >> 16)


def test_mix32_is_the_32_bit_xorshift_multiply_hash_computed_by_hand():
    values = [0, 1, 12345, 2**31 + 7, 2**32 - 1]
    got = mix32(torch.tensor(values, dtype=torch.int64)).tolist()
    assert got == [_mix32_by_hand(v) for v in values]
    assert got[0] == 0 and len(set(got)) == len(values)


def test_device_draws_depend_on_nothing_but_the_agents_seed_and_the_update():
    size = torch.tensor(1000)
    batch_keys, lone_keys = agent_keys([5, 6, 7], "cpu"), agent_keys([6], "cpu")
    indices, noise = draws(batch_keys, torch.tensor(41), size, 64, 4, 0.2)
    lone_indices, lone_noise = draws(lone_keys, torch.tensor(41), size, 64, 4, 0.2)
    assert torch.equal(indices[1], lone_indices[0]) and torch.equal(noise[1], lone_noise[0])
    assert not torch.equal(indices[0], indices[1])  # other agents, other streams
    later, _ = draws(batch_keys, torch.tensor(42), size, 64, 4, 0.2)
    assert (later != indices).float().mean() > 0.9  # the next update draws afresh
    assert indices.min() >= 0 and indices.max() < 1000 and indices.dtype == torch.int64


def test_device_draws_are_uniform_indices_and_standard_normal_noise():
    keys = agent_keys(range(4), "cpu")
    indices, noise = draws(keys, torch.tensor(3), torch.tensor(10), 20_000, 4, 1.0)
    counts = torch.bincount(indices.reshape(-1), minlength=10).double()
    assert ((counts / counts.sum() - 0.1).abs() < 0.005).all()  # 80k draws: sd of a share ~0.001
    z = noise.reshape(-1).double()
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01  # 320k draws: sd ~0.002
    assert abs((z.abs() < 1.0).double().mean() - 0.6827) < 0.005


def random_buffer(agents: int, rows: int, device: str | torch.device, seed: int = 0) -> StackedReplayBuffer:
    """A replay buffer of ``rows`` random transitions per agent (for updates without environments)."""
    buffer = StackedReplayBuffer(agents, 2 * rows, 39, 4, device)
    rng = np.random.default_rng(seed)
    for _ in range(rows):
        buffer.add(rng.normal(size=(agents, 39)), rng.uniform(-1, 1, (agents, 4)), rng.normal(size=agents),
                   rng.normal(size=(agents, 39)), rng.uniform(size=agents) < 0.1)
    return buffer


class EagerGraphFunction:
    """``fdrl.rl.graph.step`` (the function ``rl.update_graph`` compiles or records) run eagerly, called as a
    ``GraphedUpdate``: the host draws copied into fixed tensors, the update gathered and run inside."""

    def __init__(self, td3: BatchedTD3, buffer: StackedReplayBuffer, seeds) -> None:
        K, B = td3.agents, td3.cfg.batch_size
        self.td3, self.buffer = td3, buffer
        self.draws = Draws(torch.zeros(K, B, dtype=torch.int64), torch.zeros(K, B, 4), agent_keys(seeds, "cpu"),
                           torch.zeros((), dtype=torch.int64), torch.zeros((), dtype=torch.int64))

    def __call__(self, indices, noise):
        self.draws.indices.copy_(torch.as_tensor(indices))
        self.draws.noise.copy_(noise)
        out = step(self.td3, self.buffer, self.draws, False, self.td3.next_update_has_actor())
        self.td3.finish_update()
        return out


def updaters(seeds, precision: str, device, representation: bool, mode: str):
    """(BatchedTD3 with its update, the same agents with a ``GraphedUpdate`` in ``mode``, or ``eager``: the graphed
    function run eagerly) on equal random buffers."""
    cfg = load_config(None, ["rl.hidden=32,32", "rl.batch_size=16", f"rl.precision={precision}",
                             f"rl.update_graph={'off' if mode == 'eager' else mode}",
                             "representation.encoder_hidden=16,", "representation.dynamics_hidden=16,",
                             "representation.latent_dim=8"])
    pair = []
    for _ in range(2):
        rep = (StackedRepresentation(agent_generators(seeds, 7), cfg.representation).freeze().to(device)
               if representation else None)
        pair.append((BatchedTD3(seeds, cfg.rl, rep, device), random_buffer(len(seeds), 40, device)))
    (td3, buffer), (other, other_buffer) = pair
    graphed = (EagerGraphFunction(other, other_buffer, seeds) if mode == "eager"
               else GraphedUpdate(other, other_buffer, mode, False, seeds))
    return td3, buffer, other, graphed


def run_updates(td3, buffer, graphed, updates: int, tolerance: tuple[float, float] = (1e-4, 1e-6)) -> None:
    """``updates`` updates of both from the same host draws; the losses of each update must agree."""
    rng = np.random.default_rng(1)
    K, B = td3.agents, td3.cfg.batch_size
    for _ in range(updates):
        indices = rng.integers(0, buffer.size, (K, B))
        noise = torch.as_tensor(rng.standard_normal((K, B, 4), dtype=np.float32) * 0.2, device=td3.device)
        want, got = td3.update(buffer.sample(indices), noise), graphed(indices, noise)
        assert want.keys() == got.keys()
        for name in want:
            assert torch.allclose(want[name], got[name], *tolerance), name


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("representation", [False, True])
def test_the_update_as_one_function_of_tensors_equals_batched_td3_update_bit_for_bit(precision, representation):
    td3, buffer, other, graphed = updaters([3, 4], precision, "cpu", representation, "eager")
    run_updates(td3, buffer, graphed, 6)  # 3 critic-only and 3 critic + actor + target updates
    want, got = td3.state_dict(), other.state_dict()
    assert want.keys() == got.keys() and [k for k in want if not torch.equal(want[k], got[k])] == []
    assert other.updates == 6


def test_cudagraph_on_the_cpu_is_refused_with_the_fix():
    td3 = BatchedTD3([1], load_config(None, ["rl.hidden=8,8"]).rl, None, "cpu")
    with pytest.raises(ConfigError, match="cudagraph needs a CUDA device.*use compile or off"):
        GraphedUpdate(td3, random_buffer(1, 4, "cpu"), "cudagraph", False, [1])


def _trainer(directory, agents=None, checkpoint=None, *extra: str, device: str = "cpu") -> BatchedTrainer:
    cfg = load_config(None, [*TINY, *extra])
    agents = agents or [AgentSpec("raw", t, 0, 11 + i, directory / t) for i, t in enumerate(TASKS)]
    td3 = BatchedTD3([a.seed for a in agents], cfg.rl, None, device)
    return BatchedTrainer(agents, cfg.rl, td3, cfg.run.episode_steps, checkpoint)


def _state(trainer: BatchedTrainer) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu() for k, v in trainer.td3.state_dict().items()}


def assert_equal_to_rounding(want: torch.Tensor, got: torch.Tensor, name: str) -> None:
    """A compiled run against an eager one: inductor fuses and reorders the arithmetic, so after ~100 updates a
    tensor differs by rounding, elementwise up to ~1e-4 on this box's CPUs (more where a weight is small), not by
    the difference another update would make: max |diff| <= 3e-3 and ||diff|| <= 1e-3 ||want||."""
    assert (want - got).abs().max() <= 3e-3, name
    assert (want - got).norm() <= 1e-3 * want.norm(), name


def assert_batched_equals_single(tmp_path, batched: BatchedTrainer, *extra: str, device: str = "cpu",
                                 tolerance: tuple[float, float] | None = (1e-5, 1e-6)) -> None:
    """Agent k of ``batched`` (run) against agent k trained alone, eagerly with ``extra``: networks and results;
    ``tolerance`` (rtol, atol) elementwise, or None: ``assert_equal_to_rounding`` (a compiled ``batched``)."""
    for k, agent in enumerate(batched.agents):
        with _trainer(tmp_path / f"single{k}", [agent], None, *extra, device=device) as single:
            single.run()
        for (name, pb), ps in zip(batched.td3.actor.named_parameters(), single.td3.actor.parameters(), strict=True):
            if tolerance is None:
                assert_equal_to_rounding(ps[0].detach(), pb[k].detach(), f"agent {k} actor {name}")
            else:
                assert torch.allclose(pb[k], ps[0], *tolerance), f"agent {k} actor {name}"
        assert np.allclose(np.array(batched.results[k]), np.array(single.results[0]), atol=1e-3)


def assert_resume_is_bit_identical(tmp_path, *extra: str, device: str = "cpu") -> None:
    """Killed at step 130 after a checkpoint at 80, resumed: the uninterrupted run's results and state, bit for bit."""
    extra = (*extra, "rl.checkpoint_every=80")
    with _trainer(tmp_path / "a", None, None, *extra, device=device) as uninterrupted:
        uninterrupted.run()
    checkpoint = tmp_path / "b" / "checkpoint.safetensors"
    with _trainer(tmp_path / "b", None, checkpoint, *extra, device=device) as killed:
        killed.run(stop_at=130)
    with _trainer(tmp_path / "b", None, checkpoint, *extra, device=device) as resumed:
        resumed.load_checkpoint(checkpoint)
        assert resumed.step == 80
        resumed.run()
    assert resumed.results == uninterrupted.results
    want, got = _state(uninterrupted), _state(resumed)
    assert want.keys() == got.keys() and [k for k in want if not torch.equal(want[k], got[k])] == []


def test_device_sampled_batched_agents_equal_single_runs(tmp_path):
    with _trainer(tmp_path / "batched", None, None, "rl.device_sampling=true") as batched:
        batched.run()
        assert batched.keys is not None and batched.td3.updates == 100
    assert_batched_equals_single(tmp_path, batched, "rl.device_sampling=true")


def test_device_sampled_resume_is_bit_identical(tmp_path):
    assert_resume_is_bit_identical(tmp_path, "rl.device_sampling=true")


def test_device_sampling_draws_other_minibatches_than_the_host_generators(tmp_path):
    runs = {}
    for sampling in ("false", "true"):
        with _trainer(tmp_path / sampling, None, None, f"rl.device_sampling={sampling}", "rl.total_steps=62") as t:
            t.run()
            runs[sampling] = _state(t)["critic.net.net.0.weight"]
    assert not torch.equal(runs["false"], runs["true"])  # effect = result: the same distribution, other numbers


# ---------------------------------------------------------------------- compiled (one compile, shared)

COMPILED = ("rl.update_graph=compile", "rl.device_sampling=true", "rl.policy_delay=1")
"""policy_delay 1: every update is the critic + actor + target variant, so one graph compiles (the critic-only one
is that graph's first half; tests/test_cuda.py compiles both on a GPU)."""


@pytest.fixture(scope="module")
def compiled_run(tmp_path_factory):
    """Two agents trained with the compiled update (compiles both variants once for the module)."""
    if not has_cpp_compiler():
        pytest.skip("torch.compile needs a C++ compiler")
    with _trainer(tmp_path_factory.mktemp("compiled"), None, None, *COMPILED) as trainer:
        trainer.run()
    return trainer


@pytest.mark.slow
@pytest.mark.compile
def test_compiled_update_equals_the_eager_one_to_float_rounding(tmp_path, compiled_run):
    """Inductor fuses and reorders the arithmetic (and writes Adam elementwise): equal to rounding, not bit for bit.
    Adam normalises each step to ~lr, so an element whose gradient is near zero can move by up to lr (3e-4) on
    rounding alone, and such flips add up over the 100 updates: each weight within 10 lr, each tensor within 1e-3
    of its norm (measured: 2e-4 and 3e-4 at most). The Adam moments (gradient statistics) are not compared."""
    with _trainer(tmp_path, None, None, *COMPILED[1:]) as eager:
        eager.run()
    want, got = _state(eager), _state(compiled_run)
    networks = [k for k in want if "optimizer" not in k and k != "updates"]
    assert len(networks) == 24 and torch.equal(want["updates"], got["updates"])
    for k in networks:
        assert_equal_to_rounding(want[k], got[k], k)
    assert not all(torch.equal(want[k], got[k]) for k in networks)  # it did run compiled code
    assert np.allclose(np.array(eager.results), np.array(compiled_run.results), atol=1e-3)


@pytest.mark.slow
@pytest.mark.compile
def test_compiled_batched_agents_equal_single_eager_runs(tmp_path, compiled_run):
    assert_batched_equals_single(tmp_path, compiled_run, *COMPILED[1:], tolerance=None)


@pytest.mark.slow
@pytest.mark.compile
def test_compiled_resume_is_bit_identical(tmp_path, compiled_run):
    assert_resume_is_bit_identical(tmp_path, *COMPILED)  # the same compiled graphs: deterministic per seed
