#!/usr/bin/env bash
# One GPU command of the Tail3 paper-preset run (issue 5): resume the run in $RUN (default /tmp/runs/paper),
# stop after TIME_LIMIT seconds with a checkpoint (and leave the evaluation to the next command when fewer than
# EVAL_RESERVE seconds, default 150, are left once training ends), and pack the small result files into
# $OUT/results.tgz. Chain the commands within the machine's warm window (30 s); the fourth is seldom needed.
#   bash scripts/gpu_paper_run.sh [extra sweep args]
set -u
RUN=${RUN:-/tmp/runs/paper}
LIMIT=${TIME_LIMIT:-520}
if [ ! -d /tmp/site/mujoco ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
# compiled programs survive between the commands of one held machine (each resume would recompile)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
nvidia-smi -L
python3 -m lira_jax.sweep --preset paper --task tail3 --conditions nominal,full,proposal --out "$RUN" \
  --resume --time-limit "$LIMIT" --eval-reserve "${EVAL_RESERVE:-150}" --no-progress "$@" 2>&1 | grep -v -i warp | tail -30
rc=${PIPESTATUS[0]}
echo "sweep exit code $rc"
if [ -n "${OUT:-}" ]; then
  (cd "$RUN" && tar czf "$OUT/results.tgz" --exclude=checkpoints .)
  ls -la "$OUT"
fi
exit 0
