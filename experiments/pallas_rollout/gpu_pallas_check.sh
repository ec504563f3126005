#!/usr/bin/env bash
# Does the fused Pallas rollout (experiments/pallas_rollout/kernels.py) compile on this GPU with its H steps as one
# fori_loop body, and at which dot precision is it fastest? About 3-5 minutes, side by side on one card:
#   1. the returns function alone (experiments/pallas_rollout/bench_kernel.py, 36 agents × 256 candidates × H = 12,
#      blocks 32/64, 4 warps), one process per kernel dot precision (highest = float32 FMA, TF32_TF32_F32_X3,
#      BF16_BF16_F32_X6), each with a 100-s timeout; first call (compile) seconds, median µs, largest difference from
#      XLA float32;
#   2. the 36-agent policy step (scripts/benchmarks/policy.py through experiments/pallas_rollout/with_kernel.py,
#      unrolled planner, 1024 candidates) with the xla and the pallas rollout at float32, and pallas at each
#      precision that compiled in 1 (its XLA parts at that precision too).
#   bash experiments/pallas_rollout/gpu_pallas_check.sh   (from the repository root)
# Results and whole logs: $OUT/pallas_check.tgz. CHOOSE=FILE: write the verdict to FILE
# (experiments/pallas_rollout/choose_rollout.py): pallas if its float32 policy step compiled, its executed actions
# are within ACT_TOL (default 0.05) of xla's and its median step is at least 5 % faster; else xla.
set -u
. experiments/gpu_harness/gpu_env.sh || exit 1  # the wheels into /tmp/site once per machine (WHEELS=dir), PYTHONPATH
O=/tmp/pallas_out; rm -rf "$O"; mkdir -p "$O"
pack() { if [ -n "${OUT:-}" ]; then tar czf "$OUT/pallas_check.tgz" -C "$O" .; fi; }
K="python3 experiments/pallas_rollout/with_kernel.py"  # a script with the kernel as the planner's returns
nvidia-smi -L
ok=()
for p in highest TF32_TF32_F32_X3 BF16_BF16_F32_X6; do
  timeout 100 python3 experiments/pallas_rollout/bench_kernel.py --candidates 256 --blocks 32 64 --warps 4 --calls 100 \
    --precisions $p --out "$O/bk_$p.json" > "$O/bk_$p.log" 2>&1
  echo "bench_kernel --precisions $p: exit code $? (124: the 100-s timeout)"
  grep '^{' "$O/bk_$p.log" | cut -c1-240
  grep -q '"rollout": "pallas"' "$O/bk_$p.log" && ok+=("$p")
  pack
done
for r in xla pallas; do
  timeout 120 $K --rollout $r scripts/benchmarks/policy.py --agents 36 --loops unrolled --cases act \
    --save-actions "$O/act_$r.npz" --out "$O/bp_$r.json" > "$O/bp_$r.log" 2>&1
  echo "policy step, rollout $r: exit code $?"; grep "^| 36" "$O/bp_$r.log" | tail -1
  pack
  [ ${#ok[@]} = 0 ] && break
done
for p in "${ok[@]}"; do
  [ "$p" = highest ] && continue
  timeout 100 $K --rollout pallas scripts/benchmarks/policy.py --agents 36 --loops unrolled --cases act --precision $p \
    --save-actions "$O/act_pallas_$p.npz" --out "$O/bp_pallas_$p.json" > "$O/bp_pallas_$p.log" 2>&1
  echo "policy step, rollout pallas, precision $p: exit code $?"; grep "^| 36" "$O/bp_pallas_$p.log" | tail -1
  pack
done
python3 - "$O" <<'PY'
import glob, os, sys, numpy as np
o, k = sys.argv[1], "agents36_unrolled"
if os.path.exists(f"{o}/act_xla.npz"):
    ref = np.load(f"{o}/act_xla.npz")[k]
    for f in sorted(glob.glob(f"{o}/act_pallas*.npz")):
        print(f"{os.path.basename(f)[4:-4]}: executed actions max |diff| from xla float32 "
              f"{float(np.max(np.abs(np.load(f)[k] - ref))):.3g}")
PY
if [ -n "${CHOOSE:-}" ]; then
  python3 experiments/pallas_rollout/choose_rollout.py "$O" "$CHOOSE" "${ACT_TOL:-0.05}"
fi
