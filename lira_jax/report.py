"""``python -m lira_jax.report RUN_DIR``: tables and figures from a task directory of a sweep.

RUN_DIR is ``OUT/<task>`` (holding one sub-directory per group with ``metrics.jsonl`` and ``eval.json``).
Writes ``RUN_DIR/summary.md`` and PNG figures in the style of the paper's learning-curve figures (mean
and 95 % band over seeds per condition: score, light-robust gap, λ, disturbance scale) and its
test-performance figure (per-model IQM returns on the three test disturbances). Tests with a changed planner
(``eval_planner-*.json``, ``python -m lira_jax.sweep --eval-planner``) get a table each, after the paper's test.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict
from typing import Optional

import numpy as np
from scipy import stats as sstats

from lira_jax import runio, statistics

CURVES = (("score", "training score"), ("gap", "light-robust gap"), ("lambda", "λ"),
          ("dscale", "disturbance scale"))
ORDER = ("nominal", "full", "proposal", "proposal_state", "no_lira", "no_rnf", "no_hrg", "no_mmb")


def group_dirs(run_dir: str):
    """Yield every group directory (one holding ``metrics.jsonl`` or ``metrics.jsonl.gz``) below ``run_dir``,
    searched recursively in sorted order; checkpoints and tensorboard directories are skipped."""
    for root, dirs, files in sorted(os.walk(run_dir)):
        dirs[:] = sorted(d for d in dirs if d not in ("checkpoints", "tensorboard"))
        if "metrics.jsonl" in files or "metrics.jsonl.gz" in files:
            yield root


def groups(run_dir: str):
    """Yield ``(group_dir, metrics rows, eval record or None)`` for every group directory below ``run_dir``
    (:func:`group_dirs`)."""
    for root in group_dirs(run_dir):
        ep = os.path.join(root, "eval.json")
        ev = None
        if os.path.exists(ep):
            try:
                with open(ep) as f:
                    ev = json.load(f)
            except ValueError as e:
                raise ValueError(f"{ep}: eval.json is damaged ({e}); python -m lira_jax.sweep ... --resume on the run "
                                 "tests the models again") from None
        yield root, runio.read_jsonl(os.path.join(root, "metrics.jsonl")), ev


def load(run_dir: str):
    """(metrics rows, eval records) of every group directory below ``run_dir`` (searched recursively, so
    a directory holding the outputs of several hosts' seed ranges is merged)."""
    rows, evals = [], []
    for _, r, ev in groups(run_dir):
        rows += r
        if ev is not None:
            evals.append(ev)
    return rows, evals


def variant_evals(run_dir: str) -> dict:
    """``{file name: [eval records]}`` of the tests with a changed planner (``eval_planner-*.json`` in the group
    directories below ``run_dir``), by file name in sorted order; each record holds its ``planner_overrides``."""
    out = defaultdict(list)
    for root in group_dirs(run_dir):
        for name in sorted(os.listdir(root)):
            if name.startswith(runio.EVAL_VARIANT_PREFIX) and name.endswith(".json"):
                with open(os.path.join(root, name)) as f:
                    out[name].append(json.load(f))
    return dict(sorted(out.items()))


def planner_changes(overrides: dict) -> str:
    """``field = value, ...`` of planner fields changed for a test (an eval record's ``planner_overrides``)."""
    return ", ".join(f"{k} = {v}" for k, v in overrides.items())


def sorted_conditions(conds):
    """The distinct conditions in the paper's order (``ORDER``: the three methods, then the ablations), others after
    it alphabetically."""
    return sorted(set(conds), key=lambda c: (ORDER.index(c) if c in ORDER else len(ORDER), c))


def curves(rows):
    """{condition: {metric: (episodes, mean, half_width_95)}} over seeds; the half width is NaN at an episode with
    fewer than two seeds' rows (no spread: ``_fmt`` prints the mean alone, ``fill_between`` draws no band).
    A seed whose training diverged (:func:`nonfinite_seeds`) is left out from its first non-finite episode on
    (its later rows are meaningless, even where finite, e.g. the score of a policy with NaN parameters); an
    episode with no seed left is absent."""
    by = defaultdict(lambda: defaultdict(dict))  # cond -> episode -> seed -> row
    bad = nonfinite_seeds(rows)
    for r in rows:
        if r["episode"] < bad.get(r["condition"], {}).get(r["seed"], np.inf):
            by[r["condition"]][r["episode"]][r["seed"]] = r
    out = {}
    for c, eps in by.items():
        episodes = sorted(eps)
        out[c] = {}
        for key, _ in CURVES + (("l_m", ""), ("l_a", ""), ("gamma", ""), ("kl", "")):
            mean, half = [], []
            for e in episodes:
                v = np.array([row[key] for row in eps[e].values() if key in row], float)
                v = v[np.isfinite(v)]  # a missing value (an episode without an applied train step) is left out
                mean.append(v.mean() if v.size else np.nan)
                half.append(sstats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size) if v.size > 1
                            else np.nan)
            out[c][key] = (np.array(episodes), np.array(mean), np.array(half))
    return out


def eval_summary(evals):
    """Combine the groups' eval records into one summary (IQM per model, robust stats, eq:metric)."""
    from lira_jax.evaluate import summarize

    returns, conds = defaultdict(list), []
    for ev in evals:
        for name, r in ev["returns"].items():
            returns[name].append(np.asarray(r))
        conds += [lab["condition"] for lab in ev["labels"]]
    if not conds:
        return None
    returns = {k: np.concatenate(v, axis=0) for k, v in returns.items()}
    return summarize(returns, conds)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: each curve's y label (with its unit) and the range the quantity lives in (bands are clipped to it)
AXES = {"score": ("return: head-tip advance (cm)", (None, None)),  # r = 100 (x' − x), x in m
        "gap": ("ln p(y|d) − ln p(y) (nats)", (None, None)),
        "lambda": ("λ", (0.0, 1.0)),
        "dscale": ("std of d (1 = max tail torque)", (0.0, None))}
#: below this many seeds a condition's curves show each seed as a thin line instead of a 95 % band
MIN_SEEDS_FOR_BAND = 3


def _seed_curves(rows, key):
    """{condition: {seed: (episodes, values)}} of one metric (a diverged seed up to its first bad episode)."""
    bad = nonfinite_seeds(rows)
    out = defaultdict(lambda: defaultdict(list))
    for r in sorted(rows, key=lambda r: r["episode"]):
        if key in r and np.isfinite(r[key]) and r["episode"] < bad.get(r["condition"], {}).get(r["seed"], np.inf):
            out[r["condition"]][r["seed"]].append((r["episode"], r[key]))
    return {c: {sd: tuple(np.array(v) for v in zip(*pts)) for sd, pts in seeds.items()} for c, seeds in out.items()}


def curve_figure(cur, key: str, rows=None, title: str = ""):
    """One learning-curve figure: per condition the mean over seeds with its 95 % band clipped to the quantity's
    range (``AXES``), or, with fewer than ``MIN_SEEDS_FOR_BAND`` seeds, each seed as a thin line."""
    plt = _plt()
    name = dict(CURVES)[key]
    label, (lo, hi) = AXES[key]
    seeds = _seed_curves(rows, key) if rows is not None else {}
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for i, c in enumerate(sorted_conditions(cur)):
        x, m, h = cur[c][key]
        n = len(seeds.get(c, {}))
        ax.plot(x, m, color=f"C{i}", label=f"{c} (mean of {n} seed{'s' if n != 1 else ''})" if n else c)
        if 0 < n < MIN_SEEDS_FOR_BAND:
            for sx, sv in seeds[c].values():
                ax.plot(sx, sv, color=f"C{i}", lw=0.6, alpha=0.5)
        else:
            ax.fill_between(x, np.clip(m - h, lo, hi), np.clip(m + h, lo, hi), color=f"C{i}", alpha=0.25)
    if key == "gap":
        ax.axhline(1.5, color="k", lw=0.8, ls="--", label="ρ = 1.5")
    bottom, top = ax.get_ylim()
    pad = 0.03 * ((top if hi is None else hi) - (bottom if lo is None else lo))
    ax.set_ylim(bottom if lo is None else lo - pad, top if hi is None else hi + pad)
    ax.set_xlabel("training episode")
    ax.set_ylabel(label, fontsize=9)
    ax.set_title(f"{title}: {name}" if title else name, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_curves(cur, run_dir, rows=None, title: str = ""):
    """``learn_{score,gap,lambda,dscale}.png`` (:func:`curve_figure`); returns their paths."""
    plt = _plt()
    paths = []
    for key, _ in CURVES:
        fig = curve_figure(cur, key, rows, title)
        path = os.path.join(run_dir, f"learn_{key}.png")
        fig.savefig(path, dpi=100, pil_kwargs={"optimize": True})
        plt.close(fig)
        paths.append(path)
    return paths


#: with at least this many models per condition the test figure draws box plots, else the models as points
MIN_MODELS_FOR_BOX = 5


def test_figure(summary, title: str = ""):
    """Each model's IQM test return per test disturbance, grouped by condition, as points (and box plots from
    ``MIN_MODELS_FOR_BOX`` models), with the condition's robust mean (eq:metric's statistic) as a bar."""
    plt = _plt()
    conds = sorted_conditions(summary["iqm"])
    names = list(next(iter(summary["iqm"].values())))
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    width = 0.8 / max(len(conds), 1)
    for i, c in enumerate(conds):
        for j, n in enumerate(names):
            vals = np.asarray(summary["iqm"][c][n])
            xpos = j + (i - (len(conds) - 1) / 2) * width
            if vals.size >= MIN_MODELS_FOR_BOX:
                ax.boxplot(vals, positions=[xpos], widths=width * 0.8, patch_artist=True,
                           boxprops=dict(facecolor=f"C{i}", alpha=0.5), medianprops=dict(color="k"),
                           manage_ticks=False)
            mean = summary["stats"][c][n][0]
            if np.isfinite(mean):
                ax.hlines(mean, xpos - width * 0.4, xpos + width * 0.4, color=f"C{i}", lw=2)
            ax.scatter(np.full(vals.shape, xpos), vals, s=10, color=f"C{i}", zorder=3,
                       label=f"{c} ({vals.size} model{'s' if vals.size != 1 else ''})" if j == 0 else None)
    ax.set_xticks(range(len(names)), names)
    ax.set_xlabel("test disturbance")
    ax.set_ylabel("IQM test return per model (bar: robust mean)", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_test(summary, run_dir, title: str = ""):
    """``test_performance.png`` (:func:`test_figure`); returns its path."""
    fig = test_figure(summary, title)
    path = os.path.join(run_dir, "test_performance.png")
    fig.savefig(path, dpi=100, pil_kwargs={"optimize": True})
    _plt().close(fig)
    return path


def _fmt(mean, half, digits=None):
    """``mean ± half``, or the mean alone where ``half`` is not finite (no spread); ``digits`` defaults to 0 for
    |mean| ≥ 100, else 2."""
    if mean is None or not np.isfinite(mean):
        return "n/a"
    if digits is None:
        digits = 0 if abs(mean) >= 100 else 2
    return f"{mean:.{digits}f} ± {half:.{digits}f}" if np.isfinite(half) else f"{mean:.{digits}f}"


NONFINITE_KEYS = ("loss", "lambda", "gap", "dscale", "score")
#: the episode means of the train steps: missing (NaN) by design in an episode whose every step was skipped
LEARNING_KEYS = ("loss", "lambda", "gap")


def _diverged(r) -> bool:
    """A non-finite collection metric, or a non-finite learning metric of an episode that applied train steps."""
    applied = r.get("train_steps", 1) > 0
    return any(k in r and not np.isfinite(r[k]) and (applied or k not in LEARNING_KEYS) for k in NONFINITE_KEYS)


def nonfinite_seeds(rows):
    """{condition: {seed: first episode with a non-finite training metric}} (a diverged run; empty if none). An
    episode whose every train step was skipped has missing learning metrics (NaN), which is not divergence."""
    out = defaultdict(dict)
    for r in sorted(rows, key=lambda r: r["episode"]):
        if _diverged(r) and r["seed"] not in out[r["condition"]]:
            out[r["condition"]][r["seed"]] = r["episode"]
    return dict(out)


def skipped_steps(rows):
    """{condition: {seed: [(episode, skipped steps, non-finite steps), ...]}} of the episodes in which train steps
    had a non-finite gradient or update (skipped by default, ``LiRAConfig.skip_nonfinite``); empty if none."""
    out = defaultdict(lambda: defaultdict(list))
    for r in sorted(rows, key=lambda r: r["episode"]):
        sk, nf = r.get("skipped_steps", 0), r.get("nonfinite_steps", 0)
        if sk or nf:
            out[r["condition"]][r["seed"]].append((r["episode"], int(sk), int(nf)))
    return {c: dict(v) for c, v in out.items()}


def lambda_table(rows, frac: float = 0.1):
    """Final λ per condition: robust statistic over seeds of each seed's mean λ in the last ``frac``
    of the episodes (the paper's Table "balance"). A seed whose training diverged (:func:`nonfinite_seeds`) is
    left out and counted in ``diverged``; with no seed left the statistics are NaN."""
    by = defaultdict(lambda: defaultdict(list))
    for r in rows:
        by[r["condition"]][r["seed"]].append((r["episode"], r["lambda"]))
    bad = nonfinite_seeds(rows)
    out = {}
    for c, seeds in by.items():
        finals = []
        for v in seeds.values():
            v = sorted(v)
            k = max(1, int(round(frac * len(v))))
            present = [x for _, x in v[-k:] if np.isfinite(x)]  # missing: an episode without an applied train step
            finals.append(np.mean(present) if present else float("nan"))
        ok = [x for x, sd in zip(finals, seeds) if sd not in bad.get(c, {}) and np.isfinite(x)]
        mean, half = statistics.robust_mean_ci(ok) if ok else (float("nan"), float("nan"))
        out[c] = {"mean": mean, "half_width": half,
                  "std": float(np.std(ok, ddof=1)) if len(ok) > 1 else 0.0 if ok else float("nan"),
                  "per_seed": [float(x) for x in finals], "diverged": len(finals) - len(ok)}
    return out


def test_table(summ) -> list:
    """Markdown rows of a test summary (:func:`eval_summary`): per condition the robust statistic of each test
    disturbance and, where all three were run, eq:metric."""
    names = list(next(iter(summ["iqm"].values())))
    head = "| condition | " + " | ".join(names) + (" | eq:metric |" if "metric_stats" in summ else " |")
    lines = [head, "|" + "---|" * (len(names) + 1 + ("metric_stats" in summ))]
    for c in sorted_conditions(summ["iqm"]):
        cells = [_fmt(*summ["stats"][c][n]) for n in names]
        if "metric_stats" in summ:
            cells.append(_fmt(*summ["metric_stats"][c]))
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return lines


def run_title(run_dir: str, task: str) -> str:
    """``task, preset P`` from the ``sweep.json`` beside or above ``run_dir`` (its sweep's output folder), or below it
    (merged folders); ``task`` alone when there is none or they disagree."""
    here = os.path.abspath(run_dir)
    found = [os.path.join(d, "sweep.json") for d in (here, os.path.dirname(here))]
    found = [f for f in found if os.path.exists(f)] or sorted(
        os.path.join(r, "sweep.json") for r, _, files in os.walk(here) if "sweep.json" in files)
    presets = set()
    for f in found:
        try:
            with open(f) as fh:
                presets.add(json.load(fh).get("preset"))
        except (OSError, ValueError):
            continue
    return f"{task}, preset {presets.pop()}" if len(presets) == 1 and None not in presets else task


def write_summary(run_dir: str, title: Optional[str] = None) -> str:
    """``summary.md`` (tables) and the figures of the task folder ``run_dir``; ``title`` names the task and preset
    (default: :func:`run_title`). Returns the summary's path."""
    rows, evals = load(run_dir)
    if not rows:
        raise FileNotFoundError(f"{run_dir}: no metrics.jsonl below this directory")
    task = rows[0].get("task", os.path.basename(os.path.normpath(run_dir)))
    title = title or run_title(run_dir, task)
    cur = curves(rows)
    figs = plot_curves(cur, run_dir, rows, title)
    summ = eval_summary(evals)
    lines = [f"# {title}: LiRA sweep summary", ""]
    conds = sorted_conditions(cur)
    n_seeds = {c: len({r['seed'] for r in rows if r['condition'] == c}) for c in conds}
    n_ep = {c: max(r["episode"] for r in rows if r["condition"] == c) for c in conds}
    lines += ["| condition | seeds | episodes | final score (mean ± 95 % CI over seeds) | final λ | final gap |",
              "|---|---|---|---|---|---|"]
    for c in conds:
        x, m, h = cur[c]["score"]
        last = f"{n_ep[c]}" + (f" (finals at {x[-1]}: diverged later)" if x[-1] < n_ep[c] else "")
        lines.append(f"| {c} | {n_seeds[c]} | {last} | {_fmt(m[-1], h[-1], digits=1)} | "
                     f"{cur[c]['lambda'][1][-1]:.3f} | {cur[c]['gap'][1][-1]:.2f} |")
    lines.append("")
    skipped = skipped_steps(rows)
    if skipped:
        lines += ["**Skipped train steps** (a non-finite gradient or update; such a step is not applied, and an "
                  "episode whose every step was skipped has no learning metrics, left out of the curves):", ""]
        for c in sorted_conditions(skipped):
            for sd, eps in sorted(skipped[c].items()):
                total = sum(x[1] for x in eps)
                shown = ", ".join(str(x[0]) for x in eps[:12]) + (", …" if len(eps) > 12 else "")
                lines.append(f"- {c} seed {sd}: {total} skipped step{'s' if total != 1 else ''} "
                             f"({sum(x[2] for x in eps)} non-finite) in {len(eps)} episode{'s' if len(eps) != 1 else ''}: "
                             f"{shown}")
        lines.append("")
    bad = nonfinite_seeds(rows)
    if bad:
        lines += ["**Diverged training** (a non-finite loss, λ, gap, disturbance scale or score; the seed is left "
                  "out of the curves and λ statistics from that episode on):", ""]
        lines += [f"- {c}: " + ", ".join(f"seed {s} from episode {e}" for s, e in sorted(bad[c].items()))
                  for c in sorted_conditions(bad)]
        lines.append("")
    if summ is not None:
        lines += ["## Test performance (Table \"performance\")", "",
                  "Per model: IQM of the test returns; per condition: drop best and worst, drop 1.5-IQR "
                  "outliers, mean ± 95 % CI. The metric is eq:metric.", ""]
        lines += test_table(summ)
        lines.append("")
        lines.append(f"![test performance]({os.path.basename(plot_test(summ, run_dir, title))})")
        lines.append("")
    variants = {}
    for name, recs in variant_evals(run_dir).items():
        variants[name] = v = eval_summary(recs)
        changed = planner_changes(recs[0]["planner_overrides"])
        lines += [f"## Test with the planner changed: {changed}", "",
                  f"An experiment beside the paper's test, not instead of it: the same models, disturbances, trials "
                  f"and keys, with the AccelMPPI fields above changed (`{name}`, "
                  f"{len(recs)} group{'s' if len(recs) > 1 else ''}).", ""]
        lines += test_table(v)
        lines.append("")
    lam = lambda_table(rows)
    lines += ["## λ (Table \"balance\")", "",
              "Mean λ over the last 10 % of episodes per seed; robust mean ± 95 % CI (and std) over seeds.", "",
              "| condition | λ | std over seeds |", "|---|---|---|"]
    for c in conds:
        lines.append(f"| {c} | {_fmt(lam[c]['mean'], lam[c]['half_width'], digits=3)} | {lam[c]['std']:.3f} |")
    lines.append("")
    lines += ["## Learning curves (mean and 95 % band over seeds)", ""]
    lines += [f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in figs]
    lines.append("")
    timing = [ev.get("timing") for ev in evals if ev.get("timing")]
    if timing:
        lines += ["## Compute", "", "| group agents | device | train wall (s) | eval wall (s) |", "|---|---|---|---|"]
        for t in timing:
            lines.append(f"| {t['agents']} | {t['device']} ({t['platform']}) | {t['train_wall_s']:.0f} | "
                         f"{t.get('eval_wall_s', float('nan')):.0f} |")
        lines.append("")
    coll = [r["wall_collect_s"] for r in rows if "wall_collect_s" in r]
    learn = [r["wall_learn_s"] for r in rows if "wall_learn_s" in r]
    if coll:
        split = ""
        pol = [r["wall_policy_s"] for r in rows if "wall_policy_s" in r]
        if pol:
            env_s = [r["wall_env_s"] for r in rows if "wall_env_s" in r]
            split = f" (of which policy {np.median(pol):.2f} s, native physics {np.median(env_s):.2f} s)"
        lines.append(f"Per episode: collection {np.median(coll):.2f} s{split}, learning {np.median(learn):.2f} s "
                     f"(medians); last episode learning {learn[-1]:.2f} s.")
        lines.append("")
    path = os.path.join(run_dir, "summary.md")
    runio.write_text_atomic(path, "\n".join(lines))
    if summ is not None or variants:
        runio.write_json_atomic(os.path.join(run_dir, "summary.json"),
                          {"eval": summ, "lambda": lam, **({"eval_variants": variants} if variants else {})})
    return path


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m lira_jax.report", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", help="a task directory of a sweep (OUT/<task>)")
    args = p.parse_args(argv)
    if not os.path.isdir(args.run_dir):
        print(f"{p.prog}: error: {args.run_dir!r} is not a directory", file=sys.stderr)
        raise SystemExit(2)
    try:
        print(write_summary(args.run_dir))
    except (FileNotFoundError, ValueError) as e:
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2)


if __name__ == "__main__":
    main()
