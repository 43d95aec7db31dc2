#!/usr/bin/env bash
# The prepared GPU check: everything the day a GPU machine (1 H100/H200, 16 cores, no network) is lent, in < 8 min.
#
#   benchmarks/device_check.sh --fetch-wheels   # HERE, with PyPI: MetaWorld/MuJoCo/gymnasium/minari wheels for the
#                                               # device's Python 3.12 into .whl/ (46 MB; ignored by git)
#   run(command="bash benchmarks/device_check.sh", carry=[".whl"], timeout_s=540)   # ON the device
#   benchmarks/device_check.sh --dry-run        # tiny sizes on this CPU: shows every section runs (~3-5 min here)
#
# Sections (each under its own time limit, the whole run under DEVICE_CHECK_LIMIT_S = 470 s):
#   1. setup: a Python with torch; the repo from src/ (no install: the device has no network, and `pip install -e .`
#      would pull torch 2.13 over its own); MetaWorld & co. from .whl/ into .device-site/ only if not importable.
#   2. tests: the `cuda`-marked tests (batched = single agents, resume bit-identical, bf16, env workers on the
#      device) and tests/test_env_workers.py.
#      The tests include the update as CUDA graphs / compiled (rl.update_graph) with device draws (rl.device_sampling):
#      graphed = eager, batched = single, resume bit-identical, bf16; and a pretraining round on the device.
#      tests/test_cuda.py also holds a Flower pretraining on cuda against the embedded engine's; it skips there unless
#      flwr and ray are importable (the image has neither, and Ray's wheel is more than a carry holds).
#   3. graphs: the TD3 update alone at K = 21 and 105: today's path (host draws, eager), device draws, CUDA graphs,
#      torch.compile (mode reduce-overhead; K = 105 only: a compile per shape costs ~1 min).
#   4. throughput: agent-steps/s at K = 21 and 105, in-process and with W env workers (auto = cores - 1).
#   5. pretrain: collection and fdrl pretraining rounds at the paper's sizes on the device.
#   6. slice: all 105 agents (raw TD3, paper sizes) for 1k warm-up + 3k update steps, 1 evaluation of 10 episodes,
#      with the update as CUDA graphs if section 3 timed them (else eager).
#   7. predict: the paper protocol's time extrapolated from 4-6 (docs/scaling.md).
# Results: runs/device-check/results.jsonl (one JSON object per line; copied to $OUT when set, with the log).
set -uo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)

DRY=0 FETCH=0
for arg in "$@"; do
  case $arg in
    --dry-run) DRY=1 ;;
    --fetch-wheels) FETCH=1 ;;
    -h|--help) sed -n 2,20p "$0"; exit 0 ;;
    *) echo "device_check.sh: unknown option $arg (try --help)" >&2; exit 2 ;;
  esac
done

WHEELS=(metaworld==3.1.1 mujoco==3.3.0 gymnasium==1.4.0 farama-notifications==0.0.6 glfw==2.11.1 pyopengl==4.0.0
        minari==0.5.4)
# what fdrl's RL and pretraining import that the device's image (KINDS.md's package list) lacks; the rest
# (numpy, scipy, imageio, absl-py, etils, cloudpickle, typer, pyarrow, safetensors, rich, torch) is there
if [ $FETCH = 1 ]; then
  exclude=$(git rev-parse --git-path info/exclude)
  grep -qx '/.whl/' "$exclude" 2>/dev/null || echo '/.whl/' >> "$exclude"
  python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl "${WHEELS[@]}" || exit 1
  ls -la .whl; du -sh .whl
  exit 0
fi

START=$(date +%s)
LIMIT=${DEVICE_CHECK_LIMIT_S:-$([ $DRY = 1 ] && echo 900 || echo 470)}  # the dry run: a loaded 2-core box
WORK=runs/device-check
rm -rf "$WORK"; mkdir -p "$WORK"
RESULTS=$WORK/results.jsonl
LOG=$WORK/device_check.log
exec > >(tee "$LOG") 2>&1
export PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-disable}  # no rendering: no EGL/GL library needed

elapsed() { echo $(( $(date +%s) - START )); }
banner() { echo; echo "=== [$(elapsed) s] $*"; }
# section NAME SECONDS COMMAND...: run under min(SECONDS, what is left of LIMIT); skip if under 15 s are left
section() {
  local name=$1 want=$2; shift 2
  local left=$(( LIMIT - $(elapsed) - 5 ))
  local budget=$(( want < left ? want : left ))
  banner "$name (limit ${budget} s)"
  if [ "$budget" -lt 15 ]; then echo "SKIPPED $name: only ${left} s left of ${LIMIT}"; return 0; fi
  timeout --signal=INT --kill-after=15 "$budget" "$@"
  local rc=$?
  [ $rc = 124 ] && echo "TIMEOUT $name after ${budget} s (results so far are in $RESULTS)"
  [ $rc != 0 ] && [ $rc != 124 ] && echo "FAILED $name (exit $rc)"
  return 0
}

banner "setup"
PY=
for candidate in "${FDRL_PYTHON:-}" .venv/bin/python python3 python; do
  [ -n "$candidate" ] && command -v "$candidate" >/dev/null && "$candidate" -c "import torch" 2>/dev/null \
    && { PY=$candidate; break; }
done
[ -z "$PY" ] && { echo "device_check: no Python with torch found (set FDRL_PYTHON)"; exit 2; }
export PYTHONPATH="$REPO/src${PYTHONPATH:+:$PYTHONPATH}"
if ! "$PY" -c "import metaworld, gymnasium, mujoco, minari" 2>/dev/null; then
  if compgen -G ".whl/*.whl" >/dev/null; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target .device-site .whl/*.whl \
      || { echo "device_check: installing .whl/ failed"; exit 2; }
    export PYTHONPATH="$PYTHONPATH:$REPO/.device-site"
  elif "$PY" -m pip download --quiet --no-deps --timeout 5 --retries 0 -d /tmp/fdrl-probe packaging >/dev/null 2>&1; then
    # a registry is reachable: the ordinary way, a venv over this Python's torch with the project installed
    "$PY" -m venv --system-site-packages .venv-device && .venv-device/bin/pip install -q -e . --no-deps \
      && .venv-device/bin/pip install -q "${WHEELS[@]}" || { echo "device_check: pip install failed"; exit 2; }
    PY=.venv-device/bin/python
  else
    echo "device_check: metaworld/gymnasium/mujoco/minari are missing and no registry is reachable: run" \
         "benchmarks/device_check.sh --fetch-wheels where PyPI is, and carry .whl"
    exit 2
  fi
fi
"$PY" -c "import fdrl, sys; assert fdrl.__file__.startswith('$REPO'), fdrl.__file__" \
  || { echo "device_check: fdrl does not resolve into $REPO/src"; exit 2; }
echo "python: $(command -v "$PY") ($("$PY" -c 'import sys; print(sys.version.split()[0])'))"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
CHECK=("$PY" benchmarks/device_check.py --results "$RESULTS" --work "$WORK")
"${CHECK[@]}" info || echo "FAILED info"

if [ $DRY = 1 ]; then
  DEVICE=cpu
  section tests 120 "$PY" -m pytest -q -p no:cacheprovider -m "cuda or not slow" tests/test_cuda.py \
    tests/test_env_workers.py -k "cuda or auto"
  # no compile here: minutes of g++ on a loaded 2-core box (tests/test_update_graph.py compiles the same function)
  section graphs 60 "${CHECK[@]}" graphs --tiny --device $DEVICE --agents 3 --paths today,device-sampling --steps 10 \
    --repeats 1
  section throughput 120 "${CHECK[@]}" throughput --tiny --device $DEVICE --agents 3 --env-workers 1,2 --steps 20 \
    --warmup 40 --repeats 1
  section pretrain 150 "${CHECK[@]}" pretrain --tiny --device $DEVICE --rounds 2
  section slice 120 "${CHECK[@]}" slice --tiny --device $DEVICE --agents 6 --env-workers 2 --warmup 60 --steps 100 \
    --eval-every 80
else
  DEVICE=cuda
  "$PY" -c "import torch; assert torch.cuda.is_available()" || { echo "device_check: torch sees no CUDA device"; exit 2; }
  section tests 140 "$PY" -m pytest -q -p no:cacheprovider -m "cuda or not slow" tests/test_cuda.py tests/test_env_workers.py
  section graphs 80 "${CHECK[@]}" graphs --device $DEVICE --agents 21,105 --paths today,device-sampling,cudagraph,compile \
    --compile-agents 105 --steps 200 --repeats 2
  section throughput 70 "${CHECK[@]}" throughput --device $DEVICE --agents 21,105 --env-workers 1,0 --steps 200 \
    --warmup 300 --repeats 2
  section pretrain 90 "${CHECK[@]}" pretrain --device $DEVICE --rounds 2
  GRAPH=off  # the slice's update: CUDA graphs where section 3 timed them at K = 105
  grep -q '"section": "graphs".*"agents": 105, "path": "cudagraph"' "$RESULTS" 2>/dev/null && GRAPH=cudagraph
  section slice 90 "${CHECK[@]}" slice --device $DEVICE --agents 105 --env-workers 0 --warmup 1000 --steps 3000 \
    --eval-every 3500 --update-graph $GRAPH
fi
banner "predict"
"${CHECK[@]}" predict $([ $DRY = 1 ] && echo --tiny) || echo "FAILED predict"
banner "done in $(elapsed) s (limit ${LIMIT} s); results: $RESULTS"
if [ -n "${OUT:-}" ]; then cp "$RESULTS" "$LOG" "$OUT/" 2>/dev/null; fi
exit 0
