"""Regenerate results/REPRODUCTION.md: the paper's worm results against ours, claim by claim.

Reads task directories of sweeps (each ``<dir>/<group>/metrics.jsonl[.gz]`` + ``eval.json``), e.g. the
committed ``results/tail3_paper/tail3``, and writes the side-by-side tables, every qualitative claim of the
paper with our evidence and a verdict computed by the explicit rule printed next to it, and the compute
cost. Claims whose runs are missing say "not run". The story behind the verdicts is docs/reproduction.md.

    python scripts/reproduction_report.py [--runs results/tail3_paper/tail3 ...] [--out results/REPRODUCTION.md]
"""
from __future__ import annotations

import argparse
import os
import sys
from collections import defaultdict

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

PAPER_PERF = {  # Table "performance" (eq:metric, robust mean ± 95 % CI over 12 models)
    "nominal": {"tail2": (-1044, 349), "tail3": (-768, 265), "tail4": (-556, 167)},
    "full": {"tail2": (-994, 391), "tail3": (-759, 327), "tail4": (-394, 197)},
    "proposal": {"tail2": (-689, 276), "tail3": (-553, 232), "tail4": (-360, 117)},
}
PAPER_LAMBDA = {"tail2": (0.474, 0.279), "tail3": (0.630, 0.282), "tail4": (0.694, 0.274)}
RHO = 1.5


def load_runs(dirs):
    """{task: run} from run directories. Directories of the same task are merged (a group split into
    per-condition runs, e.g. Tail4 Proposal on one machine and Tail4 Nominal on the next: every agent's
    random numbers come from its own label, so the merge is the group run to float rounding, docs/training.md
    §3)."""
    from lira_jax import report

    raw = {}
    for d in dirs:
        rows, evals, invocations = [], [], []
        for g, metrics, ev in report.groups(d):  # each group's metrics read once
            rows += metrics
            evals += [ev] if ev is not None else []
            invocations += _invocations(g, metrics, ev)
        if not rows:
            continue
        r = raw.setdefault(rows[0]["task"], dict(dirs=[], rows=[], evals=[], invocations=[], variants={}))
        for name, recs in report.variant_evals(d).items():  # tests with a changed planner (--eval-planner)
            r["variants"].setdefault(name, []).extend(recs)
        clash = {x["condition"] for x in rows} & {x["condition"] for x in r["rows"]}
        if clash:
            raise SystemExit(f"{d}: condition(s) {sorted(clash)} of task {rows[0]['task']} already come from "
                             f"{', '.join(r['dirs'])}; pass each condition's run once")
        r["dirs"].append(d)
        r["rows"] += rows
        r["evals"] += evals
        r["invocations"] += invocations
    # a run trained but not yet evaluated (its machine was taken back first) has no eval records
    return {task: dict(dir=", ".join(r["dirs"]), rows=r["rows"], evals=r["evals"], **_summaries(r["evals"]),
                       lam=report.lambda_table(r["rows"]), curves=report.curves(r["rows"]),
                       invocations=r["invocations"],
                       variants={n: dict(records=recs, **_summaries(recs)) for n, recs in r["variants"].items()})
            for task, r in raw.items()}


PAPER_CONDITIONS = ("nominal", "full", "proposal")  # Table "performance"
ABLATIONS = ("no_lira", "no_rnf", "no_hrg", "no_mmb")  # Fig. "ablation_summary", each against Proposal
TRAIN_ONLY = {"no_hrg"}  # conditions whose claim needs no test (the compute table says so of their untested groups)
DISTURBANCES = ("nominal", "brownian3", "brownian6")  # the test disturbances, as named in eval.json


def _all_paper_conditions(run):
    """Whether Table "performance"'s three methods all have test results in this task's run."""
    return bool(run) and set(PAPER_CONDITIONS) <= set(run["summary"].get("metric_stats", {}))


def _eval_subset(evals, conditions):
    """The eval records restricted to the agents of ``conditions`` (records with none of them are left out)."""
    out = []
    for ev in evals:
        keep = [i for i, lab in enumerate(ev["labels"]) if lab["condition"] in conditions]
        if keep:
            out.append(dict(ev, labels=[ev["labels"][i] for i in keep],
                            returns={n: np.asarray(r)[keep] for n, r in ev["returns"].items()}))
    return out


def _summaries(evals):
    """``summary``: every condition's test statistics (``iqm``, ``stats``: per condition, whatever else was run)
    with the eq:metric (``metric``, ``metric_stats``) of the paper's three conditions alone, as in Table
    "performance"; ``ablation_summary``: the eq:metric of Proposal and the ablations, as in Fig. "ablation_summary".
    eq:metric subtracts the best nominal score over all the conditions it is computed over, so an ablation run
    beside the main ones must not move the table's numbers."""
    from lira_jax import report

    summary = report.eval_summary(evals) or {}
    for key in ("metric", "metric_stats"):
        summary.pop(key, None)
    main = report.eval_summary(_eval_subset(evals, PAPER_CONDITIONS)) or {}
    summary.update({k: main[k] for k in ("metric", "metric_stats") if k in main})
    ablation = report.eval_summary(_eval_subset(evals, ("proposal",) + ABLATIONS)) or {}
    return dict(summary=summary, ablation_summary=ablation)


def _models(run, cond):
    """How many models of ``cond`` were tested (0 if none)."""
    return len(run["summary"].get("iqm", {}).get(cond, {}).get("nominal", []))


TASKS = ("tail2", "tail3", "tail4")
LAMBDA_ORDER_STEP = 0.05  # the least step of λ between neighbouring tasks that counts as "smaller" (claim 5)


def _invocations(group_dir, metrics, ev):
    """The group's invocations.jsonl rows (wall time and device of each command that trained it), each marked
    with the group directory, whether the group has been evaluated (``ev``: its eval record or None) and how many
    agents it trains (from its ``metrics`` rows); none if the group has no invocations.jsonl."""
    from lira_jax.runio import read_jsonl

    path = os.path.join(group_dir, "invocations.jsonl")
    if not os.path.exists(path):
        return []
    agents = len({(x["condition"], x["seed"]) for x in metrics})
    conditions = sorted({x["condition"] for x in metrics})
    return [dict(r, group=group_dir, evaluated=ev is not None, agents=agents, conditions=conditions)
            for r in read_jsonl(path)]


def _conditions(ev) -> list:
    """The conditions an eval record tested, in its labels' order."""
    return list(dict.fromkeys(lab["condition"] for lab in ev.get("labels", ())))


def _source(run, cond):
    """How many seeds of ``cond`` the run has and the devices that trained them, e.g. "12 seeds, NVIDIA H100 80GB
    HBM3" or "1 seed, cpu" (a run trained on another machine than the 12-seed GPU runs is told apart), and any
    seed whose training diverged (``report.nonfinite_seeds``)."""
    from lira_jax import report

    n = len({r["seed"] for r in run["rows"] if r["condition"] == cond})
    devices = sorted({x["device"] for x in run["invocations"] if cond in x.get("conditions", ())})
    bad = report.nonfinite_seeds([r for r in run["rows"] if r["condition"] == cond]).get(cond, {})
    return (f"{n} seed{'s' if n != 1 else ''}" + (f", {', '.join(devices)}" if devices else "")
            + "".join(f"; seed {s} diverged at episode {e}, its finals are over the episodes before"
                      for s, e in sorted(bad.items())))


def _fmt(m, h, digits=0):
    """``report._fmt`` with whole numbers (every ``mean ± half`` here is a test score, in the hundreds)."""
    from lira_jax import report
    return report._fmt(m, h, digits)


def _combine(res):
    """The overall verdict of a claim checked per task: [(evidence, verdict)] -> holds on every task run, does not
    hold on any, or partly."""
    vs = [v for _, v in res]
    return "holds" if all(v == "holds" for v in vs) else "does not hold" if all(v == "does not hold" for v in vs) \
        else "partly"


PER_TASK_RULE = ("; per task, overall: holds if it holds on every task run, does not hold if on none (not even "
                 "partly), else partly")


def _per_task_claim(name, res, rule):
    """[(claim, evidence, verdict, rule)] of a claim checked per task (``res``: [(evidence, verdict)]; none: [])."""
    return [(name, "; ".join(e for e, _ in res), _combine(res), rule + PER_TASK_RULE)] if res else []


def claims(runs):
    """[(claim, evidence, verdict, rule)]"""
    out = []
    t3 = runs.get("tail3")

    def stats(task, cond, dist):
        s = runs[task]["summary"]["stats"].get(cond, {}).get(dist)
        return (np.nan, np.nan) if s is None else s

    tested = [t for t in TASKS if t in runs and runs[t]["summary"].get("stats")]
    # the curve claims (4, 6) use trained-only tasks too
    with_proposal = [t for t in TASKS if t in runs and "proposal" in runs[t]["curves"]]

    # 1. Nominal degrades as the disturbance grows
    res = []
    for t in (t for t in tested if "nominal" in runs[t]["summary"]["stats"]):
        v = [stats(t, "nominal", d)[0] for d in DISTURBANCES]
        drop = 1 - v[2] / v[0] if v[0] > 0 else np.nan
        verdict = "holds" if v[0] > v[1] > v[2] and drop > 0.2 else ("partly" if v[0] > v[2] else "does not hold")
        lost = f"{100 * drop:.1f} %" if np.isfinite(drop) else "n/a (nominal score ≤ 0)"
        res.append((f"{t.capitalize()} Nominal test returns (robust mean over models): nominal {v[0]:.0f}, "
                    f"k=3 {v[1]:.0f}, k=6 {v[2]:.0f} ({lost} lost at k=6): {verdict}", verdict))
    out += _per_task_claim("Nominal degrades as the disturbance grows", res,
                           "holds if strictly decreasing with > 20 % lost at k=6")
    # 2. Full keeps its performance but is conservative under the nominal noise
    res = []
    for t in (t for t in tested if "full" in runs[t]["summary"]["stats"]):
        st = runs[t]["summary"]["stats"]
        f = [stats(t, "full", d)[0] for d in DISTURBANCES]
        others = [stats(t, c, "nominal")[0] for c in ("nominal", "proposal") if c in st]
        fr = [r for r in runs[t]["rows"] if r["condition"] == "full"]
        if not others or not fr:  # nothing to call it conservative against, or no training rows (a partial merge)
            continue
        keeps = abs(f[2] - f[0]) <= 0.2 * max(abs(f[0]), 1e-9) or abs(f[2] - f[0]) < 10
        conservative = all(f[0] < o for o in others)
        useful = f[0] > 0.25 * max(others)
        verdict = "holds" if keeps and conservative and useful else ("partly" if conservative else "does not hold")
        last = max(r["episode"] for r in fr)
        tail = [r["score"] for r in fr if r["episode"] > 0.9 * last]
        peak = float(np.nanmax(runs[t]["curves"]["full"]["score"][1]))  # the seed-mean training score per episode
        res.append((f"{t.capitalize()} Full: nominal {f[0]:.0f}, k=3 {f[1]:.0f}, k=6 {f[2]:.0f}; the other "
                    f"conditions' nominal scores {', '.join(f'{o:.0f}' for o in others)}. Full's training score "
                    f"over the last 10 % of its {last} episodes averages {np.mean(tail):.0f} (seed-mean peak "
                    f"{peak:.0f}): {verdict}", verdict))
    out += _per_task_claim("Full keeps its performance but is conservative under the nominal noise", res,
                           "holds if Full's k=6 score is within 20 % of its nominal one, below the others' nominal "
                           "scores, and still more than a quarter of the best (a working but conservative policy); "
                           "'partly' if only conservative")
    # 3. Proposal has the best metric on all three tasks with the smallest spread
    best = []
    for task in TASKS:
        r = runs.get(task)
        if not _all_paper_conditions(r):
            continue  # a comparison needs all three methods (Proposal alone would "win")
        ms = r["summary"]["metric_stats"]
        top = max(ms, key=lambda c: ms[c][0])
        tight = min(ms, key=lambda c: ms[c][1])
        best.append((task, top, tight, {c: ms[c] for c in ms}))
    if best:
        ev = "; ".join(f"{t}: best mean {top}, smallest CI {tight} ("
                       + ", ".join(f"{c} {_fmt(*v)}" for c, v in m.items()) + ")" for t, top, tight, m in best)
        n_tasks = len(best)
        ok = all(top == "proposal" and tight == "proposal" for _, top, tight, _ in best)
        verdict = ("holds" if ok and n_tasks == 3 else "partly" if any(top == "proposal" for _, top, _, _ in best)
                   else "does not hold") + ("" if n_tasks == 3 else f" (only {n_tasks} of 3 tasks have all three methods)")
        out.append(("Proposal has the best eq:metric on all three tasks, with the smallest spread", ev, verdict,
                    "holds if Proposal has the highest mean and the smallest half-width on every task"))
    # 4. The proposal's gap settles near ρ
    res = []
    for t in with_proposal:
        x, m, _ = runs[t]["curves"]["proposal"]["gap"]
        k = max(1, len(m) // 10)
        g = float(np.mean(m[-k:]))
        verdict = "holds" if abs(g - RHO) <= 0.5 * RHO else ("partly" if abs(g - RHO) <= RHO else "does not hold")
        res.append((f"{t.capitalize()} Proposal: mean gap over the last {k} episodes {g:.2f} (seed mean); λ = "
                    f"{runs[t]['lam']['proposal']['mean']:.3f}: {verdict}", verdict))
    out += _per_task_claim("Proposal's light-robust gap settles near ρ = 1.5", res,
                           "holds if within ±50 % of ρ, partly within ±100 %")
    # 5. λ smaller for fewer tail joints
    lam = {t: runs[t]["lam"]["proposal"]["mean"] for t in TASKS
           if t in runs and "proposal" in runs[t]["lam"]}
    order = [t for t in TASKS if t in lam]
    step = LAMBDA_ORDER_STEP
    broken = any(lam[b] - lam[a] < step for a, b in zip(order, order[1:]) if (a, b) != ("tail2", "tail4"))
    if len(lam) == 3:
        verdict = "holds" if lam["tail3"] - lam["tail2"] >= step and lam["tail4"] - lam["tail3"] >= step \
            else "does not hold"
        ev = ", ".join(f"{t} {v:.3f}" for t, v in lam.items())
    elif broken:  # two neighbouring tasks already out of order: the third cannot mend it
        missing = [t for t in TASKS if t not in lam]
        verdict = f"does not hold ({', '.join(missing)} not run)"
        ev = ", ".join(f"{t} {lam[t]:.3f}" for t in order)
    else:
        verdict, ev = "not run", f"needs Tail2, Tail3, Tail4 Proposal runs; have {sorted(lam) or 'none'}"
    out.append(("λ is smaller for fewer tail joints (Tail2 < Tail3 < Tail4)", ev, verdict,
                f"holds if the final λ (seed mean over the last 10 % of episodes) grows by at least {step} from Tail2 "
                "to Tail3 and from Tail3 to Tail4 (smaller steps, such as two λ saturated at 1, are no order)"))
    # 6. Early-learning curriculum: λ first rises then falls
    res = []
    for t in with_proposal:
        x, m, _ = runs[t]["curves"]["proposal"]["lambda"]
        peak = int(np.argmax(m))
        fall = float(m[peak] - m[-1])
        verdict = "holds" if 0 < peak < len(m) - 1 and fall > 0.1 else "does not hold"
        res.append((f"{t.capitalize()} Proposal seed-mean λ: {m[0]:.2f} at episode 1, peak {m[peak]:.2f} at episode "
                    f"{x[peak]}, {m[-1]:.2f} at episode {x[-1]}: {verdict}", verdict))
    out += _per_task_claim("Early-learning curriculum: λ first rises, then falls", res,
                           "holds if the peak is interior and λ then falls by > 0.1")
    out += ablation_claims(t3, stats)
    return out


LAMBDA_HIGH = 0.9  # "λ → 1" in the ablation claims: the seed-mean λ over the last 10 % of episodes at least this
MIN_MODELS = 3  # the least number of tested models of each condition for an eq:metric comparison between them


def _half(h):
    """A 95 % half-width, 0 where there is none (one model: ``robust_stat`` gives NaN)."""
    return float(h) if np.isfinite(h) else 0.0


def _final(t3, cond, key, upper=False):
    """Seed-mean curve of ``key`` for ``cond``, averaged over the last 10 % of episodes (NaN if absent). With
    ``upper``: the upper end of its 95 % band over seeds there (mean + half-width, each averaged over those
    episodes; the mean alone where there is no spread, i.e. one seed)."""
    if cond not in t3["curves"]:
        return np.nan
    _, m, h = t3["curves"][cond][key]
    k = max(1, len(m) // 10)
    half = h[-k:]
    extra = float(np.nanmean(half)) if upper and np.any(np.isfinite(half)) else 0.0
    return float(np.nanmean(m[-k:])) + extra


def ablation_claims(t3, stats):
    """The five claims of the ablation section (Tail3), each with an explicit rule; 'not run' without the run.

    ``stats(task, cond, disturbance)`` -> (robust mean, half-width) of the test returns."""
    out = []
    have = (lambda c: bool(t3) and c in t3["curves"])
    ablations = [c for c in ("proposal",) + ABLATIONS if have(c)]
    # -LiRA: the worst performance, a too conservative policy
    name, rule = ("-LiRA (no_lira) is the most conservative",
                  f"with the same number (at least {MIN_MODELS}) of tested models of each condition compared: holds "
                  "if no_lira has the "
                  "lowest eq:metric of Proposal and the ablations tested (computed over those alone, as in Fig. "
                  "\"ablation_summary\"), its 95 % interval below every other mean; 'partly' if only its mean is the "
                  "lowest, or only its nominal-noise test score. Otherwise the eq:metric is not compared (it "
                  "subtracts each condition's best nominal score over its own models, which favours the condition "
                  "with fewer models): holds if no_lira's test score lies below every other tested "
                  "condition's 95 % interval on all three disturbances (a single model has no interval of its own), "
                  "'partly' if it is the lowest on at least one; needs test results of no_lira and of Proposal or "
                  "another ablation")
    tested = [c for c in ablations if _models(t3, c) > 0] if t3 else []
    if "no_lira" in tested and len(tested) >= 2:
        src = ", ".join(f"{c} ({_source(t3, c)})" for c in tested)
        counts = {_models(t3, c) for c in tested}
        if len(counts) == 1 and min(counts) >= MIN_MODELS:
            metric = t3["ablation_summary"]["metric_stats"]
            ms = {c: metric[c] for c in tested}
            nom = {c: stats("tail3", c, "nominal")[0] for c in tested}
            m, h = ms["no_lira"]
            lowest = min(ms, key=lambda c: ms[c][0]) == "no_lira"
            clear = lowest and all(m + h < v[0] for c, v in ms.items() if c != "no_lira")
            nom_lowest = all(np.isfinite(list(nom.values()))) and min(nom, key=nom.get) == "no_lira"
            verdict = "holds" if clear else "partly" if lowest or nom_lowest else "does not hold"
            ev = ("Tail3 eq:metric: " + ", ".join(f"{c} {_fmt(*v)}" for c, v in ms.items())
                  + "; nominal-noise test score: " + ", ".join(f"{c} {v:.0f}" for c, v in nom.items()))
        else:
            sc = {c: [stats("tail3", c, d) for d in DISTURBANCES] for c in tested}
            mine = sc["no_lira"]
            below = all(mine[i][0] + _half(mine[i][1]) < v[i][0] - _half(v[i][1])
                        for c, v in sc.items() if c != "no_lira" for i in range(3))
            lowest = any(min(sc, key=lambda c: sc[c][i][0]) == "no_lira" for i in range(3))
            verdict = "holds" if below else "partly" if lowest else "does not hold"
            ev = ("Tail3 test scores (nominal, k=3, k=6): " + "; ".join(
                f"{c} " + ", ".join(_fmt(*x) for x in v) for c, v in sc.items())
                + " (unequal numbers of models: eq:metric not compared)")
        if t3 and _models(t3, "full") > 0:  # -LiRA is Full plus the prior's regularization (the paper)
            ev += "; Full (not an ablation): " + ", ".join(_fmt(*stats("tail3", "full", d)) for d in DISTURBANCES)
        out.append((name, f"{ev}; from {src}", verdict, rule))
    else:
        out.append((name, "no test results of a Tail3 `no_lira` run beside Proposal or another ablation",
                    "not run", rule))
    # -RNF: the gap is not reduced even with λ → 1
    name, rule = ("-RNF violates the constraint even with λ → 1",
                  f"holds if no_rnf's final λ ≥ {LAMBDA_HIGH} and its final gap > ρ = {RHO} (final: the seed mean "
                  "over the last 10 % of episodes); 'partly' if the gap stays > ρ with a lower λ")
    if have("no_rnf"):
        lam, gap = _final(t3, "no_rnf", "lambda"), _final(t3, "no_rnf", "gap")
        ref = f"; Proposal: λ {_final(t3, 'proposal', 'lambda'):.3f}, gap {_final(t3, 'proposal', 'gap'):.2f}" \
            if have("proposal") else ""
        verdict = "holds" if lam >= LAMBDA_HIGH and gap > RHO else "partly" if gap > RHO else "does not hold"
        out.append((name, f"Tail3 no_rnf ({_source(t3, 'no_rnf')}): final λ {lam:.3f}, final gap {gap:.2f}{ref}",
                    verdict, rule))
    else:
        out.append((name, "no Tail3 `no_rnf` run", "not run", rule))
    # -HRG: the adversary's scale does not come back to the prior's with λ → 1
    name, rule = ("-HRG fails to move the adversary's scale back toward the prior",
                  f"holds if no_hrg's final λ ≥ {LAMBDA_HIGH}, its final disturbance scale (std of d) is more than "
                  "twice the prior's (Nominal's, which samples the prior) and above the upper end of Proposal's "
                  "95 % band over seeds (HRG makes the difference); 'partly' if only the first two")
    if have("no_hrg") and have("nominal"):
        lam, sc, prior = (_final(t3, "no_hrg", "lambda"), _final(t3, "no_hrg", "dscale"),
                          _final(t3, "nominal", "dscale"))
        prop = _final(t3, "proposal", "dscale") if have("proposal") else np.nan
        prop_hi = _final(t3, "proposal", "dscale", upper=True) if have("proposal") else np.nan
        wide = lam >= LAMBDA_HIGH and sc > 2 * prior
        verdict = "holds" if wide and sc > prop_hi else "partly" if wide else "does not hold"
        out.append((name, f"Tail3 no_hrg ({_source(t3, 'no_hrg')}): final λ {lam:.3f}, scale {sc:.3f}; "
                    f"prior (Nominal) {prior:.3f}, "
                    f"Proposal {prop:.3f} (band up to {prop_hi:.3f})", verdict, rule))
    else:
        out.append((name, "no Tail3 `no_hrg` run (with Nominal for the prior's scale)", "not run", rule))
    # -RNF and -HRG: worse than Proposal under the test disturbances, except the nominal noise
    name, rule = ("-RNF and -HRG degrade the test performance against Proposal, except under the nominal noise",
                  "per ablation: holds if its k = 3 and k = 6 test scores are both below Proposal's by more than the "
                  "larger of their 95 % half-widths, 'partly' if both are below Proposal's means (or one clearly "
                  "below), else does not hold; the nominal-noise score is shown, not judged; overall: holds if it "
                  "holds for both, does not hold if for neither (not even partly), else partly; needs test results "
                  "of no_rnf, no_hrg and Proposal")
    noisy = ("brownian3", "brownian6")
    tested_p = t3 and _models(t3, "proposal") > 0
    parts, verdicts = [], []
    for c in ("no_rnf", "no_hrg"):
        if not (have(c) and _models(t3, c) > 0):
            parts.append(f"{c}: " + ("trained, not tested" if have(c) else "not run"))
            continue
        if not tested_p:
            parts.append(f"{c}: tested, but Proposal is not")
            continue
        missing = [k for k in noisy if not (np.isfinite(stats("tail3", c, k)[0])
                                            and np.isfinite(stats("tail3", "proposal", k)[0]))]
        if missing:
            parts.append(f"{c}: no {', '.join(missing)} test score of its own or of Proposal")
            continue
        below = [stats("tail3", "proposal", k)[0] - stats("tail3", c, k)[0] for k in noisy]
        clear = [b > max(_half(stats("tail3", c, k)[1]), _half(stats("tail3", "proposal", k)[1]))
                 for b, k in zip(below, noisy)]
        v = "holds" if all(clear) else "partly" if all(b > 0 for b in below) or any(clear) else "does not hold"
        verdicts.append(v)
        parts.append(f"{c} ({_source(t3, c)}): " + ", ".join(
            f"{k} {_fmt(*stats('tail3', c, k))} (Proposal {_fmt(*stats('tail3', 'proposal', k))})"
            for k in ("nominal",) + noisy) + f": {v}")
    if len(verdicts) == 2:
        verdict = ("holds" if verdicts == ["holds"] * 2 else
                   "does not hold" if verdicts == ["does not hold"] * 2 else "partly")
    else:
        verdict = "not run"
    out.append((name, "Tail3 " + "; ".join(parts), verdict, rule))
    # -MMB: λ drifts to 1, less robust than Proposal at the strongest disturbance
    name, rule = ("-MMB drifts to λ → 1 and is less robust at the strongest disturbance",
                  f"holds if no_mmb's final λ ≥ {LAMBDA_HIGH} and its k = 6 test score is below Proposal's by more "
                  "than the larger of their 95 % half-widths (a single model has no interval of its own: 0); 'partly' if one "
                  "of the two; needs both test results")
    k6, k6p = ((stats("tail3", c, "brownian6") if t3 and c in t3["summary"].get("stats", {}) else (np.nan, np.nan))
               for c in ("no_mmb", "proposal"))
    if have("no_mmb") and have("proposal") and np.isfinite(k6[0]) and np.isfinite(k6p[0]):
        lam = _final(t3, "no_mmb", "lambda")
        less_robust = k6p[0] - k6[0] > max(_half(k6[1]), _half(k6p[1]))
        n = int(lam >= LAMBDA_HIGH) + int(less_robust)
        verdict = "holds" if n == 2 else "partly" if n == 1 else "does not hold"
        out.append((name, f"Tail3 no_mmb ({_source(t3, 'no_mmb')}): final λ {lam:.3f}, k=6 test score {_fmt(*k6)} "
                    f"(Proposal {_fmt(*k6p)}); "
                    f"nominal noise {stats('tail3', 'no_mmb', 'nominal')[0]:.0f} (Proposal "
                    f"{stats('tail3', 'proposal', 'nominal')[0]:.0f})", verdict, rule))
    else:
        out.append((name, "no test results of a Tail3 `no_mmb` run beside Proposal", "not run", rule))
    return out


def machine_time(runs) -> dict:
    """{platform: seconds} the runs held their machines: the union, per machine, of the training commands'
    intervals (``invocations.jsonl``: each line's end time and wall time; commands that trained at the same time
    on one machine, e.g. two processes on one card, count once; a machine is its recorded host, else its device
    name; a line without an end time counts its wall time alone), the training time of an evaluated group without
    such lines, and every evaluation's wall time (the paper's test and tests with a changed planner)."""
    import datetime

    spans, total = defaultdict(list), defaultdict(float)
    for r in runs.values():
        covered = set()
        for x in r["invocations"]:
            platform = x.get("platform", "gpu")
            covered.update(x.get("conditions", ()))
            if "time" not in x:
                total[platform] += x["wall_s"]
                continue
            end = datetime.datetime.fromisoformat(x["time"]).timestamp()
            machine = (x.get("machine") or {}).get("host") or x.get("device")
            spans[(platform, machine)].append((end - x["wall_s"], end))
        recs = list(r["evals"]) + [ev for v in r.get("variants", {}).values() for ev in v["records"]]
        for ev in recs:
            tm = ev.get("timing", {})
            total[tm.get("platform", "gpu")] += tm.get("eval_wall_s", 0)
        for ev in r["evals"]:
            if not set(_conditions(ev)) & covered:
                tm = ev.get("timing", {})
                total[tm.get("platform", "gpu")] += tm.get("train_wall_s", 0)
    for (platform, _), iv in spans.items():
        end = -np.inf
        for a, b in sorted(iv):
            total[platform] += max(0.0, b - max(a, end))
            end = max(end, b)
    return dict(total)


def _changed(ev) -> str:
    """The planner fields an eval record of ``--eval-planner`` changed, as ``field = value, ...``."""
    from lira_jax import report

    return report.planner_changes(ev["planner_overrides"])


def _variant_tables(runs) -> list:
    """Per task and test with a changed planner (``python -m lira_jax.sweep --eval-planner``): the test returns per
    disturbance and eq:metric (over the paper's three conditions, where all three were tested so), beside the paper's
    test of the same models. Nothing when no run has one."""
    if not any(r.get("variants") for r in runs.values()):
        return []
    lines = ["## Tests with a changed planner (beside the paper's test, not instead of it)", "",
             "The same trained models, test disturbances, trials and random keys as the paper's test above, with the "
             "AccelMPPI fields named changed (`python -m lira_jax.sweep --resume --eval-planner FIELD=VALUE`). "
             "Nothing in the claims below uses these numbers.", ""]
    for t, r in runs.items():
        for name, v in r.get("variants", {}).items():
            st, ms = v["summary"].get("stats", {}), v["summary"].get("metric_stats", {})
            names = list(next(iter(st.values())))
            lines += [f"**{t}**, test with {_changed(v['records'][0])}", "",
                      "| condition | " + " | ".join(f"{n} (paper's test → this test)" for n in names)
                      + " | eq:metric (paper's test → this test) |", "|---|" + "---|" * (len(names) + 1)]
            paper_st, paper_ms = r["summary"].get("stats", {}), r["summary"].get("metric_stats", {})
            for c in st:
                cells = [(_fmt(*paper_st[c][n]) if c in paper_st else "n/a") + " → " + _fmt(*st[c][n]) for n in names]
                cells.append((_fmt(*paper_ms[c]) if c in paper_ms else "n/a") + " → "
                             + (_fmt(*ms[c]) if c in ms else "n/a"))
                lines.append(f"| {c} | " + " | ".join(cells) + " |")
            lines.append("")
    return lines


def _compute_rows(t, r, earlier=False):
    """The compute table's rows of one task's run: per evaluated group its train and eval wall, per group trained
    only the wall of the commands that trained it, per test with a changed planner its eval wall. An ``earlier``
    sample's rows say so after their conditions, and its untested groups read "not tested"."""
    note = " (earlier sample, not in the claims)" if earlier else ""
    lines = []
    eps = max(x["episode"] for x in r["rows"])
    for ev in r["evals"]:
        tm = ev.get("timing", {})
        lines.append(f"| {t} | {', '.join(_conditions(ev))}{note} | {tm.get('device')} | {tm.get('agents')} | {eps} | "
                     f"{tm.get('train_wall_s', 0):.0f} | {tm.get('eval_wall_s', 0):.0f} |")
    # conditions trained only (their machine was taken back before the evaluation): the wall time from the
    # commands that trained them, a row per group (groups of different runs may have run on different machines)
    inv = [x for x in r["invocations"] if not x["evaluated"]]
    for g in dict.fromkeys(x["group"] for x in inv):
        mine = [x for x in inv if x["group"] == g]
        devices = ", ".join(sorted({x["device"] for x in mine}))
        conds = mine[0]["conditions"]
        # -HRG's claim reads training only, so its groups may be trained with --no-eval (the CPU seeds were)
        if earlier:
            todo = "not tested"
        elif set(conds) <= TRAIN_ONLY:
            todo = "not run (its own claim reads training only)"
        else:
            todo = "not yet evaluated"
        lines.append(f"| {t} | {', '.join(conds)}{note} | {devices} | {mine[0]['agents']} | {eps} | "
                     f"{sum(x['wall_s'] for x in mine):.0f} | {todo} |")
    for name, v in r.get("variants", {}).items():  # tests with a changed planner: evaluation time only
        for ev in v["records"]:
            tm = ev.get("timing", {})
            lines.append(f"| {t} | {', '.join(_conditions(ev))}{note} | {tm.get('device')} | {tm.get('agents')} | test with {_changed(ev)} | "
                         f"— | {tm.get('eval_wall_s', 0):.0f} |")
    return lines


def write(runs, out_path, earlier=None):
    lines = ["# Reproduction of the paper's worm results", "",
             "Regenerated by `python scripts/reproduction_report.py` from the run directories listed below. "
             "Our numbers use the paper's metric and statistic (per model: IQM of 30 test returns; per "
             "condition: drop best/worst and 1.5-IQR outliers, mean ± 95 % CI; eq:metric). Scores are not "
             "comparable in absolute terms: the worm's torques, friction and body are our choices "
             "(docs/deviations.md), so only the orderings and the qualitative behaviour carry over.", ""]
    lines += ["Runs: " + ", ".join(f"`{r['dir']}` ({t})" for t, r in runs.items()), ""]
    if earlier:
        lines += ["Earlier samples of the same protocol, in the compute table only: " + ", ".join(
            f"`{r['dir']}` ({t})" for t, r in earlier.items()), ""]
    lines += ["## Table \"performance\" (eq:metric)", "", "| condition | " + " | ".join(
        f"{t} paper | {t} ours" for t in TASKS) + " |", "|---|" + "---|---|" * 3]
    for c in ("nominal", "full", "proposal"):
        cells = []
        for t in TASKS:
            p = PAPER_PERF[c][t]
            cells.append(_fmt(*p))
            r = runs.get(t)
            ms = r["summary"].get("metric_stats", {}).get(c) if r else None
            cells.append((_fmt(*ms) + ("" if _all_paper_conditions(r) else " †")) if ms
                         else "trained, not yet evaluated" if r and c in r["curves"] else "not run")
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    if any(r["summary"].get("metric_stats") and not _all_paper_conditions(r) for r in runs.values()):
        lines += ["", "† Not all of Nominal, Full and Proposal are evaluated on this task: eq:metric's first "
                  "term takes its max over the methods evaluated so far, so this number changes when the others "
                  "are added."]
    lines += ["", "## Table \"balance\" (final λ of Proposal)", "", "| task | paper | ours |", "|---|---|---|"]
    for t in TASKS:
        r = runs.get(t)
        ours = r["lam"].get("proposal") if r else None
        lines.append(f"| {t} | {PAPER_LAMBDA[t][0]:.3f} ± {PAPER_LAMBDA[t][1]:.3f} | "
                     + (f"{ours['mean']:.3f} ± {ours['half_width']:.3f} (std {ours['std']:.3f})" if ours else "not run")
                     + " |")
    lines += ["", "## Test returns per disturbance (ours)", ""]
    for t, r in runs.items():
        st = r["summary"].get("stats")
        if not st:
            lines += [f"**{t}**: trained ({max(x['episode'] for x in r['rows'])} episodes), not yet evaluated.", ""]
            continue
        names = list(next(iter(st.values())))
        lines += [f"**{t}**", "", "| condition | models | " + " | ".join(names) + " |",
                  "|---|---|" + "---|" * len(names)]
        for c in st:
            lines.append(f"| {c} | {_source(r, c)} | " + " | ".join(_fmt(*st[c][n]) for n in names) + " |")
        lines.append("")
    lines += _variant_tables(runs)
    lines += ["## Claims", "", "| claim | our evidence | verdict | rule |", "|---|---|---|---|"]
    for claim, ev, verdict, rule in claims(runs):
        lines.append(f"| {claim} | {ev} | **{verdict}** | {rule} |")
    lines += ["", "## Compute", "", "| task | conditions | device | agents | episodes | train wall (s) | eval wall (s) |",
              "|---|---|---|---|---|---|---|"]
    for t, r in runs.items():
        lines += _compute_rows(t, r)
    for t, r in (earlier or {}).items():
        lines += _compute_rows(t, r, earlier=True)
    total = machine_time({**runs, **{f"earlier {t}": r for t, r in (earlier or {}).items()}})
    gpu = sum(v for p, v in total.items() if p != "cpu")
    lines += ["", f"Total: {gpu:.0f} s of GPU time" + (f" and {total['cpu']:.0f} s of CPU time" if "cpu" in total
                                                       else "") + " in these runs (commands that ran at the same "
              "time, such as two runs sharing a card, counted once).", ""]
    lines += ["What each verdict rests on, what explains the differences from the paper and which readings are "
              "still open: [docs/reproduction.md](../docs/reproduction.md).", ""]
    with open(out_path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return out_path


def check_earlier(runs, earlier, run_dirs, earlier_dirs) -> None:
    """SystemExit unless every ``--earlier`` directory differs from the ``--runs`` ones and each of its conditions is
    one that ``--runs`` has for that task (an earlier sample of a condition the claims use; else its time would be
    counted twice or it would be no earlier sample of anything)."""
    same = sorted({os.path.realpath(d) for d in earlier_dirs} & {os.path.realpath(d) for d in run_dirs})
    if same:
        raise SystemExit(f"--earlier {', '.join(same)}: also given in --runs; pass each directory once")
    for t, r in earlier.items():
        have = {x["condition"] for x in runs.get(t, {}).get("rows", [])}
        extra = sorted({x["condition"] for x in r["rows"]} - have)
        if extra:
            raise SystemExit(f"--earlier {r['dir']}: {t} {', '.join(extra)} not in --runs; an earlier sample needs "
                             f"its condition's current run there (--runs has {', '.join(sorted(have)) or 'none'}; a bare "
                             f"--earlier leaves the earlier samples out)")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", default=["results/tail3_paper/tail3", "results/tail2_paper/tail2",
                                                  "results/tail3_ablations/no_lira/tail3",
                                                  "results/tail3_ablations/no_rnf/tail3",
                                                  "results/tail3_ablations/no_hrg/tail3",
                                                  "results/tail3_ablations/no_mmb/tail3",
                                                  "results/tail4_paper/proposal/tail4",
                                                  "results/tail4_paper/nominal_full/tail4"])
    ap.add_argument("--earlier", nargs="*", default=["results/tail3_ablations/no_rnf_first/tail3",
                                                     "results/tail3_ablations/no_hrg_first/tail3"],
                    help="earlier trainings of conditions that --runs has (other samples of the same seeds): listed "
                         "in the compute table and its total, left out of the tables and claims (none: leave out)")
    ap.add_argument("--out", default="results/REPRODUCTION.md")
    args = ap.parse_args()
    runs = load_runs(args.runs)
    earlier = load_runs(args.earlier) if args.earlier else {}
    check_earlier(runs, earlier, args.runs, args.earlier or [])
    print(write(runs, args.out, earlier))


if __name__ == "__main__":
    main()
