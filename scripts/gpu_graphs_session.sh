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
. scripts/xla_variants.sh  # FLAGS, PREC, SLICES per label, shared with gpu_xla_flags_check.sh
usable() {  # a label this script can run: known, and float32 dots (a precision variant is timed, not run here)
  [ -n "${FLAGS[$1]+x}" ] && [ -z "${PREC[$1]+x}" ]
}
keep() { printf '%s' "${FLAGS[$1]}" > "$RUN/xla_flags"; echo "${SLICES[$1]:-1}" > "$RUN/host_slices"; }
C=${CHOOSE:-time}
V=(${VARIANTS:-default triton_any})
for l in $([ "$C" = time ] && echo "${V[@]}" || echo "$C"); do
  usable "$l" || { echo "variant '$l': allowed: time (CHOOSE only) and" \
    "$(for k in "${!FLAGS[@]}"; do usable "$k" && printf '%s ' "$k"; done)" >&2; exit 2; }
done
if [ "$C" != time ] && [ ! -f "$RUN/xla_flags" ]; then keep "$C"; fi
if [ ! -f "$RUN/xla_flags" ] && [ -f "$RUN/sweep.json" ]; then
  # a run started without this script (XLA's defaults): it resumes as it began, with its own host slices
  : > "$RUN/xla_flags"
  python3 -c 'import json, sys; print(json.load(open(sys.argv[1])).get("host_slices", 1))' "$RUN/sweep.json" \
    > "$RUN/host_slices"
  echo "$RUN was started without a choice of options: it resumes under XLA's defaults"
fi
if [ ! -f "$RUN/xla_flags" ]; then
  BENCH=episode COLLECT=host REPEAT=1 SLICE_LIST= FILL=${FILL:-20000} TIMEOUT=${TIMEOUT:-150} \
    bash scripts/gpu_xla_flags_check.sh "${V[@]}"
  BEST=$(python3 - /tmp/xla_flags_out/summary.json $(for l in "${V[@]}"; do echo "$l=${SLICES[$l]:-1}"; done) <<'PY'
import json, sys
# each variant's episode at the run's mean buffer, as scripts/xla_flags_report.py computed it (its summary.json)
path, slices = sys.argv[1], dict(a.split("=") for a in sys.argv[2:])  # label -> its own host slices
try:
    rows = json.load(open(path))["rows"]
except (OSError, KeyError, ValueError):
    rows = []
t = {l: None for l in slices}
for r in rows:
    if r["variant"] in t and r["slices"] == int(slices[r["variant"]]):
        t[r["variant"]] = r["episode_50k_s"]
ok = {l: v for l, v in t.items() if v is not None}
best = min(ok, key=ok.get) if ok else "default"
if "default" in ok and ok[best] >= 0.97 * ok["default"]:
    best = "default"
print(f"episode at 50k rows: {t} -> {best}", file=sys.stderr)
print(best)
PY
)
  usable "$BEST" || BEST=default
  keep "$BEST"
fi
XLA_FLAGS=$(cat "$RUN/xla_flags"); export XLA_FLAGS
S=$(cat "$RUN/host_slices" 2>/dev/null || echo 1)
echo "XLA_FLAGS='$XLA_FLAGS' host slices $S"
CMD_LIMIT=$(( ${CMD_LIMIT:-560} - ($(date +%s) - T0) )) bash scripts/gpu_paper_session.sh --host-slices "$S" "$@"
