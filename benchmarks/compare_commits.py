"""Wall and CPU time of one command at two commits, in the same run (ABBA order against drift), printed as a table.

Each commit runs from its own checkout (a detached git worktree under --work) with that checkout's ``src`` first
on ``PYTHONPATH``, in this venv. ``{out}`` in the command becomes a fresh output directory per run.

    python benchmarks/compare_commits.py --base f896153 --pairs 1 -- fdrl run --preset demo --out {out}
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def checkout(commit: str, work: Path) -> Path:
    """A detached worktree of ``commit`` under ``work`` (reused when it exists)."""
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", commit], check=True,
                            capture_output=True, text=True).stdout.strip()
    path = work / commit
    if not path.exists():
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), commit], check=True,
                       capture_output=True)
    return path


def timed(command: list[str], source: Path, out: Path) -> tuple[float, float]:
    """(wall s, CPU s of the command and its children) of one run of ``command`` from ``source``."""
    shutil.rmtree(out, ignore_errors=True)
    argv = [part.replace("{out}", str(out)) for part in command]
    env = {**os.environ, "PYTHONPATH": str(source / "src")}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(argv, cwd=source, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the commit to compare against")
    parser.add_argument("--head", default="HEAD", help="the commit under test (default HEAD)")
    parser.add_argument("--pairs", type=int, default=1, help="ABBA pairs: each commit runs 2 x pairs times")
    parser.add_argument("--work", type=Path, default=Path("/tmp/fdrl-compare"), help="checkouts and outputs")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- the command, {out} = its output dir")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command after --")
    if command[0] == "fdrl":
        command[0] = str(Path(sys.executable).with_name("fdrl"))
    sources = {name: checkout(commit, args.work) for name, commit in (("base", args.base), ("head", args.head))}
    times: dict[str, list[tuple[float, float]]] = {"base": [], "head": []}
    order = ["base", "head", "head", "base"] * args.pairs
    for i, name in enumerate(order):
        times[name].append(timed(command, sources[name], args.work / f"out-{name}-{i}"))
    print(f"| commit | runs | median wall s | median CPU s | wall / base |  ({' '.join(command)})")
    print("|---|---|---|---|---|")
    base_wall = statistics.median(w for w, _ in times["base"])
    for name, commit in (("base", args.base), ("head", args.head)):
        wall = statistics.median(w for w, _ in times[name])
        cpu = statistics.median(c for _, c in times[name])
        print(f"| {name} {commit} | {len(times[name])} | {wall:.1f} | {cpu:.1f} | {wall / base_wall:.2f} |")


if __name__ == "__main__":
    main()
