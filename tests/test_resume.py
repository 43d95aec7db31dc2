"""Kill-and-resume of the real ``fdrl`` command, and NaN losses that stop a stage cleanly.

A ``fdrl pretrain`` / ``fdrl train`` subprocess is SIGKILLed (its whole process group) in the middle
of its run, once its first round log / checkpoint is on disk; the same command is then run again.
The final outputs must equal, byte for byte, those of an uninterrupted run of the same command,
which runs at the same time in another directory; and what was complete before the kill (round
logs) must not have been rewritten. Both runs use ``run.torch_threads=1``, so the float
reductions are the same in every process.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fdrl.cli import main
from fdrl.io import load_arrays, load_tensors, read_json
from fdrl.layout import RunLayout

from .flower_processes import alive, process_tree, send

FDRL = Path(sys.executable).with_name("fdrl")
TASKS = ["reach-v3", "drawer-close-v3"]
PRETRAIN = ["pretrain", "--preset", "smoke", "--set", f"run.tasks={','.join(TASKS)}", "--set", "run.torch_threads=1",
            "--set", "federation.rounds=8", "--set", "representation.local_epochs=2"]
# (8 rounds: after the kill at round 2 enough work is left that even an idle machine is still running)
TRAIN = ["train", "--method", "raw", "--preset", "smoke", "--set", "run.tasks=reach-v3", "--set", "run.torch_threads=1",
         "--set", "run.episode_steps=50", "--set", "rl.total_steps=300", "--set", "rl.learning_starts=100",
         "--set", "rl.checkpoint_every=100", "--set", "rl.eval_every=100", "--set", "rl.batch_size=32"]

ENCODERS = str(RunLayout(Path()).encoder("fdrl", "*", 0))  # pretrain/fdrl/seed0/encoders/*.safetensors
ROUNDS = str(RunLayout(Path()).rounds("fdrl", 0) / "*.json")  # pretrain/fdrl/seed0/rounds/*.json
STATE = str(RunLayout(Path()).pretraining("fdrl", 0) / "state.npz")
pytestmark = pytest.mark.slow


def _start(args: list[str], out: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.Popen([str(FDRL), *args, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env=env, start_new_session=True, preexec_fn=_interruptible)


@pytest.fixture
def start():
    """``start(args, out)``: an ``fdrl`` subprocess in its own session, always reaped when the test ends.

    A test that fails before it finishes (or kills) a run, the uninterrupted reference runs included, would
    otherwise leave it (and Ray's processes, under ``--engine flower``) running: the finalizer SIGKILLs each
    run's process group and every process of its session or below it."""
    started: list[subprocess.Popen] = []

    def spawn(args: list[str], out: Path) -> subprocess.Popen:
        started.append(_start(args, out))
        return started[-1]

    yield spawn
    for proc in started:
        tree = process_tree(proc.pid)  # (the session outlives its leader: orphans are still found)
        send(proc.pid, signal.SIGKILL, group=True)
        for pid in tree:
            send(pid, signal.SIGKILL)
        proc.wait(timeout=60)
        if proc.stdout is not None:
            proc.stdout.close()


def _interruptible() -> None:
    """In the child: SIGINT back to its default, as in a terminal. A suite started in the background
    (``cmd &``, nohup) inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def finish(proc: subprocess.Popen, timeout: float = 600) -> str:
    try:
        output, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = output.decode(errors="replace")
    assert proc.returncode == 0, text[-3000:]
    return text


def kill_when(proc: subprocess.Popen, ready: Path, done: Path, timeout: float = 600) -> set[int]:
    """SIGKILL ``proc``'s process group as soon as ``ready`` exists; the run must not be ``done`` yet.

    Returns the processes of ``proc``'s tree (descendants and its session) just before the kill."""
    deadline = time.monotonic() + timeout
    try:
        while not ready.exists():
            assert proc.poll() is None, proc.stdout.read().decode(errors="replace")[-3000:]
            assert time.monotonic() < deadline, f"{ready} did not appear"
            time.sleep(0.02)
        tree = process_tree(proc.pid)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not done.exists(), "the kill came too late: the stage had already completed"
    return tree


def alive_of(pids: set[int]) -> set[int]:
    return {pid for pid in pids if alive(pid)}


def files(root: Path, pattern: str) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.glob(pattern)) if p.is_file()}


@pytest.fixture
def two_runs(small_datasets, tmp_path):
    """Two run directories holding the session's datasets: ``reference`` and ``killed``."""
    source, _ = small_datasets
    runs = {}
    for name in ("reference", "killed"):
        runs[name] = tmp_path / name
        for task in TASKS:
            shutil.copytree(source.dataset(task), runs[name] / "data" / task)
    return runs["reference"], runs["killed"]


def test_pretrain_killed_mid_run_resumes_to_identical_outputs(start, two_runs):
    ref, killed = two_runs
    reference = start(PRETRAIN, ref)
    victim = start(PRETRAIN, killed)
    rounds = RunLayout(killed).rounds("fdrl", 0)
    kill_when(victim, rounds / "round_0002.json", killed / "stages" / "pretrain-fdrl.done")
    # complete = saved in state.npz; a round whose log was written just before the kill but whose state
    # was not is redone (to the same bytes)
    saved = int(load_arrays(killed / STATE)["round"])
    complete = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(rounds.glob("round_*.json"))
                if int(p.stem.split("_")[1]) <= saved}
    assert 1 <= len(complete) < 8

    finish(start(PRETRAIN, killed))  # the same command again
    finish(reference)

    for pattern in (ROUNDS, ENCODERS):
        got, want = files(killed, pattern), files(ref, pattern)
        assert got.keys() == want.keys() and got == want, pattern
    assert len(files(ref, ROUNDS)) == 8
    got, want = load_arrays(killed / STATE), load_arrays(ref / STATE)
    assert got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)
    for name, (content, mtime) in complete.items():  # rounds complete before the kill were not redone
        assert (rounds / name).read_bytes() == content and (rounds / name).stat().st_mtime_ns == mtime


@pytest.mark.parametrize("eval_every", [100, 300])
def test_nan_loss_stops_training_keeps_the_checkpoint_and_resumes_after_a_fix(capsys, tmp_path, eval_every):
    """A diverging learning rate: one line naming the loss, the agent and the step; the last good
    checkpoint stays (also when checkpoints fall between evaluations: eval_every=300, checkpoints every
    100); lowering the rate in the run's config.toml and rerunning resumes from it."""
    out = tmp_path / "run"
    rc = main([*TRAIN, "--set", "rl.learning_rate=1e30", "--set", f"rl.eval_every={eval_every}", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    line = err.strip()
    assert "\n" not in line and ("became nan" in line or "became inf" in line), err
    assert "raw/reach-v3/seed0 step 200" in line and "config.toml" in line
    checkpoint = out / "rl" / "raw" / "checkpoint.safetensors"
    from safetensors import safe_open

    with safe_open(str(checkpoint), framework="pt") as fh:
        assert '"step": 100' in fh.metadata()["state"]  # the last checkpoint before the divergence
    assert all(bool(v.isfinite().all()) for v in load_tensors(checkpoint).values() if v.is_floating_point())
    assert not (out / "stages" / "train-raw.done").exists()

    config = out / "config.toml"
    config.write_text(config.read_text().replace("learning_rate = 1e+30", "learning_rate = 0.0003"))
    assert main(["train", "--method", "raw", "--out", str(out)]) == 0
    captured = capsys.readouterr().out
    assert "resuming 1 agents at step 100" in captured
    rows = (out / "rl/raw/reach-v3/seed0/results.csv").read_text().splitlines()
    assert [r.split(",")[3] for r in rows[1:]] == [str(s) for s in range(eval_every, 301, eval_every)]


def test_nan_loss_in_pretraining_names_round_and_client_and_writes_no_round(capsys, small_datasets, tmp_path):
    source, _ = small_datasets
    out = tmp_path / "run"
    for task in TASKS:
        shutil.copytree(source.dataset(task), out / "data" / task)
    rc = main([*PRETRAIN, "--set", "representation.learning_rate=1e30", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "Traceback" not in err and "\n" not in err, err
    for needle in ("in stage 'pretrain' (method fdrl, client reach-v3, pretraining seed 0, round 1, epoch 0",
                   "representation loss", "nothing was saved", "representation.learning_rate"):
        assert needle in err, (needle, err)
    assert not (out / STATE).exists()
    assert not list(out.glob(ROUNDS))
    assert read_json(out / "data" / TASKS[0] / "manifest.json")["task"] == TASKS[0]  # data untouched


def test_collect_killed_between_clients_resumes_to_identical_datasets(start, tmp_path):
    args = ["collect", "--preset", "smoke", "--set", f"run.tasks={','.join(TASKS)}", "--set", "run.episode_steps=30"]
    ref, killed = tmp_path / "reference", tmp_path / "killed"
    reference = start(args, ref)
    victim = start(args, killed)
    first = killed / "data" / TASKS[0] / "manifest.json"
    kill_when(victim, first, killed / "data" / TASKS[1] / "manifest.json")
    kept = {p: p.stat().st_mtime_ns for p in (killed / "data" / TASKS[0]).rglob("*") if p.is_file()}

    output = finish(start(args, killed))
    assert "collected 1 dataset(s)" in output  # only the missing client
    finish(reference)
    def visible(root: Path) -> dict[str, bytes]:  # a kill may leave a hidden staging folder; nothing reads it
        return {k: v for k, v in files(root, "data/**/*").items() if not any(part.startswith(".") for part in
                                                                           Path(k).parts)}

    assert visible(killed) == visible(ref) and len(visible(ref)) > 10  # byte-identical Minari files, manifests
    assert all(p.stat().st_mtime_ns == mtime for p, mtime in kept.items())  # the complete client was kept


def test_run_killed_during_training_resumes_to_identical_results(start, small_datasets, tmp_path):
    """`fdrl run` (method fdrl, one task) SIGKILLed in the middle of its RL; pretraining is not redone."""
    source, _ = small_datasets
    args = ["run", "--preset", "smoke", "--set", "run.tasks=reach-v3", "--set", "run.methods=fdrl",
            *TRAIN[5:], "--set", "rl.total_steps=600"]
    ref, killed = tmp_path / "reference", tmp_path / "killed"
    for root in (ref, killed):
        shutil.copytree(source.dataset("reach-v3"), root / "data" / "reach-v3")
    reference = start(args, ref)
    victim = start(args, killed)
    kill_when(victim, killed / "rl" / "fdrl" / "checkpoint.safetensors", killed / "stages" / "train-fdrl.done")
    pretrained = {p: p.stat().st_mtime_ns for p in (killed / "pretrain").rglob("*") if p.is_file()}
    assert (killed / "stages" / "pretrain-fdrl.done").is_file() and pretrained

    output = finish(start(args, killed))
    assert "resuming 1 agents at step 100" in output
    finish(reference)
    for pattern in ("rl/fdrl/reach-v3/seed0/results.csv", "rl/fdrl/checkpoint.safetensors", "pretrain/fdrl/**/*",
                    "report/tables/*.csv"):
        got, want = files(killed, pattern), files(ref, pattern)
        assert got and got.keys() == want.keys(), pattern
        assert [k for k in want if got[k] != want[k]] == [], pattern
    assert all(p.stat().st_mtime_ns == mtime for p, mtime in pretrained.items())  # pretraining not redone


def test_flower_engine_pretrain_killed_resumes_to_the_embedded_result(start, two_runs):
    """SIGKILL of `fdrl pretrain --engine flower` (Ray workers, client state in Flower's context lost):
    the rerun resumes from the server state and the clients' checkpoints on disk, matches the embedded
    engine's uninterrupted run byte for byte, and no Ray process outlives the kill."""
    ref, killed = two_runs
    embedded = start(PRETRAIN, ref)
    victim = start([*PRETRAIN, "--engine", "flower"], killed)
    rounds = RunLayout(killed).rounds("fdrl", 0)
    tree = kill_when(victim, rounds / "round_0001.json", killed / "stages" / "pretrain-fdrl.done")
    assert len(tree) > 3, tree  # the driver and Ray's processes
    deadline = time.monotonic() + 120  # generous: the loop ends when the last one is gone
    while alive_of(tree) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not alive_of(tree), f"processes outlived the killed run: {alive_of(tree)}"

    finish(start([*PRETRAIN, "--engine", "flower"], killed))
    finish(embedded)
    for pattern in (ROUNDS, ENCODERS):
        got, want = files(killed, pattern), files(ref, pattern)
        assert got.keys() == want.keys() and got == want, pattern



def test_ctrl_c_stops_with_one_line_and_the_rerun_resumes(start, tmp_path):
    out = tmp_path / "run"
    args = [*TRAIN, "--set", "rl.total_steps=500"]
    proc = start(args, out)
    checkpoint = out / "rl" / "raw" / "checkpoint.safetensors"
    deadline = time.monotonic() + 300
    while not checkpoint.exists():
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)  # what Ctrl-C in a terminal sends
    output, _ = proc.communicate(timeout=120)
    text = output.decode(errors="replace")
    assert proc.returncode == 130, text[-2000:]
    assert "interrupted; rerun the same command to resume" in text and "Traceback" not in text
    assert not (out / "stages" / "train-raw.done").exists()
    assert "resuming 1 agents at step" in finish(start(args, out))
