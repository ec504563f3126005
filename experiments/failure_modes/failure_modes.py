"""Which trained models barely move at test, per condition and seed, and what that does to the comparisons.

The paper's test statistic (per model the IQM of 30 test returns, per condition a robust mean over the models) is
read here model by model. A model *barely moves* when all three of its test scores (nominal noise, Brownian k = 3,
k = 6) are below ``--threshold`` (default 30 return units; Full's and −LiRA's models, which stand still, score
−30 … +6). Written to ``OUT.json`` and ``OUT.md``:

- per condition and seed: the three per-model IQMs, and which models barely move;
- per condition: the count, and the mean of the walking models alone;
- Proposal against each ablation that can walk, seed by seed (the same seed index is the same initial networks in
  every condition, ``lira_jax.sweep.agent_keys``): how many pairs are higher, the median difference and the
  Wilcoxon signed-rank p per test disturbance; and Fisher's exact test of the barely-moving counts (Proposal
  against each, and against the light-robust ablations pooled);
- whether the barely-moving models gather on seed indices: a permutation test that shuffles each condition's
  models over the seeds (``--permutations``, fixed random seed), statistic Σ_seeds C(failures at that seed, 2),
  over the conditions with at least one walking model;
- the training return over the first episodes (``--early-window``, default 1–10) against whether a model barely moves
  (Mann-Whitney), and whether that early return is set by the seed index (Friedman's test over the conditions);
- MMB's γ as a marker: each model's mean γ over ``--gamma-window`` episodes against whether it barely moves, over
  the conditions that train with MMB (γ not identically 0) and have a walking model, with Fisher's exact p at
  ``--gamma-cut``.

    python experiments/failure_modes/failure_modes.py [--runs DIR ...]
        [--out experiments/failure_modes/results/failure_modes_tail3.json]

``--runs`` are task directories of sweeps (``OUT/<task>``, as for ``lira_jax.report``), all of one task, each
condition given once; the default is the Tail3 paper runs (main conditions and the four tested ablations).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax.runio import write_results  # noqa: E402

DISTURBANCES = ("nominal", "brownian3", "brownian6")
LIGHT_ROBUST_ABLATIONS = ("no_rnf", "no_hrg", "no_mmb")  # the ablations that keep the light-robust adversary
DEFAULT_RUNS = ["results/tail3_paper/tail3", "results/tail3_ablations/no_lira/tail3",
                "results/tail3_ablations/no_rnf/tail3", "results/tail3_ablations/no_hrg/tail3",
                "results/tail3_ablations/no_mmb/tail3"]


def load(dirs):
    """``(task, {condition: {seed: [IQM per disturbance]}}, {condition: {seed: [metrics rows]}})`` of the groups below
    ``dirs`` that were tested. A condition may be split over several groups (seed ranges); SystemExit on a model (condition
    and seed) tested twice, on more than one task, or on no tested group."""
    from lira_jax import report, statistics

    scores, rows, tasks, where = {}, {}, set(), {}
    for d in dirs:
        if not os.path.isdir(d):
            raise SystemExit(f"--runs {d}: no such directory")
        for g, metrics, ev in report.groups(d):
            if ev is None:
                continue
            for i, lab in enumerate(ev["labels"]):
                c, s = lab["condition"], int(lab["seed"])
                tasks.add(lab["task"])
                # a condition may come from several groups (seed ranges of different commands), a model once
                if (c, s) in where:
                    raise SystemExit(f"{g}: {c} seed {s} was tested in {where[(c, s)]} already; pass each model once")
                where[(c, s)] = g
                scores.setdefault(c, {})[s] = [float(statistics.iqm(np.asarray(ev["returns"][k][i])))
                                               for k in DISTURBANCES]
            for r in metrics:
                rows.setdefault(r["condition"], {}).setdefault(int(r["seed"]), []).append(r)
    if not scores:
        raise SystemExit(f"no tested group below {', '.join(dirs)}")
    if len(tasks) > 1:
        raise SystemExit(f"--runs mixes tasks {sorted(tasks)}; pass the runs of one task")
    return tasks.pop(), scores, rows


def seed_clustering(fail: dict, rng, permutations: int):
    """``(per-seed failure counts, statistic, p)``: Σ_seeds C(k, 2) of the failures over the conditions given
    (``{condition: bool array over the same seeds}``) against the same with each condition's array shuffled."""
    m = np.array(list(fail.values()), int)
    stat = lambda a: int((a.sum(0) * (a.sum(0) - 1) // 2).sum())  # noqa: E731
    s0 = stat(m)
    hits = sum(stat(np.array([rng.permutation(r) for r in m])) >= s0 for _ in range(permutations))
    return m.sum(0).tolist(), s0, (hits + 1) / (permutations + 1)


def _pairs(a, b) -> dict:
    """Per test disturbance, condition ``a`` against Proposal ``b`` (``[seeds, 3]`` per-model IQMs of the same seed
    indices): how many pairs are higher, the median difference and the Wilcoxon signed-rank p (None if all equal)."""
    from scipy import stats as st

    out = {}
    for j, k in enumerate(DISTURBANCES):
        d = a[:, j] - b[:, j]
        out[k] = dict(higher=int((d > 0).sum()), of=len(d), median_diff=float(np.median(d)),
                      wilcoxon_p=float(st.wilcoxon(d).pvalue) if np.any(d != 0) else None)
    return out


def _early_return(rows, seeds, fails, walkers, shared, window):
    """The training return over the first episodes (``window``) as a predictor: its mean per model, barely moving or
    not (Mann-Whitney p), over the conditions with a walking model; and whether it is set by the seed index (the
    initial networks): Friedman's test with the seeds as treatments and the conditions as blocks, over the seeds that
    all those conditions share. None without the rows."""
    from scipy import stats as st

    lo, hi = window
    per, fail_flags, vals = {}, [], []
    for c in walkers:
        got = {s: [r["score"] for r in rows.get(c, {}).get(s, []) if lo <= r["episode"] <= hi and "score" in r]
               for s in seeds[c]}
        if not all(got.values()):
            return None
        per[c] = {s: float(np.mean(v)) for s, v in got.items()}
        fail_flags += [bool(f) for f in fails[c]]
        vals += [per[c][s] for s in seeds[c]]
    if not per:
        return None
    f, v = np.array(fail_flags), np.array(vals)
    out = dict(window=[lo, hi], conditions=list(per), mean_return=dict(
        barely_moving=float(v[f].mean()) if f.any() else None, walking=float(v[~f].mean()) if (~f).any() else None),
        per_model={c: {s: round(x, 2) for s, x in m.items()} for c, m in per.items()})
    if f.any() and (~f).any():
        out["mannwhitney_p"] = float(st.mannwhitneyu(v[f], v[~f]).pvalue)
    if len(per) >= 2 and len(shared) >= 3:
        table = np.array([[per[c][s] for s in shared] for c in per])  # [conditions, seeds]
        out["by_seed"] = dict(seeds=shared, seed_mean=table.mean(0).round(2).tolist(),
                              friedman_p=float(st.friedmanchisquare(*table.T).pvalue))
    return out


def analyse(scores, rows, *, threshold: float, gamma_window, gamma_cut: float, permutations: int,
            early_window=(1, 10)):
    """The record written to JSON (see the module docstring)."""
    from scipy import stats as st

    from lira_jax import report

    conds = report.sorted_conditions(scores)
    seeds = {c: sorted(scores[c]) for c in conds}
    arr = {c: np.array([scores[c][s] for s in seeds[c]]) for c in conds}
    fails = {c: arr[c].max(1) < threshold for c in conds}
    per_cond = {}
    for c in conds:
        walk = ~fails[c]
        per_cond[c] = dict(seeds=seeds[c], iqm={k: arr[c][:, j].round(2).tolist() for j, k in enumerate(DISTURBANCES)},
                           barely_moving=[s for s, f in zip(seeds[c], fails[c]) if f], n=len(seeds[c]),
                           walking_mean={k: (float(arr[c][walk, j].mean()) if walk.any() else None)
                                         for j, k in enumerate(DISTURBANCES)})
    out = dict(threshold=threshold, conditions=per_cond, pairs={}, fisher={})
    if "proposal" in conds:
        p_fail, p_n = int(fails["proposal"].sum()), len(seeds["proposal"])
        fisher = lambda cf, n: float(st.fisher_exact([[p_fail, p_n - p_fail], [cf, n - cf]]).pvalue)  # noqa: E731
        for c in conds:
            if c == "proposal" or not (~fails[c]).any():
                continue
            common = sorted(set(seeds[c]) & set(seeds["proposal"]))
            if not common:  # no shared initial networks: no pairs (the counts below still compare)
                out["pairs"][c] = {k: dict(higher=0, of=0, median_diff=None, wilcoxon_p=None) for k in DISTURBANCES}
            else:
                out["pairs"][c] = _pairs(np.array([scores[c][s] for s in common]),
                                         np.array([scores["proposal"][s] for s in common]))
            out["fisher"][c] = fisher(int(fails[c].sum()), len(seeds[c]))
        pooled = [c for c in LIGHT_ROBUST_ABLATIONS if c in conds]
        if pooled:  # Proposal against the light-robust ablations together
            out["fisher"]["pooled:" + ",".join(pooled)] = fisher(int(sum(fails[c].sum() for c in pooled)),
                                                                 sum(len(seeds[c]) for c in pooled))
    walkers = [c for c in conds if (~fails[c]).any()]
    shared = sorted(set.intersection(*(set(seeds[c]) for c in walkers))) if walkers else []
    if len(walkers) >= 2 and shared:
        fail_on = {c: np.array([fails[c][seeds[c].index(s)] for s in shared]) for c in walkers}
        counts, stat, p = seed_clustering(fail_on, np.random.default_rng(0), permutations)
        out["seed_clustering"] = dict(conditions=walkers, seeds=shared, failures_per_seed=counts, statistic=stat,
                                      p=p, permutations=permutations)
    early = _early_return(rows, seeds, fails, walkers, shared, early_window)
    if early:
        out["early_return"] = early
    lo, hi = gamma_window
    table, per_model = [[0, 0], [0, 0]], {}
    for c in walkers:  # a condition whose models all stand still (Full, −LiRA) says nothing of the marker
        g = {s: [r.get("gamma") for r in rows.get(c, {}).get(s, []) if lo <= r["episode"] <= hi] for s in seeds[c]}
        g = {s: np.array([x for x in v if x is not None], float) for s, v in g.items()}
        if not all(v.size for v in g.values()) or np.nanmax(np.concatenate(list(g.values()))) == 0.0:
            continue  # no γ for that window, or no MMB (γ = 0 by construction)
        per_model[c] = {}
        for s, f in zip(seeds[c], fails[c]):
            gm = float(np.mean(g[s]))
            if not np.isfinite(gm):  # a diverged model's γ: neither high nor low
                continue
            per_model[c][s] = round(gm, 4)
            table[int(gm <= gamma_cut)][int(not f)] += 1
    if per_model:
        out["gamma_marker"] = dict(window=[lo, hi], cut=gamma_cut, mean_gamma=per_model,
                                   high_gamma=dict(barely_moving=table[0][0], walking=table[0][1]),
                                   low_gamma=dict(barely_moving=table[1][0], walking=table[1][1]),
                                   fisher_p=float(st.fisher_exact(table).pvalue))
    return out


def markdown(task, rec, dirs):
    t = rec["threshold"]
    md = [f"# Models that barely move at test — {task} (issue 6)", "",
          f"`python experiments/failure_modes/failure_modes.py` over {', '.join(f'`{d}`' for d in dirs)}. Per model: the IQM of its 30 "
          f"test returns per disturbance (nominal noise / k = 3 / k = 6); a model *barely moves* when all three are "
          f"below {t:g}.", "", "## Per seed", ""]
    all_seeds = sorted({s for r in rec["conditions"].values() for s in r["seeds"]})
    md += ["| condition | " + " | ".join(f"seed {s}" for s in all_seeds) + " | barely moving |",
           "|---|" + "---|" * (len(all_seeds) + 1)]
    for c, r in rec["conditions"].items():
        cells = []
        for s in all_seeds:  # a seed this condition lacks: an empty cell
            if s not in r["seeds"]:
                cells.append("")
                continue
            i = r["seeds"].index(s)
            v = "/".join(f"{r['iqm'][k][i]:.0f}" for k in DISTURBANCES)
            cells.append(f"**{v}**" if s in r["barely_moving"] else v)
        md.append(f"| {c} | " + " | ".join(cells) + f" | {len(r['barely_moving'])} of {r['n']} |")
    md += ["", "Bold: barely moving.", "", "## Walking models alone (mean IQM)", "",
           "| condition | walking | nominal | k = 3 | k = 6 |", "|---|---|---|---|---|"]
    for c, r in rec["conditions"].items():
        w = r["walking_mean"]
        if w["nominal"] is not None:
            md.append(f"| {c} | {r['n'] - len(r['barely_moving'])} | " + " | ".join(f"{w[k]:.0f}" for k in DISTURBANCES)
                      + " |")
    if rec["pairs"]:
        md += ["", "## Against Proposal, seed by seed (same initial networks)", "",
               "| condition | nominal: higher, median Δ, p | k = 3 | k = 6 | barely moving vs Proposal: Fisher p |",
               "|---|---|---|---|---|"]
        for c, pair in rec["pairs"].items():
            cells = [("no shared seeds" if not pair[k]["of"] else
                      f"{pair[k]['higher']}/{pair[k]['of']}, {pair[k]['median_diff']:+.0f}, "
                      + (f"{pair[k]['wilcoxon_p']:.3f}" if pair[k]["wilcoxon_p"] is not None else "–"))
                     for k in DISTURBANCES]
            md.append(f"| {c} | " + " | ".join(cells) + f" | {rec['fisher'][c]:.2f} |")
        for k, p in rec["fisher"].items():
            if k.startswith("pooled:"):
                md += ["", f"Proposal's barely-moving count against the light-robust ablations pooled "
                           f"({k[len('pooled:'):]}): Fisher's exact p = {p:.2f}."]
    sc = rec.get("seed_clustering")
    if sc:
        md += ["", "## Do the barely-moving models gather on seed indices?", "",
               f"Over {', '.join(sc['conditions'])} (the conditions with a walking model), failures per seed "
               f"{dict(zip(sc['seeds'], sc['failures_per_seed']))}; statistic Σ C(k, 2) = {sc['statistic']}; "
               f"permutation p = {sc['p']:.4f} ({sc['permutations']} shuffles of each condition's models over the "
               f"seeds)."]
    er = rec.get("early_return")
    if er:
        lo, hi = er["window"]
        mr = er["mean_return"]
        fmt = lambda x: "–" if x is None else f"{x:.1f}"  # noqa: E731
        md += ["", f"## The training return over episodes {lo}–{hi}", "",
               f"Mean per model over {', '.join(er['conditions'])}: {fmt(mr['barely_moving'])} for the models that "
               f"barely move at test, {fmt(mr['walking'])} for the others"
               + (f" (Mann-Whitney p = {er['mannwhitney_p']:.2g})" if "mannwhitney_p" in er else "") + "."]
        if "by_seed" in er:
            bs = er["by_seed"]
            md += ["", "By seed index, the mean over those conditions: " + ", ".join(
                f"{s}: {m:.1f}" for s, m in zip(bs["seeds"], bs["seed_mean"]))
                + f"; Friedman's test of a seed effect (conditions as blocks): p = {bs['friedman_p']:.2g}."]
    gm = rec.get("gamma_marker")
    if gm:
        md += ["", "## MMB's γ as a marker", "",
               f"Mean γ over episodes {gm['window'][0]}–{gm['window'][1]} per model, over "
               f"{', '.join(gm['mean_gamma'])} (the conditions with MMB and a walking model): above {gm['cut']:g}, "
               f"{gm['high_gamma']['barely_moving']} barely moving and {gm['high_gamma']['walking']} walking; at or "
               f"below, {gm['low_gamma']['barely_moving']} and {gm['low_gamma']['walking']}; Fisher's exact p = "
               f"{gm['fisher_p']:.2g}."]
    return md


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", default=DEFAULT_RUNS)
    ap.add_argument("--out", default="experiments/failure_modes/results/failure_modes_tail3.json")
    ap.add_argument("--threshold", type=float, default=30.0)
    ap.add_argument("--gamma-window", type=int, nargs=2, default=[21, 100], metavar=("FIRST", "LAST"))
    ap.add_argument("--gamma-cut", type=float, default=0.25)
    ap.add_argument("--early-window", type=int, nargs=2, default=[1, 10], metavar=("FIRST", "LAST"),
                    help="the first episodes whose training return is read as a predictor")
    ap.add_argument("--permutations", type=int, default=100_000)
    args = ap.parse_args(argv)
    if args.permutations < 1:
        ap.error(f"--permutations {args.permutations}: must be at least 1")
    if args.gamma_window[0] > args.gamma_window[1] or args.gamma_window[0] < 1:
        ap.error(f"--gamma-window {args.gamma_window}: expected FIRST <= LAST, both >= 1")
    if args.early_window[0] > args.early_window[1] or args.early_window[0] < 1:
        ap.error(f"--early-window {args.early_window}: expected FIRST <= LAST, both >= 1")
    if not args.out.endswith(".json"):
        ap.error(f"--out {args.out}: expected a .json path (the .md is written beside it)")
    task, scores, rows = load(args.runs)
    rec = analyse(scores, rows, threshold=args.threshold, gamma_window=args.gamma_window, gamma_cut=args.gamma_cut,
                  permutations=args.permutations, early_window=args.early_window)
    rec.update(task=task, runs=args.runs)
    write_results(args.out, rec, markdown(task, rec, args.runs))


if __name__ == "__main__":
    main()
