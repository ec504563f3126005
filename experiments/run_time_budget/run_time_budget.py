"""Where a whole paper-preset run's wall time goes, part by part, against what each part costs at best.

Reads a finished one-group run (its group's ``metrics.jsonl[.gz]``, ``invocations.jsonl`` and ``eval.json``) and the
benchmark records of the same card type, and writes one table: each part of the run as measured, its cost per
unit (per control step, per train step), and a *floor* per unit from a benchmark that removes that part's known
overheads:

* policy: the device's busy kernel time of one control step (``experiments/collect_diagnosis/profile_policy.py``,
  label ``default``, the same agent count): every launch gap and host round trip removed;
* physics: the fastest back-to-back native control step of the same batch over the measured thread counts
  (``experiments/collect_diagnosis/results/collect_diagnosis_gpu/env_threads.json``): no wait for the planner before
  it, no wake-up of sleeping threads;
* learning: one train step of the same agent count in a ``lax.scan`` on its own (``scripts/benchmarks/train_step.py``):
  the replay's permutation, gathers and per-chunk synchronisation removed (launch gaps inside the loop remain, so
  this is an upper bound on the device floor);
* start-up, checkpoints and resumes: the first episode's excess over the median episode (one compile);
* evaluation: as measured.

The floors add up to what this design could take if every removable overhead went away, which tells whether a
target is within reach of tuning or needs another design.

    python experiments/run_time_budget/run_time_budget.py [--run results/tail3_paper]
        [--out experiments/run_time_budget/results/run_time_budget_tail3.json]
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax.runio import read_jsonl, write_results  # noqa: E402


def run_parts(run: str) -> dict:
    """The measured parts (seconds) of a one-group run, and the units they are counted in."""
    groups = sorted({os.path.dirname(p) for p in glob.glob(os.path.join(run, "**", "invocations.jsonl"),
                                                              recursive=True)})
    if not groups:
        raise SystemExit(f"{run}: no group with an invocations.jsonl (expected a sweep run directory)")
    if len(groups) != 1:
        raise SystemExit(f"{run}: {len(groups)} groups; the floors are per program, give a one-group run")
    g = groups[0]
    rows = read_jsonl(os.path.join(g, "metrics.jsonl"))  # or metrics.jsonl.gz
    ev_path = os.path.join(g, "eval.json")
    if not rows or not os.path.exists(ev_path):
        raise SystemExit(f"{g}: needs metrics.jsonl[.gz] and eval.json (a run trained and evaluated to the end)")
    eps = {}
    for r in rows:
        eps.setdefault(r["episode"], r)  # every agent's row carries the group's wall times
    eps = [eps[e] for e in sorted(eps)]
    with open(ev_path) as f:
        ev = json.load(f)
    timing = ev["timing"]
    walls = [r["wall_collect_s"] + r["wall_learn_s"] for r in eps]
    total = lambda k: sum(r[k] for r in eps)  # noqa: E731
    return dict(group=os.path.relpath(g, run), collect_s=total("wall_collect_s"), policy_s=total("wall_policy_s"),
                physics_s=total("wall_env_s"), learn_s=total("wall_learn_s"),
                invocations_s=sum(i["wall_s"] for i in read_jsonl(os.path.join(g, "invocations.jsonl"))),
                eval_s=timing["eval_wall_s"], control_steps=ev["episode_length"] * len(eps),
                train_steps=int(total("train_steps")), startup_s=walls[0] - statistics.median(walls[1:6]),
                agents=timing["agents"], device=timing["device"], episodes=len(eps))


def floors(agents: int, profile: str, physics: str, train_step: str, device: str) -> dict:
    """Per-unit floors (ms) from the benchmark records, each for ``agents`` agents on ``device``'s card type."""
    prof = [r for r in read_jsonl(profile) if r.get("label") == "default" and r["agents"] == agents
            and r["device_kind"] == device]
    if not prof:
        raise SystemExit(f"{profile}: no 'default' record of {agents} agents on {device}")
    phys = json.load(open(physics))
    runs = [r for r in phys["runs"] if r["batch"] == agents and r.get("mode", "step_batch") == "step_batch"]
    if phys["device_kind"] != device or not runs:
        raise SystemExit(f"{physics}: no step_batch timing of {agents} worms on {device}'s host")
    ts = json.load(open(train_step))
    rows = [r for r in ts["rows"] if r["agents"] == agents]
    if ts["info"]["device_kind"] != device or not rows:
        raise SystemExit(f"{train_step}: no {agents}-agent train step on {device}")
    best = min(runs, key=lambda r: r["ms_per_control_step"])
    return dict(policy_ms=prof[-1]["busy_ms_per_call"], policy_kernels=prof[-1]["kernels_per_call"],
                physics_ms=best["ms_per_control_step"], physics_threads=best["nthread"],
                train_step_ms=rows[0]["ms_per_step"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default="results/tail3_paper")
    ap.add_argument("--profile", default="experiments/collect_diagnosis/results/profile_policy_gpu.jsonl")
    ap.add_argument("--physics", default="experiments/collect_diagnosis/results/collect_diagnosis_gpu/env_threads.json")
    ap.add_argument("--train-step", default="results/bench/train_step_gpu.json")
    ap.add_argument("--target-min", type=float, default=15.0)
    ap.add_argument("--out", default="experiments/run_time_budget/results/run_time_budget_tail3.json")
    a = ap.parse_args(argv)
    m = run_parts(a.run)
    f = floors(m["agents"], a.profile, a.physics, a.train_step, m["device"])
    cs, ts = m["control_steps"], m["train_steps"]
    other_collect = m["collect_s"] - m["policy_s"] - m["physics_s"]
    other = m["invocations_s"] - m["collect_s"] - m["learn_s"]
    parts = [
        ("policy (planner + exploration + adversary, GPU)", m["policy_s"], cs, f["policy_ms"] * cs / 1e3,
         f"{f['policy_ms']:.2f} ms: device busy time of the step's {f['policy_kernels']:.0f} kernels"),
        ("physics (native MuJoCo, host)", m["physics_s"], cs, f["physics_ms"] * cs / 1e3,
         f"{f['physics_ms']:.2f} ms: back to back, {f['physics_threads']} threads"),
        ("collection bookkeeping", other_collect, cs, 0.0, "0"),
        ("learning (replay epochs)", m["learn_s"], ts, f["train_step_ms"] * ts / 1e3,
         f"{f['train_step_ms']:.3f} ms: a train step in a bare lax.scan"),
        ("start-up, checkpoints, resumes", other, None, m["startup_s"], "one compile (the first episode's excess)"),
        ("evaluation", m["eval_s"], None, m["eval_s"], "as measured"),
    ]
    total = sum(p[1] for p in parts)
    floor = sum(p[3] for p in parts)
    rec = dict(run=a.run, device=m["device"], agents=m["agents"], episodes=m["episodes"], control_steps=cs,
               train_steps=ts, parts=[dict(part=p[0], measured_s=p[1], units=p[2], floor_s=p[3], floor_per_unit=p[4])
                                      for p in parts],
               total_s=total, floor_s=floor, target_s=a.target_min * 60, floors=f)
    unit = lambda s, n: f"{1e3 * s / n:.3f} ms" if n else "–"  # noqa: E731
    md = [f"# Where the whole run's time goes ({m['device']}, {m['agents']} agents, {m['episodes']} episodes)", "",
          f"`experiments/run_time_budget/run_time_budget.py --run {a.run}`: each part as measured in the run and its "
          "floor from a benchmark of the same card type that removes the part's known overheads (see the script's docstring). "
          f"{cs:,} control steps and {ts:,} train steps (each for all agents at once).", "",
          "| part | measured s | per unit | floor per unit | floor s |", "|---|---|---|---|---|"]
    for p in parts:
        md.append(f"| {p[0]} | {p[1]:.0f} | {unit(p[1], p[2])} | {p[4]} | {p[3]:.0f} |")
    md += [f"| **whole run** | **{total:.0f}** ({total / 60:.1f} min) | | | **{floor:.0f}** ({floor / 60:.1f} min) |", "",
           f"Target: {a.target_min:g} min = {a.target_min * 60:.0f} s. The floor leaves "
           f"{a.target_min * 60 - floor:.0f} s for every overhead of the parts above together "
           f"(measured: {total - floor:.0f} s). The benchmarks may come from other hosts of the same card type than the "
           "run (hosts of one kind differ in their CPUs), so the floor is an estimate."]
    write_results(a.out, rec, md)


if __name__ == "__main__":
    main()
