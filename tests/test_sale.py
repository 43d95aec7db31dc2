"""The sale method (TD3 + TD7's SALE, fdrl.rl.sale) against hand-computed cases: AvgL1Norm, the encoder loss, who
gets which gradient, the refresh schedule of the fixed copies and TD7's input layout."""

from __future__ import annotations

import torch

from fdrl.config import load_config
from fdrl.rl.buffer import Batch
from fdrl.rl.encoder_training import refreshes_after
from fdrl.rl.networks import avg_l1_norm
from fdrl.rl.sale import SALE, SaleEncoders, sale_loss
from fdrl.rl.td3 import BatchedTD3

CFG = load_config(None, ["rl.hidden=16,16", "rl.batch_size=8", "rl.sale_latent_dim=6", "rl.sale_encoder_hidden=8,8",
                         "rl.encoder_refresh_every=3"]).rl


def _batch(K: int = 2, B: int = 8, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(K, B, 39, generator=g), torch.rand(K, B, 4, generator=g) * 2 - 1,
                 torch.randn(K, B, generator=g), torch.randn(K, B, 39, generator=g), torch.zeros(K, B))


def test_avg_l1_norm_divides_by_the_mean_absolute_value_over_features():
    x = torch.tensor([[1.0, -3.0, 2.0, 2.0], [0.0, 0.0, 0.0, 0.0]])
    out = avg_l1_norm(x)
    assert torch.allclose(out[0], torch.tensor([0.5, -1.5, 1.0, 1.0]))  # mean |x| = 2
    assert torch.equal(out[1], torch.zeros(4))  # mean |x| = 0: divided by eps, no NaN
    assert torch.allclose(avg_l1_norm(torch.randn(3, 5, 7) * 100).abs().mean(dim=-1), torch.ones(3, 5))


def test_sale_defaults_are_td7s():
    cfg = load_config(None, []).rl
    assert (cfg.sale_latent_dim, cfg.sale_encoder_hidden, cfg.sale_encoder_activation, cfg.sale_critic_activation,
            cfg.sale_learning_rate, cfg.encoder_refresh_every) == (256, [256, 256], "elu", "elu", 3e-4, 250)
    encoders = SaleEncoders([torch.Generator().manual_seed(0)], cfg)
    assert [lin.weight.shape[1:] for lin in encoders.state.linears] == [(256, 39), (256, 256), (256, 256)]
    assert [lin.weight.shape[1:] for lin in encoders.state_action.linears] == [(256, 260), (256, 256), (256, 256)]
    assert isinstance(encoders.state.net[1], torch.nn.ELU)


def test_sale_loss_is_the_mse_of_z_sa_to_the_next_states_z_by_hand():
    encoders = SaleEncoders([torch.Generator().manual_seed(k) for k in range(2)], CFG)
    batch = _batch()
    with torch.no_grad():
        want = torch.stack([
            ((encoders.z_sa(encoders.z(batch.observations), batch.actions)[k]
              - avg_l1_norm(encoders.state(batch.next_observations))[k]) ** 2).mean() for k in range(2)])
    assert torch.allclose(sale_loss(encoders, batch), want)
    # a hand-made encoder: f passes s's first two features through (ELU is the identity on positives)
    tiny = load_config(None, ["rl.sale_latent_dim=2", "rl.sale_encoder_hidden=2,"]).rl
    enc = SaleEncoders([torch.Generator()], tiny)
    with torch.no_grad():
        for p in enc.parameters():
            p.zero_()
        enc.state.linears[0].weight[0, 0, 0] = 1.0  # h = elu([s_0, s_1]), f = h
        enc.state.linears[0].weight[0, 1, 1] = 1.0
        enc.state.linears[1].weight[0] = torch.eye(2)
    s = torch.zeros(1, 1, 39)
    s[0, 0, :2] = torch.tensor([1.0, 3.0])
    s_next = torch.zeros(1, 1, 39)
    s_next[0, 0, :2] = torch.tensor([2.0, 2.0])
    b = Batch(s, torch.zeros(1, 1, 4), torch.zeros(1, 1), s_next, torch.zeros(1, 1))
    # z(s) = [1, 3] / 2 = [0.5, 1.5]; z(s') = [1, 1]; g = 0 (zero weights): z_sa = [0, 0]; MSE = (1 + 1) / 2
    assert torch.allclose(enc.z(s), torch.tensor([[[0.5, 1.5]]]))
    assert torch.allclose(sale_loss(enc, b), torch.tensor([1.0]))


def test_the_encoder_step_trains_f_and_g_only_and_stops_the_gradient_at_z_next():
    sale = SALE([0, 1], CFG, torch.device("cpu"))
    batch = _batch()
    loss = sale_loss(sale.encoders, batch)
    grads = torch.autograd.grad(loss.sum(), sale.params, allow_unused=True)
    assert all(g is not None and g.abs().sum() > 0 for g in grads)
    # the target z(s') carries no graph: the loss's gradient equals that of a detached target
    with torch.no_grad():
        target = sale.encoders.z(batch.next_observations)
    prediction = sale.encoders.z_sa(sale.encoders.z(batch.observations), batch.actions)
    manual = torch.autograd.grad((prediction - target).pow(2).mean(dim=(1, 2)).sum(), sale.params)
    assert all(torch.allclose(a, b) for a, b in zip(grads, manual, strict=True))
    before = [p.detach().clone() for p in sale.params]
    fixed = [p.detach().clone() for p in sale.fixed.parameters()]
    sale.step(batch)
    assert all(not torch.equal(b, p) for b, p in zip(before, sale.params, strict=True))  # Adam moved every tensor
    assert all(torch.equal(b, p) for b, p in zip(fixed, sale.fixed.parameters(), strict=True))  # copies: not yet


def test_refresh_schedule_every_n_updates_target_gets_the_old_fixed_copy():
    assert [u for u in range(1, 11) if refreshes_after(u, 3)] == [3, 6, 9]
    td3 = BatchedTD3([0, 1], CFG, None, "cpu", sale=True)
    sale = td3.sale
    snapshots = []  # the encoders after each update
    for i in range(7):
        td3.update(_batch(seed=i), torch.zeros(2, 8, 4))
        snapshots.append([p.detach().clone() for p in sale.params])

    def equal(module, tensors):
        return all(torch.equal(a, b) for a, b in zip(module.parameters(), tensors, strict=True))

    # after update 7: fixed = encoders after update 6, fixed target = encoders after update 3
    assert equal(sale.fixed, snapshots[5]) and equal(sale.fixed_target, snapshots[2])
    assert not equal(sale.fixed, snapshots[6])
    assert not any(p.requires_grad for m in (sale.fixed, sale.fixed_target) for p in m.parameters())


def test_no_actor_or_critic_gradient_reaches_the_encoders():
    """Steps of the critic and actor alone (the encoder's own step skipped) leave every encoder tensor unchanged."""
    td3 = BatchedTD3([0, 1], CFG, None, "cpu", sale=True)
    td3.updates = 1  # (a policy_delay-th update next: actor too)
    before = {k: v.clone() for k, v in td3.state_dict().items() if k.startswith("sale_")}
    sale, td3.sale = td3.sale, None  # the TD3 part of the update only
    losses = td3.update_step(_batch(), torch.zeros(2, 8, 4), with_actor=True)
    td3.sale = sale
    assert "actor_loss" in losses and "encoder_loss" not in losses
    assert all(torch.equal(before[k], v) for k, v in td3.state_dict().items() if k.startswith("sale_"))


def test_sale_reads_td7s_input_layout():
    """Critics [AvgL1Norm(W [s, a]), z_sa, z_s] (ELU), actor [AvgL1Norm(W s), z_s] (ReLU), W of rl.hidden[0]."""
    td3 = BatchedTD3([0], CFG, None, "cpu", sale=True)
    D, H = CFG.sale_latent_dim, CFG.hidden[0]
    assert td3.actor.projection.linears[0].weight.shape == (1, H, 39)
    assert td3.actor.linears[0].weight.shape == (1, H, H + D)
    assert td3.critic.projection.linears[0].weight.shape == (2, H, 43)
    assert td3.critic.net.linears[0].weight.shape == (2, H, H + 2 * D)
    assert isinstance(td3.critic.net.net[1], torch.nn.ELU) and isinstance(td3.actor.net[1], torch.nn.ReLU)
    batch = _batch(K=1)
    s, a = batch.observations, batch.actions
    with torch.no_grad():
        z = td3.sale.fixed.z(s)
        x = td3.critic.inputs(s, a, td3.critic_embeddings(td3.sale.fixed, z, a))
        w, b = td3.critic.projection.parameters()
        head = avg_l1_norm(torch.baddbmm(b.unsqueeze(1), torch.cat([s, a], -1).repeat(2, 1, 1), w.transpose(1, 2)))
        assert torch.allclose(x[:, :, :H], head)
        assert torch.allclose(x[0, :, H:H + D], td3.sale.fixed.z_sa(z, a)[0]) and torch.allclose(x[0, :, H + D:], z[0])
