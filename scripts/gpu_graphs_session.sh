#!/usr/bin/env bash
# The whole Tail3 paper run (issue 5) with the fastest of XLA's default options and the variants of
# scripts/gpu_xla_flags_check.sh (CUDA graphs, Triton GEMM fusions, two alternating host slices), each call
# the same command (chain them within the machine's warm window until "sweep exit code 0"):
#   RUN=/tmp/runs/paper bash scripts/gpu_graphs_session.sh
# The first call on a machine (no $RUN/xla_flags yet) times one 36-agent training episode under each of VARIANTS
# (default: `default triton_any`, since `graphs` and `graphs_slices2` lost on an H200, results/xla_flags_gpu.md;
# scripts/gpu_xla_flags_check.sh, FILL rows per agent, default 20,000;
# its $OUT/xla_flags.tgz comes back) and keeps the fastest episode (collection + learning scaled to the run's mean
# buffer of 50,000 rows) if it is at least 3 % faster than `default`. The choice is written to $RUN/xla_flags and
# $RUN/host_slices, so every later call resumes the run under the same options. Then scripts/gpu_paper_session.sh
# runs with what is left of CMD_LIMIT (default 560 s).
# CHOOSE=<variant> skips the timing and takes that variant (when device time is short).
# graphs and slices change how the same programs are launched; triton_any compiles the dots another way (float32,
# other rounding), so the choice is kept for the whole run.
set -u
T0=$(date +%s)
RUN=${RUN:-/tmp/runs/paper}; export RUN
mkdir -p "$RUN"
G="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1"
T="--xla_gpu_triton_gemm_any=true"
declare -A VF=([default]="" [graphs]="$G" [triton_any]="$T" [slices2]="" [graphs_slices2]="$G")
declare -A VS=([default]=1 [graphs]=1 [triton_any]=1 [slices2]=2 [graphs_slices2]=2)
C=${CHOOSE:-time}
if [ "$C" != time ]; then
  [ -n "${VS[$C]+x}" ] || { echo "CHOOSE=$C: allowed: time ${!VS[*]}" >&2; exit 2; }
  [ -f "$RUN/xla_flags" ] || { printf '%s' "${VF[$C]}" > "$RUN/xla_flags"; echo "${VS[$C]}" > "$RUN/host_slices"; }
fi
if [ ! -f "$RUN/xla_flags" ] && [ -f "$RUN/sweep.json" ]; then
  # a run started without this script (XLA's defaults): it resumes as it began, with its own host slices
  : > "$RUN/xla_flags"
  python3 -c 'import json, sys; print(json.load(open(sys.argv[1])).get("host_slices", 1))' "$RUN/sweep.json" \
    > "$RUN/host_slices"
  echo "$RUN was started without a choice of options: it resumes under XLA's defaults"
fi
if [ ! -f "$RUN/xla_flags" ]; then
  V=(${VARIANTS:-default triton_any})
  BENCH=episode REPEAT=1 SLICE_LIST= FILL=${FILL:-20000} TIMEOUT=${TIMEOUT:-150} \
    bash scripts/gpu_xla_flags_check.sh "${V[@]}"
  BEST=$(python3 - /tmp/xla_flags_out "${FILL:-20000}" "${V[@]}" <<'PY'
import json, os, sys
o, fill, labels = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
def episode(label):  # seconds of one episode at the run's mean buffer (learning is linear in the rows)
    want = 2 if label.endswith("slices2") else 1
    try:
        r = next(r for r in json.load(open(os.path.join(o, f"be_{label}.json")))["rows"] if r["slices"] == want)
    except (OSError, KeyError, StopIteration, ValueError):
        return None
    return r["collect_s"] + r["learn_s"] * 50_000 / fill
t = {l: episode(l) for l in labels}
ok = {l: v for l, v in t.items() if v is not None}
best = min(ok, key=ok.get) if ok else "default"
if "default" in ok and ok[best] >= 0.97 * ok["default"]:
    best = "default"
print(f"episode at 50k rows: {t} -> {best}", file=sys.stderr)
print(best)
PY
)
  [ -n "${VS[$BEST]+x}" ] || BEST=default
  printf '%s' "${VF[$BEST]}" > "$RUN/xla_flags"; echo "${VS[$BEST]}" > "$RUN/host_slices"
fi
XLA_FLAGS=$(cat "$RUN/xla_flags"); export XLA_FLAGS
S=$(cat "$RUN/host_slices" 2>/dev/null || echo 1)
echo "XLA_FLAGS='$XLA_FLAGS' host slices $S"
CMD_LIMIT=$(( ${CMD_LIMIT:-560} - ($(date +%s) - T0) )) bash scripts/gpu_paper_session.sh --host-slices "$S" "$@"
