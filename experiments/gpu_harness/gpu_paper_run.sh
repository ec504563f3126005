#!/usr/bin/env bash
# One GPU command of the Tail3 paper-preset run: resume the run in $RUN (default /tmp/runs/paper),
# stop after TIME_LIMIT seconds with a checkpoint (and leave the evaluation to the next command when fewer than
# EVAL_RESERVE seconds, default 150, are left once training ends), and pack the small result files into
# $OUT/results.tgz. Chain the commands within the machine's warm window (30 s); the fourth is seldom needed.
# A command that ends with training complete but no evaluation also returns $OUT/slim.tgz.part_* (an
# evaluation-only copy, experiments/gpu_harness/slim_run.py); SLIM=that.tgz on a later machine evaluates it there.
#   bash experiments/gpu_harness/gpu_paper_run.sh [extra sweep args]   (from the repository root)
set -u
RUN=${RUN:-/tmp/runs/paper}
LIMIT=${TIME_LIMIT:-520}
. experiments/gpu_harness/gpu_env.sh || exit 1  # the wheels into /tmp/site once per machine (WHEELS=dir), PYTHONPATH; SLIM=copy.tgz or .txz into $RUN
# compiled programs survive between the commands of one held machine (each resume would recompile)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
nvidia-smi -L
python3 -m lira_jax.sweep --preset paper --task tail3 --conditions nominal,full,proposal --out "$RUN" \
  --resume --time-limit "$LIMIT" --eval-reserve "${EVAL_RESERVE:-150}" --no-progress "$@" 2>&1 | grep -v -i warp | tail -30
rc=${PIPESTATUS[0]}
echo "sweep exit code $rc"
if [ -n "${OUT:-}" ]; then
  (cd "$RUN" && tar czf "$OUT/results.tgz" --exclude=checkpoints .)
  # trained to the end but stopped before the evaluation (exit 3): bring back an evaluation-only copy, in
  # 15-MB parts (the limit on a returned file), in case the machine is gone before the next command
  if [ "$rc" = 3 ] && python3 - "$RUN" <<'PY'
import json, os, sys
run = sys.argv[1]
eps = json.load(open(os.path.join(run, "sweep.json")))["settings"]["episodes"]
groups = [os.path.join(r, "checkpoints") for r, d, f in os.walk(run) if "checkpoints" in d]
done = [g for g in groups if str(eps) in os.listdir(g)]
sys.exit(0 if groups and len(done) == len(groups) else 1)
PY
  then
    rm -rf /tmp/slim_run && python3 experiments/gpu_harness/slim_run.py "$RUN" /tmp/slim_run --tar /tmp/slim_run.tgz > /tmp/slim_run.log 2>&1 \
      && split -b 15m /tmp/slim_run.tgz "$OUT/slim.tgz.part_" \
      && echo "evaluation-only copy: \$OUT/slim.tgz.part_* (cat them into one .tgz; SLIM=that.tgz resumes it)"
    grep -v -i warn /tmp/slim_run.log | tail -3
  fi
  ls -la "$OUT"
fi
exit 0
