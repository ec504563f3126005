#!/usr/bin/env bash
# Where does a training episode's collection time go on the GPU machine? (The Tail3 paper run collected at 9.4 ms
# per control step, the episode benchmark at 5.7.) One command, about 5 minutes:
#   1. native physics alone, 36 worms, 1/4/8/16 threads;
#   2. the sweep's own path (paper preset, 4 episodes, no evaluation; the env's default physics threads):
#      per-episode policy vs physics seconds from its metrics;
#   3. the episode benchmark, 1 and 36 agents, host driver, 500 steps (the speed-up side by side);
#   4. the planner alone at matmul precision highest vs default; GPU clocks/power logged throughout.
# Results into $OUT: env.json, sweep.jsonl, bench_episode.{json,md}, mpc_<precision>.{json,md}, cpu.txt, smi.csv.
#   bash experiments/collect_diagnosis/gpu_collect_diagnosis.sh   (from the repository root)
set -u
. experiments/gpu_harness/gpu_env.sh || exit 1  # the wheels into /tmp/site once per machine (WHEELS=dir), PYTHONPATH
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
O=${OUT:-/tmp/diag_out}; mkdir -p "$O"
nvidia-smi --query-gpu=timestamp,clocks.sm,clocks.max.sm,power.draw,temperature.gpu,utilization.gpu \
  --format=csv -lms 2000 > "$O/smi.csv" 2>&1 &
SMI=$!
{ nvidia-smi -L; nproc; lscpu | grep -E "Model name|^CPU\(s\)|Thread|MHz"; } | tee "$O/cpu.txt"
python3 scripts/benchmarks/env.py --backends mujoco --native-batches 36 --nthreads 1,4,8,16 --out "$O/env.json" \
  2>&1 | grep -v -i warn | tail -8
rm -rf /tmp/diag_sweep
python3 -m lira_jax.sweep --preset paper --task tail3 --episodes 4 --no-eval --no-progress --out /tmp/diag_sweep \
  2>&1 | grep -v -i warn | tail -3
cp /tmp/diag_sweep/tail3/main/metrics.jsonl "$O/sweep.jsonl"
python3 - "$O/sweep.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
for r in rows[::36]:
    print(f"ep {r['episode']}: collect {r['wall_collect_s']:.2f} s = policy "
          f"{r['wall_policy_s']:.2f} + physics {r['wall_env_s']:.2f}; learn {r['wall_learn_s']:.2f} s")
PY
python3 scripts/benchmarks/episode.py --agents 1 36 --collect host --steps 500 --out "$O/bench_episode.json" \
  2>&1 | grep -v -i warn | tail -6
for prec in highest default; do
  python3 scripts/benchmarks/mpc.py --cases vmap36_1024,single_1024 --calls 100 --matmul-precision $prec \
    --out "$O/mpc_$prec.json" 2>&1 | grep -E "^(vmap|single)"
done
kill $SMI
ls -la "$O"
