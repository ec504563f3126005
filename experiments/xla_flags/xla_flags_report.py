"""Table of the GPU checks of XLA options, host slices and dot precision (``gpu_xla_flags_check.sh`` beside it).

Reads ``DIR/commands.json`` (the commands in the order they ran on one held machine, each with its ``bench``,
``episode`` by default, and its outputs in the order they ran, the XLA_FLAGS of each in ``<output>.flags``) and
writes ``OUT.{json,md}``.
- ``episode``: outputs of ``scripts/benchmarks/episode.py``, one 36-agent Tail3 training episode after a warm-up episode
  per row; "episode at 50k rows" adds the learning time scaled to the mean buffer of a 200-episode run (learning is
  linear in the rows), which is what the whole run's training time is 200 times.
- ``policy``: outputs of ``scripts/benchmarks/policy.py``, the 36-agent policy step's median over its calls; with the
  executed actions of each variant (``act_<variant>.npz``), their largest difference from the first variant's.
Every row is also given as a ratio to its command's first row of the same driver (the rows of one command ran next to
each other).

    python experiments/xla_flags/xla_flags_report.py [--dir experiments/xla_flags/results/xla_flags_gpu]
        [--out experiments/xla_flags/results/xla_flags_gpu]

Host slices (two agent slices whose control steps alternated) were an option of the host driver when the committed
outputs were measured; their rows keep their column.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax.runio import write_results  # noqa: E402

MEAN_ROWS = 50_000  # the mean buffer of a 200-episode paper run (102,400 capacity, 500 rows per episode)
GRAPHS = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1"
BENCHES = ("episode", "policy")


def _options(flags: str) -> str:
    return "graphs" + flags[len(GRAPHS):] if flags.startswith(GRAPHS) else (flags or "default")


def episode_at_mean_buffer(r: dict) -> float:
    """A bench_episode row's collection plus its learning scaled to the run's mean buffer (learning is linear in
    the rows)."""
    return r["collect_s"] + r["learn_s"] * MEAN_ROWS / r["buffer_rows"]


def _s(x: float) -> str:
    """Seconds for the table; the jit driver has no policy/physics split (NaN): a dash."""
    return "–" if x != x else f"{x:.2f}"


def _variant(name: str) -> str:
    """``bp_triton_any_r2.json`` -> ``triton_any`` (the label of gpu_xla_flags_check.sh)."""
    stem = name[:-len(".json")]
    stem = stem.split("_", 1)[1] if stem[:3] in ("be_", "bp_") else stem
    head, _, tail = stem.rpartition("_r")
    return head if head and tail.isdigit() else stem


def _max_diff(directory: str, first: str, variant: str):
    import numpy as np

    a, b = (os.path.join(directory, f"act_{v}.npz") for v in (first, variant))
    if not (os.path.exists(a) and os.path.exists(b)):
        return None
    with np.load(a) as x, np.load(b) as y:
        return max(float(np.max(np.abs(x[k] - y[k]))) for k in x.files)


def rows_of(directory: str) -> tuple[list, str, list]:
    with open(os.path.join(directory, "commands.json")) as f:
        commands = json.load(f)
    rows, cards = [], set()
    for c in commands:
        bench = c.get("bench", "episode")
        if bench not in BENCHES:
            raise ValueError(f"{directory}/commands.json: command {c['command']} bench {bench!r}; allowed {BENCHES}")
        for name in c["files"]:
            with open(os.path.join(directory, name)) as f:
                d = json.load(f)
            flags_file = os.path.join(directory, name[:-len(".json")] + ".flags")
            if not os.path.exists(flags_file):
                raise FileNotFoundError(f"{flags_file}: every output needs the XLA_FLAGS it ran under")
            with open(flags_file) as f:
                flags = f.read().strip()
            cards.add(d["info"]["device_kind"])
            base = dict(command=c["command"], bench=bench, file=name, variant=_variant(name), options=_options(flags),
                        precision=d["info"]["matmul_precision"])
            for r in d["rows"]:
                if bench == "policy":
                    if (r["agents"], r["case"]) != (36, "act"):
                        continue
                    rows.append(dict(base, median_ms=r["median_ms"], p99_ms=r["p99_ms"], cost=r["median_ms"]))
                else:
                    episode = episode_at_mean_buffer(r)
                    rows.append(dict(base, driver=r.get("collect", "host"), slices=r.get("slices", 1), steps=r["steps"], buffer_rows=r["buffer_rows"],
                                     collect_s=r["collect_s"], policy_s=r["policy_s"], physics_s=r["env_s"],
                                     learn_s=r["learn_s"], ms_per_train_step=1e3 / r["train_steps_per_s"],
                                     episode_50k_s=episode, cost=episode))
    if len(cards) != 1:
        raise ValueError(f"{directory}: outputs from several cards {sorted(cards)}; one table compares one card")
    for r in rows:
        # policy rows, and episode rows of the same driver: a jit row is not a flags effect against a host row
        first = next(x for x in rows if x["command"] == r["command"] and x.get("driver") == r.get("driver"))
        r["vs_first"] = r["cost"] / first["cost"]
        if r["bench"] == "policy":
            r["max_action_diff"] = _max_diff(directory, first["variant"], r["variant"])
    return rows, cards.pop(), commands


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", default="experiments/xla_flags/results/xla_flags_gpu")
    ap.add_argument("--out", default="experiments/xla_flags/results/xla_flags_gpu")
    args = ap.parse_args(argv)
    rows, card, commands = rows_of(args.dir)
    md = [f"# XLA options, host slices and dot precision: the training episode and the policy step ({card})", "",
          f"`python experiments/xla_flags/xla_flags_report.py --dir {args.dir}`. The commands ran in this order on one held machine, "
          "each variant in its own process; rows of one process ran side by side. `graphs` = `" + GRAPHS + "`."]
    ep = [r for r in rows if r["bench"] == "episode"]
    if ep:
        steps = "/".join(str(n) for n in sorted({r["steps"] for r in ep}))
        md += ["", f"Episode rows: one 36-agent Tail3 training episode of `scripts/benchmarks/episode.py` ({steps} control "
               "steps after a warm-up episode; driver `host`: native MuJoCo stepped by the host, `jit`: the whole episode in "
               "one program with MJX physics), learning one epoch over the buffer; *episode at 50k rows* "
               "scales the learning to a 200-episode run's mean buffer.", "",
               "| command | options | precision | driver | host slices | collect s | policy s | physics s | learn s (rows) | "
               "ms per train step | episode at 50k rows s | vs the command's first row of its driver |",
               "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        md += [f"| {r['command']} | {r['options']} | {r['precision']} | {r['driver']} | {r['slices']} | {r['collect_s']:.2f} | "
               f"{_s(r['policy_s'])} | {_s(r['physics_s'])} | {r['learn_s']:.2f} ({r['buffer_rows']}) | "
               f"{r['ms_per_train_step']:.3f} | {r['episode_50k_s']:.2f} | {r['vs_first']:.2f}× |" for r in ep]
        base = [r["episode_50k_s"] for r in ep
                if (r["options"], r["precision"], r["driver"], r["slices"]) == ("default", "highest", "host", 1)]
        if len(base) > 1:
            md += ["", f"The same default episode (host driver, XLA's default options, float32 dots, one slice) took "
                   f"{min(base):.2f}–{max(base):.2f} s in the {len(base)} processes that ran it on this one machine: the host's speed "
                   "drifts, so only rows of one command, which ran next to each other, compare."]
    po = [r for r in rows if r["bench"] == "policy"]
    if po:
        md += ["", "Policy rows: the 36-agent policy step of `scripts/benchmarks/policy.py` (plan + exploration + adversary, "
               "unrolled planner), median and p99 over its calls; the executed actions' largest difference from the "
               "command's first variant.", "",
               "| command | variant | options | precision | median ms | p99 ms | vs the command's first row | "
               "max action difference |", "|---|---|---|---|---|---|---|---|"]
        md += [f"| {r['command']} | {r['variant']} | {r['options']} | {r['precision']} | {r['median_ms']:.3f} | "
               f"{r['p99_ms']:.3f} | {r['vs_first']:.2f}× | "
               + ("–" if r["max_action_diff"] is None else f"{r['max_action_diff']:.1e}") + " |" for r in po]
    md += ["", "Commands:", ""] + [f"{c['command']}. `{c['run']}`" for c in commands]
    write_results(args.out + ".json", dict(card=card, rows=rows, commands=commands), md)


if __name__ == "__main__":
    main()
