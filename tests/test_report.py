"""Tables and figures from saved runs (lira_jax.report)."""
import json
import os

import numpy as np
import pytest


def test_report_merges_hosts_seed_ranges(tmp_path):
    """Two hosts' outputs (different --seed-offset) below one directory are merged by the report."""
    from lira_jax import report
    from lira_jax.runio import append_jsonl, write_json_atomic

    rng = np.random.default_rng(0)
    for host, seeds in (("host0", (0, 1, 2)), ("host1", (3, 4, 5))):
        g = tmp_path / host / "tail3" / "main"
        g.mkdir(parents=True)
        rows, labels = [], []
        for c in ("nominal", "proposal"):
            for sd in seeds:
                labels.append({"task": "tail3", "condition": c, "seed": sd})
                for ep in (1, 2):
                    rows.append({"task": "tail3", "condition": c, "seed": sd, "agent": len(labels) - 1,
                                 "episode": ep, "score": float(rng.normal()), "gap": 1.0, "lambda": 0.5,
                                 "dscale": 0.1, "l_m": 0.0, "l_a": 0.0, "gamma": 0.0, "kl": 0.0})
        append_jsonl(str(g / "metrics.jsonl"), rows)
        ret = {n: rng.normal(size=(len(labels), 4)).tolist() for n in ("nominal", "brownian3", "brownian6")}
        write_json_atomic(str(g / "eval.json"), {"labels": labels, "returns": ret})
    report.write_summary(str(tmp_path))
    s = json.load(open(tmp_path / "summary.json"))
    assert len(s["eval"]["iqm"]["proposal"]["nominal"]) == 6  # 3 seeds from each host
    md = open(tmp_path / "summary.md").read()
    assert "| proposal | 6 | 2 |" in md


def test_a_one_seed_summary_prints_means_without_a_spread(tmp_path):
    """With one seed there is no spread over seeds: the score and λ cells hold the mean alone (they read
    "± 0.0" and "± nan" before)."""
    from lira_jax import report
    from lira_jax.runio import append_jsonl

    g = tmp_path / "main"
    g.mkdir()
    append_jsonl(str(g / "metrics.jsonl"), [
        {"task": "tail4", "condition": "proposal", "seed": 0, "agent": 0, "episode": ep, "score": 10.0 * ep,
         "gap": 2.0, "lambda": 0.9, "dscale": 0.1, "l_m": 0.0, "l_a": 0.0, "gamma": 0.0, "kl": 0.0}
        for ep in (1, 2, 3)])
    report.write_summary(str(tmp_path))
    md = open(tmp_path / "summary.md").read()
    assert "| proposal | 1 | 3 | 30.0 | 0.900 | 2.00 |" in md
    assert "| proposal | 0.900 | 0.000 |" in md
    assert "nan" not in md and "± 0.0" not in md


def test_a_diverged_seed_is_named_and_left_out_of_the_curves_and_lambda_from_its_first_nan(tmp_path):
    """A seed whose training went NaN (e.g. a run with skip_nonfinite=False) does not stop the report: the summary
    names it and the episode it diverged in, and its later rows (even a finite score) leave the seed means."""
    from lira_jax import report
    from lira_jax.runio import append_jsonl

    g = tmp_path / "main"
    g.mkdir()
    nan = float("nan")
    rows = [{"task": "tail3", "condition": "no_hrg", "seed": sd, "agent": sd, "episode": ep,
             "score": (0.0 if sd == 1 and ep >= 8 else 100.0), "gap": 2.0,
             "lambda": (nan if sd == 1 and ep >= 9 else 0.9), "dscale": 0.1, "loss": (nan if sd == 1 and ep >= 8
                                                                                      else -1.0),
             "l_m": 0.0, "l_a": 0.0, "gamma": 0.0, "kl": 0.0} for sd in (0, 1, 2) for ep in range(1, 11)]
    append_jsonl(str(g / "metrics.jsonl"), rows)
    assert report.nonfinite_seeds(rows) == {"no_hrg": {1: 8}}
    lam = report.lambda_table(rows)["no_hrg"]
    assert lam["diverged"] == 1 and lam["mean"] == pytest.approx(0.9)
    x, m, _ = report.curves(rows)["no_hrg"]["score"]
    np.testing.assert_array_equal(m, 100.0)  # seed 1's score 0 from episode 8 on is left out
    report.write_summary(str(tmp_path))
    md = open(tmp_path / "summary.md").read()
    assert "- no_hrg: seed 1 from episode 8" in md and "| no_hrg | 3 | 10 | 100.0 ± 0.0 | 0.900 | 2.00 |" in md




def _rows(n_seeds, lam=0.95, spread=0.2, episodes=6):
    rng = np.random.default_rng(0)
    return [{"task": "tail3", "condition": "proposal", "seed": sd, "agent": sd, "episode": ep,
             "score": float(rng.normal(10, 5)), "gap": 2.0, "lambda": float(np.clip(lam + spread * rng.normal(), 0, 1)),
             "dscale": float(abs(0.01 + 0.05 * rng.normal())), "l_m": 0.0, "l_a": 0.0, "gamma": 0.5, "kl": 0.0}
            for sd in range(n_seeds) for ep in range(1, episodes + 1)]


def test_curve_bands_stay_in_each_quantitys_range_and_few_seeds_show_as_lines():
    """λ's 95 % band is clipped to [0, 1] and the scale's to >= 0; with fewer than 3 seeds the seeds are drawn as thin
    lines instead of a band; every figure names the run and the quantity and labels its axes with units."""
    import matplotlib.collections as mc

    from lira_jax import report

    rows = _rows(12)
    cur = report.curves(rows)
    for key, lo, hi in (("lambda", 0.0, 1.0), ("dscale", 0.0, np.inf)):
        fig = report.curve_figure(cur, key, rows, "tail3, preset paper")
        ax = fig.axes[0]
        bands = [c for c in ax.collections if isinstance(c, mc.PolyCollection)]
        assert bands and len(ax.lines) == 1  # the mean and its band, no seed lines at 12 seeds
        ys = np.concatenate([p.vertices[:, 1] for b in bands for p in b.get_paths()])
        assert ys.min() >= lo and ys.max() <= hi
        assert ax.get_title() == f"tail3, preset paper: {dict(report.CURVES)[key]}"
        assert ax.get_xlabel() == "training episode" and ax.get_ylabel() == report.AXES[key][0]
    few = _rows(2)
    fig = report.curve_figure(report.curves(few), "lambda", few, "x")
    ax = fig.axes[0]
    assert not [c for c in ax.collections if isinstance(c, mc.PolyCollection)]
    assert len(ax.lines) == 3 and "mean of 2 seeds" in ax.get_legend().get_texts()[0].get_text()
    assert "(cm)" in report.AXES["score"][0] and "(nats)" in report.AXES["gap"][0]


def test_the_test_figure_shows_few_models_as_points_and_many_as_boxes():
    from lira_jax import report

    for n, boxes in ((2, False), (12, True)):
        rng = np.random.default_rng(n)
        returns = {k: rng.normal(50, 10, (2 * n, 4)) for k in ("nominal", "brownian3", "brownian6")}
        from lira_jax.evaluate import summarize

        summ = summarize(returns, ["nominal"] * n + ["proposal"] * n)
        ax = report.test_figure(summ, "tail3, preset quick").axes[0]
        assert ax.get_xlabel() == "test disturbance" and ax.get_title() == "tail3, preset quick"
        assert bool(ax.patches) == boxes  # box plots draw patches
        import matplotlib.collections as mc

        points = sum(len(c.get_offsets()) for c in ax.collections if isinstance(c, mc.PathCollection))
        assert points == 2 * n * 3
        assert f"({n} models)" in ax.get_legend().get_texts()[0].get_text()


def test_the_summary_title_names_the_task_and_preset_from_sweep_json(tmp_path):
    from lira_jax import report
    from lira_jax.runio import append_jsonl, write_json_atomic

    g = tmp_path / "tail4" / "main"
    g.mkdir(parents=True)
    append_jsonl(str(g / "metrics.jsonl"), _rows(3))
    write_json_atomic(str(tmp_path / "sweep.json"), {"preset": "paper"})
    report.write_summary(str(tmp_path / "tail4"))
    assert open(tmp_path / "tail4" / "summary.md").readline() == "# tail3, preset paper: LiRA sweep summary\n"


def test_episodes_without_an_applied_train_step_are_named_and_left_out_not_called_divergence(tmp_path):
    """An episode whose every train step was skipped has NaN (missing) learning metrics: the summary names the seed,
    how many steps and which episodes; the curves leave those values out; it is not a diverged seed."""
    from lira_jax import report
    from lira_jax.runio import append_jsonl

    rows = _rows(3, lam=0.8, spread=0.0)
    for r in rows:
        if r["seed"] == 1 and r["episode"] in (3, 4):
            r.update(train_steps=0, skipped_steps=5, nonfinite_steps=5, loss=float("nan"), gap=float("nan"),
                     **{"lambda": float("nan")})
        else:
            r.update(train_steps=5, skipped_steps=0, nonfinite_steps=0, loss=-1.0)
    assert report.nonfinite_seeds(rows) == {}
    assert report.skipped_steps(rows) == {"proposal": {1: [(3, 5, 5), (4, 5, 5)]}}
    x, m, _ = report.curves(rows)["proposal"]["lambda"]
    assert np.all(np.isfinite(m)) and list(x) == [1, 2, 3, 4, 5, 6]
    assert report.lambda_table(rows)["proposal"]["mean"] == pytest.approx(0.8)
    g = tmp_path / "main"
    g.mkdir()
    append_jsonl(str(g / "metrics.jsonl"), rows)
    report.write_summary(str(tmp_path))
    md = open(tmp_path / "summary.md").read()
    assert "- proposal seed 1: 10 skipped steps (10 non-finite) in 2 episodes: 3, 4" in md
    assert "Diverged" not in md
