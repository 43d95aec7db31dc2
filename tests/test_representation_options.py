"""F-DRL+ representation options (issue 28, 3a-3b): output norms, the EMA target, eq 6-8 shaping E_theta, InfoNCE.

Hand-computed cases of each piece, then the pieces in ``ClientStack``, the ``local`` baseline, the encoder file, and
a real federated run (killed and resumed: the EMA target is checkpointed, never sent). Off under ``--preset paper``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from fdrl.config import CollectSection, RepresentationSection, load_config
from fdrl.data import collect_episodes, episodes_to_transitions
from fdrl.errors import ConfigError, DataError
from fdrl.federation.stage import pretrain_encoders
from fdrl.io import load_metadata, read_json
from fdrl.representation.dynamics import state_action_losses, wrong_action_chance, wrong_action_infonce
from fdrl.representation.local_training import ClientStack, cycle_powers, derangement, epoch_plan
from fdrl.representation.model import (
    LAYER_NORM_EPS,
    LOSS_TERMS,
    LossBatch,
    StackedRepresentation,
    load_representation,
    normalise_output,
    save_representation,
)
from fdrl.rl.buffer import Batch
from fdrl.rl.embeddings import standardise_embeddings
from fdrl.rl.local import RepresentationBatch, loss_batch, representation_loss
from tests.test_federation_engines import TASKS, StopAfter, data_dir, encoder_files, make_run, round_files  # noqa: F401

CFG = RepresentationSection(batch_size=32, fingerprint_batches=3, fingerprint_batch_size=16)
PLUS = dataclasses.replace(CFG, output_norm="avg_l1", dynamics_target="ema", target_ema_tau=0.25,
                           dynamics_shapes_encoder=True, wrong_action_form="infonce", wrong_action_count=3)


@pytest.fixture(scope="module")
def reach():
    """Training transitions of reach-v3: 3 episodes (random and noisy expert) of 100 steps."""
    torch.set_num_threads(1)
    episodes = collect_episodes("reach-v3", CollectSection(random_episodes=2, expert_episodes=1), 0, episode_steps=100)
    return episodes_to_transitions(episodes, [0, 1, 2])


def generators(n: int) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(k) for k in range(n)]


# ----------------------------------------------------------------------------- by hand


def test_avg_l1_norm_by_hand():
    x = torch.tensor([[1.0, -3.0], [0.0, 0.0], [2e-9, 0.0]])
    # mean |x| = 2 -> x / 2; zeros stay zeros (the clamp at 1e-8, as TD7); 2e-9 / max(1e-9, 1e-8)
    expected = torch.tensor([[0.5, -1.5], [0.0, 0.0], [0.2, 0.0]])
    torch.testing.assert_close(normalise_output(x, "avg_l1"), expected, rtol=1e-6, atol=0)
    assert torch.equal(normalise_output(x, "none"), x)


def test_layer_norm_by_hand():
    x = torch.tensor([[1.0, 3.0], [5.0, 5.0]])
    scale = 1.0 / math.sqrt(1.0 + LAYER_NORM_EPS)  # mean 2, biased var 1; a constant row is all zeros
    torch.testing.assert_close(normalise_output(x, "layer_norm"), torch.tensor([[-scale, scale], [0.0, 0.0]]))


def test_infonce_by_hand_and_its_chance_level():
    z_next = torch.tensor([[1.0, 0.0]])
    z_pred = torch.tensor([[2.0, 0.0]])  # cos 1
    wrong = [torch.tensor([[0.0, 3.0]]), torch.tensor([[-1.0, 0.0]])]  # cos 0, cos -1
    t = 0.5  # logits 2, 0, -2
    expected = math.log(math.exp(2) + 1 + math.exp(-2)) - 2
    assert wrong_action_infonce(z_pred, wrong, z_next, t).item() == pytest.approx(expected, rel=1e-6)
    same = [z_pred.clone(), z_pred.clone()]
    assert wrong_action_infonce(z_pred, same, z_next, t).item() == pytest.approx(math.log(3), rel=1e-6)
    cfg = dataclasses.replace(CFG, wrong_action_form="infonce", wrong_action_count=2, contrastive_temperature=t)
    terms = state_action_losses(torch.zeros(1, 2), z_pred, wrong, z_next, cfg)
    assert terms["wrong_action"].item() == pytest.approx(expected, rel=1e-6)
    assert terms["state_action_total"].item() == pytest.approx(1.0 + expected, rel=1e-6)  # eq 6: ||(1,0)-(2,0)||^2
    # displacement cosines: every vector minus z(s) = (1, 0): z_next - z = 0 has cosine 0 with all -> chance ln 3
    displaced = state_action_losses(torch.tensor([[1.0, 0.0]]), z_pred, wrong, z_next,
                                    dataclasses.replace(cfg, wrong_action_cosine="displacement"))
    assert displaced["wrong_action"].item() == pytest.approx(math.log(3), rel=1e-6)


def test_wrong_action_chance_levels():
    assert wrong_action_chance(CFG) == pytest.approx(math.log(2), abs=3e-6)  # -log(1/2 + 1e-6)
    assert wrong_action_chance(dataclasses.replace(CFG, wrong_action_form="infonce", wrong_action_count=7)) == \
        pytest.approx(math.log(8))


def test_powers_of_the_step_cycle_are_k_distinct_wrong_rows():
    cycle = derangement(16, np.random.default_rng(3))
    powers = np.stack(cycle_powers(cycle, 7))  # [7, 16]
    for i in range(16):
        rows = powers[:, i]
        assert len(set(rows.tolist())) == 7 and i not in rows
    assert np.array_equal(powers[1], cycle[cycle])


def test_paper_preset_and_defaults_keep_every_option_off():
    for rep in (load_config("paper").representation, RepresentationSection()):
        assert (rep.output_norm, rep.dynamics_target, rep.dynamics_shapes_encoder, rep.wrong_action_form) == \
            ("none", "online", False, "paper")


def test_too_many_wrong_actions_is_a_one_line_error():
    with pytest.raises(ConfigError, match="wrong_action_count=128 needs fewer"):
        load_config("smoke", ["representation.wrong_action_form=infonce", "representation.wrong_action_count=128"])


# ----------------------------------------------------------------------------- in the representation object


def _scaled(cfg: RepresentationSection, n: int = 2) -> StackedRepresentation:
    """A representation whose raw outputs are ~1000x PyTorch's init scale (the study's embedding scale)."""
    rep = StackedRepresentation(generators(n), cfg)
    with torch.no_grad():
        for net in (rep.encoder, rep.dynamics):
            net.linears[-1].weight.mul_(1000.0)
    rep.reset_target()
    return rep


@pytest.mark.parametrize("norm", ["avg_l1", "layer_norm"])
def test_output_norm_bounds_z_and_z_sa_and_travels_in_the_file(tmp_path, norm):
    rep = _scaled(dataclasses.replace(CFG, output_norm=norm))
    obs, act = torch.randn(2, 8, 39), torch.rand(2, 8, 4) * 2 - 1
    z = rep.z(obs)
    z_sa = rep.z_sa(z, act)
    for x in (z, z_sa):
        if norm == "avg_l1":
            torch.testing.assert_close(x.abs().mean(-1), torch.ones(2, 8))
        else:
            torch.testing.assert_close(x.mean(-1), torch.zeros(2, 8), atol=1e-5, rtol=0)
    save_representation(tmp_path / "enc.safetensors", rep, 1)
    assert load_metadata(tmp_path / "enc.safetensors") == {
        "architecture": f'{{"dynamics_form": "paper", "output_norm": "{norm}"}}'}
    loaded = load_representation([tmp_path / "enc.safetensors"])
    assert torch.equal(loaded.z(obs[1:]), z[1:]) and torch.equal(loaded.z_sa(z[1:], act[1:]), z_sa[1:])
    with pytest.raises(ConfigError, match="output_norm"):
        standardise_embeddings(loaded, [None])
    paper = StackedRepresentation(generators(1), CFG)
    save_representation(tmp_path / "paper.safetensors", paper)
    assert load_metadata(tmp_path / "paper.safetensors") == {"dynamics_form": "paper"}  # earlier files' bytes


def test_files_of_one_stack_must_share_the_output_norm(tmp_path):
    for name, norm in (("a", "none"), ("b", "avg_l1")):
        save_representation(tmp_path / f"{name}.safetensors",
                            StackedRepresentation(generators(1), dataclasses.replace(CFG, output_norm=norm)))
    with pytest.raises(DataError, match="architecture differs"):
        load_representation([tmp_path / "a.safetensors", tmp_path / "b.safetensors"])


def _batch(rep: StackedRepresentation, cfg: RepresentationSection, rng: np.random.Generator, b: int = 32,
           count: int = 1) -> LossBatch:
    n = len(rep)
    states = torch.as_tensor(rng.normal(size=(n, 4 * b, 39)), dtype=torch.float32)
    actions = torch.as_tensor(rng.uniform(-1, 1, (n, (2 + count) * b, 4)), dtype=torch.float32)
    return LossBatch(states, actions, torch.as_tensor(rng.normal(size=(n, 2 * b)), dtype=torch.float32))


def test_infonce_in_losses_uses_every_wrong_block():
    cfg = dataclasses.replace(CFG, wrong_action_form="infonce", wrong_action_count=3)
    rep = StackedRepresentation(generators(2), cfg)
    batch = _batch(rep, cfg, np.random.default_rng(0), count=3)
    terms = rep.losses(batch, cfg)
    assert list(terms) == list(LOSS_TERMS) and terms["wrong_action"].shape == (2,)
    b = 32
    z = rep.z(batch.states[:, :b])
    z_next = rep.z(batch.states[:, b:2 * b])
    preds = [rep.z_sa(z, batch.actions[:, k * b:(k + 1) * b]) for k in (0, 2, 3, 4)]
    expected = wrong_action_infonce(preds[0], preds[1:], z_next, cfg.contrastive_temperature)
    torch.testing.assert_close(terms["wrong_action"], expected)
    unfused = rep.losses(batch, cfg, fused=False)
    torch.testing.assert_close(unfused["wrong_action"], expected)


def _encoder_grads(rep: StackedRepresentation, loss: torch.Tensor) -> list[torch.Tensor | None]:
    return list(torch.autograd.grad(loss.sum(), list(rep.encoder.parameters()), allow_unused=True))


def test_dynamics_shapes_encoder_sends_eq_6_8_to_e_theta_through_z_s_only():
    rng = np.random.default_rng(1)
    off = StackedRepresentation(generators(1), CFG)
    batch = _batch(off, CFG, rng)
    assert all(g is None for g in _encoder_grads(off, off.losses(batch, CFG)["state_action_total"]))
    cfg = dataclasses.replace(CFG, dynamics_shapes_encoder=True)
    on = StackedRepresentation(generators(1), cfg)
    ours = _encoder_grads(on, on.losses(batch, cfg)["state_action_total"])
    # by hand: F_phi on z(s) with its graph, against z(s') computed without one
    b = 32
    z_s = on.z(batch.states[:, :b])
    with torch.no_grad():
        z_target = on.z(batch.states[:, b:2 * b])
    z_pred, z_wrong = on.z_sa(z_s, batch.actions[:, :b]), on.z_sa(z_s, batch.actions[:, 2 * b:])
    theirs = _encoder_grads(on, state_action_losses(z_s, z_pred, z_wrong, z_target, cfg)["state_action_total"])
    assert all(g is not None and float(g.abs().max()) > 0 for g in ours)
    for mine, ref in zip(ours, theirs, strict=True):
        torch.testing.assert_close(mine, ref)


def test_ema_target_gives_z_next_and_moves_by_tau_after_each_step(reach):
    cfg = dataclasses.replace(CFG, dynamics_target="ema", target_ema_tau=0.25)
    data = reach.take(np.arange(cfg.batch_size))  # one step per epoch
    stack = ClientStack.create(cfg, [4])
    before = [p.clone() for p in stack.params[:6]]
    assert all(torch.equal(t, p) for t, p in zip(stack.target, before, strict=True))  # starts as E_theta's copy
    stack.train_round([data], 1, [0])
    after = stack.params[:6]
    for t, b, a in zip(stack.target, before, after, strict=True):
        assert not torch.equal(a, b)
        assert torch.equal(t, torch.lerp(b, a, 0.25))
    # tau 0: the target stays E_theta^0, and eq 6's target is its z(s'), not the current encoder's
    frozen = ClientStack.create(dataclasses.replace(cfg, target_ema_tau=0.0), [4])
    frozen.train_round([reach], 2, [0])
    assert all(torch.equal(t, b) for t, b in zip(frozen.target, before, strict=True))
    obs = torch.as_tensor(reach.next_observations[None, :5])
    rep = frozen.representation
    assert torch.equal(rep.target_z(obs), StackedRepresentation.from_seeds([4], cfg).z(obs))
    assert not torch.equal(rep.target_z(obs), rep.z(obs))


def test_ema_target_is_client_state_that_round_trips_and_is_never_a_shared_parameter(reach):
    first = ClientStack.create(PLUS, [4, 5])
    first.train_round([reach, reach], 1, [40, 41])
    state = first.state_arrays(1)
    assert sorted(k for k in state if k.startswith("target_encoder.")) == \
        [f"target_encoder.net.{i}.{p}" for i in (0, 2, 4) for p in ("bias", "weight")]
    assert not any(k.startswith("target") for k in first.get_params(1))  # what a client can send
    second = ClientStack.create(PLUS, [99])
    second.load_state_arrays(0, state)
    assert first.train_round([reach, reach], 1, [42, 43])[1] == second.train_round([reach], 1, [43])[0]
    again = first.state_arrays(1)
    assert all(np.array_equal(again[k], v) for k, v in second.state_arrays(0).items())
    with pytest.raises(DataError, match="target_encoder"):
        ClientStack.create(PLUS, [1]).load_state_arrays(0, {k: v for k, v in state.items()
                                                              if not k.startswith("target")})


def test_every_option_together_trains_each_client_like_a_lone_client(reach):
    data = [reach, reach.take(np.arange(50, 250))]
    stack = ClientStack.create(PLUS, [11, 12])
    history = stack.train_round(data, 2, [11, 12])
    alone = ClientStack.create(PLUS, [12])
    assert alone.train_round([data[1]], 2, [12])[0] == history[1]
    assert all(np.array_equal(alone.state_arrays(0)[k], v) for k, v in stack.state_arrays(1).items())
    assert set(history[0][0]) == set(LOSS_TERMS) and all(np.isfinite(list(history[0][-1].values())))
    z = stack.member(0).z(torch.as_tensor(reach.observations[None, :10]))
    torch.testing.assert_close(z.abs().mean(-1), torch.ones(1, 10))


def test_epoch_indices_hold_k_wrong_actions_from_the_cycle_powers(reach):
    stack = ClientStack.create(PLUS, [1])
    plan = epoch_plan(len(reach), PLUS.batch_size, np.random.default_rng(0), PLUS.pair_sampling)
    _, actions, _, offsets = stack._client_tables([reach])
    indices, _ = stack._epoch_indices([plan], offsets, len(actions))
    b = PLUS.batch_size
    a_idx = indices[1][0, 0].numpy()  # step 0, client 0
    assert a_idx.shape == ((2 + 3) * b,)
    for k, power in enumerate(cycle_powers(plan.wrong[0], 3)):
        assert np.array_equal(a_idx[(2 + k) * b:(3 + k) * b], plan.first[0][power])


# ----------------------------------------------------------------------------- the local baseline


def test_local_loss_batch_and_lazy_ema_step():
    rng = np.random.default_rng(2)
    rep = StackedRepresentation(generators(2), PLUS)

    def part() -> Batch:
        return Batch(*(torch.as_tensor(rng.normal(size=shape), dtype=torch.float32)
                       for shape in ((2, 32, 39), (2, 32, 4), (2, 32), (2, 32, 39), (2, 32))))

    wrong = torch.as_tensor(np.stack([derangement(32, rng) for _ in range(2)]))
    batch = RepresentationBatch(part(), part(), wrong)
    lb = loss_batch(batch, 3)
    second = torch.gather(wrong, 1, wrong)
    torch.testing.assert_close(lb.actions[:, 3 * 32:4 * 32], torch.gather(
        batch.first.actions, 1, second[..., None].expand(-1, -1, 4)))
    with torch.no_grad():
        rep.encoder.linears[0].bias.add_(1.0)  # as an optimiser step would
    before = [t.clone() for t in rep.target_encoder.parameters()]
    total, terms = representation_loss(rep, PLUS, batch)
    for t, b, p in zip(rep.target_encoder.parameters(), before, rep.encoder.parameters(), strict=True):
        assert torch.equal(t, torch.lerp(b, p.detach(), 0.25))
    assert total.shape == (2,) and "representation_wrong_action" in terms
    assert any(k.startswith("target_encoder.") for k in rep.state_dict())  # so in local's TD3 checkpoint


# ----------------------------------------------------------------------------- a federated run


OPTIONS = ["representation.output_norm=avg_l1", "representation.dynamics_target=ema",
           "representation.dynamics_shapes_encoder=true", "representation.wrong_action_form=infonce",
           "representation.wrong_action_count=3"]


def test_a_federated_run_with_every_option_resumes_to_the_uninterrupted_result(data_dir, tmp_path):  # noqa: F811
    config, whole = make_run(data_dir, tmp_path / "whole", *OPTIONS)
    assert pretrain_encoders(config, whole, "fdrl")
    config, killed = make_run(data_dir, tmp_path / "killed", *OPTIONS)
    with pytest.raises(KeyboardInterrupt):
        pretrain_encoders(config, killed, "fdrl", StopAfter(1))
    assert pretrain_encoders(config, killed, "fdrl")
    assert round_files(killed, "fdrl") == round_files(whole, "fdrl")
    assert encoder_files(killed, "fdrl") == encoder_files(whole, "fdrl")
    log = read_json(whole.rounds("fdrl") / "round_0002.json")
    for task in TASKS:  # every loss term of every epoch is logged per round
        assert all(set(epoch) == set(LOSS_TERMS) for epoch in log["losses"][task])
    assert "avg_l1" in load_metadata(whole.encoder("fdrl", TASKS[0]))["architecture"]
    rep = load_representation([whole.encoder("fdrl", t) for t in TASKS])
    assert rep.target_encoder is None  # the target is training state, not exported
