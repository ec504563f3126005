"""The readings of the paper side by side: Proposal under the paper-literal default and under each reading.

    python scripts/readings_table.py [--baseline results/tail3_paper/tail3] [--runs results/tail3_readings/tail3]
                                     [--out results/tail3_readings/SCREENING.md]

Per arm (a condition of the runs, e.g. ``proposal@clip``; the baseline's ``proposal``): final λ (each seed's mean
over the last 10 % of episodes; mean ± sd over seeds), the λ curve's shape (the seed-mean curve's peak episode and
how far it falls after it), the gap against ρ and the adversary's scale over the last 20 episodes, γ, the test
returns under the three test disturbances and eq:metric computed with the baseline run's Nominal and Full (the
paper's Table "performance": the max in eq:metric runs over those methods), beside the paper's values. The share of
rows inside ε's band comes from a run's ``gap_decomposition_gpu.json`` where there is one.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

#: the paper's Tail3 values (Table "balance", Table "performance"); the prior's scale is σ0 = 0.2/3
PAPER = {"lambda": "0.630 ± 0.282", "metric": "−553 ± 232", "curve": "dips, rises, then falls"}
SIGMA0 = 0.2 / 3
LAST = 20


def _arms(run_dir: str):
    from lira_jax import report

    rows, evals = report.load(run_dir)
    gd = {}
    path = os.path.join(os.path.dirname(os.path.normpath(run_dir)), "gap_decomposition_gpu.json")
    if os.path.exists(path):
        with open(path) as f:
            gd = {r["condition"]: r for r in json.load(f)["rows"]}
    return rows, evals, gd


def _returns(evals, condition):
    """``{disturbance: [models, trials]}`` of one condition of a run's eval records."""
    out = {}
    for ev in evals:
        idx = [i for i, lab in enumerate(ev["labels"]) if lab["condition"] == condition]
        for name, r in ev["returns"].items():
            out.setdefault(name, []).extend(np.asarray(r)[idx].tolist())
    return {k: np.asarray(v) for k, v in out.items()}


def arm_row(name, rows, evals, gd, others, rho=1.5) -> dict:
    """The table's numbers of condition ``name``; ``others``: the baseline's Nominal and Full returns."""
    from lira_jax import evaluate, report

    mine = [r for r in rows if r["condition"] == name]
    lam = report.lambda_table(mine)[name]
    cur = report.curves(mine)[name]
    x, m, _ = cur["lambda"]
    peak = int(np.argmax(m))
    last_ep = max(r["episode"] for r in mine)
    tail = [r for r in mine if r["episode"] > last_ep - LAST]
    returns = _returns(evals, name)
    conds = ["nominal"] * len(others["nominal"]["nominal"]) + ["full"] * len(others["full"]["nominal"]) \
        + [name] * len(returns["nominal"])
    joint = {k: np.concatenate([others["nominal"][k], others["full"][k], returns[k]]) for k in returns}
    summ = evaluate.summarize(joint, conds)
    return {
        "arm": name, "seeds": len({r["seed"] for r in mine}),
        "lambda": (lam["mean"], float(np.std(lam["per_seed"], ddof=1))),
        "peak_episode": int(x[peak]), "fall_after_peak": float(m[peak] - m[-1]),
        "gap": float(np.mean([r["gap"] for r in tail])), "rho": rho,
        "dscale": float(np.mean([r["dscale"] for r in tail])),
        "gamma": float(np.mean([r["gamma"] for r in tail])),
        "in_band": gd.get(name, {}).get("in_band_share"),
        "test": {k: tuple(v) for k, v in summ["stats"][name].items()},
        "metric": tuple(summ["metric_stats"][name]),
    }


def table(rows_) -> list[str]:
    f = lambda v, d=0: f"{v[0]:.{d}f} ± {v[1]:.{d}f}"
    lines = ["| arm | seeds | final λ (mean ± sd) | λ curve: peak episode, fall after it | gap vs ρ (last 20 ep.) | "
             "rows with \\|δ\\| ≤ ε | adversary scale / prior's | γ | test: nominal / k = 3 / k = 6 | eq:metric |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows_:
        band = "—" if r["in_band"] is None else f"{100 * r['in_band']:.0f} %"
        t = r["test"]
        lines.append(f"| {r['arm']} | {r['seeds']} | {f(r['lambda'], 3)} | {r['peak_episode']}, "
                     f"−{r['fall_after_peak']:.2f} | {r['gap']:.2f} vs {r['rho']} | {band} | "
                     f"{r['dscale'] / SIGMA0:.1f}× | {r['gamma']:.2f} | {f(t['nominal'])} / {f(t['brownian3'])} / "
                     f"{f(t['brownian6'])} | {f(r['metric'])} |")
    lines.append(f"| paper (Tail3 Proposal) | 12 | {PAPER['lambda']} | {PAPER['curve']} | — | — | — | → 1 | — | "
                 f"{PAPER['metric']} |")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="results/tail3_paper/tail3")
    ap.add_argument("--runs", nargs="+", default=["results/tail3_readings/tail3"])
    ap.add_argument("--out", default="results/tail3_readings/SCREENING.md")
    args = ap.parse_args(argv)
    from lira_jax import runio

    b_rows, b_evals, b_gd = _arms(args.baseline)
    others = {c: _returns(b_evals, c) for c in ("nominal", "full")}
    out = [arm_row("proposal", b_rows, b_evals, b_gd, others)]
    for run in args.runs:
        rows, evals, gd = _arms(run)
        for c in sorted({r["condition"] for r in rows}):
            out.append(arm_row(c, rows, evals, gd, others))
    md = ["# Proposal under the readings of the paper (Tail3, paper preset)", "",
          f"`python scripts/readings_table.py` from `{args.baseline}` (the paper-literal default, `proposal`) and "
          f"{', '.join(f'`{r}`' for r in args.runs)}. Each arm's eq:metric uses the baseline run's Nominal and Full "
          "models; an arm with a reading shares its seeds' initial networks and random streams with `proposal`.", ""]
    md += table(out)
    runio.write_results(os.path.splitext(args.out)[0] + ".json", {"rows": out}, md)


if __name__ == "__main__":
    main()
