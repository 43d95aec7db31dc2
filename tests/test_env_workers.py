"""rl.env_workers: environments stepped in worker processes give the same transitions and results as in-process
stepping, bit for bit; a killed worker stops the run with one line and a rerun resumes to the same results; workers
are always reaped. rl.overlap_env_update (on by default) changes none of it: the reference steps in process with
it off."""

from __future__ import annotations

import multiprocessing
import os
import signal

import numpy as np
import pytest
import torch

from fdrl.config import load_config
from fdrl.envs import make_env
from fdrl.errors import TrainingError
from fdrl.rl.td3 import BatchedTD3
from fdrl.rl.train import AgentSpec, BatchedTrainer
from fdrl.rl.vecenv import AgentEnvs, env_workers

torch.set_num_threads(1)

TASKS = ["reach-v3", "drawer-close-v3", "window-open-v3"]
STEPS = 200


def _config(workers: int, *extra: str):
    return load_config(None, ["rl.hidden=32,32", "rl.batch_size=32", "rl.learning_starts=60", "rl.eval_every=100",
                              "rl.eval_episodes=1", "run.episode_steps=50", "rl.seeds=1", f"rl.total_steps={STEPS}",
                              f"rl.checkpoint_every={STEPS}", f"rl.env_workers={workers}", *extra])


@pytest.fixture
def trainers():
    """Makes trainers and closes every one of them, whatever the test did (no worker outlives a test)."""
    made: list[BatchedTrainer] = []

    def make(directory, workers: int, checkpoint=None, *extra: str) -> BatchedTrainer:
        cfg = _config(workers, *extra)
        agents = [AgentSpec("raw", t, 0, 11 + i, directory / t) for i, t in enumerate(TASKS)]
        td3 = BatchedTD3([a.seed for a in agents], cfg.rl, None, "cpu")
        made.append(BatchedTrainer(agents, cfg.rl, td3, cfg.run.episode_steps, checkpoint))
        return made[-1]

    try:
        yield make
    finally:
        for trainer in made:
            trainer.close()
        assert multiprocessing.active_children() == []


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    """The reference: every environment stepped in this process, each step after the previous update."""
    cfg = _config(1, "rl.overlap_env_update=false")
    directory = tmp_path_factory.mktemp("in_process")
    agents = [AgentSpec("raw", t, 0, 11 + i, directory / t) for i, t in enumerate(TASKS)]
    with BatchedTrainer(agents, cfg.rl, BatchedTD3([a.seed for a in agents], cfg.rl, None, "cpu"),
                        cfg.run.episode_steps, None) as trainer:
        assert trainer.envs.workers == 1 and trainer.envs.pids == []
        trainer.run()
        assert trainer.overlapped_steps == 0
    return trainer.results, trainer.td3.state_dict(), {k: v.clone() for k, v in trainer.buffer.data.items()}


def _assert_same(trainer: BatchedTrainer, reference) -> None:
    results, state, buffer = reference
    assert trainer.results == results
    got = trainer.td3.state_dict()
    assert got.keys() == state.keys() and [k for k in state if not torch.equal(state[k], got[k])] == []
    assert [k for k in buffer if not torch.equal(buffer[k], trainer.buffer.data[k])] == []


def test_env_workers_give_the_same_transitions_and_results_as_in_process(tmp_path, trainers, in_process):
    """Three agents in two workers (an uneven split): every stored transition, network and evaluation identical."""
    trainer = trainers(tmp_path, 2)
    assert len(trainer.envs.pids) == 2 and [len(s) for s in trainer.envs.slices] == [2, 1]
    trainer.run()
    _assert_same(trainer, in_process)
    assert [r[0] for r in trainer.results[0]] == [100, 200]
    # updates at steps 61-200; the odd ones leave the actor alone (policy_delay 2) and none is an evaluation step
    assert trainer.overlapped_steps == len(range(61, 200, 2)) == 70


def test_overlapping_the_next_env_step_with_the_update_changes_nothing_in_process(tmp_path, trainers, in_process):
    """rl.overlap_env_update with in-process stepping (step_wait does the work; the workers' case is the first
    test, overlap being on by default); a reorder of the generators' draws (acting before the update's minibatch)
    would change every result."""
    trainer = trainers(tmp_path, 1, None, "rl.overlap_env_update=true")
    trainer.run()
    assert trainer.overlapped_steps == 70
    _assert_same(trainer, in_process)
    trainer = trainers(tmp_path, 1, None, "rl.policy_delay=1")  # every update moves the actor: no overlap
    trainer.run(stop_at=80)
    assert trainer.overlapped_steps == 0


def test_a_killed_env_worker_stops_with_one_line_and_the_rerun_resumes_to_the_same_results(tmp_path, trainers,
                                                                                          in_process):
    checkpoint = tmp_path / "checkpoint.safetensors"
    killed = trainers(tmp_path, 2, checkpoint, "rl.checkpoint_every=80")
    killed.run(stop_at=130)  # last checkpoint at step 80, in the middle of an episode (50 steps each)
    victim = killed.envs.processes[1]
    os.kill(victim.pid, signal.SIGKILL)
    victim.join(timeout=10)
    with pytest.raises(TrainingError) as error:
        killed.run()
    message = str(error.value)
    assert "\n" not in message and "killed by signal 9" in message and "resume from the last checkpoint" in message
    assert killed.step == 130
    pids = killed.envs.pids
    killed.close()
    for pid in pids:  # reaped: no zombie, no orphan
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)

    resumed = trainers(tmp_path, 2, checkpoint, "rl.checkpoint_every=80")
    resumed.load_checkpoint(checkpoint)
    assert resumed.step == 80
    resumed.run()
    _assert_same(resumed, in_process)


def test_a_failing_worker_raises_its_error_and_every_worker_is_reaped():
    specs = {"train": [("reach-v3", 1), ("no-such-task-v3", 2)], "eval": [("reach-v3", 3), ("no-such-task-v3", 4)]}
    with pytest.raises(TrainingError, match="unknown task 'no-such-task-v3'") as error:
        AgentEnvs(specs, 50, 2)
    assert "\n" not in str(error.value)
    assert multiprocessing.active_children() == []


def test_env_workers_auto_is_in_process_on_the_cpu_and_one_per_spare_core_on_a_gpu(monkeypatch):
    import fdrl.rl.vecenv as vecenv

    monkeypatch.setattr(vecenv, "usable_cores", lambda: 16)
    assert env_workers(0, 21, "cpu") == 1
    assert env_workers(0, 21, "cuda") == 15 and env_workers(0, 4, torch.device("cuda")) == 4
    assert env_workers(3, 21, "cpu") == 3 and env_workers(8, 2, "cpu") == 2
    monkeypatch.setattr(vecenv, "usable_cores", lambda: 2)
    assert env_workers(0, 21, "cuda") == 1  # one spare core: a worker would only add a hop
    assert np.all([env_workers(w, 1, "cpu") == 1 for w in range(4)])


def test_the_active_mask_and_partial_resets_reach_exactly_the_named_environments_in_workers_as_in_process():
    """The evaluation's ``active`` mask and the trainer's resets of some agents, checked against each agent's own
    environment made alone: an inactive environment is not stepped (its next step is its first after the reset),
    a reset touches only the agents named (agent 2's second reset draws its second goal)."""
    specs = {"train": [(t, 30 + i) for i, t in enumerate(TASKS)], "eval": [(t, 40 + i) for i, t in enumerate(TASKS)]}
    a = np.random.default_rng(0).uniform(-1.0, 1.0, (2, 3, 4)).astype(np.float32)
    alone = [make_env(task, seed, 50) for task, seed in specs["eval"]]
    first = [env.reset()[0] for env in alone]
    expected = {"s1_0": alone[0].step(a[0, 0])[0], "s1_2": alone[2].step(a[0, 2])[0], "r_2": alone[2].reset()[0],
                "s2_1": alone[1].step(a[1, 1])[0], "s2_2": alone[2].step(a[1, 2])[0]}
    for workers in (1, 2):
        envs = AgentEnvs(specs, 50, workers)
        try:
            assert np.array_equal(envs.reset("eval", [0, 1, 2]), np.asarray(first, np.float32))
            s1 = envs.step("eval", a[0], np.array([True, False, True]))
            r = envs.reset("eval", [2])
            s2 = envs.step("eval", a[1], np.array([False, True, True]))
        finally:
            envs.close()
        got = {"s1_0": s1.obs[0], "s1_2": s1.obs[2], "r_2": r[0], "s2_1": s2.obs[1], "s2_2": s2.obs[2]}
        assert [k for k in expected if not np.array_equal(np.float32(expected[k]), got[k])] == [], workers
        assert s1.reward[1] == 0.0 and s2.reward[0] == 0.0 and s1.reward[0] != 0.0
