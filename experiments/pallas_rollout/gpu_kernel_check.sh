#!/usr/bin/env bash
# Is the fused Pallas rollout (experiments/pallas_rollout/kernels.py) correct and faster on this GPU? One command,
# about 4 minutes, everything side by side on one card:
#   0. the returns function alone, xla vs pallas at blocks 32/64/128 × 4/8 warps (experiments/pallas_rollout/bench_kernel.py);
#   1. the policy step of 36 agents (unrolled planner, full float32), xla vs pallas (scripts/benchmarks/policy.py
#      through experiments/pallas_rollout/with_kernel.py): median / p99 ms and the executed actions (their largest
#      difference is printed);
#   2. a device trace of the pallas step (kernels per call, busy vs span), appended to the xla profile;
#   3. the policy step with the XLA rollout at the float32-accurate dot algorithms BF16_BF16_F32_X6 and
#      TF32_TF32_F32_X3 (tensor cores), their actions against float32's;
#   4. one training episode, 36 agents, xla vs pallas (collection and learning seconds; EPISODES=0 skips it).
# BRIEF=1 runs steps 1 and 3 only.
#   bash experiments/pallas_rollout/gpu_kernel_check.sh   (from the repository root)
# Every step has a timeout (a compile that hangs must not eat the command). Results, with every step's whole log
# (<step>.log), packed into $OUT/kernel_check.tgz (at most 8 files come back): bench_kernel_gpu.{json,md},
# bp_<rollout or precision>.{json,md}, act_<rollout or precision>.npz, profile_policy_gpu.{jsonl,md},
# bench_episode_<rollout>.{json,md}.
set -u
. experiments/gpu_harness/gpu_env.sh || exit 1  # the wheels into /tmp/site once per machine (WHEELS=dir), PYTHONPATH
O=/tmp/kernel_out; rm -rf "$O"; mkdir -p "$O"  # nothing stale from an earlier call
pack() { if [ -n "${OUT:-}" ]; then tar czf "$OUT/kernel_check.tgz" -C "$O" .; fi; }  # after every step
K="python3 experiments/pallas_rollout/with_kernel.py"  # a script with the kernel as the planner's returns
nvidia-smi -L
if [ "${BRIEF:-0}" != 1 ]; then  # BRIEF=1: only the policy-step comparisons (steps 1, 3)
timeout 150 python3 experiments/pallas_rollout/bench_kernel.py --blocks 32 64 128 --warps 4 8 \
  --out "$O/bench_kernel_gpu.json" 2>&1 | tee "$O/bench_kernel.log" | grep -v -i warn | tail -9
pack
fi
for r in xla pallas; do
  timeout 150 $K --rollout $r scripts/benchmarks/policy.py --agents 36 --loops unrolled --cases act \
    --save-actions "$O/act_$r.npz" --out "$O/bp_$r.json" 2>&1 | tee "$O/bp_$r.log" | grep -v -i warn | grep "^| 36\|Error\|error" | tail -5
  pack
done
# the XLA rollout with float32-accurate dot algorithms on tensor cores (sweep --matmul-precision)
for p in BF16_BF16_F32_X6 TF32_TF32_F32_X3; do
  timeout 120 python3 scripts/benchmarks/policy.py --agents 36 --loops unrolled --cases act --precision $p \
    --save-actions "$O/act_$p.npz" --out "$O/bp_$p.json" 2>&1 | tee "$O/bp_$p.log" | grep -v -i warn | grep "^| 36\|Error\|error" | tail -5
  pack
done
python3 - "$O" <<'PY'
import glob, os, sys, numpy as np
o, k = sys.argv[1], "agents36_unrolled"
for f in sorted(glob.glob(f"{o}/act_*.npz")):
    name = os.path.basename(f)[4:-4]
    if name == "xla":
        continue
    try:
        print(f"executed actions, {name} vs xla (highest): max |diff| = "
              f"{np.max(np.abs(np.load(f)[k] - np.load(f'{o}/act_xla.npz')[k])):.3g}")
    except Exception as e:  # a case failed above
        print(f"{name}: no comparison:", e)
PY
if [ "${BRIEF:-0}" != 1 ]; then
cp experiments/collect_diagnosis/results/profile_policy_gpu.jsonl "$O/" 2>/dev/null
timeout 120 $K --rollout pallas experiments/collect_diagnosis/profile_policy.py --label pallas \
  --out "$O/profile_policy_gpu.jsonl" 2>&1 | tee "$O/profile_pallas.log" | grep -v -i warn | tail -2
pack
fi
for r in $([ "${EPISODES:-1}" = 0 ] || [ "${BRIEF:-0}" = 1 ] || echo xla pallas); do  # EPISODES=0 skips the episode benchmark
  timeout 120 $K --rollout $r scripts/benchmarks/episode.py --agents 36 --collect host --steps 500 --fill 50000 \
    --out "$O/bench_episode_$r.json" 2>&1 | tee "$O/bench_episode_$r.log" | grep -v -i warn | grep "^| host" | tail -2
  pack
done
ls -la "$O"
pack
exit 0
