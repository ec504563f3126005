#!/usr/bin/env bash
# The whole Tail3 paper run (issue 5) with the faster of XLA's default runtime options and CUDA graphs, each call
# the same command (chain them within the machine's warm window until "sweep exit code 0"):
#   RUN=/tmp/runs/paper bash scripts/gpu_graphs_session.sh
# The first call on a machine (no $RUN/xla_flags yet) times one 36-agent training episode under `default` and
# `graphs` (scripts/gpu_xla_flags_check.sh, FILL rows per agent, default 20,000; its $OUT/xla_flags.tgz comes back)
# and keeps `graphs` if its episode (collection + learning scaled to the run's mean buffer of 50,000 rows) is at
# least 3 % faster. The choice is written to $RUN/xla_flags, so every later call resumes the run under the same
# options. Then scripts/gpu_paper_session.sh runs with what is left of CMD_LIMIT (default 560 s).
# CHOOSE=graphs or CHOOSE=default skips the timing and takes that variant (when device time is short).
# The options change how the same compiled programs are launched, not what they compute.
set -u
T0=$(date +%s)
RUN=${RUN:-/tmp/runs/paper}; export RUN
mkdir -p "$RUN"
G="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1"
case "${CHOOSE:-time}" in
  time) ;;
  graphs) [ -f "$RUN/xla_flags" ] || echo "$G" > "$RUN/xla_flags" ;;
  default) [ -f "$RUN/xla_flags" ] || : > "$RUN/xla_flags" ;;
  *) echo "CHOOSE=${CHOOSE}: allowed: time, graphs, default" >&2; exit 2 ;;
esac
if [ ! -f "$RUN/xla_flags" ]; then
  FILL=${FILL:-20000} TIMEOUT=${TIMEOUT:-150} bash scripts/gpu_xla_flags_check.sh default graphs
  python3 - /tmp/xla_flags_out "${FILL:-20000}" "$G" "$RUN/xla_flags" <<'PY'
import json, os, sys
o, fill, graphs, dest = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
def episode(label):  # seconds of one episode at the run's mean buffer (learning is linear in the rows)
    try:
        r = json.load(open(os.path.join(o, f"be_{label}.json")))["rows"][0]
    except (OSError, KeyError, IndexError, ValueError):
        return None
    return r["collect_s"] + r["learn_s"] * 50_000 / fill
d, g = episode("default"), episode("graphs")
keep = d is not None and g is not None and g < 0.97 * d
print(f"episode at 50k rows: default {d} s, graphs {g} s -> {'graphs' if keep else 'default'}")
open(dest, "w").write(graphs if keep else "")
PY
fi
XLA_FLAGS=$(cat "$RUN/xla_flags"); export XLA_FLAGS
echo "XLA_FLAGS='$XLA_FLAGS'"
CMD_LIMIT=$(( ${CMD_LIMIT:-560} - ($(date +%s) - T0) )) bash scripts/gpu_paper_session.sh "$@"
