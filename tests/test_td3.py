"""TD3 math and update rules of the batched agents: hand-computed targets, Polyak, policy delay, frozen encoders."""

from __future__ import annotations

import copy

import pytest
import torch

from fdrl.config import RepresentationSection, RLSection
from fdrl.errors import DataError
from fdrl.nn.stacked import StackedMLP
from fdrl.rl.buffer import Batch
from fdrl.rl.embeddings import load_frozen
from fdrl.rl.networks import TwinCritic, agent_generators
from fdrl.rl.td3 import BatchedTD3, polyak_update, smoothed_target_action, td3_target

torch.set_num_threads(1)

SMALL = RLSection(hidden=[16, 16], batch_size=8, learning_rate=1e-2)


def _batch(K: int, B: int = 8, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(K, B, 39, generator=g), torch.rand(K, B, 4, generator=g) * 2 - 1,
                 torch.randn(K, B, generator=g), torch.randn(K, B, 39, generator=g), torch.zeros(K, B))


def _params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _changed(before: list[torch.Tensor], module: torch.nn.Module) -> bool:
    return any(not torch.equal(b, p) for b, p in zip(before, module.parameters(), strict=True))


def test_td3_target_on_a_hand_made_batch():
    rewards = torch.tensor([[1.0, 2.0, -1.0]])
    dones = torch.tensor([[0.0, 1.0, 0.0]])
    q1 = torch.tensor([[10.0, 5.0, 3.0]])
    q2 = torch.tensor([[8.0, 7.0, 4.0]])
    y = td3_target(rewards, dones, q1, q2, gamma=0.9)
    # 1 + 0.9 * min(10, 8); terminal: 2; -1 + 0.9 * min(3, 4)
    assert torch.allclose(y, torch.tensor([[8.2, 2.0, 1.7]]))


def test_smoothed_target_action_clips_noise_then_action():
    a = torch.tensor([0.5, 0.9, -0.2, 0.0])
    noise = torch.tensor([0.7, 0.3, -0.1, -2.0])
    out = smoothed_target_action(a, noise, noise_clip=0.5)
    # noise clipped to [0.5, 0.3, -0.1, -0.5]; sums 1.0, 1.2 -> 1, -0.3, -0.5
    assert torch.allclose(out, torch.tensor([1.0, 1.0, -0.3, -0.5]))


def test_polyak_update_moves_targets_by_tau():
    source = [torch.ones(3), torch.full((2,), 2.0)]
    target = [torch.zeros(3), torch.zeros(2)]
    polyak_update(source, target, tau=0.005)
    assert torch.allclose(target[0], torch.full((3,), 0.005)) and torch.allclose(target[1], torch.full((2,), 0.01))
    polyak_update(source, target, tau=0.005)
    assert torch.allclose(target[0], torch.full((3,), 0.005 + 0.995 * 0.005))


def test_stacked_mlp_equals_per_agent_linear_layers():
    gens = agent_generators([3, 4], 1)
    mlp = StackedMLP.seeded(gens, [5, 7, 2], "tanh")
    x = torch.randn(2, 6, 5)
    for k in range(2):  # member k is nn.Linear's layout and names
        member = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.ReLU(), torch.nn.Linear(7, 2))
        member.load_state_dict({name.removeprefix("net."): v for name, v in mlp.member_state(k).items()})
        assert torch.allclose(mlp(x)[k], torch.tanh(member(x[k])), atol=1e-6)
    # agent 4's weights do not depend on which other agents share the stack
    alone = StackedMLP.seeded(agent_generators([4], 1), [5, 7, 2], "tanh")
    assert torch.equal(alone.linears[0].weight[0], mlp.linears[0].weight[1])


def test_fused_twin_critic_equals_two_separate_critics():
    critic = TwinCritic(agent_generators([1, 2], 2), agent_generators([1, 2], 3), 6, [8, 8])
    q1_alone = StackedMLP.seeded(agent_generators([1, 2], 2), [6, 8, 8, 1])
    q2_alone = StackedMLP.seeded(agent_generators([1, 2], 3), [6, 8, 8, 1])
    s, a = torch.randn(2, 5, 4), torch.randn(2, 5, 2)
    x = torch.cat([s, a], dim=-1)
    q1, q2 = critic(s, a)
    assert torch.allclose(q1, q1_alone(x).squeeze(-1), atol=1e-6)
    assert torch.allclose(q2, q2_alone(x).squeeze(-1), atol=1e-6)
    assert torch.allclose(critic.q1(s, a), q1, atol=1e-6)


def test_policy_delay_updates_actor_and_targets_every_second_call():
    td3 = BatchedTD3([0, 1], SMALL, None, "cpu")
    actor, critic, actor_t, critic_t = (_params(m) for m in (td3.actor, td3.critic, td3.actor_target,
                                                             td3.critic_target))
    losses = td3.update(_batch(2), torch.zeros(2, 8, 4))
    assert _changed(critic, td3.critic)
    assert not _changed(actor, td3.actor) and not _changed(actor_t, td3.actor_target)
    assert not _changed(critic_t, td3.critic_target) and "actor_loss" not in losses
    losses = td3.update(_batch(2, seed=1), torch.zeros(2, 8, 4))
    assert _changed(actor, td3.actor) and _changed(actor_t, td3.actor_target) and _changed(critic_t, td3.critic_target)
    assert losses["actor_loss"].shape == (2,) and losses["critic_loss"].shape == (2,)


def test_targets_follow_polyak_of_the_online_networks():
    td3 = BatchedTD3([0], SMALL, None, "cpu")
    target_before = _params(td3.critic_target)
    td3.update(_batch(1), torch.zeros(1, 8, 4))
    td3.update(_batch(1, seed=1), torch.zeros(1, 8, 4))
    for before, online, target in zip(target_before, td3.critic.parameters(), td3.critic_target.parameters(),
                                      strict=True):
        assert torch.allclose(target, 0.995 * before + 0.005 * online.detach(), atol=1e-7)


@pytest.fixture
def encoder_files(tmp_path):
    from tests.representation_reference import build_networks, save_modules

    cfg = RepresentationSection(encoder_hidden=[8, 8], dynamics_hidden=[8, 8], latent_dim=4)
    paths = []
    for k in range(2):
        torch.manual_seed(k)
        encoder, dynamics = build_networks(cfg)
        encoder.obs_mean.fill_(0.1 * k)
        save_modules(tmp_path / f"enc{k}.safetensors", encoder, dynamics)
        paths.append(tmp_path / f"enc{k}.safetensors")
    return paths


def test_stacked_frozen_encoders_equal_the_files_modules(encoder_files):
    from tests.representation_reference import load_modules

    rep = load_frozen(encoder_files)
    obs, a = torch.randn(2, 5, 39), torch.rand(2, 5, 4)
    z = rep.z(obs)
    for k, path in enumerate(encoder_files):
        encoder, dynamics = load_modules(path)
        assert torch.allclose(z[k], encoder(obs[k]), atol=1e-6)
        assert torch.allclose(rep.z_sa(z, a)[k], dynamics(encoder(obs[k]), a[k]), atol=1e-6)


def test_frozen_encoders_unchanged_while_actor_gradient_flows_through_dynamics(encoder_files):
    rep = load_frozen(encoder_files)
    before = copy.deepcopy(rep.state_dict())
    td3 = BatchedTD3([0, 1], SMALL, rep, "cpu")
    for i in range(4):
        td3.update(_batch(2, seed=i), torch.zeros(2, 8, 4))
    assert all(torch.equal(before[k], v) for k, v in rep.state_dict().items())
    assert not any(p.requires_grad for p in rep.parameters())

    # the critic's only dependence on the action is through z(s, a): the actor's gradient must still be non-zero
    s = _batch(2).observations
    with torch.no_grad():
        td3.critic.net.linears[0].weight[:, :, 39:43].zero_()  # rows of the raw action a in [s, a, z, z_sa]
    z = rep.z(s)
    pi = td3.actor.policy(s, z)
    loss = -td3.critic.q1(s, pi, td3.critic_embeddings(rep, z, pi)).mean(dim=1).sum()
    grads = torch.autograd.grad(loss, list(td3.actor.parameters()))
    assert all(torch.count_nonzero(g) > 0 for g in grads)


def test_adam_checkpoint_holds_every_key_from_the_start_and_a_restored_copy_continues_identically():
    from fdrl.rl.optim import adam_state, load_adam_state, make_adam

    g = torch.Generator().manual_seed(0)
    params = [torch.randn(3, 5, generator=g).requires_grad_(), torch.randn(1, 5, generator=g).requires_grad_()]
    adam = make_adam(params, lr=1e-2)
    assert set(adam_state(adam)) == {f"{i}.{k}" for i in range(2) for k in ("exp_avg", "exp_avg_sq", "step")}
    assert all(float(v.abs().sum()) == 0 for v in adam_state(adam).values())  # zeros, step 0: before any step

    def step(optimizer, tensors, grads):
        for p, grad in zip(tensors, grads, strict=True):
            p.grad = grad.clone()
        optimizer.step()

    for _ in range(3):
        step(adam, params, [torch.randn(p.shape, generator=g) for p in params])
    assert float(adam_state(adam)["1.step"]) == 3
    copies = [p.detach().clone().requires_grad_() for p in params]
    restored = make_adam(copies, lr=1e-2)
    load_adam_state(restored, {k: v.clone() for k, v in adam_state(adam).items()})  # what a checkpoint gives back
    grads = [torch.randn(p.shape, generator=g) for p in params]
    step(adam, params, grads)
    step(restored, copies, grads)
    assert all(torch.equal(a, b) for a, b in zip(params, copies, strict=True))


def test_bf16_is_autocast_over_fp32_parameters_and_adam():
    """rl.precision = bf16: the parameters, their gradients and Adam's moments stay fp32; the losses are computed
    by bf16 matmuls (they differ from fp32's, by bf16 rounding only)."""
    cfg = RLSection(hidden=[16, 16], batch_size=8, learning_rate=1e-2, precision="bf16")
    bf16, fp32 = BatchedTD3([0, 1], cfg, None, "cpu"), BatchedTD3([0, 1], SMALL, None, "cpu")
    assert bf16.precision == "bf16"
    for i in range(3):  # past an actor and target update
        want, got = fp32.update(_batch(2, seed=10 + i), torch.zeros(2, 8, 4)), bf16.update(_batch(2, seed=10 + i),
                                                                                            torch.zeros(2, 8, 4))
        assert not torch.equal(want["critic_loss"], got["critic_loss"])
        assert torch.allclose(want["critic_loss"], got["critic_loss"], rtol=0.05)
    assert all(v.dtype == torch.float32 for k, v in bf16.state_dict().items() if k != "updates")


def test_precision_auto_follows_the_probe_and_bf16_where_slower_says_so(monkeypatch):
    from fdrl import devices

    for speedup, want in ((0.05, "fp32"), (2.3, "bf16")):
        monkeypatch.setattr(devices, "bf16_speedup", lambda device_type, s=speedup: s)
        assert devices.resolve_precision("auto", torch.device("cpu")) == (want, None)
        assert devices.resolve_precision("fp32", torch.device("cpu")) == ("fp32", None)
    monkeypatch.setattr(devices, "bf16_speedup", lambda device_type: 0.05)
    precision, note = devices.resolve_precision("bf16", torch.device("cpu"))
    assert precision == "bf16" and note.startswith("rl.precision = bf16 is 20.0x slower than fp32 on this cpu")
    assert "\n" not in note and note.endswith("set rl.precision=fp32 or auto")


def test_the_bf16_probe_runs_once_per_process():
    from fdrl.devices import bf16_speedup

    first = bf16_speedup("cpu")
    assert first > 0 and bf16_speedup("cpu") == first and bf16_speedup.cache_info().hits >= 1


def test_actor_preactivation_penalty_adds_lambda_mean_u_squared_and_pulls_u_back():
    s = _batch(2).observations
    plain = BatchedTD3([0, 1], RLSection(hidden=[16, 16], batch_size=8, learning_rate=1e-2,
                                         actor_preactivation_penalty=0.0), None, "cpu")  # TD3 as written
    penalised = BatchedTD3([0, 1], RLSection(hidden=[16, 16], batch_size=8, learning_rate=1e-2,
                                             actor_preactivation_penalty=0.5), None, "cpu")
    u = plain.actor.policy_pre_activation(s, None).detach()
    assert torch.allclose(torch.tanh(u), plain.actor.policy(s, None))
    by_hand = (u ** 2).mean(dim=(1, 2))  # [K]: mean over the batch and the 4 action dimensions

    loss, terms = plain.actor_loss(s, None)
    assert torch.equal(loss, terms["actor_q_loss"]) and torch.allclose(terms["actor_preactivation"], by_hand)
    loss, terms = penalised.actor_loss(s, None)  # same seeds, so the same networks
    assert torch.allclose(loss - terms["actor_q_loss"], 0.5 * by_hand)

    # with the critic's action gradient switched off, only the penalty acts: |u| shrinks with every actor step
    with torch.no_grad():
        penalised.critic.net.linears[0].weight[:, :, 39:43].zero_()
    before = u.abs().mean()
    for _ in range(20):
        loss, _ = penalised.actor_loss(s, None)
        penalised.actor_optimizer.zero_grad()
        loss.sum().backward(inputs=penalised.actor_params)
        penalised.actor_optimizer.step()
    assert penalised.actor.policy_pre_activation(s, None).abs().mean() < 0.5 * before


# ----------------------------------------------------------------------------- local: end-to-end representation


def _local(K: int = 2):
    """A local BatchedTD3 (default representation section: Adam 1e-4, batch 128) and an offline batch for it."""
    import numpy as np

    from fdrl.data import Transitions
    from fdrl.rl.buffer import StackedReplayBuffer
    from fdrl.rl.embeddings import StackedRepresentation
    from fdrl.rl.local import OfflineData

    rep_cfg = RepresentationSection()
    rep = StackedRepresentation(agent_generators(list(range(K)), 4), rep_cfg)
    td3 = BatchedTD3(list(range(K)), SMALL, rep, "cpu", rep_cfg)
    rng = np.random.default_rng(0)
    f32 = np.float32
    tables = [Transitions(rng.standard_normal((n, 39)).astype(f32), rng.uniform(-1, 1, (n, 4)).astype(f32),
                          rng.standard_normal(n).astype(f32), rng.standard_normal((n, 39)).astype(f32),
                          np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, np.int64), np.zeros(n, bool))
              for n in (200, 150)[:K]]
    offline = OfflineData(tables, rep_cfg.batch_size, 0.0)
    replay = StackedReplayBuffer(K, 4, 39, 4, "cpu")
    rngs = [np.random.default_rng(k) for k in range(K)]
    return td3, offline.gather([offline.draw(k, g, 1) for k, g in enumerate(rngs)], replay)


def test_local_td_loss_gradient_reaches_encoder_and_dynamics():
    td3, _ = _local()
    critic_loss, _ = td3.critic_loss(_batch(2), torch.zeros(2, 8, 4))
    grads = torch.autograd.grad(critic_loss.sum(), td3.critic_params + td3.trained_representation)  # TD loss alone
    critic_grads, rep_grads = grads[: len(td3.critic_params)], grads[len(td3.critic_params) :]
    names = [n for n, p in td3.representation.named_parameters() if p.requires_grad]
    assert len(rep_grads) == len(names) and any(n.startswith("encoder.") for n in names)
    assert any(n.startswith("dynamics.") for n in names)
    for name, grad in zip(names, rep_grads, strict=True):
        assert grad.abs().sum() > 0, name  # E_theta (through z(s)) and F_phi (through z(s, a)) both get TD gradient
    assert len(critic_grads) == len(list(td3.critic.parameters()))


def test_local_representation_has_its_own_adam_at_the_representation_learning_rate():
    """The critic Adam steps the critics only (rl.learning_rate); E_theta and F_phi take Adam steps of
    representation.learning_rate = 1e-4 on TD loss + eq 1-8 (Adam's first step moves each weight by ~lr)."""
    td3, offline_batch = _local()
    assert offline_batch.first.observations.shape == (2, 128, 39)  # representation.batch_size rows
    def lr(optimizer):
        return optimizer.param_groups[0]["lr"]

    def params(optimizer):
        return {id(p) for p in optimizer.param_groups[0]["params"]}

    assert lr(td3.representation_optimizer) == RepresentationSection().learning_rate == 1e-4
    assert lr(td3.critic_optimizer) == SMALL.learning_rate
    rep_ids = {id(p) for p in td3.representation.parameters()}
    assert not rep_ids & params(td3.critic_optimizer)
    assert rep_ids == params(td3.representation_optimizer)

    rep_before, critic_before = _params(td3.representation), _params(td3.critic)
    losses = td3.update(_batch(2), torch.zeros(2, 8, 4), offline_batch)
    rep_step = max(float((p - b).abs().max()) for b, p in zip(rep_before, td3.representation.parameters(),
                                                             strict=True))
    critic_step = max(float((p - b).abs().max()) for b, p in zip(critic_before, td3.critic.parameters(), strict=True))
    assert rep_step == pytest.approx(1e-4, rel=1e-3) and critic_step == pytest.approx(SMALL.learning_rate, rel=1e-3)
    assert set(losses) >= {"critic_loss", "representation_loss", "representation_state_total",
                           "representation_state_action_total"}
    assert float(td3.representation_optimizer.state_dict()["state"][0]["step"]) == 1.0
    with pytest.raises(ValueError, match="representation_batch"):
        td3.update(_batch(2), torch.zeros(2, 8, 4))


def test_a_checkpoint_of_the_old_layout_is_refused_with_what_to_do():
    td3 = BatchedTD3([0], SMALL, None, "cpu")
    old = {k.replace(".net.", ".layers."): v for k, v in td3.state_dict().items()}
    with pytest.raises(DataError, match="old \\[K, in, out\\] layout.*delete"):
        td3.load_state_dict(old)


def test_input_layout_sale_puts_the_normalised_projected_state_beside_frozen_z(encoder_files):
    """rl.input_layout = sale for a pretrained method: actor [AvgL1Norm(W s), z(s)], critics [AvgL1Norm(W [s, a]),
    z(s, a), z(s)]; the paper's concat layout has no projection. The frozen encoders stay frozen."""
    from fdrl.rl.networks import avg_l1_norm

    rep = load_frozen(encoder_files)
    before = copy.deepcopy(rep.state_dict())
    concat = BatchedTD3([0, 1], SMALL, rep, "cpu")
    assert concat.actor.projection is None and concat.critic.projection is None
    td3 = BatchedTD3([0, 1], RLSection(hidden=[16, 16], batch_size=8, learning_rate=1e-2, input_layout="sale"), rep,
                     "cpu")
    assert td3.actor.linears[0].weight.shape == (2, 16, 16 + 4)  # [W s (16), z (4)]
    assert td3.critic.net.linears[0].weight.shape == (4, 16, 16 + 8)  # [W [s, a] (16), z_sa (4), z (4)]
    s = _batch(2).observations
    with torch.no_grad():
        w, b = td3.actor.projection.parameters()
        x = torch.cat([avg_l1_norm(torch.baddbmm(b.unsqueeze(1), s, w.transpose(1, 2))), rep.z(s)], dim=-1)
        assert torch.allclose(td3.actor.policy(s, rep.z(s)), td3.actor(x))
    for i in range(4):
        td3.update(_batch(2, seed=i), torch.zeros(2, 8, 4))
    assert all(torch.equal(before[k], v) for k, v in rep.state_dict().items())
    assert "actor.projection.net.0.weight" in td3.state_dict()
