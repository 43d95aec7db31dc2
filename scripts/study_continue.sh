#!/usr/bin/env bash
# Continue the Table 2 study on this machine (docs/study.md, "Where the study stands"): a worktree of the study's
# code (branch `study`, made from STUDY_COMMIT if the worktree is missing, with this checkout's results/table2, i.e.
# every chunk committed so far), then one background loop per chunk
# list (one per core), each running its chunks one after another with `nice fdrl study --preset table2 --commit
# --only CHUNK` (a failed chunk is logged and the loop goes on). Each chunk resumes from its checkpoints in the
# worktree's runs/table2 and commits its outputs on branch `study`; merge that branch into main afterwards.
#
#   scripts/study_continue.sh STUDY_COMMIT "CHUNK CHUNK ..." ["CHUNK ..."]
#
# A worktree kept from an earlier session on this machine is reused, with its partial chunks (they resume from
# their checkpoints); if its code is not STUDY_COMMIT's, STUDY_COMMIT is merged into its branch first.
# Needs .venv (make venv). STUDY_WORKTREE (default ../study beside this checkout) and STUDY_BRANCH (default study)
# override where and on which branch it runs.
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 STUDY_COMMIT \"CHUNK ...\" [\"CHUNK ...\"]  (docs/study.md gives the commit and the lists)" >&2
  exit 2
fi
repo=$(git -C "$(dirname "$0")/.." rev-parse --show-toplevel)
worktree=${STUDY_WORKTREE:-$(dirname "$repo")/study}
branch=${STUDY_BRANCH:-study}
commit=$1
shift
export FDRL="$repo/.venv/bin/fdrl"
if [ ! -x "$FDRL" ]; then
  echo "$FDRL is missing: run make venv first" >&2
  exit 1
fi
running=$(pgrep -f -- "fdrl study --preset table2 --commit --only" || true)
if [ -n "$running" ]; then
  # this machine came back with the loops still running: a second loop would race them for the chunks
  echo "study chunks are still running here (pids $(echo $running)); merge what they commit, or stop them first" >&2
  exit 1
fi
code=(src configs pyproject.toml)
if [ ! -d "$worktree" ]; then
  if git -C "$repo" rev-parse -q --verify "refs/heads/$branch" > /dev/null; then
    # the branch outlived its worktree (this machine came back, the worktree was removed): keep its chunks
    git -C "$repo" worktree add "$worktree" "$branch"
  else
    git -C "$repo" worktree add -b "$branch" "$worktree" "$commit"
  fi
  # the committed chunks are the ones in this checkout (merged from earlier study branches): without them the
  # study would run those chunks again
  git -C "$worktree" checkout "$(git -C "$repo" rev-parse HEAD)" -- results/table2
  git -C "$worktree" commit -q -m "study: the chunks committed so far, from $(git -C "$repo" rev-parse --short HEAD)" \
    -- results/table2 > /dev/null || true
fi
if ! git -C "$worktree" diff --quiet "$commit" HEAD -- "${code[@]}"; then
  # a worktree kept from an earlier session, on older code: its branch holds only results beyond that code, so
  # merging STUDY_COMMIT brings its code in; a chunk's partial run (checkpoints) resumes on it
  git -C "$worktree" merge -q --no-edit "$commit"
  if ! git -C "$worktree" diff --quiet "$commit" HEAD -- "${code[@]}"; then
    echo "$worktree: its code (${code[*]}) differs from $commit after merging it; remove the worktree or merge by hand" >&2
    exit 1
  fi
  echo "merged $commit into $worktree (its code was older)"
fi
mkdir -p "$worktree/runs"
n=0
for list in "$@"; do
  n=$((n + 1))
  log="$worktree/runs/table2-train-$(date -u +%Y%m%dT%H%M%S)-$n.log"
  # shellcheck disable=SC2086  # each list is split into its chunk ids on purpose
  (cd "$worktree" && setsid nohup bash -c '
    for c in "$@"; do
      echo "$(date -u +%FT%TZ) start $c"
      PYTHONPATH="$PWD/src" nice -n 10 "$FDRL" study --preset table2 --commit --only "$c" || echo "chunk $c: exit $?"
      echo "$(date -u +%FT%TZ) end $c"
    done' _ $list > "$log" 2>&1 < /dev/null &)
  echo "started in $worktree: $list (log $log)"
done
