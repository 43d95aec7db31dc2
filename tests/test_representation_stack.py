"""ClientStack: N clients in one batched step are bit for bit N lone clients; state, export, errors.

Real MetaWorld data (reach-v3, 4 episodes of 100 steps), small batches so that each test runs in seconds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fdrl.config import CollectSection, RepresentationSection
from fdrl.data import collect_episodes, episodes_to_transitions
from fdrl.errors import DataError, TrainingError
from fdrl.representation.local_training import ClientStack, epoch_plan
from fdrl.representation.model import LOSS_TERMS, LossBatch
from fdrl.representation.step import AdamState, masked_adam, step_gradients
from tests.representation_reference import (
    build_networks,
    load_modules,
    make_optimizer,
    module_losses,
    to_modules,
    train_modules_epoch,
)

CFG = RepresentationSection(batch_size=32, fingerprint_batches=3, fingerprint_batch_size=16)


@pytest.fixture(scope="module")
def reach():
    """(train, validation) transitions of reach-v3: 3 + 1 episodes (random and noisy expert) of 100 steps."""
    torch.set_num_threads(1)
    episodes = collect_episodes("reach-v3", CollectSection(random_episodes=2, expert_episodes=2), 0, episode_steps=100)
    return episodes_to_transitions(episodes, [0, 1, 2]), episodes_to_transitions(episodes, [3])


def client_data(train):
    """Three clients with different dataset sizes (9, 6 and 4 batches of 32 per epoch)."""
    return [train, train.take(np.arange(50, 250)), train.take(np.arange(140, 280))]


def assert_same_state(a: dict[str, np.ndarray], b: dict[str, np.ndarray]):
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key


VARIANTS = {
    "paper": CFG,
    "options": dataclasses.replace(CFG, pair_sampling="permutation", causality_variant="reward_masked",
                                   dynamics_form="residual", observation_std_floor=0.01,
                                   wrong_action_cosine="displacement"),
}


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_stack_is_bitwise_identical_to_lone_clients(reach, variant):
    cfg = VARIANTS[variant]
    train, validation = reach
    data, seeds = client_data(train), [11, 12, 13]
    stack = ClientStack.create(cfg, seeds)
    history = stack.train_round(data, 2, seeds)
    summaries = stack.summaries([validation] * 3, seeds)
    diagnostics = stack.validation_diagnostics([validation] * 3, seeds)
    for i in range(3):
        alone = ClientStack.create(cfg, [seeds[i]])
        assert alone.train_round([data[i]], 2, [seeds[i]])[0] == history[i]
        assert_same_state(alone.state_arrays(0), stack.state_arrays(i))
        assert np.array_equal(alone.summaries([validation], [seeds[i]])[0], summaries[i])
        assert alone.validation_diagnostics([validation], [seeds[i]])[0] == diagnostics[i]
    assert [len(h) for h in history] == [2, 2, 2]
    assert stack.state_arrays(0)["adam.step"][0] == 2 * 9 and stack.state_arrays(2)["adam.step"][0] == 2 * 4
    assert not np.array_equal(stack.get_params(0)["encoder.net.0.weight"], stack.get_params(1)["encoder.net.0.weight"])


def test_create_initialises_each_client_like_a_lone_seeded_client():
    stack = ClientStack.create(CFG, [3, 5])
    assert_same_state(stack.get_params(1), ClientStack.create(CFG, [5]).get_params(0))
    torch.manual_seed(5)
    encoder, dynamics = build_networks(CFG)
    assert np.array_equal(stack.get_params(1)["encoder.net.2.weight"], encoder.net[2].weight.detach().numpy())
    assert np.array_equal(stack.get_params(1)["dynamics.net.4.bias"], dynamics.net[4].bias.detach().numpy())
    names = list(stack.get_params(0))
    assert names[0] == "encoder.net.0.weight" and names[-1] == "dynamics.net.4.bias" and len(names) == 12


@pytest.mark.parametrize("wrong_action_cosine", ["absolute", "displacement"])
def test_stack_step_matches_the_plain_module_reference(reach, wrong_action_cosine):
    """Batched losses and gradients (stacked layers) == nn.Module + autograd on the same batch (to float rounding)."""
    train, _ = reach
    cfg = dataclasses.replace(CFG, wrong_action_cosine=wrong_action_cosine)
    stack = ClientStack.create(cfg, [7])
    torch.manual_seed(7)
    encoder, dynamics = build_networks(CFG)
    plan = epoch_plan(len(train), CFG.batch_size, np.random.default_rng(0), CFG.pair_sampling)
    states, actions, rewards, offsets = stack._client_tables([train])
    indices, _ = stack._epoch_indices([plan], offsets, len(actions))
    batch = [table[idx[0].reshape(-1)].view(1, idx.shape[2], *table.shape[1:])
             for table, idx in zip((states, actions, rewards), indices, strict=True)]
    our_grads, ours = step_gradients(stack.representation, stack.params, LossBatch(*batch), cfg)
    theirs = module_losses(encoder, dynamics, train, plan.first[0], plan.second[0], plan.wrong[0], cfg)
    for k, key in enumerate(LOSS_TERMS):
        assert ours[0, k].item() == pytest.approx(theirs[key].item(), rel=1e-5), key
    params = [*encoder.parameters(), *dynamics.parameters()]
    their_grads = torch.autograd.grad(theirs["state_total"] + theirs["state_action_total"], params)
    for part in (slice(0, 6), slice(6, 12)):  # E_theta, F_phi; a bias whose true gradient is 0 holds only rounding
        scale = max(float(g.abs().max()) for g in their_grads[part])
        for mine, ref in zip(our_grads[part], their_grads[part], strict=True):
            torch.testing.assert_close(mine[0], ref, rtol=1e-4, atol=1e-5 * scale)


def test_adam_step_matches_torch_adam_and_masked_rows_stay_put():
    torch.manual_seed(0)
    start = torch.randn(2, 5, 10)
    params = [start.clone()]
    state = AdamState.zeros(params)
    reference = torch.nn.Parameter(start[0].clone())
    optimizer = torch.optim.Adam([reference], lr=1e-2)
    for step in range(5):
        grad = torch.randn(2, 5, 10) * 10.0 ** (-step)
        mask = np.array([True, False])
        masked_adam(params, [grad], state.exp_avg, state.exp_avg_sq, *state.scalars(1e-2, mask, "cpu"),
                    torch.as_tensor(mask), state.betas, state.eps)
        reference.grad = grad[0].clone()
        optimizer.step()
        torch.testing.assert_close(params[0][0], reference.detach(), rtol=1e-6, atol=1e-7)
    assert torch.equal(params[0][1], start[1]) and state.steps.tolist() == [5, 0]
    assert torch.equal(state.exp_avg[0][1], torch.zeros(5, 10))


def test_stack_of_one_tracks_the_module_reference_over_epochs(reach):
    """Whole epochs: ours and nn.Module + torch.optim.Adam stay close (Adam amplifies rounding of tiny grads)."""
    train, _ = reach
    stack = ClientStack.create(CFG, [7])
    torch.manual_seed(7)
    encoder, dynamics = build_networks(CFG)
    optimizer = make_optimizer(encoder, dynamics, CFG)
    history = stack.train_round([train], 2, [21])[0]
    rng = np.random.default_rng(21)
    reference = [train_modules_epoch(encoder, dynamics, optimizer, train,
                                     epoch_plan(len(train), CFG.batch_size, rng, CFG.pair_sampling), CFG)
                 for _ in range(2)]
    for ours, theirs in zip(history, reference, strict=True):
        for key in ("state_total", "variance", "causality", "dynamics", "wrong_action"):
            assert ours[key] == pytest.approx(theirs[key], rel=2e-3), key
    params = stack.get_params(0)
    for key, value in encoder.state_dict().items():
        if key.startswith("net."):
            np.testing.assert_allclose(params[f"encoder.{key}"], value.numpy(), atol=20 * CFG.learning_rate)


def test_dynamics_losses_give_theta_no_gradient(reach):
    train, _ = reach
    encoder, dynamics = build_networks(CFG)
    rows = np.arange(32)
    losses = module_losses(encoder, dynamics, train, rows, rows + 40, np.roll(rows, 1), CFG)
    grads = torch.autograd.grad(losses["state_action_total"], [*encoder.parameters(), *dynamics.parameters()],
                                allow_unused=True)
    assert all(g is None for g in grads[:6]) and all(g is not None for g in grads[6:])
    # the same through the stack: with every state weight 0, a round leaves theta exactly as it was
    frozen = dataclasses.replace(CFG, weight_temporal=0.0, weight_proportionality=0.0, weight_repeatability=0.0,
                                 weight_causality=0.0, weight_variance=0.0)
    stack = ClientStack.create(frozen, [1])
    before = stack.get_params(0)
    stack.train_round([train], 1, [1])
    after = stack.get_params(0)
    assert all(np.array_equal(before[k], after[k]) for k in before if k.startswith("encoder."))
    assert not any(np.array_equal(before[k], after[k]) for k in before if k.endswith("weight") and "dynamics" in k)


def test_state_arrays_round_trip_continues_identically(reach):
    train, _ = reach
    first = ClientStack.create(CFG, [4])
    first.train_round([train], 1, [40])
    second = ClientStack.create(CFG, [99])
    second.load_state_arrays(0, first.state_arrays(0))
    assert first.train_round([train], 1, [41]) == second.train_round([train], 1, [41])
    assert_same_state(first.state_arrays(0), second.state_arrays(0))


def test_set_params_accepts_a_partial_dict_and_rejects_unknown_names():
    stack = ClientStack.create(CFG, [0, 1])
    encoder_only = {k: v for k, v in stack.get_params(1).items() if k.startswith("encoder.")}
    stack.set_params(0, encoder_only)
    assert_same_state({k: stack.get_params(0)[k] for k in encoder_only}, encoder_only)
    dynamics_weight = "dynamics.net.0.weight"
    assert not np.array_equal(stack.get_params(0)[dynamics_weight], stack.get_params(1)[dynamics_weight])
    with pytest.raises(DataError, match="unknown representation parameter"):
        stack.set_params(0, {"encoder.net.9.weight": np.zeros(3)})
    with pytest.raises(DataError, match="shape"):
        stack.set_params(0, {"encoder.net.0.weight": np.zeros((2, 2))})


@pytest.mark.parametrize("form", ["paper", "residual"])
def test_export_round_trips_through_the_encoder_file(reach, tmp_path, form):
    train, _ = reach
    cfg = dataclasses.replace(CFG, dynamics_form=form, observation_std_floor=0.05)
    stack = ClientStack.create(cfg, [2, 3])
    stack.train_round([train, train], 1, [5, 6])
    stack.export(1, tmp_path / "enc.safetensors")
    encoder, dynamics = load_modules(tmp_path / "enc.safetensors")
    ref_encoder, ref_dynamics = to_modules(stack.representation, 1)
    obs, act = torch.as_tensor(train.observations[:8]), torch.as_tensor(train.actions[:8])
    with torch.no_grad():
        assert torch.equal(encoder(obs), ref_encoder(obs))
        assert torch.equal(dynamics(encoder(obs), act), ref_dynamics(ref_encoder(obs), act))
    assert dynamics.form == form and not torch.equal(encoder.obs_std, torch.ones(39))


def test_user_errors_are_one_line(reach):
    train, _ = reach
    stack = ClientStack.create(CFG, [0])
    with pytest.raises(DataError, match="fewer than representation.batch_size"):
        stack.train_round([train.take(np.arange(10))], 1, [0])
    broken = train.take(np.arange(64))
    broken.observations = broken.observations.copy()
    broken.observations[3, 0] = np.nan
    with pytest.raises(TrainingError, match="client 0, epoch 0"):
        stack.train_round([broken], 1, [0])


def test_results_do_not_depend_on_the_thread_count(reach):
    """A Flower client process may run with another torch thread count than the embedded runner."""
    train, _ = reach
    data, seeds = client_data(train), [5, 6, 7]
    results = {}
    threads = torch.get_num_threads()
    try:
        for count in (1, 2):
            torch.set_num_threads(count)
            stack = ClientStack.create(CFG, seeds)
            results[count] = (stack.train_round(data, 1, seeds), stack.state_arrays(2))
    finally:
        torch.set_num_threads(threads)
    assert results[1][0] == results[2][0]
    assert_same_state(results[1][1], results[2][1])
