"""rl.encoder_training = decoupled (issue 28 item 3c, fdrl.rl.encoder_training) on real MetaWorld rows: the exported
encoders keep training on replay by eq 1-8 while a frozen run's stay as the file; the encoder step's rows and its
first Adam step by hand; the networks' inputs change only at a refresh; no TD gradient reaches the encoders; raw,
sale and local ignore the key; an overlapped environment step never reads fixed copies an update refreshes.
(Resume and batched == single: tests/test_rl_training.py.)"""

from __future__ import annotations

import copy
import shutil

import numpy as np
import pytest
import torch

from fdrl.config import PRETRAIN_METHODS, deviations, load_config
from fdrl.data import load_client_data
from fdrl.errors import ConfigError
from fdrl.io import load_tensors
from fdrl.layout import RunLayout, encoder_seed
from fdrl.representation.local_training import derangement
from fdrl.representation.model import LOSS_TERMS, LossBatch, StackedRepresentation, save_representation
from fdrl.rl import stage
from fdrl.rl import train as train_module
from fdrl.rl.buffer import StackedReplayBuffer
from fdrl.rl.encoder_training import replay_representation_batch
from fdrl.rl.td3 import BatchedTD3
from fdrl.rl.train import AgentSpec, BatchedTrainer

torch.set_num_threads(1)

TASKS = ["reach-v3", "drawer-close-v3"]
SMALL = ["rl.hidden=32,32", "rl.batch_size=32", "rl.learning_starts=60", "rl.eval_every=100", "rl.eval_episodes=1",
         "run.episode_steps=50", "rl.seeds=1", "representation.encoder_hidden=16,16",
         "representation.dynamics_hidden=16,16", "rl.encoder_refresh_every=25"]


def _config(*extra: str, steps: int = 100):
    return load_config(None, [f"run.tasks={','.join(TASKS)}", f"rl.total_steps={steps}",
                              f"rl.checkpoint_every={steps}", *SMALL, *extra])


def _representation(cfg, seeds=(3, 4)) -> StackedRepresentation:
    """Two members as pretraining initialises them (theta^0 of seeds 3 and 4), frozen as an encoder file loads."""
    return StackedRepresentation.from_seeds(list(seeds), cfg.representation).freeze()


@pytest.fixture(scope="module")
def replay(small_datasets):
    """A replay buffer of two agents holding the first 200 rows of reach's and of drawer-close's train splits."""
    layout, _ = small_datasets
    tables = [load_client_data(layout.dataset(t), t).train.take(np.arange(200)) for t in TASKS]
    buffer = StackedReplayBuffer(2, 300, 39, 4, "cpu")
    buffer.prefill(tables, [1.0, 1.0])
    return buffer


@pytest.fixture(scope="module")
def encoder_files(tmp_path_factory):
    """A run directory holding an encoder file of every pretrained method per task (theta^0 of a seed)."""
    cfg = _config()
    layout = RunLayout(tmp_path_factory.mktemp("run"))
    for i, method in enumerate(PRETRAIN_METHODS):
        for j, task in enumerate(TASKS):
            save_representation(layout.encoder(method, task, encoder_seed(cfg, 0)),
                                StackedRepresentation.from_seeds([10 * i + j], cfg.representation))
    return layout


def _copy_run(source: RunLayout, tmp_path) -> RunLayout:
    shutil.copytree(source.root, tmp_path / "run")
    return RunLayout(tmp_path / "run")


def test_decoupled_trains_the_exported_encoders_a_frozen_run_keeps_them_and_logs_every_term(encoder_files, tmp_path,
                                                                                             monkeypatch):
    """100 steps, warm-up 60: 40 updates, one refresh (after update 25). Decoupled: the trained encoders moved away
    from the file, the fixed copy is the encoders after update 25, the fixed target is still the file; TensorBoard
    gets the window's mean of every eq 1-8 term. Frozen: the checkpoint's encoder is the file's, bit for bit."""
    logged = []
    monkeypatch.setattr(train_module, "log_scalars", lambda directory, step, scalars: logged.append(dict(scalars)))
    runs = {}
    for mode in ("frozen", "decoupled"):
        layout = _copy_run(encoder_files, tmp_path / mode)
        cfg = _config(f"rl.encoder_training={mode}")
        assert stage.train_agents(cfg, layout, "fdrl") is True
        runs[mode] = load_tensors(stage.checkpoint_path(layout, "fdrl"))
    for k, task in enumerate(TASKS):
        file = load_tensors(encoder_files.encoder("fdrl", task, 0))
        frozen, decoupled = runs["frozen"], runs["decoupled"]
        for name in ("encoder.net.0.weight", "encoder.net.4.bias", "dynamics.net.0.weight", "dynamics.net.4.bias"):
            assert torch.equal(frozen[f"representation.{name}"][k], file[name])
            assert not torch.equal(decoupled[f"decoupled_encoders.{name}"][k], file[name]), name
            assert not torch.equal(decoupled[f"decoupled_fixed.{name}"][k], file[name]), name
            assert not torch.equal(decoupled[f"decoupled_fixed.{name}"][k], decoupled[f"decoupled_encoders.{name}"][k])
            assert torch.equal(decoupled[f"decoupled_fixed_target.{name}"][k], file[name])
        assert not any(key.startswith("decoupled_") for key in frozen)
    assert float(runs["decoupled"]["decoupled_optimizer.0.step"]) == 40
    decoupled_logs = logged[len(logged) // 2:]  # (frozen's first)
    want = {f"loss/representation_{term}" for term in LOSS_TERMS} | {"loss/representation_loss"}
    assert all(want <= set(scalars) for scalars in decoupled_logs)
    assert not any(key.startswith("loss/representation") for scalars in logged[:len(logged) // 2] for key in scalars)
    assert all(np.isfinite(scalars[key]) for scalars in decoupled_logs for key in want)


def test_the_encoder_step_reads_the_minibatch_a_second_replay_batch_and_a_derangement_and_takes_one_adam_step(
        replay):
    """The LossBatch built by hand from the drawn rows (s_t1, s'_t1 = the TD minibatch; s_t2, s'_t2 = replay rows
    drawn by each agent's generator; wrong actions = a derangement of the minibatch's) gives the step's loss terms;
    the first Adam step from zero moments moves every parameter element by lr * sign(grad) (|grad| >> eps)."""
    cfg = _config("rl.encoder_training=decoupled")
    td3 = BatchedTD3([3, 4], cfg.rl, _representation(cfg), "cpu", decoupled=cfg.representation)
    B, size = cfg.rl.batch_size, replay.size
    first_rows = np.stack([np.random.default_rng(7 + k).integers(0, size, B) for k in range(2)])
    first = replay.sample(first_rows)
    batch = replay_representation_batch(replay, first, [np.random.default_rng(k) for k in range(2)], "independent")
    data, second_rows, wrong = replay.data, np.zeros((2, B), np.int64), np.zeros((2, B), np.int64)
    for k in range(2):  # agent k's generator: its second batch, then its wrong actions
        rng = np.random.default_rng(k)
        second_rows[k], wrong[k] = rng.integers(0, size, B), derangement(B, rng)
        assert torch.equal(batch.second.observations[k], data["observations"][k, second_rows[k]])
        assert torch.equal(batch.second.next_observations[k], data["next_observations"][k, second_rows[k]])
        assert np.array_equal(batch.wrong[k].numpy(), wrong[k]) and not (wrong[k] == np.arange(B)).any()
    agents = torch.arange(2)[:, None]
    by_hand = LossBatch(
        torch.cat([data[f][agents, torch.as_tensor(r)] for r in (first_rows, second_rows)
                   for f in ("observations", "next_observations")], dim=1),
        torch.cat([data["actions"][agents, torch.as_tensor(first_rows)], data["actions"][agents, torch.as_tensor(
            second_rows)], data["actions"][agents, torch.as_tensor(first_rows[np.arange(2)[:, None], wrong])]], dim=1),
        torch.cat([data["rewards"][agents, torch.as_tensor(r)] for r in (first_rows, second_rows)], dim=1))
    rep = td3.decoupled.encoders
    before = copy.deepcopy(rep)
    old_params = [p for p in before.parameters() if p.requires_grad]
    terms = before.losses(by_hand, cfg.representation)
    grads = torch.autograd.grad((terms["state_total"] + terms["state_action_total"]).sum(), old_params)
    losses = td3.decoupled.step(batch)
    for term in LOSS_TERMS:
        torch.testing.assert_close(losses[f"representation_{term}"], terms[term].detach(), rtol=1e-5, atol=1e-6)
    lr, checked = cfg.representation.learning_rate, 0
    for new, old, grad in zip(td3.decoupled.params, old_params, grads, strict=True):
        moved = (new - old).detach()
        big = grad.abs() > 1e-6  # (then lr |g| / (|g| + 1e-8) is lr to 1%)
        torch.testing.assert_close(moved[big], -lr * grad[big].sign(), rtol=1e-2, atol=1e-9)
        assert torch.equal(moved[grad == 0], torch.zeros_like(moved[grad == 0]))  # e.g. ReLU units dead on every row
        checked += int(big.sum())
    assert checked > 0.5 * sum(p.numel() for p in old_params)
    # eq 1-5 see z only through differences and its variance, and eq 6-8 not at all (stop-gradient): E_theta's
    # output bias has no gradient but rounding
    assert grads[len(list(rep.encoder.parameters())) - 1].abs().max() < 1e-6
    fixed = td3.decoupled.fixed  # not refreshed yet: the loaded encoder
    assert all(torch.equal(a, b) for a, b in zip(fixed.parameters(), before.parameters(), strict=True))


def test_pair_sampling_permutation_pairs_the_minibatch_with_itself_under_a_derangement(replay):
    first = replay.sample(np.stack([np.arange(32), np.arange(32, 64)]))
    batch = replay_representation_batch(replay, first, [np.random.default_rng(k) for k in range(2)], "permutation")
    for k in range(2):
        rng = np.random.default_rng(k)
        perm = derangement(32, rng)
        assert torch.equal(batch.second.observations[k], first.observations[k, perm])
        assert torch.equal(batch.second.actions[k], first.actions[k, perm])
        assert np.array_equal(batch.wrong[k].numpy(), derangement(32, rng))


def test_the_networks_inputs_change_only_at_a_refresh_and_no_td_gradient_reaches_the_encoders(replay):
    """Refresh every 3 updates: after each update, the actor's and critics' z(s), z(s, a) and the target's z(s')
    of fixed probe rows stay constant between refreshes and change at updates 3 and 6; the fixed copy is the
    encoders after update 6, the fixed target those after update 3. The critic and actor losses have no gradient
    with respect to the trained encoders (None: not in their graphs)."""
    cfg = _config("rl.encoder_training=decoupled", "rl.encoder_refresh_every=3")
    td3 = BatchedTD3([3, 4], cfg.rl, _representation(cfg), "cpu", decoupled=cfg.representation)
    rngs = [np.random.default_rng(k) for k in range(2)]
    probe = replay.sample(np.stack([np.arange(16), np.arange(16)]))

    def inputs():
        with torch.no_grad():
            z = td3.embed(probe.observations)
            return [z, *td3.critic_embeddings(td3.representation, z, probe.actions),
                    td3.target_representation.z(probe.next_observations)]

    history, encoders = [inputs()], []
    for _ in range(7):
        batch = replay.sample(np.stack([rng.integers(0, replay.size, 32) for rng in rngs]))
        losses = td3.update(batch, torch.zeros(2, 32, 4), replay_representation_batch(replay, batch, rngs,
                                                                                       "independent"))
        assert {f"representation_{t}" for t in LOSS_TERMS} <= set(losses)
        history.append(inputs())
        encoders.append([p.detach().clone() for p in td3.decoupled.encoders.parameters()])
    changed = [u for u in range(1, 8) if not all(torch.equal(a, b) for a, b in zip(history[u - 1], history[u],
                                                                                      strict=True))]
    assert changed == [3, 6]
    # the first refresh: fixed <- encoders, fixed target <- fixed (still the loaded encoder); the second moves both
    assert [torch.equal(a, b) for a, b in zip(history[2], history[3], strict=True)] == [False, False, False, True]
    assert not any(torch.equal(a, b) for a, b in zip(history[5], history[6], strict=True))

    def equal(module, tensors):
        return all(torch.equal(a, b) for a, b in zip(module.parameters(), tensors, strict=True))

    assert equal(td3.decoupled.fixed, encoders[5]) and equal(td3.decoupled.fixed_target, encoders[2])
    assert not equal(td3.decoupled.fixed, encoders[6])

    batch = replay.sample(np.stack([np.arange(32), np.arange(32)]))
    critic_loss, z = td3.critic_loss(batch, torch.zeros(2, 32, 4))
    actor_loss, _ = td3.actor_loss(batch.observations, z)
    for loss in (critic_loss, actor_loss):
        grads = torch.autograd.grad(loss.sum(), td3.decoupled.params, allow_unused=True)
        assert all(g is None for g in grads)
    before = [p.detach().clone() for p in td3.decoupled.encoders.parameters()]
    decoupled, td3.decoupled = td3.decoupled, None  # the TD3 part of an update alone (critic and actor)
    td3.update_step(batch, torch.zeros(2, 32, 4), with_actor=True)
    td3.decoupled = decoupled
    assert equal(td3.decoupled.encoders, before)


def test_raw_sale_and_local_ignore_the_key_and_the_paper_preset_keeps_encoders_frozen(small_datasets):
    """The key is of the pretrained methods: raw (no encoder), sale (its own encoders, always decoupled) and local
    (end to end) build the same agents under either value. It is off under --preset paper, listed as a deviation
    when on, and a value other than its two is one line naming them."""
    layout, _ = small_datasets
    frozen, decoupled = _config(), _config("rl.encoder_training=decoupled")
    agents = [AgentSpec("raw", TASKS[0], 0, 5, layout.root / "raw")]
    for method in ("raw", "sale", "local"):
        a, b = (stage.build_td3(c, layout, method, agents, torch.device("cpu")) for c in (frozen, decoupled))
        assert b.decoupled is None
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa), method
    assert load_config("paper").rl.encoder_training == "frozen"
    assert "rl.encoder_training" not in {s.key for s in deviations(load_config("paper")).differs}
    on = deviations(load_config("paper", ["rl.encoder_training=decoupled"])).method_differs
    assert [(s.key, s.value, s.paper) for s in on] == [("rl.encoder_training", "decoupled", "frozen")]
    with pytest.raises(ConfigError, match=r"^config key rl.encoder_training = 'joint' is not one of frozen, decoupled"):
        load_config(None, ["rl.encoder_training=joint"])


@pytest.mark.parametrize("method", ["sale", "decoupled"])
def test_an_overlapped_env_step_never_reads_fixed_copies_the_update_refreshes(tmp_path, method):
    """Refreshes every 25 updates, an odd number: update 25 leaves the actor alone (policy delay 2) but changes
    the fixed copies that acting reads, so the next environment step must wait for it. rl.overlap_env_update on
    gives the results and every tensor of off, bit for bit."""
    runs = {}
    for overlap in ("false", "true"):
        cfg = _config(f"rl.overlap_env_update={overlap}", "rl.sale_latent_dim=8", "rl.sale_encoder_hidden=8,8",
                      steps=200)
        agents = [AgentSpec(method, TASKS[0], 0, 11, tmp_path / overlap)]
        if method == "sale":
            td3 = BatchedTD3([11], cfg.rl, None, "cpu", sale=True)
        else:
            td3 = BatchedTD3([11], cfg.rl, _representation(cfg, [3]), "cpu", decoupled=cfg.representation)
        with BatchedTrainer(agents, cfg.rl, td3, cfg.run.episode_steps, None) as trainer:
            trainer.run()
            runs[overlap] = trainer.results, trainer.td3.state_dict(), trainer.overlapped_steps
    (want, want_state, none), (got, got_state, overlapped) = runs["false"], runs["true"]
    assert none == 0 and overlapped == len([u for u in range(1, 140) if u % 2 and u % 25]) == 67
    assert got == want and [k for k in want_state if not torch.equal(want_state[k], got_state[k])] == []
