"""How far the 15-minute target for the Tail3 paper run is from every 36-agent training episode measured on a GPU.

The whole Tail3 paper run is 200 training episodes of the 36 agents as one program, then the evaluation, plus the
start-up. Each measured episode (``scripts/benchmarks/episode.py``: 500 control steps of collection after a warm-up
episode, and one replay epoch whose time is scaled to the run's mean buffer of 50,000 rows per agent) gives an
estimate of the whole run:

    200 × episode + start-up (one compile: the floor of ``run_time_budget``) + evaluation (as measured on that card)

and the target gives the episode time it needs: (900 s − start-up − evaluation) / 200. The estimate leaves out
the checkpoints and resumes (57 s in the H100 run) and assumes that one episode's host speed for the whole run
(hosts drift: one H200 gave 4.2–6.1 s for the same episode within minutes), so it is an estimate, not a bound.
The run's own mean episode (its collection and learning over 200) is listed too. The fastest episode per card is
taken among float32 rows (``--matmul-precision highest``, the sweep's default); every row is listed.
Left out: 200-step episodes (``results/bench/episode_gpu_200steps``) and the learning of a 2,000-row buffer
(``experiments/collect_diagnosis/results/bench_episode_wait_gpu``: scaling it 25× to the mean buffer says little).

Inputs: the outputs of ``scripts/benchmarks/episode.py`` (``rows`` with ``agents``, ``collect_s``, ``learn_s``,
``buffer_rows``) and of ``experiments/xla_flags/xla_flags_report.py`` (``rows`` with ``episode_50k_s``), and the run's
time budget (``experiments/run_time_budget/results/run_time_budget_tail3.json``) for the start-up and evaluation.

    python experiments/run_time_budget/target_estimate.py [--out experiments/run_time_budget/results/target_estimate]
"""
from __future__ import annotations

import argparse
import json
import os
import sys

EXPERIMENTS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(EXPERIMENTS))
sys.path.insert(0, os.path.join(EXPERIMENTS, "xla_flags"))  # xla_flags_report.py
from xla_flags_report import episode_at_mean_buffer  # noqa: E402

from lira_jax.runio import write_results  # noqa: E402

TARGET_S = 900.0
EPISODES = 200
BUDGET = "experiments/run_time_budget/results/run_time_budget_tail3.json"
#: the evaluation (36 models × 3 test disturbances × 30 trials, MJX) as measured on each card
EVALUATIONS = {
    "NVIDIA H100 80GB HBM3": "results/tail3_paper/tail3/main/eval.json",  # the Tail3 run
    "NVIDIA H200": "results/tail2_paper/tail2/main/eval.json",  # the Tail2 run's (no Tail3 evaluation on an H200)
}
#: (file, what it is) of every 36-agent paper-episode measurement on a GPU, oldest first
SOURCES = (
    ("results/bench/episode_gpu_fill10k.json", "bench_episode, 2026-12-14 code, host A"),
    ("results/bench/episode_gpu.json", "bench_episode, 2026-12-14 code, host B"),
    ("experiments/xla_flags/results/xla_flags_gpu.json", "flags check, 2026-12-23"),
    ("experiments/xla_flags/results/xla_flags_h100/summary.json", "flags check, 2026-12-24"),
    ("experiments/xla_flags/results/xla_flags_jit_h200/summary.json", "flags check, 2026-12-24"),
)


def episodes_of(path: str, label: str) -> list:
    """The 36-agent episode rows of one output, each with its episode time at the run's mean buffer."""
    with open(path) as f:
        d = json.load(f)
    card = d["card"] if "card" in d else d["info"]["device_kind"]
    # bench_episode: one dot precision per output, in its info; xla_flags_report: one per row
    precision = d["info"]["matmul_precision"] if "info" in d else None
    out = []
    for r in d["rows"]:
        if r.get("bench", "episode") != "episode" or r.get("agents", 36) != 36:
            continue
        episode = r["episode_50k_s"] if "episode_50k_s" in r else episode_at_mean_buffer(r)
        out.append(dict(source=path, label=label, card=card, driver=r.get("driver", r.get("collect", "host")),
                        options=r.get("options", "default"), precision=r.get("precision") or precision,
                        slices=r.get("slices", 1), collect_s=r["collect_s"],
                        learn_50k_s=episode - r["collect_s"], episode_s=episode))
    return out


def estimate(rows: list, startup_s: float, eval_s: dict) -> dict:
    """Each row's whole-run estimate with its card's evaluation time (``eval_s``: card -> s); per card, the episode
    the target needs and the fastest float32 row."""
    need = {c: (TARGET_S - startup_s - e) / EPISODES for c, e in eval_s.items()}
    for i, r in enumerate(rows):
        if r["card"] not in eval_s:
            raise ValueError(f"{r['source']}: no evaluation time for card {r['card']!r}; known: {sorted(eval_s)}")
        r["row"] = i + 1
        r["run_estimate_s"] = EPISODES * r["episode_s"] + startup_s + eval_s[r["card"]]
    best = {}
    for r in rows:
        if r["precision"] == "highest" and (r["card"] not in best or r["episode_s"] < best[r["card"]]["episode_s"]):
            best[r["card"]] = r
    return dict(startup_s=startup_s, eval_s=eval_s, target_s=TARGET_S, episode_needed_s=need, rows=rows,
                best={c: dict(row=r["row"], episode_s=r["episode_s"], run_estimate_s=r["run_estimate_s"],
                              episode_needed_s=need[c], speedup_needed=r["episode_s"] / need[c], source=r["source"],
                              label=r["label"]) for c, r in best.items()})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", default=BUDGET)
    ap.add_argument("--out", default="experiments/run_time_budget/results/target_estimate")
    args = ap.parse_args(argv)
    with open(args.budget) as f:
        b = json.load(f)
    parts = {p["part"].split(" ")[0]: p for p in b["parts"]}
    startup = parts["start-up,"]["floor_s"]
    ev = {}
    for card, path in EVALUATIONS.items():
        with open(path) as f:
            timing = json.load(f)["timing"]
        if timing["device"] != card:
            raise ValueError(f"{path}: its evaluation ran on {timing['device']!r}, not {card!r}")
        ev[card] = timing["eval_wall_s"]
    run = sum(p["measured_s"] for k, p in parts.items() if k in ("policy", "physics", "collection", "learning"))
    rows = [dict(source=b["run"], label="the run's mean episode", card=b["device"], driver="host", options="default",
                 precision="highest", slices=1, collect_s=sum(parts[k]["measured_s"] for k in ("policy", "physics",
                                                                                              "collection")) / EPISODES,
                 learn_50k_s=parts["learning"]["measured_s"] / EPISODES, episode_s=run / EPISODES)]
    rows += [r for path, label in SOURCES for r in episodes_of(path, label)]
    res = estimate(rows, startup, ev)
    needs = "; ".join(f"{c}: {v:.2f} s" for c, v in res["episode_needed_s"].items())
    evals = ", ".join(f"{c} {v:.0f} s (`{EVALUATIONS[c]}`)" for c, v in ev.items())
    md = ["# Issue 5's 15-minute target against the measured 36-agent training episodes", "",
          f"`python experiments/run_time_budget/target_estimate.py`. Whole-run estimate = {EPISODES} × episode + start-up {startup:.0f} s "
          f"(one compile, from `{args.budget}`) + the card's evaluation ({evals}); the episode is collection + "
          "learning scaled to the run's mean buffer of 50,000 rows. It leaves out checkpoints and resumes and assumes "
          "that one episode's host speed for the whole run (hosts drift), so it is an estimate, not a bound (the "
          f"H100 run itself: {b['total_s']:.0f} s). Rows are single episodes; rows of one file and command ran side "
          "by side, other rows on other hosts, several with older code. Left out: 200-step episodes and a 2,000-row "
          f"learning timing (see the script). **The target needs an episode of at most: {needs}.**", "",
          "| row | measurement: file | card | driver | options | precision | host slices | collect s | learning at 50k rows s | "
          "episode s | whole-run estimate s (min) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    md += [f"| {r['row']} | {r['label']}: `{r['source']}` | {r['card']} | "
           f"{r['driver']} | {r['options']} | {r['precision']} | {r['slices']} | {r['collect_s']:.2f} | "
           f"{r['learn_50k_s']:.2f} | {r['episode_s']:.2f} | {r['run_estimate_s']:.0f} "
           f"({r['run_estimate_s'] / 60:.1f}) |" for r in rows]
    md += ["", "Fastest float32 episode per card, and the speed-up it would still need:", ""]
    md += [f"- {c}: row {v['row']} ({v['label']}), {v['episode_s']:.2f} s → whole run ≈ {v['run_estimate_s']:.0f} s "
           f"({v['run_estimate_s'] / 60:.1f} min); {v['speedup_needed']:.2f}× faster needed"
           for c, v in res["best"].items()]
    write_results(args.out + ".json", res, md)


if __name__ == "__main__":
    main()
