"""``run.storage`` (fdrl.storage) on real files through pyarrow's local filesystem (``file://`` URIs): the
``atomic_path`` observer, push and pull with their quick check, a stage run in a scratch copy that uploads each
file as it is written, and bad URIs as one line. The Ray side is in tests/test_ray_executor.py."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest.importorskip("pyarrow")

from fdrl.cli import main  # noqa: E402
from fdrl.errors import ConfigError  # noqa: E402
from fdrl.io import on_written, write_json, write_text  # noqa: E402
from fdrl.layout import RunLayout  # noqa: E402
from fdrl.storage import ScratchStage, Storage, open_storage, pull, pull_run, push  # noqa: E402


def test_on_written_sees_each_atomic_write_in_order_after_the_rename_and_only_inside_its_block(tmp_path):
    seen: list[tuple[Path, str]] = []

    def observe(path: Path) -> None:
        seen.append((path, path.read_text()))  # the file is in place when the callback runs

    write_text(tmp_path / "before.txt", "x")
    with on_written(observe):
        write_text(tmp_path / "a.txt", "one")
        write_json(tmp_path / "sub" / "b.json", {"k": 1})
        write_text(tmp_path / "a.txt", "two")
    write_text(tmp_path / "after.txt", "y")
    assert seen == [(tmp_path / "a.txt", "one"), (tmp_path / "sub" / "b.json", '{\n  "k": 1\n}\n'),
                    (tmp_path / "a.txt", "two")]


def test_on_written_is_removed_when_its_block_raises(tmp_path):
    seen: list[Path] = []
    with pytest.raises(RuntimeError), on_written(seen.append):
        raise RuntimeError("boom")
    write_text(tmp_path / "a.txt", "x")
    assert seen == []


def test_an_observer_error_is_the_writers_error_with_the_file_in_place(tmp_path):
    def fails(path: Path) -> None:
        raise OSError("upload failed")

    with pytest.raises(OSError, match="upload failed"), on_written(fails):
        write_text(tmp_path / "a.txt", "x")
    assert (tmp_path / "a.txt").read_text() == "x"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]  # no temporary file left


def run_tree(root: Path) -> RunLayout:
    write_text(root / "config.toml", "a = 1\n")
    write_text(root / "data" / "reach-v3" / "manifest.json", "{}\n")
    write_text(root / "stages" / "timing.json", '{"collect": 2.0}\n')
    write_text(root / "stages" / ".timing.lock", "")  # dotfiles (locks, temporaries) stay local
    write_text(root / "report" / "index.md", "# old report\n")  # the driver's own
    return RunLayout(root)


def test_push_uploads_what_the_storage_lacks_then_nothing_until_a_file_changes(tmp_path):
    layout = run_tree(tmp_path / "run")
    store = open_storage(f"file://{tmp_path}/store")
    assert sorted(push(layout, store)) == ["config.toml", "data/reach-v3/manifest.json", "stages/timing.json"]
    assert (tmp_path / "store" / "config.toml").read_text() == "a = 1\n"
    assert not (tmp_path / "store" / "report").exists()
    assert not (tmp_path / "store" / "stages" / ".timing.lock").exists()
    assert push(layout, store) == []  # the quick check: same size and time
    write_text(layout.config, "a = 22\n")
    assert push(layout, store) == ["config.toml"]
    assert (tmp_path / "store" / "config.toml").read_text() == "a = 22\n"


def test_pull_downloads_new_and_changed_files_with_the_storage_time_and_skips_what_it_is_told(tmp_path):
    layout = run_tree(tmp_path / "run")
    store = open_storage(f"file://{tmp_path}/store")
    push(layout, store)
    remote = tmp_path / "store"
    write_text(remote / "rl" / "raw" / "checkpoint.safetensors", "step 100")
    write_text(remote / "stages" / "timing.json", '{"train/raw": 5.0}\n')
    assert pull(layout, store, ["rl", "stages"], skip=["stages/timing.json"]) == ["rl/raw/checkpoint.safetensors"]
    got = layout.root / "rl" / "raw" / "checkpoint.safetensors"
    assert got.read_text() == "step 100"
    assert got.stat().st_mtime_ns == (remote / "rl" / "raw" / "checkpoint.safetensors").stat().st_mtime_ns
    assert pull(layout, store, ["rl"]) == []
    write_text(remote / "rl" / "raw" / "checkpoint.safetensors", "step 200")  # same size, a later version
    assert pull(layout, store, ["rl"]) == ["rl/raw/checkpoint.safetensors"]
    assert got.read_text() == "step 200"


def test_a_scratch_stage_uploads_each_file_as_it_is_written_and_leaves_the_run_directory_alone(tmp_path):
    layout = run_tree(tmp_path / "run")
    store = open_storage(f"file://{tmp_path}/store")
    push(layout, store)
    remote = tmp_path / "store"
    log: list[tuple[str, list[str]]] = []

    def stage(config, scratch: RunLayout, method: str, progress) -> bool:
        """A stage that checks its inputs were downloaded, writes two files, and records what the storage holds
        after each write (the second write must find the first one uploaded)."""
        assert scratch.root != layout.root and (scratch.root / "data" / "reach-v3" / "manifest.json").is_file()
        for name in ("checkpoint.safetensors", "seed0/results.csv"):
            write_text(scratch.root / "rl" / method / name, name)
            log.append((name, sorted(str(p.relative_to(remote / "rl")) for p in remote.glob("rl/**/*") if p.is_file())))
        write_json(scratch.root / "stages" / "timing.json", {"collect": 2.0, "train/raw": 7.5})
        write_text(scratch.root / "tensorboard" / "rl" / method / "events.out", "appended, not atomic")
        return True

    task = ScratchStage(stage, "train", store.uri, token="t1")
    assert task(None, layout, "raw", None) is True
    assert log == [("checkpoint.safetensors", ["raw/checkpoint.safetensors"]),
                   ("seed0/results.csv", ["raw/checkpoint.safetensors", "raw/seed0/results.csv"])]
    assert (remote / "tensorboard" / "rl" / "raw" / "events.out").is_file()  # the tree sync at the end
    assert (remote / "stages" / "timing.json").read_text() == '{"collect": 2.0}\n'  # a shared file: never uploaded
    assert not task.scratch("raw").exists() and not task.scratch("raw").parent.exists()
    assert not (layout.root / "rl").exists()  # nothing reached the run directory yet
    pull_run(layout, store, ["train/raw"])
    assert (layout.root / "rl" / "raw" / "seed0" / "results.csv").read_text() == "seed0/results.csv"
    assert (layout.root / "tensorboard" / "rl" / "raw" / "events.out").is_file()
    assert (layout.root / "stages" / "timing.json").read_text() == '{\n  "collect": 2.0,\n  "train/raw": 7.5\n}\n'
    assert (layout.root / "report" / "index.md").read_text() == "# old report\n"


def test_a_storage_pickles_as_its_uri(tmp_path):
    import pickle

    store = pickle.loads(pickle.dumps(Storage(f"file://{tmp_path}")))
    assert (store.uri, store.base) == (f"file://{tmp_path}", str(tmp_path))


@pytest.mark.parametrize(("uri", "says"), [
    ("nosuch://bucket/prefix", "Unrecognized filesystem type"),
    ("runs/store", "neither an absolute path nor a filesystem URI"),
    ("file://otherhost/abs", "Unsupported hostname"),
    ("file:///proc/fdrl-store", "cannot be used"),  # not writable
])
def test_a_bad_storage_uri_is_one_config_error(uri, says):
    with pytest.raises(ConfigError, match=says) as error:
        open_storage(uri)
    assert "run.storage" in str(error.value) and "--storage" in str(error.value) and "\n" not in str(error.value)


def test_a_bad_storage_uri_stops_the_cli_in_one_line_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "--preset", "smoke", "--set", "run.tasks=reach-v3", "--out", str(out), "--executor", "ray",
               "--storage", "nosuch://bucket/runs"])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "run.storage = 'nosuch://bucket/runs'" in lines[0] and "--storage" in lines[0]
    assert not out.exists()


def test_the_storage_flag_is_stored_as_an_execution_key(tmp_path):
    from fdrl.config import config_changes, load_config

    a = load_config("smoke", ["run.executor=ray"])
    b = load_config("smoke", ["run.executor=ray", f'run.storage="file://{tmp_path}/s"'])
    assert [(c.key, c.effect) for c in config_changes(a, b)] == [("run.storage", "execution")]
    assert os.fspath(b.run.storage) == f"file://{tmp_path}/s"
