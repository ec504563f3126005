#!/usr/bin/env bash
# The whole Tail3 paper run in as few GPU commands as possible, each one the same call:
#   RUN=/tmp/runs/paper bash experiments/gpu_harness/gpu_paper_session.sh [extra sweep args]   (from the repository root)
# Each call runs experiments/gpu_harness/gpu_paper_run.sh with what is left of CMD_LIMIT (default 560 s). Chain
# further calls within the machine's warm window until "sweep exit code 0"; the call that completes the run also
# writes $OUT/gap_decomposition_gpu.{json,md} from its checkpoints.
# The planner's returns are XLA's (the sweep has no other rollout; the fused Pallas kernel, which lost on an H200,
# is measured by experiments/pallas_rollout/).
# SLIM=FILE.tgz or .txz: start $RUN from an evaluation-only copy (experiments/gpu_harness/slim_run.py) and evaluate it.
set -u
T0=$(date +%s)
RUN=${RUN:-/tmp/runs/paper}; export RUN
mkdir -p "$RUN"
. experiments/gpu_harness/gpu_env.sh || exit 1  # the wheels into /tmp/site once per machine (WHEELS=dir), PYTHONPATH; SLIM=copy.tgz or .txz into $RUN
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
LEFT=$(( ${CMD_LIMIT:-560} - ($(date +%s) - T0) - 25 ))
echo "time limit $LEFT s"
TIME_LIMIT=$LEFT bash experiments/gpu_harness/gpu_paper_run.sh "$@" | tee /tmp/session_run.log
# once the run is complete, and while its checkpoints are still on this machine: where the light-robust gap
# comes from, per output dimension (experiments/gap_decomposition/gap_decomposition.py; about a minute)
REM=$(( ${CMD_LIMIT:-560} + 25 - ($(date +%s) - T0) ))
if grep -q "sweep exit code 0" /tmp/session_run.log && [ -n "${OUT:-}" ] && [ "$REM" -gt 45 ]; then
  timeout "$REM" python3 experiments/gap_decomposition/gap_decomposition.py "$RUN" --out "$OUT/gap_decomposition_gpu.json" 2>&1 \
    | grep -v -i warn | tail -6
  echo "gap_decomposition exit code ${PIPESTATUS[0]} (124: out of time)"
fi
