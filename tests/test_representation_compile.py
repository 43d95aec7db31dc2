"""representation.compile: the compiled whole step equals the eager one to float rounding, keeps clients apart.

The compiled step is not bit-identical to eager (inductor fuses and reorders the arithmetic), so the default
(auto) uses it only for long embedded runs, never at test sizes. The test compiles once per session: ~58 s on this
busy 2-core box with a cold inductor cache (the g++ runs of ~22 kernels; one hidden layer instead of two
saved nothing), ~9 s from inductor's on-disk cache (/tmp/torchinductor_$USER). Marked slow and compile
(deselect: -m "not compile").
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fdrl.config import CollectSection, load_config
from fdrl.data import collect_episodes, episodes_to_transitions
from fdrl.errors import ConfigError
from fdrl.representation.local_training import ClientStack, epoch_plan
from fdrl.representation.model import LossBatch
from fdrl.representation.step import has_cpp_compiler, step_gradients, use_compiled_step
from tests.test_representation_stack import CFG, assert_same_state, client_data


@pytest.fixture(scope="module")
def train():
    torch.set_num_threads(1)
    episodes = collect_episodes("reach-v3", CollectSection(random_episodes=2, expert_episodes=2), 0, episode_steps=100)
    return episodes_to_transitions(episodes, [0, 1, 2])


@pytest.mark.parametrize(("mode", "engine", "rounds", "rows", "expected"), [
    ("off", "embedded", 100, [8000], False),
    ("on", "flower", 1, [64], True),
    ("auto", "embedded", 100, [8000], True),     # 100 rounds x 20 epochs x 62 steps = 124,000 >= 20,000
    ("auto", "embedded", 100, [2000, 1000], True),  # 100 x 20 x 15 = 30,000: the largest client counts
    ("auto", "embedded", 20, [1280], False),     # 20 x 20 x 10 = 4,000
    ("auto", "flower", 100, [8000], False),      # a Flower client compiles only with "on"
])
def test_use_compiled_step_follows_mode_engine_and_run_size(mode, engine, rounds, rows, expected):
    if mode != "off" and not has_cpp_compiler():
        pytest.skip("no C++ compiler: torch.compile cannot run here")
    config = load_config(None, [f"representation.compile={mode}", f"federation.rounds={rounds}"])
    assert use_compiled_step(config, engine, rows) is expected


def test_without_a_cpp_compiler_auto_stays_eager_and_on_says_what_to_do(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # an empty directory: no g++, clang++ or c++
    monkeypatch.delenv("CXX", raising=False)
    auto = load_config(None, ["representation.compile=auto"])
    assert use_compiled_step(auto, "embedded", [8000]) is False
    with pytest.raises(ConfigError, match="representation.compile=on needs a C\\+\\+ compiler") as info:
        use_compiled_step(load_config(None, ["representation.compile=on"]), "embedded", [8000])
    assert "representation.compile=off" in str(info.value) and "\n" not in str(info.value)


@pytest.mark.slow
@pytest.mark.compile
@pytest.mark.skipif(not has_cpp_compiler(), reason="no C++ compiler: torch.compile cannot run here")
def test_compiled_step_equals_eager_to_float_rounding_and_keeps_clients_apart(train):
    data, seeds = client_data(train)[:2], [11, 12]  # 9 and 6 batches of 32: the last 3 steps are masked for one
    eager, compiled = ClientStack.create(CFG, seeds), ClientStack.create(CFG, seeds, compiled=True)

    # one step from the same parameters: the same losses but for rounding
    rng = np.random.default_rng(0)
    plans = [epoch_plan(len(d), CFG.batch_size, rng, CFG.pair_sampling) for d in data]
    grad = _flat(_first_gradients(eager, data, plans))
    first = [stack._step(*_first_step(stack, data, plans)) for stack in (eager, compiled)]
    torch.testing.assert_close(first[1], first[0], rtol=1e-5, atol=1e-7)
    # and the same Adam step, except where the gradient is rounding noise (e.g. the last encoder bias, whose
    # true gradient is 0): there Adam's first step is +-lr by the noise's sign, in both forms
    gap, real = (_flat(compiled.params) - _flat(eager.params)).abs(), grad.abs() > 1e-6
    assert gap[real].max() <= 1e-6 and gap.max() <= 2.01 * CFG.learning_rate

    # whole epochs (masked steps included): those sign flips make the runs drift apart slowly (measured
    # after 19 steps: losses within 0.21%, parameters within 8.4 lr)
    histories = [stack.train_round(data, 2, seeds) for stack in (eager, compiled)]
    for client in range(2):
        for ours, theirs in zip(histories[1][client], histories[0][client], strict=True):
            for key in ("state_total", "variance", "causality", "dynamics", "wrong_action"):
                assert ours[key] == pytest.approx(theirs[key], rel=1e-2), key
    np.testing.assert_allclose(_flat(compiled.params).numpy(), _flat(eager.params).numpy(), atol=20 * CFG.learning_rate)
    assert compiled.adam.steps.tolist() == eager.adam.steps.tolist() == [1 + 2 * 9, 1 + 2 * 6]

    # no operation mixes clients: the same two clients in the other order give the same numbers, bit for bit
    swapped = ClientStack.create(CFG, seeds[::-1], compiled=True)
    swapped._step(*_first_step(swapped, data[::-1], plans[::-1]))
    swapped_history = swapped.train_round(data[::-1], 2, seeds[::-1])
    assert swapped_history[::-1] == histories[1]
    for i in range(2):
        assert_same_state(swapped.state_arrays(1 - i), compiled.state_arrays(i))


def _first_batches(stack: ClientStack, data, plans):
    """The tables, the epoch's row indices and its step mask [S, N] of ``plans`` over ``data``."""
    tables = stack._client_tables(data)
    indices, mask = stack._epoch_indices(plans, tables[3], len(tables[1]))
    return tables[:3], indices, mask


def _first_step(stack: ClientStack, data, plans):
    """``ClientStack._step``'s arguments for the first step of ``plans`` over ``data`` (counts one Adam step)."""
    tables, indices, mask = _first_batches(stack, data, plans)
    scalars = (*stack.adam.scalars(CFG.learning_rate, mask[:1], stack.device), torch.as_tensor(mask[:1]))
    return tables, indices, 0, scalars


def _first_gradients(stack: ClientStack, data, plans) -> list[torch.Tensor]:
    """d loss / d params of every client at the first step of ``plans`` (eager autograd)."""
    tables, indices, _ = _first_batches(stack, data, plans)
    n = len(stack)
    batch = [t[i[0].reshape(-1)].view(n, i.shape[2], *t.shape[1:]) for t, i in zip(tables, indices, strict=True)]
    return step_gradients(stack.representation, stack.params, LossBatch(*batch), CFG)[0]


def _flat(tensors) -> torch.Tensor:
    """[N, P]: each client's tensors one after another."""
    return torch.cat([t.reshape(t.shape[0], -1) for t in tensors], dim=1)
