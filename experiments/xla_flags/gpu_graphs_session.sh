#!/usr/bin/env bash
# The whole Tail3 paper run with the fastest of XLA's default options and the variants of
# experiments/xla_flags/gpu_xla_flags_check.sh (CUDA graphs, Triton GEMM fusions), each call the same command (chain
# them within the machine's warm window until "sweep exit code 0"):
#   RUN=/tmp/runs/paper bash experiments/xla_flags/gpu_graphs_session.sh [extra sweep args]   (from the repository root)
# The first call on a machine (no $RUN/xla_flags yet) times one 36-agent training episode under each of VARIANTS
# (default: `default triton_any`, since `graphs` lost on an H200, experiments/xla_flags/results/xla_flags_gpu.md;
# gpu_xla_flags_check.sh, FILL rows per agent, default 20,000; its $OUT/xla_flags.tgz comes back) and keeps the
# fastest episode (collection + learning scaled to the run's mean buffer of 50,000 rows) if it is at least 3 % faster
# than `default`. The choice is written to $RUN/xla_flags, so every later call resumes the run under the same
# options. Then experiments/gpu_harness/gpu_paper_session.sh runs with what is left of CMD_LIMIT (default 560 s).
# CHOOSE=<variant> skips the timing and takes that variant (when device time is short).
# graphs changes how the same programs are launched; triton_any compiles the dots another way (float32, other
# rounding), so the choice is kept for the whole run.
set -u
T0=$(date +%s)
RUN=${RUN:-/tmp/runs/paper}; export RUN
mkdir -p "$RUN"
. experiments/xla_flags/xla_variants.sh  # FLAGS, PREC per label, shared with gpu_xla_flags_check.sh
usable() {  # a label this script can run: known, and float32 dots (a precision variant is timed, not run here)
  [ -n "${FLAGS[$1]+x}" ] && [ -z "${PREC[$1]+x}" ]
}
keep() { printf '%s' "${FLAGS[$1]}" > "$RUN/xla_flags"; }
C=${CHOOSE:-time}
V=(${VARIANTS:-default triton_any})
for l in $([ "$C" = time ] && echo "${V[@]}" || echo "$C"); do
  usable "$l" || { echo "variant '$l': allowed: time (CHOOSE only) and" \
    "$(for k in "${!FLAGS[@]}"; do usable "$k" && printf '%s ' "$k"; done)" >&2; exit 2; }
done
if [ "$C" != time ] && [ ! -f "$RUN/xla_flags" ]; then keep "$C"; fi
if [ ! -f "$RUN/xla_flags" ] && [ -f "$RUN/sweep.json" ]; then
  # a run started without this script (XLA's defaults): it resumes as it began
  : > "$RUN/xla_flags"
  echo "$RUN was started without a choice of options: it resumes under XLA's defaults"
fi
if [ ! -f "$RUN/xla_flags" ]; then
  BENCH=episode COLLECT=host REPEAT=1 FILL=${FILL:-20000} TIMEOUT=${TIMEOUT:-150} \
    bash experiments/xla_flags/gpu_xla_flags_check.sh "${V[@]}"
  BEST=$(python3 - /tmp/xla_flags_out/summary.json "${V[@]}" <<'PY'
import json, sys
# each variant's episode at the run's mean buffer, as experiments/xla_flags/xla_flags_report.py computed it
path, labels = sys.argv[1], sys.argv[2:]
try:
    rows = json.load(open(path))["rows"]
except (OSError, KeyError, ValueError):
    rows = []
t = {l: None for l in labels}
for r in rows:
    if r["variant"] in t:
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
echo "XLA_FLAGS='$XLA_FLAGS'"
CMD_LIMIT=$(( ${CMD_LIMIT:-560} - ($(date +%s) - T0) )) bash experiments/gpu_harness/gpu_paper_session.sh "$@"
