#!/usr/bin/env bash
# Run the benchmark scripts (the product's scripts/benchmarks/ and the lab's) on the current machine and put their
# JSON/Markdown in OUTDIR.
#   bash experiments/gpu_harness/run_benchmarks.sh OUTDIR [part]   (from the repository root)
#   part: train_step | guard | mpc | env | episode | concurrent | policy | kernel | all (default); kernel, concurrent
#   (programs at once on one card) and the device trace in policy only on a GPU
# On the GPU machine (see ../shared/device/README.md) run it after installing the carried wheels.
set -u
out=${1:?usage: run_benchmarks.sh OUTDIR [part]}
part=${2:-all}
mkdir -p "$out"
py=${PYTHON:-python3}
plat=$($py -c 'import jax; print(jax.devices()[0].platform)' 2>/dev/null)
run() { echo "== $*"; "$@" 2>&1 | grep -v -i "warp" | tail -40; }
if [[ $part == all || $part == train_step ]]; then
  run $py scripts/benchmarks/train_step.py --agents 1 36 --steps 2000 --out "$out/bench_train_step_$plat.json"
fi
if [[ $part == all || $part == guard ]]; then
  run $py experiments/guard_fusion/bench_guard_fusion.py --agents 1 36 --steps 100 --rounds 2 --out "$out/bench_guard_fusion_$plat.json"
fi
if [[ $part == all || $part == mpc ]]; then
  run $py scripts/benchmarks/mpc.py --out "$out/bench_mpc_$plat.json"
fi
if [[ $part == all || $part == env ]]; then
  run $py scripts/benchmarks/env.py --out "$out/bench_env_$plat.json" --md "$out/bench_env_$plat.md"
fi
if [[ $part == all || $part == episode ]]; then
  run $py scripts/benchmarks/episode.py --agents 1 12 36 --collect host --steps ${EPISODE_STEPS:-500} \
      --fill 50000 --out "$out/bench_episode_$plat.json"
  run $py scripts/benchmarks/episode.py --agents 1 36 --collect jit --steps 200 --fill 10000 \
      --out "$out/bench_episode_jit_$plat.json"
fi
if [[ ($part == all || $part == concurrent) && $plat == gpu ]]; then
  run $py experiments/concurrency/bench_concurrent.py --procs 1 3 --agents 12 --single 36 --out "$out/bench_concurrent_$plat.json"
fi
if [[ $part == all || $part == policy ]]; then
  run $py scripts/benchmarks/policy.py --agents 1 36 --out "$out/bench_policy_$plat.json"
  run $py experiments/collect_diagnosis/bench_physics_gaps.py --out "$out/physics_gaps_$plat.json"
  if [[ $plat == gpu ]]; then
    run $py experiments/collect_diagnosis/profile_policy.py --out "$out/profile_policy_$plat.jsonl"
  fi
fi
if [[ ($part == all || $part == kernel) && $plat == gpu ]]; then
  run $py experiments/pallas_rollout/bench_kernel.py --out "$out/bench_kernel_$plat.json"
fi
