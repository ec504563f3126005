#!/usr/bin/env bash
# Is the fused Pallas rollout (lira_jax.kernels, --rollout pallas) correct and faster on this GPU? One
# command, about 4 minutes, everything side by side on one card:
#   0. the returns function alone, xla vs pallas at blocks 32/64/128 × 4/8 warps (scripts/bench_kernel.py);
#   1. the policy step of 36 agents (unrolled planner, full float32), xla vs pallas: median / p99 ms and the
#      executed actions (their largest difference is printed);
#   2. a device trace of the pallas step (kernels per call, busy vs span), appended to the xla profile;
#   3. one training episode, 36 agents, xla vs pallas (collection and learning seconds).
# Every step has a timeout (a compile that hangs must not eat the command). Results, with every step's whole log (<step>.log), packed into $OUT/kernel_check.tgz (at most 8 files come back):
# bench_kernel_gpu.{json,md}, bp_<rollout>.{json,md}, act_<rollout>.npz, profile_policy_gpu.{jsonl,md},
# bench_episode_<rollout>.{json,md}.
set -u
if [ ! -d /tmp/site/mujoco ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
O=/tmp/kernel_out; rm -rf "$O"; mkdir -p "$O"  # nothing stale from an earlier call
pack() { if [ -n "${OUT:-}" ]; then tar czf "$OUT/kernel_check.tgz" -C "$O" .; fi; }  # after every step
nvidia-smi -L
timeout 150 python3 scripts/bench_kernel.py --blocks 32 64 128 --warps 4 8 --out "$O/bench_kernel_gpu.json" 2>&1 \
  | tee "$O/bench_kernel.log" | grep -v -i warn | tail -9
pack
for r in xla pallas; do
  timeout 150 python3 scripts/bench_policy.py --agents 36 --loops unrolled --cases act --rollout $r \
    --save-actions "$O/act_$r.npz" --out "$O/bp_$r.json" 2>&1 | tee "$O/bp_$r.log" | grep -v -i warn | grep "^| 36\|Error\|error" | tail -5
  pack
done
python3 - "$O" <<'PY'
import sys, numpy as np
o = sys.argv[1]
try:
    a, b = np.load(f"{o}/act_xla.npz"), np.load(f"{o}/act_pallas.npz")
    k = "agents36_unrolled"
    print(f"executed actions, pallas vs xla: max |diff| = {np.max(np.abs(a[k] - b[k])):.3g}")
except Exception as e:  # the pallas case failed above
    print("no comparison:", e)
PY
cp results/profile_policy_gpu.jsonl "$O/" 2>/dev/null
timeout 120 python3 scripts/profile_policy.py --label pallas --rollout pallas --out "$O/profile_policy_gpu.jsonl" 2>&1 \
  | tee "$O/profile_pallas.log" | grep -v -i warn | tail -2
pack
for r in xla pallas; do
  timeout 120 python3 scripts/bench_episode.py --agents 36 --collect host --steps 500 --fill 50000 --rollout $r \
    --out "$O/bench_episode_$r.json" 2>&1 | tee "$O/bench_episode_$r.log" | grep -v -i warn | grep "^| host" | tail -2
  pack
done
ls -la "$O"
pack
exit 0
