"""Table of the GPU checks of XLA runtime options, host slices and dot precision on one training episode.

Reads ``results/xla_flags_gpu/commands.json`` (the commands in the order they ran on one held machine, and the
``bench_episode.py`` outputs of each, with the XLA_FLAGS of each in ``<file>.flags``) and writes
``results/xla_flags_gpu.{json,md}``. Each row: one 36-agent Tail3 training episode after a warm-up episode;
"episode at 50k rows" adds the learning time scaled to the mean buffer of a 200-episode run (learning is linear in
the rows), which is what the whole run's training time is 200 times.

    python scripts/xla_flags_report.py [--dir results/xla_flags_gpu] [--out results/xla_flags_gpu]
"""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from _results import write_results  # noqa: E402

MEAN_ROWS = 50_000  # the mean buffer of a 200-episode paper run (102,400 capacity, 500 rows per episode)
GRAPHS = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1"


def rows_of(directory: str) -> tuple[list, str]:
    with open(os.path.join(directory, "commands.json")) as f:
        commands = json.load(f)
    rows, cards = [], set()
    for c in commands:
        for name in c["files"]:
            with open(os.path.join(directory, name)) as f:
                d = json.load(f)
            flags_file = os.path.join(directory, name[:-len(".json")] + ".flags")
            if not os.path.exists(flags_file):
                raise FileNotFoundError(f"{flags_file}: every output needs the XLA_FLAGS it ran under")
            with open(flags_file) as f:
                flags = f.read().strip()
            cards.add(d["info"]["device_kind"])
            for r in d["rows"]:
                rows.append(dict(command=c["command"], file=name, options="graphs" if flags == GRAPHS else
                                 (flags or "default"), precision=d["info"]["matmul_precision"],
                                 slices=r.get("slices", 1), buffer_rows=r["buffer_rows"], collect_s=r["collect_s"],
                                 policy_s=r["policy_s"], physics_s=r["env_s"], learn_s=r["learn_s"],
                                 ms_per_train_step=1e3 / r["train_steps_per_s"],
                                 episode_50k_s=r["collect_s"] + r["learn_s"] * MEAN_ROWS / r["buffer_rows"]))
    if len(cards) != 1:
        raise ValueError(f"{directory}: outputs from several cards {sorted(cards)}; one table compares one card")
    return rows, cards.pop(), commands


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", default="results/xla_flags_gpu")
    ap.add_argument("--out", default="results/xla_flags_gpu")
    args = ap.parse_args(argv)
    rows, card, commands = rows_of(args.dir)
    md = [f"# XLA runtime options, host slices and dot precision on one training episode ({card})", "",
          "`python scripts/xla_flags_report.py` from `results/xla_flags_gpu/`. Each row: one 36-agent Tail3 training "
          "episode of `scripts/bench_episode.py` (500 control steps, host collection, after a warm-up episode), "
          "learning one epoch over the buffer; *episode at 50k rows* scales the learning to a 200-episode run's mean "
          "buffer. The commands ran in this order on one held machine, each variant in its own process; rows of one "
          "process (host slices 1 and 2) ran side by side. `graphs` = `" + GRAPHS + "`.", "",
          "| command | options | precision | host slices | collect s | policy s | physics s | learn s (rows) | "
          "ms per train step | episode at 50k rows s | vs the command's first row |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        first = next(x for x in rows if x["command"] == r["command"])
        r["vs_first"] = r["episode_50k_s"] / first["episode_50k_s"]
        md.append(f"| {r['command']} | {r['options']} | {r['precision']} | {r['slices']} | {r['collect_s']:.2f} | "
                  f"{r['policy_s']:.2f} | {r['physics_s']:.2f} | {r['learn_s']:.2f} ({r['buffer_rows']}) | "
                  f"{r['ms_per_train_step']:.3f} | {r['episode_50k_s']:.2f} | {r['vs_first']:.2f}× |")
    base = [r["episode_50k_s"] for r in rows if (r["options"], r["precision"], r["slices"]) == ("default", "highest", 1)]
    md += ["", f"The same default episode (XLA's default options, float32 dots, one slice) took {min(base):.2f}–"
           f"{max(base):.2f} s in the {len(base)} processes that ran it on this one machine within minutes: the host's "
           "speed drifts, so only rows of one command, which ran next to each other, compare.",
           "", "Commands:", ""] + [f"{c['command']}. `{c['run']}`" for c in commands]
    write_results(args.out + ".json", dict(card=card, rows=rows, commands=commands), md)


if __name__ == "__main__":
    main()
