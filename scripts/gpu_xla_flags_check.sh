#!/usr/bin/env bash
# Do XLA's GPU runtime options shorten a training episode (issue 5's 15-minute target)? One command, each variant
# its own process (XLA reads XLA_FLAGS when the backend starts), one after the other on the same card:
# scripts/bench_episode.py with the sweep's Tail3 paper trainer, 36 agents, host collection, 500 control steps,
# learning timed over one epoch of --fill rows per agent (default 50,000: the mean buffer of a 200-episode run).
# The variants change how the same program is launched (CUDA graphs for loops and conditionals, graphs of any
# size, one executable at a time on the card), never what it computes; graphs_bf16x6 adds a float32-accurate dot
# algorithm on tensor cores (`--matmul-precision`, which rounds differently); slices2 and graphs_slices2 run the
# host driver with two agent slices whose control steps alternate (`--host-slices 2`: one slice's physics on the
# host while the card plans the other's actions).
#   bash scripts/gpu_xla_flags_check.sh [LABEL ...]   (default: every variant below, in this order)
# Results: $OUT/xla_flags.tgz (be_<label>.{json,md,log}, summary.md); `python scripts/unpack_results.py` is not
# needed: `tar xzf xla_flags.tgz -C results/xla_flags_gpu`. FILL=rows, STEPS=control steps, TIMEOUT=s per variant;
# SLICE_LIST="1 2" times every variant with each of these --host-slices, side by side in its process.
set -u
. scripts/gpu_env.sh || exit 1  # the wheels into /tmp/site once per machine, PYTHONPATH
O=/tmp/xla_flags_out; rm -rf "$O"; mkdir -p "$O"
G="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1"
declare -A FLAGS=(
  [default]=""
  [graphs]="$G"
  [graphs_lock]="$G --xla_gpu_require_exclusive_lock=true"
  [graphs_unroll]="$G --xla_gpu_command_buffer_unroll_loops=true"
  [graphs_bf16x6]="$G"
  [slices2]=""
  [graphs_slices2]="$G"
)
declare -A PREC=([graphs_bf16x6]=BF16_BF16_F32_X6)  # the others: highest
declare -A SLICES=([slices2]=2 [graphs_slices2]=2)  # --host-slices (the others: 1)
ORDER=(default graphs graphs_lock graphs_unroll graphs_bf16x6 slices2 graphs_slices2)
[ $# -ge 1 ] && ORDER=("$@")
for l in "${ORDER[@]}"; do
  [ -n "${FLAGS[$l]+x}" ] || { echo "unknown variant '$l'; allowed: ${!FLAGS[*]}" >&2; exit 2; }
done
nvidia-smi -L 2>/dev/null || echo "no nvidia-smi"
pack() { if [ -n "${OUT:-}" ]; then tar czf "$OUT/xla_flags.tgz" -C "$O" .; fi; }
for l in "${ORDER[@]}"; do
  echo "== $l: XLA_FLAGS='${FLAGS[$l]}' precision ${PREC[$l]:-highest}"
  XLA_FLAGS="${FLAGS[$l]}" timeout "${TIMEOUT:-200}" python3 scripts/bench_episode.py --agents 36 --collect host \
    --steps "${STEPS:-500}" --fill "${FILL:-50000}" --precision "${PREC[$l]:-highest}" --slices ${SLICE_LIST:-${SLICES[$l]:-1}} \
    --out "$O/be_$l.json" \
    > "$O/be_$l.log" 2>&1
  echo "exit $?" >> "$O/be_$l.log"
  grep -v -i warn "$O/be_$l.log" | grep '^{\|exit\|Error' | tail -3
  printf '%s\n' "${FLAGS[$l]}" > "$O/be_$l.flags"
  pack
done
python3 - "$O" "${STEPS:-500}" "${ORDER[@]}" <<'PY'
import json, os, sys
o, steps, order = sys.argv[1], sys.argv[2], sys.argv[3:]
rows, card = [], "?"
for l in order:
    f = os.path.join(o, f"be_{l}.json")
    flags = open(os.path.join(o, f"be_{l}.flags")).read().strip()
    if not os.path.exists(f):
        rows.append(f"| {l} | `{flags or '-'}` | | failed: see be_{l}.log | | | | | | |")
        continue
    d = json.load(open(f))
    card = d["info"]["device_kind"]
    for r in d["rows"]:
        rows.append(f"| {l} | `{flags or '-'}` | {r.get('slices', 1)} | {d['info']['matmul_precision']} | "
                    f"{r['first_collect_s']:.1f} | {r['collect_s']:.2f} | {r['policy_s']:.2f} | {r['env_s']:.2f} | "
                    f"{r['learn_s']:.2f} | {1e3 / r['train_steps_per_s']:.3f} |")
md = [f"# XLA runtime options and one training episode ({card})", "",
      "`scripts/gpu_xla_flags_check.sh`: `scripts/bench_episode.py`, Tail3 paper trainer, 36 agents, host collection, "
      f"{steps} control steps; learning = one epoch over the filled buffer. Each variant its own process, one after the "
      "other on one card.", "",
      "| variant | XLA_FLAGS | host slices | precision | first collect s (compile) | collect s | policy s | physics s | learn s | ms per train step |",
      "|---|---|---|---|---|---|---|---|---|---|"] + rows
open(os.path.join(o, "summary.md"), "w").write("\n".join(md) + "\n")
print("\n".join(md))
PY
pack
ls -la "${OUT:-$O}"
exit 0
