#!/usr/bin/env bash
# Do XLA's GPU runtime and compiler options shorten a training episode (the 15-minute target)? One command,
# each variant its own process (XLA reads XLA_FLAGS when the backend starts), one after the other on the same card.
#   BENCH=episode (default): scripts/benchmarks/episode.py with the sweep's Tail3 paper trainer, 36 agents, host
#     collection, STEPS control steps (500), learning timed over one epoch of FILL rows per agent (default 50,000:
#     the mean buffer of a 200-episode run);
#   COLLECT="host jit" (episode only) also times the MJX driver (the whole episode as one program) in each process,
#     after the host driver: the graphs options can capture its loops (the scan, MJX's solver) on the device
#     (each driver compiles and warms up in the process: give TIMEOUT about 120 s per driver at FILL=50000);
#   BENCH=policy: scripts/benchmarks/policy.py, the 36-agent policy step alone (median of 200 calls; less exposed to the
#     host's drift than one episode), with the executed actions saved to compare the variants' numbers.
# Variants: `graphs*` launch the same programs as CUDA graphs (loops and conditionals too, graphs of any size, one
# executable at a time on the card, loops unrolled in graphs), never changing what they compute; `triton_any` lets
# XLA emit any dot as a Triton GEMM fusion (elementwise neighbours fused into it: fewer kernels; another GEMM
# implementation, so other rounding); graphs_bf16x6 adds a float32-accurate dot algorithm on tensor cores
# (`--matmul-precision`, other rounding).
#   bash experiments/xla_flags/gpu_xla_flags_check.sh [LABEL ...]   (default: every variant of xla_variants.sh, in its order)
# REPEAT=N runs the whole order N times (A B A B ...), so that a drifting host shows as a spread, not a winner.
# TIMEOUT=s per process; CALLS=policy calls per process (200). Results: $OUT/xla_flags.tgz with each process's output
# (<name>.json/.log/.flags), the manifest commands.json, and summary.{json,md} from
# experiments/xla_flags/xla_flags_report.py; unpack it with `mkdir -p experiments/xla_flags/results/DIR && tar xzf
# xla_flags.tgz -C experiments/xla_flags/results/DIR`, then `python experiments/xla_flags/xla_flags_report.py --dir
# experiments/xla_flags/results/DIR --out experiments/xla_flags/results/DIR/summary` regenerates the table.
set -u
. experiments/gpu_harness/gpu_env.sh || exit 1  # the wheels into /tmp/site once per machine, PYTHONPATH
O=/tmp/xla_flags_out; rm -rf "$O"; mkdir -p "$O"
. experiments/xla_flags/xla_variants.sh  # FLAGS, PREC per label; ORDER
[ $# -ge 1 ] && ORDER=("$@")
BENCH=${BENCH:-episode}; REPEAT=${REPEAT:-1}; COLLECT=${COLLECT:-host}
case "$BENCH" in episode|policy) ;; *) echo "BENCH=$BENCH: allowed: episode, policy" >&2; exit 2 ;; esac
read -ra CA <<< "$COLLECT"  # the drivers, in order
[ ${#CA[@]} -ge 1 ] || { echo "COLLECT='$COLLECT': allowed: host, jit or both ('host jit')" >&2; exit 2; }
for c in "${CA[@]}"; do
  case "$c" in host|jit) ;; *) echo "COLLECT='$COLLECT': allowed: host, jit or both ('host jit')" >&2; exit 2 ;; esac
done
[ "$BENCH" = policy ] && [ "${CA[*]}" != host ] && { echo "COLLECT='$COLLECT' times an episode: use BENCH=episode" >&2; exit 2; }
[[ "$REPEAT" =~ ^[1-9][0-9]*$ ]] || { echo "REPEAT=$REPEAT: allowed: an integer >= 1" >&2; exit 2; }
for l in "${ORDER[@]}"; do
  [ -n "${FLAGS[$l]+x}" ] || { echo "unknown variant '$l'; allowed: ${!FLAGS[*]}" >&2; exit 2; }
done
nvidia-smi -L 2>/dev/null || echo "no nvidia-smi"
FILES=()
manifest() {  # commands.json for experiments/xla_flags/xla_flags_report.py: this command and its outputs in the order they ran
  python3 - "$O" "$BENCH" "$*" "${FILES[@]}" <<'PY'
import json, os, sys
o, bench, run, files = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:]
files = [f for f in files if os.path.exists(os.path.join(o, f))]
json.dump([{"command": 1, "bench": bench, "run": run, "files": files}], open(os.path.join(o, "commands.json"), "w"),
          indent=1)
PY
}
RUNLINE="BENCH=$BENCH COLLECT=\"$COLLECT\" REPEAT=$REPEAT STEPS=${STEPS:-500} FILL=${FILL:-50000} CALLS=${CALLS:-200} TIMEOUT=${TIMEOUT:-200}"
RUNLINE="$RUNLINE bash experiments/xla_flags/gpu_xla_flags_check.sh ${ORDER[*]}"
pack() {
  manifest "$RUNLINE"
  [ -s "$O/commands.json" ] && python3 experiments/xla_flags/xla_flags_report.py --dir "$O" --out "$O/summary" > /dev/null 2>"$O/summary.log"
  if [ -n "${OUT:-}" ]; then tar czf "$OUT/xla_flags.tgz" -C "$O" .; fi
}
for r in $(seq 1 "$REPEAT"); do
  for l in "${ORDER[@]}"; do
    n="be_$l"; [ "$BENCH" = policy ] && n="bp_$l"; [ "$REPEAT" -gt 1 ] && n="${n}_r$r"
    echo "== $n: XLA_FLAGS='${FLAGS[$l]}' precision ${PREC[$l]:-highest}"
    if [ "$BENCH" = episode ]; then
      XLA_FLAGS="${FLAGS[$l]}" timeout "${TIMEOUT:-200}" python3 scripts/benchmarks/episode.py --agents 36 \
        --collect "${CA[@]}" --steps "${STEPS:-500}" --fill "${FILL:-50000}" --precision "${PREC[$l]:-highest}" \
        --out "$O/$n.json" > "$O/$n.log" 2>&1
    else
      save=(); [ "$r" = 1 ] && save=(--save-actions "$O/act_$l.npz")
      XLA_FLAGS="${FLAGS[$l]}" timeout "${TIMEOUT:-200}" python3 scripts/benchmarks/policy.py --agents 36 --loops unrolled \
        --cases act --calls "${CALLS:-200}" --precision "${PREC[$l]:-highest}" "${save[@]}" --out "$O/$n.json" \
        > "$O/$n.log" 2>&1
    fi
    echo "exit $?" >> "$O/$n.log"
    rm -f "$O/$n.md"
    grep -v -i warn "$O/$n.log" | grep '^{\|^| 36\|exit\|Error' | tail -3
    printf '%s\n' "${FLAGS[$l]}" > "$O/$n.flags"
    FILES+=("$n.json")
    pack
  done
done
cat "$O/summary.md" 2>/dev/null || cat "$O/summary.log"
ls -la "${OUT:-$O}"
exit 0
