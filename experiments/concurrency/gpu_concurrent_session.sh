#!/usr/bin/env bash
# Several paper-preset sweeps at once on one GPU, each its own process and run directory (the wall time of the paper
# runs, the ablations): groups of 12 agents leave the card idle much of the time (the policy step is launch-latency
# bound and the native physics runs on the host), so two or three processes may overlap where one program cannot.
#   bash experiments/concurrency/gpu_concurrent_session.sh NAME='SWEEP ARGS' [NAME='SWEEP ARGS' ...]
# e.g. bash experiments/concurrency/gpu_concurrent_session.sh no_hrg='--task tail3 --conditions no_hrg' \
#        no_mmb='--task tail3 --conditions no_mmb'
# NAME: letters, digits and '_'. Job NAME runs `experiments/gpu_harness/gpu_paper_run.sh SWEEP ARGS` with
# RUN=$RUNS/NAME (RUNS default /tmp/runs) and its own copy of the GPU-memory share (XLA_PYTHON_CLIENT_MEM_FRACTION =
# 0.85 / jobs unless set); each process's physics threads are the worm env's default (a quarter of the CPUs, at most
# 4). SLIM_NAME=copy.txz starts job NAME from an evaluation-only copy (experiments/gpu_harness/slim_run.py), as SLIM
# does for gpu_paper_session.sh.
# Every job stops by CMD_LIMIT (default 560 s) with a checkpoint; chain the same command on the held machine until
# every job has printed "sweep exit code 0". A job that completes also writes its gap decomposition (when at least 45
# s are left; an evaluation-only copy has none) and is skipped by later commands. What comes back: $OUT/concurrent.json (per job: exit code, wall
# time, episodes done; the card) and the jobs' files (results.tgz, gap_decomposition_gpu.*, slim.tgz.part_*) as one
# tar in 15-MB parts, $OUT/jobs.tar.part_*: `cat jobs.tar.part_* | tar x` gives NAME/<file> per job.
# MPS=1 runs the jobs under NVIDIA's Multi-Process Service (nvidia-cuda-mps-control -d, pipe and log directories under
# /tmp, stopped when the command ends), so that the processes' kernels may share the card instead of taking turns
# (experiments/concurrency/bench_concurrent.py --mps measures both); without the control program the jobs run without it, as
# concurrent.json's "mps" says. Results never depend on it.
# Without a GPU (a dry run on the CPU) it runs the same way on the CPU's backend.
set -u
T0=$(date +%s)
[ $# -ge 1 ] || { echo "usage: $0 NAME='SWEEP ARGS' [NAME='SWEEP ARGS' ...]" >&2; exit 2; }
names=(); declare -A ARGS
for spec in "$@"; do
  name=${spec%%=*}
  if [ "$name" = "$spec" ] || ! [[ "$name" =~ ^[A-Za-z0-9_]+$ ]]; then
    echo "job '$spec': expected NAME='SWEEP ARGS' with NAME of letters, digits and '_'" >&2; exit 2
  fi
  [ -n "${ARGS[$name]+x}" ] && { echo "job $name given twice" >&2; exit 2; }
  names+=("$name"); ARGS[$name]=${spec#*=}
done
N=${#names[@]}
RUNS=${RUNS:-/tmp/runs}
. experiments/gpu_harness/gpu_env.sh || exit 1  # the wheels into /tmp/site once, before the jobs start (they would race)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
nvidia-smi -L 2>/dev/null || echo "no nvidia-smi: $(python3 -c 'import jax; print(jax.default_backend())' 2>/dev/null)"
O=/tmp/concurrent_out; rm -rf "$O"; mkdir -p "$O"
FRAC=${XLA_PYTHON_CLIENT_MEM_FRACTION:-$(python3 -c "print(round(0.85 / $N, 3))")}
CMD_LIMIT=${CMD_LIMIT:-560}
MPS_ON=0
if [ "${MPS:-0}" = 1 ]; then
  if command -v nvidia-cuda-mps-control > /dev/null; then
    export CUDA_MPS_PIPE_DIRECTORY=/tmp/lira_mps_pipe CUDA_MPS_LOG_DIRECTORY=/tmp/lira_mps_log
    mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
    # a daemon left by a command that was killed (no EXIT trap on SIGKILL) is stopped first
    echo quit | nvidia-cuda-mps-control > /dev/null 2>&1 && sleep 1
    if nvidia-cuda-mps-control -d; then
      MPS_ON=1; trap 'echo quit | nvidia-cuda-mps-control' EXIT; echo "MPS control daemon started"
    else
      unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY
      echo "MPS=1: nvidia-cuda-mps-control -d failed; the jobs run without MPS"
    fi
  else
    echo "MPS=1: no nvidia-cuda-mps-control on this machine; the jobs run without MPS"
  fi
fi
for name in "${names[@]}"; do
  run="$RUNS/$name"; mkdir -p "$run" "$O/$name"
  if [ -f "$run/.done" ]; then
    echo "$name: complete in an earlier command, skipped"; echo skipped > "$O/$name/status"; continue
  fi
  slimvar="SLIM_$name"
  (
    # gpu_env.sh (sourced by gpu_paper_run.sh) unpacks SLIM into RUN when RUN has no sweep.json yet
    export RUN="$run" OUT="$O/$name" XLA_PYTHON_CLIENT_MEM_FRACTION=$FRAC SLIM="${!slimvar:-}"
    S=$(date +%s)
    # shellcheck disable=SC2086  # the job's sweep args are words
    TIME_LIMIT=$(( CMD_LIMIT - (S - T0) - 25 )) bash experiments/gpu_harness/gpu_paper_run.sh ${ARGS[$name]} \
      > "$O/$name/log" 2>&1
    E=$(date +%s)
    rc=$(sed -n 's/^sweep exit code \([0-9]*\)$/\1/p' "$O/$name/log" | tail -1)
    echo "${rc:-none} $S $E" > "$O/$name/status"
    REM=$(( CMD_LIMIT + 25 - (E - T0) ))
    if [ "$rc" = 0 ] && [ "$REM" -gt 45 ]; then
      timeout "$REM" python3 experiments/gap_decomposition/gap_decomposition.py "$run" --out "$OUT/gap_decomposition_gpu.json" \
        > "$O/$name/gap.log" 2>&1
      grc=$?
      echo "gap_decomposition exit code $grc" >> "$O/$name/gap.log"
      # done unless the decomposition ran out of time (an evaluation-only copy has no buffers to decompose: exit 2,
      # and nothing to do in a later command either)
      [ "$grc" != 124 ] && touch "$run/.done"
    fi
  ) &
done
wait
python3 - "$O" "$T0" "$MPS_ON" "${names[@]}" <<'PY'
import json, os, re, subprocess, sys, time
o, t0, mps, names = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1", sys.argv[4:]
try:
    card = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                          text=True).stdout.strip() or "cpu"
except OSError:
    card = "cpu"
jobs = {}
for n in names:
    st = open(os.path.join(o, n, "status")).read().split()
    log = open(os.path.join(o, n, "log")).read() if os.path.exists(os.path.join(o, n, "log")) else ""
    ep = re.findall(r"time limit reached after episode (\d+)", log)
    jobs[n] = (dict(status="complete in an earlier command") if st == ["skipped"] else
               dict(exit_code=None if st[0] == "none" else int(st[0]), start_s=int(st[1]) - t0,
                    wall_s=int(st[2]) - int(st[1]), stopped_after_episode=int(ep[-1]) if ep else None))
out = dict(card=card, mps=mps, jobs=jobs, command_wall_s=int(time.time()) - t0, time=time.strftime("%Y-%m-%dT%H:%M:%S"))
json.dump(out, open(os.path.join(o, "concurrent.json"), "w"), indent=1)
print(json.dumps(out))
PY
for name in "${names[@]}"; do
  echo "== $name: $(cat "$O/$name/status")"; [ -f "$O/$name/log" ] && grep -v -i warn "$O/$name/log" | tail -4
  [ -f "$O/$name/gap.log" ] && grep -v -i warn "$O/$name/gap.log" | tail -2
done
if [ -n "${OUT:-}" ]; then
  cp "$O/concurrent.json" "$OUT/"
  (cd "$O" && tar cf /tmp/concurrent_jobs.tar --exclude=status "${names[@]}") && split -b 15m /tmp/concurrent_jobs.tar "$OUT/jobs.tar.part_"
  ls -la "$OUT"
fi
exit 0
