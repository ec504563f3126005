#!/usr/bin/env bash
# The whole Tail3 paper run (issue 5) in as few GPU commands as possible, each one the same call:
#   RUN=/tmp/runs/paper bash scripts/gpu_paper_session.sh
# With PALLAS=1 the first command on a machine decides the planner's rollout on this card: it times the 36-agent
# policy step with --rollout xla and pallas (scripts/bench_policy.py, 200 calls each), compares the executed actions, and
# keeps pallas only if it compiled, its actions match xla's to ACT_TOL (default 0.05) and its median step is
# at least 5 % faster. The choice is written to $RUN/rollout so that every later command resumes the same run
# (the checkpoint fingerprint includes the rollout). Then it runs scripts/gpu_paper_run.sh with what is left of
# CMD_LIMIT (default 560 s). Chain further calls within the machine's warm window until "sweep exit code 0";
# the call that completes the run also writes $OUT/gap_decomposition_gpu.{json,md} from its checkpoints.
# Without PALLAS=1 (or REQUIRE=pallas) it writes xla at once and spends no GPU time on the comparison: on an H200
# the pallas policy step of 36 agents was 2x slower than xla's (8.2 vs 4.0 ms, results/pallas_check_h200/).
# SLIM=FILE.tgz or .txz: start $RUN from an evaluation-only copy (scripts/slim_run.py) and evaluate it.
# REQUIRE=pallas: start the run only if pallas was chosen; otherwise exit with code 3 right after the choice (so
# that the same command can go on with other work, e.g. `...; [ $? = 3 ] && bash scripts/gpu_paper_run.sh ...`).
set -u
T0=$(date +%s)
RUN=${RUN:-/tmp/runs/paper}; export RUN
mkdir -p "$RUN"
. scripts/gpu_env.sh || exit 1  # the wheels into /tmp/site once per machine (WHEELS=dir), PYTHONPATH; SLIM=copy.tgz or .txz into $RUN
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
O=/tmp/session_out  # packed into $OUT/rollout_choice.tgz (at most 8 files come back)
[ "${REQUIRE:-}" = pallas ] && PALLAS=1
if [ ! -f "$RUN/rollout" ] && [ "${PALLAS:-0}" != 1 ]; then
  echo xla > "$RUN/rollout"
  echo "rollout: xla (pallas not tried; PALLAS=1 tries it)"
elif [ ! -f "$RUN/rollout" ]; then
  rm -rf "$O"; mkdir -p "$O"  # nothing stale from an earlier call
  for r in xla pallas; do
    # the whole log comes back (bp_<rollout>.log): a failure must say why
    timeout 150 python3 scripts/bench_policy.py --agents 36 --loops unrolled --cases act --rollout $r \
      --save-actions "$O/act_$r.npz" --out "$O/bp_$r.json" > "$O/bp_$r.log" 2>&1
    echo "bench_policy --rollout $r: exit code $? (124: the 150-s timeout)"
    grep -v -i warn "$O/bp_$r.log" | grep "^| 36" | tail -2
  done
  python3 scripts/choose_rollout.py "$O" "$RUN/rollout" "${ACT_TOL:-0.05}"
  [ -n "${OUT:-}" ] && tar czf "$OUT/rollout_choice.tgz" -C "$O" .
fi
R=$(cat "$RUN/rollout" 2>/dev/null || echo xla)
if [ "${REQUIRE:-}" = pallas ] && [ "$R" != pallas ]; then
  echo "rollout $R: the run is not started (REQUIRE=pallas); exit code 3"
  exit 3
fi
LEFT=$(( ${CMD_LIMIT:-560} - ($(date +%s) - T0) - 25 ))
echo "rollout $R, time limit $LEFT s"
TIME_LIMIT=$LEFT bash scripts/gpu_paper_run.sh --rollout "$R" "$@" | tee /tmp/session_run.log
# once the run is complete, and while its checkpoints are still on this machine: where the light-robust gap
# comes from, per output dimension (scripts/gap_decomposition.py; about a minute)
REM=$(( ${CMD_LIMIT:-560} + 25 - ($(date +%s) - T0) ))
if grep -q "sweep exit code 0" /tmp/session_run.log && [ -n "${OUT:-}" ] && [ "$REM" -gt 45 ]; then
  timeout "$REM" python3 scripts/gap_decomposition.py "$RUN" --out "$OUT/gap_decomposition_gpu.json" 2>&1 \
    | grep -v -i warn | tail -6
  echo "gap_decomposition exit code ${PIPESTATUS[0]} (124: out of time)"
fi
