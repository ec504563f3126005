"""scripts/reproduction_report.py: the claim verdicts follow the rules printed next to them."""
import importlib.util
import os

import numpy as np
import pytest

from lira_jax import report

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("reproduction_report",
                                               os.path.join(ROOT, "scripts", "reproduction_report.py"))
rr = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rr)

DISTS = ("nominal", "brownian3", "brownian6")


def _run(task, lam_curve, gap_curve, tests=None, seeds=3):
    """A fake task run: Proposal and Full rows with the given seed-mean λ and gap curves, and optionally test
    statistics {condition: (nominal, k=3, k=6)} (None: trained, not yet evaluated)."""
    rows = []
    for s in range(seeds):
        for e, (lam, gap) in enumerate(zip(lam_curve, gap_curve), 1):
            rows.append(dict(task=task, condition="proposal", seed=s, episode=e, score=10.0, gap=gap, dscale=0.5,
                             **{"lambda": lam}))
            rows.append(dict(task=task, condition="full", seed=s, episode=e, score=-5.0, gap=60.0, dscale=0.9,
                             **{"lambda": 0.0}))
    summary = {}
    if tests:
        summary = {"stats": {c: {d: (v, 5.0) for d, v in zip(DISTS, vals)} for c, vals in tests.items()},
                   "metric_stats": {c: (-float(sum(vals)), 10.0) for c, vals in tests.items()}}
    return dict(dir=task, rows=rows, evals=[], summary=summary, lam=report.lambda_table(rows),
                curves=report.curves(rows), invocations=[])


def _verdicts(runs):
    return {name: verdict for name, _, verdict, _ in rr.claims(runs)}


@pytest.mark.parametrize("vs, out", [(["holds", "holds"], "holds"), (["holds", "does not hold"], "partly"),
                                     (["partly", "does not hold"], "partly"),
                                     (["does not hold", "does not hold"], "does not hold")])
def test_a_claim_checked_per_task_holds_only_on_every_task(vs, out):
    assert rr._combine([("", v) for v in vs]) == out


def test_claims_combine_the_tasks_and_skip_unevaluated_ones_for_the_test_claims():
    flat, gap_ok, gap_far = [0.5] * 10, [1.6] * 10, [4.5] * 10
    tests_degrade = {"nominal": (200, 150, 120), "full": (-2, -2, -4), "proposal": (150, 120, 100)}
    tests_flat = {"nominal": (200, 205, 210), "full": (-2, -2, -4), "proposal": (150, 120, 100)}
    runs = {"tail2": _run("tail2", flat, gap_ok, tests_degrade), "tail3": _run("tail3", flat, gap_far, tests_flat)}
    ev = {name: evidence for name, evidence, _, _ in rr.claims(runs)}
    v = _verdicts(runs)
    assert v["Nominal degrades as the disturbance grows"] == "partly"  # holds on Tail2, not at all on Tail3
    assert "Tail2 Nominal" in ev["Nominal degrades as the disturbance grows"] and \
        "Tail3 Nominal" in ev["Nominal degrades as the disturbance grows"]
    assert _verdicts({"tail3": runs["tail3"]})["Nominal degrades as the disturbance grows"] == "does not hold"
    assert v["Proposal's light-robust gap settles near ρ = 1.5"] == "partly"  # 1.6 near 1.5; 4.5 is not
    # the same Tail3 trained but not evaluated: the test-return claims rest on Tail2 alone, the curve claims on both
    runs["tail3"] = _run("tail3", flat, gap_far, None)
    v = _verdicts(runs)
    assert v["Nominal degrades as the disturbance grows"] == "holds"
    assert v["Proposal's light-robust gap settles near ρ = 1.5"] == "partly"
    assert v["Proposal has the best eq:metric on all three tasks, with the smallest spread"].endswith(
        "(only 1 of 3 tasks have all three methods)")


def test_a_task_without_all_three_methods_is_no_comparison_and_an_untrained_method_is_not_run(tmp_path):
    flat, gap = [0.5] * 10, [1.6] * 10
    full3 = {"nominal": (200, 150, 120), "full": (-2, -2, -4), "proposal": (150, 120, 100)}
    runs = {"tail2": _run("tail2", flat, gap, full3),
            "tail4": _run("tail4", flat, gap, {"proposal": (15, 9, 5)})}  # Full trained, not evaluated
    ev = {name: (evidence, verdict) for name, evidence, verdict, _ in rr.claims(runs)}
    evidence, verdict = ev["Proposal has the best eq:metric on all three tasks, with the smallest spread"]
    assert "tail4" not in evidence and verdict.endswith("(only 1 of 3 tasks have all three methods)")
    table = open(rr.write(runs, str(tmp_path / "R.md"))).read().split("## ")[1]
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ") for line in table.splitlines()
            if line.startswith("| nominal") or line.startswith("| full") or line.startswith("| proposal")}
    assert rows["nominal"][6].strip(" |") == "not run"  # tail4 ours: never trained
    assert rows["full"][6].strip(" |") == "trained, not yet evaluated"
    assert rows["proposal"][6].strip(" |").endswith("†") and "† Not all of Nominal" in table
    assert "†" not in rows["proposal"][2]  # tail2 has all three


@pytest.mark.parametrize("finals, verdict", [((0.45, 0.60, 0.70), "holds"), ((0.45, 0.48, 0.70), "does not hold"),
                                             ((0.9999, 0.9999, None), "does not hold (tail4 not run)"),
                                             ((0.40, 0.60, None), "not run")])
def test_the_lambda_order_needs_a_real_step_between_neighbouring_tasks(finals, verdict):
    runs = {t: _run(t, [0.5] * 9 + [f], [1.5] * 10) for t, f in zip(rr.TASKS, finals) if f is not None}
    # the final λ is the mean over the last 10 % of episodes: the last of 10 here
    assert _verdicts(runs)["λ is smaller for fewer tail joints (Tail2 < Tail3 < Tail4)"] == verdict


def test_the_curriculum_claim_needs_an_interior_peak_and_a_fall():
    rise_fall = list(np.linspace(0.5, 0.9, 5)) + list(np.linspace(0.85, 0.6, 5))
    assert _verdicts({"tail3": _run("tail3", rise_fall, [1.5] * 10)})[
        "Early-learning curriculum: λ first rises, then falls"] == "holds"
    assert _verdicts({"tail3": _run("tail3", list(np.linspace(0.5, 1.0, 10)), [1.5] * 10)})[
        "Early-learning curriculum: λ first rises, then falls"] == "does not hold"


def _write_group(path, task, conditions, seeds=2, episodes=3):
    """A group directory with training rows of ``conditions`` (a name, or a tuple of names trained together)."""
    import json

    os.makedirs(path)
    with open(os.path.join(path, "metrics.jsonl"), "w") as f:
        for c in (conditions,) if isinstance(conditions, str) else conditions:
            for s in range(seeds):
                for e in range(1, episodes + 1):
                    f.write(json.dumps(dict(task=task, condition=c, seed=s, episode=e, score=1.0, gap=1.5,
                                            dscale=0.5, **{"lambda": 0.6})) + "\n")


def test_per_condition_runs_of_one_task_merge_and_a_repeated_condition_is_refused(tmp_path):
    _write_group(str(tmp_path / "tail4p" / "tail4" / "main"), "tail4", "proposal")
    _write_group(str(tmp_path / "tail4n" / "tail4" / "main"), "tail4", "nominal")
    _write_group(str(tmp_path / "tail3" / "main"), "tail3", "proposal")
    dirs = [str(tmp_path / "tail4p" / "tail4"), str(tmp_path / "tail4n" / "tail4"), str(tmp_path / "tail3")]
    runs = rr.load_runs(dirs)
    assert list(runs) == ["tail4", "tail3"]
    assert {r["condition"] for r in runs["tail4"]["rows"]} == {"nominal", "proposal"}
    assert len(runs["tail4"]["rows"]) == 12 and set(runs["tail4"]["curves"]) == {"nominal", "proposal"}
    assert runs["tail4"]["dir"] == ", ".join(dirs[:2])
    # trained, not evaluated: the compute table takes its wall time from the commands that trained it
    with open(tmp_path / "tail4n" / "tail4" / "main" / "invocations.jsonl", "w") as f:
        f.write('{"wall_s": 700.0, "device": "NVIDIA H200", "platform": "gpu", "time": "2026-12-20T14:00:00"}\n')
    out = rr.write(rr.load_runs(dirs), str(tmp_path / "R.md"))
    assert "| tail4 | nominal | NVIDIA H200 | 2 | 3 | 700 | not yet evaluated |" in open(out).read()
    # a second such group, trained on another machine: a row of its own, not one row summing both
    with open(tmp_path / "tail4p" / "tail4" / "main" / "invocations.jsonl", "w") as f:
        f.write('{"wall_s": 5000.0, "device": "cpu", "platform": "cpu", "time": "2026-12-20T15:00:00"}\n')
    text = open(rr.write(rr.load_runs(dirs), str(tmp_path / "R.md"))).read()
    assert "| tail4 | nominal | NVIDIA H200 | 2 | 3 | 700 | not yet evaluated |" in text
    assert "| tail4 | proposal | cpu | 2 | 3 | 5000 | not yet evaluated |" in text
    assert "700 s of GPU time and 5000 s of CPU time" in text
    with pytest.raises(SystemExit, match=r"\['proposal'\] of task tail4 already come from"):
        rr.load_runs(dirs[:1] + dirs[:1])


def test_an_ablation_run_on_another_machine_is_labelled_and_its_cpu_time_counted_apart(tmp_path):
    import json

    gpu, cpu = tmp_path / "gpu" / "tail3", tmp_path / "cpu" / "tail3"
    _write_group(str(gpu / "main"), "tail3", "proposal", seeds=3, episodes=10)
    _write_group(str(cpu / "no_rnf"), "tail3", "no_rnf", seeds=1, episodes=10)
    for d, dev, plat, wall in ((gpu, "NVIDIA H100 80GB HBM3", "gpu", 900.0), (cpu, "cpu", "cpu", 4000.0)):
        group = d / ("main" if plat == "gpu" else "no_rnf")
        with open(group / "invocations.jsonl", "w") as f:
            f.write(json.dumps(dict(wall_s=wall, device=dev, platform=plat, time="2026-12-21T05:00:00")) + "\n")
    runs = rr.load_runs([str(gpu), str(cpu)])
    ev = {name: (evidence, verdict) for name, evidence, verdict, _ in rr.claims(runs)}
    evidence, verdict = ev["-RNF violates the constraint even with λ → 1"]
    assert evidence.startswith("Tail3 no_rnf (1 seed, cpu): final λ 0.600, final gap 1.50")
    assert verdict == "does not hold"  # λ 0.6 < 0.9 and the gap 1.5 is not above ρ
    assert rr._source(runs["tail3"], "proposal") == "3 seeds, NVIDIA H100 80GB HBM3"
    text = open(rr.write(runs, str(tmp_path / "R.md"))).read()
    assert "Total: 900 s of GPU time and 4000 s of CPU time in these runs (commands that ran at the same" in text


def test_runs_that_shared_a_card_at_the_same_time_count_once_in_the_total(tmp_path):
    import json

    a, b = tmp_path / "a" / "tail3", tmp_path / "b" / "tail3"
    _write_group(str(a / "no_hrg"), "tail3", "no_hrg", seeds=1, episodes=10)
    _write_group(str(b / "main"), "tail3", "no_mmb", seeds=1, episodes=10)
    # two processes on one card: 500 + 300 s each, at the same time; then b alone for 100 s more
    for group, lines in ((a / "no_hrg", [(500.0, "2026-12-23T04:26:45"), (300.0, "2026-12-23T04:32:19")]),
                         (b / "main", [(500.0, "2026-12-23T04:26:45"), (300.0, "2026-12-23T04:32:19"),
                                       (100.0, "2026-12-23T04:40:00")])):
        with open(group / "invocations.jsonl", "w") as f:
            for wall, t in lines:
                f.write(json.dumps(dict(wall_s=wall, device="NVIDIA H100 80GB HBM3", platform="gpu", time=t)) + "\n")
    runs = rr.load_runs([str(a), str(b)])
    assert rr.machine_time(runs) == {"gpu": pytest.approx(900.0)}
    text = open(rr.write(runs, str(tmp_path / "R.md"))).read()
    assert "Total: 900 s of GPU time in these runs" in text
    assert "| 800 | not run (its own claim reads training only) |" in text  # each row keeps its own wall time
    # evaluated: b's eval.json says 900 s of training (its invocations, counted already) and 60 s of testing
    _write_eval(str(b / "main"), "tail3", {"no_mmb": [(1, 1, 1)]})
    ev = json.load(open(b / "main" / "eval.json"))
    ev["timing"] = dict(train_wall_s=900.0, eval_wall_s=60.0, platform="gpu", device="NVIDIA H100 80GB HBM3", agents=1)
    json.dump(ev, open(b / "main" / "eval.json", "w"))
    # a group evaluated on another host, with no invocations.jsonl (an older run): its eval record's times count
    c = tmp_path / "c" / "tail2"
    _write_group(str(c / "main"), "tail2", "proposal", seeds=1, episodes=10)
    _write_eval(str(c / "main"), "tail2", {"proposal": [(1, 1, 1)]})
    ev = json.load(open(c / "main" / "eval.json"))
    ev["timing"] = dict(train_wall_s=1000.0, eval_wall_s=50.0, platform="gpu", device="NVIDIA H200", agents=1)
    json.dump(ev, open(c / "main" / "eval.json", "w"))
    # the same times on two hosts of one card kind are two machines, not one
    with open(a / "no_hrg" / "invocations.jsonl", "w") as f:
        for wall, t in ((500.0, "2026-12-23T04:26:45"), (300.0, "2026-12-23T04:32:19")):
            f.write(json.dumps(dict(wall_s=wall, device="NVIDIA H100 80GB HBM3", platform="gpu", time=t,
                                    machine=dict(host="other"))) + "\n")
        f.write(json.dumps(dict(wall_s=7.0, device="NVIDIA H100 80GB HBM3", platform="gpu")) + "\n")  # no time
    runs = rr.load_runs([str(a), str(b), str(c)])
    assert rr.machine_time(runs) == {"gpu": pytest.approx(900.0 + 60.0 + 1000.0 + 50.0 + 800.0 + 7.0)}


def test_an_earlier_sample_is_in_the_compute_table_and_total_but_not_in_the_claims(tmp_path):
    import json

    now, first = tmp_path / "now" / "tail3", tmp_path / "first" / "tail3"
    _write_group(str(now / "no_rnf"), "tail3", "no_rnf", seeds=1, episodes=10)
    _write_eval(str(now / "no_rnf"), "tail3", {"no_rnf": [(5, 4, 3)]})
    _write_group(str(first / "no_rnf"), "tail3", "no_rnf", seeds=1, episodes=10)  # trained, never tested
    for group, wall, t in ((now / "no_rnf", 400.0, "2026-12-23T19:00:00"), (first / "no_rnf", 700.0,
                                                                             "2026-12-21T10:00:00")):
        with open(group / "invocations.jsonl", "w") as f:
            f.write(json.dumps(dict(wall_s=wall, device="NVIDIA H200", platform="gpu", time=t)) + "\n")
    runs, earlier = rr.load_runs([str(now)]), rr.load_runs([str(first)])
    with pytest.raises(SystemExit, match="already come from"):  # as runs of the claims they would clash
        rr.load_runs([str(now), str(first)])
    text = open(rr.write(runs, str(tmp_path / "R.md"), earlier)).read()
    assert "| tail3 | no_rnf (earlier sample, not in the claims) | NVIDIA H200 | 1 | 10 | 700 | not tested |" in text
    assert "Total: 1100 s of GPU time" in text  # its time counts
    assert f"in the compute table only: `{first}` (tail3)" in text
    rr.check_earlier(runs, earlier, [str(now)], [str(first)])  # a sample of a condition the claims use: fine
    with pytest.raises(SystemExit, match="also given in --runs"):
        rr.check_earlier(runs, earlier, [str(now)], [str(now) + "/"])
    with pytest.raises(SystemExit, match="no_rnf not in --runs"):
        rr.check_earlier({}, earlier, [], [str(first)])
    alone = open(rr.write(runs, str(tmp_path / "R2.md"))).read()
    assert alone.split("## Compute")[0] == text.split("## Compute")[0].replace(
        f"Earlier samples of the same protocol, in the compute table only: `{first}` (tail3)\n\n", "")


@pytest.mark.parametrize("hrg_scale, verdict", [(0.19, "partly"), (0.30, "holds"), (0.10, "does not hold")])
def test_the_hrg_claim_needs_a_scale_above_proposals_band_not_a_tie_with_its_mean(hrg_scale, verdict):
    # one -HRG seed against three Proposal seeds whose scales spread 0.15-0.23 (mean 0.19, 95 % band to ~0.29):
    # equal to Proposal's mean is not "above Proposal's" (a 1-seed tie at the 4th digit once decided it)
    rows = []
    for e in range(1, 11):
        for s, sc in enumerate((0.15, 0.19, 0.23)):
            rows.append(dict(task="tail3", condition="proposal", seed=s, episode=e, score=1.0, gap=1.0, dscale=sc,
                             **{"lambda": 1.0}))
            rows.append(dict(task="tail3", condition="nominal", seed=s, episode=e, score=1.0, gap=1.0,
                             dscale=0.066, **{"lambda": 0.0}))
        rows.append(dict(task="tail3", condition="no_hrg", seed=0, episode=e, score=1.0, gap=1.0, dscale=hrg_scale,
                         **{"lambda": 0.999}))
    t3 = dict(dir="tail3", rows=rows, evals=[], summary={}, lam=report.lambda_table(rows),
              curves=report.curves(rows), invocations=[])
    out = {name: (evidence, v) for name, evidence, v, _ in rr.ablation_claims(t3, lambda *a: (np.nan, np.nan))}
    evidence, v = out["-HRG fails to move the adversary's scale back toward the prior"]
    assert v == verdict, evidence
    assert "Proposal 0.190 (band up to 0.289)" in evidence


def _write_eval(group, task, scores, trials=4):
    """An eval.json for ``group``: ``scores[condition]`` = one (nominal, k=3, k=6) test return per model (every trial
    of a model the same, so its IQM is that number)."""
    import json

    labels, returns = [], {d: [] for d in DISTS}
    for c, models in scores.items():
        for s, vals in enumerate(models):
            labels.append(dict(task=task, condition=c, seed=s))
            for d, v in zip(DISTS, vals):
                returns[d].append([float(v)] * trials)
    with open(os.path.join(group, "eval.json"), "w") as f:
        json.dump(dict(labels=labels, returns=returns, trials=trials, episode_length=10, timing={}), f)


MAIN_SCORES = {  # five models per condition: (nominal, k=3, k=6) each
    "nominal": [(200, 150, 120), (210, 160, 130), (190, 140, 110), (205, 155, 125), (195, 145, 115)],
    "full": [(-2, -2, -4), (-1, -3, -5), (-3, -1, -3), (-2, -2, -4), (-2, -2, -4)],
    "proposal": [(150, 120, 100), (160, 110, 90), (140, 130, 95), (155, 115, 92), (145, 125, 98)]}


def _main_and_ablation(tmp_path, ablation, ablation_scores):
    """A Tail3 run of the paper's three conditions (MAIN_SCORES) and a 1-model ablation run, both evaluated.
    Proposal's robust statistics (the middle three of five): nominal 150 ± 12.4, k=3 120 ± 12.4, k=6 95 ± 7.5."""
    gpu, cpu = tmp_path / "gpu" / "tail3", tmp_path / "cpu" / "tail3"
    _write_group(str(gpu / "main"), "tail3", tuple(MAIN_SCORES), seeds=5, episodes=10)
    _write_eval(str(gpu / "main"), "tail3", MAIN_SCORES)
    _write_group(str(cpu / ablation), "tail3", ablation, seeds=1, episodes=10)
    _write_eval(str(cpu / ablation), "tail3", {ablation: ablation_scores})
    return [str(gpu), str(cpu)]


def test_compute_table_names_each_rows_conditions_and_a_training_only_no_hrg_group(tmp_path):
    dirs = _main_and_ablation(tmp_path, "no_lira", [(-10, -12, -15)])
    hrg = tmp_path / "cpu2" / "tail3" / "no_hrg"
    _write_group(str(hrg), "tail3", "no_hrg", seeds=1, episodes=10)  # trained with --no-eval: no eval.json
    with open(hrg / "invocations.jsonl", "w") as f:
        f.write('{"wall_s": 900.0, "device": "cpu", "platform": "cpu", "time": "2026-12-22T04:00:00"}\n')
    text = open(rr.write(rr.load_runs(dirs + [str(tmp_path / "cpu2" / "tail3")]), str(tmp_path / "R.md"))).read()
    compute = text[text.index("## Compute"):]
    assert "| task | conditions | device |" in compute
    assert "| tail3 | nominal, full, proposal |" in compute and "| tail3 | no_lira |" in compute
    assert "| tail3 | no_hrg | cpu | 1 | 10 | 900 | not run (its own claim reads training only) |" in compute


def test_an_ablation_beside_the_main_run_does_not_move_table_performance(tmp_path):
    # eq:metric subtracts the best nominal score over the conditions it is computed over: an ablation model with a
    # higher nominal score than every main model would lower all three rows if it were included
    dirs = _main_and_ablation(tmp_path, "no_lira", [(400, 20, 10)])
    main_only = rr.load_runs(dirs[:1])["tail3"]["summary"]["metric_stats"]
    t3 = rr.load_runs(dirs)["tail3"]
    assert set(main_only) == {"nominal", "full", "proposal"}
    np.testing.assert_array_equal([t3["summary"]["metric_stats"][c] for c in main_only], list(main_only.values()))
    # ... which the same evals through report.eval_summary, all conditions together, would have done
    together = report.eval_summary(t3["evals"])["metric_stats"]
    assert all(together[c][0] < main_only[c][0] - 100 for c in main_only)
    assert t3["summary"]["stats"]["no_lira"]["nominal"][0] == 400  # its test returns are still reported
    assert set(t3["ablation_summary"]["metric_stats"]) == {"proposal", "no_lira"}
    text = open(rr.write({"tail3": t3}, str(tmp_path / "R.md"))).read()
    assert "| no_lira | 1 seed | 400 | 20 | 10 |" in text


@pytest.mark.parametrize("scores, verdict", [((-10, -12, -15), "holds"),  # below Proposal's interval everywhere
                                             ((145, 100, 60), "partly"),  # the lowest at k = 3 and k = 6 only
                                             ((300, 200, 150), "does not hold")])
def test_one_no_lira_seed_is_judged_on_its_test_scores_not_on_eq_metric(tmp_path, scores, verdict):
    t3 = rr.load_runs(_main_and_ablation(tmp_path, "no_lira", [scores]))["tail3"]

    def stats(task, cond, dist):
        return tuple(t3["summary"]["stats"][cond][dist])

    out = {name: (evidence, v) for name, evidence, v, _ in rr.ablation_claims(t3, stats)}
    evidence, v = out["-LiRA (no_lira) is the most conservative"]
    assert v == verdict, evidence
    assert "eq:metric not compared" in evidence and "no_lira (1 seed)" in evidence and "Full (not an ablation)" in evidence


def test_no_lira_with_as_many_models_as_proposal_is_judged_on_eq_metric(tmp_path):
    dirs = _main_and_ablation(tmp_path, "no_lira", [(-10, -12, -15)])
    t3 = rr.load_runs(dirs[:1])["tail3"]
    for r in t3["rows"]:  # relabel Full as -LiRA: five models each of Proposal and no_lira
        r["condition"] = "no_lira" if r["condition"] == "full" else r["condition"]
    for ev in t3["evals"]:
        for lab in ev["labels"]:
            lab["condition"] = "no_lira" if lab["condition"] == "full" else lab["condition"]
    t3.update(rr._summaries(t3["evals"]), curves=report.curves(t3["rows"]))
    out = {name: (evidence, v) for name, evidence, v, _ in rr.ablation_claims(
        t3, lambda task, c, d: tuple(t3["summary"]["stats"][c][d]))}
    evidence, v = out["-LiRA (no_lira) is the most conservative"]
    assert v == "holds" and evidence.startswith("Tail3 eq:metric: proposal"), evidence


def test_one_no_mmb_seed_has_no_interval_of_its_own_in_the_k6_comparison(tmp_path):
    # Proposal's k = 6: 95 ± 7.5; one -MMB model at 70 is below it by more than that (with a NaN half-width of its
    # own, the comparison was always False before)
    t3 = rr.load_runs(_main_and_ablation(tmp_path, "no_mmb", [(180, 120, 70)]))["tail3"]
    for r in t3["rows"]:  # every row of this fake run has λ 0.6; -MMB's λ → 1 is the claim's other half
        if r["condition"] == "no_mmb":
            r["lambda"] = 0.999
    t3["curves"] = report.curves(t3["rows"])
    out = {name: (evidence, v) for name, evidence, v, _ in rr.ablation_claims(
        t3, lambda task, c, d: tuple(t3["summary"]["stats"][c][d]))}
    evidence, v = out["-MMB drifts to λ → 1 and is less robust at the strongest disturbance"]
    assert v == "holds", evidence


@pytest.mark.parametrize("rnf, hrg, verdict", [
    ((200, 90, 60), (100, 80, 50), "holds"),  # both clearly below Proposal's 120 ± 12.4 / 95 ± 7.5; nominal not judged
    ((200, 90, 60), (160, 115, 93), "partly"),  # -HRG below Proposal's means only
    ((200, 130, 100), (160, 125, 99), "does not hold"),
    ((200, 90, 60), (160, 130, 100), "partly"),  # holds for -RNF, not for -HRG: mixed
    ((200, 130, 100), (160, 100, 100), "partly"),  # -HRG clearly below at k = 3, above at k = 6: partly; -RNF not
    ((200, 90, 60), None, "not run")])  # -HRG trained, not tested
def test_rnf_and_hrg_degrade_the_test_performance_except_under_the_nominal_noise(tmp_path, rnf, hrg, verdict):
    dirs = _main_and_ablation(tmp_path, "no_rnf", [rnf])
    hrg_dir = tmp_path / "cpu2" / "tail3" / "no_hrg"
    _write_group(str(hrg_dir), "tail3", "no_hrg", seeds=1, episodes=10)
    if hrg is not None:
        _write_eval(str(hrg_dir), "tail3", {"no_hrg": [hrg]})
    t3 = rr.load_runs(dirs + [str(tmp_path / "cpu2" / "tail3")])["tail3"]
    out = {name: (evidence, v) for name, evidence, v, _ in rr.ablation_claims(
        t3, lambda task, c, d: tuple(t3["summary"]["stats"].get(c, {}).get(d, (np.nan, np.nan))))}
    evidence, v = out["-RNF and -HRG degrade the test performance against Proposal, except under the nominal noise"]
    assert v == verdict, evidence
    assert f"no_rnf (1 seed): nominal {rnf[0]} (Proposal 150 ± 12), brownian3 {rnf[1]} (Proposal 120 ± 12)" in evidence
    if hrg is None:
        assert "no_hrg: trained, not tested" in evidence


def test_rnf_and_hrg_claim_needs_proposals_test_and_every_disturbance(tmp_path):
    dirs = _main_and_ablation(tmp_path, "no_rnf", [(200, 90, 60)])
    hrg_dir = tmp_path / "cpu2" / "tail3" / "no_hrg"
    _write_group(str(hrg_dir), "tail3", "no_hrg", seeds=1, episodes=10)
    _write_eval(str(hrg_dir), "tail3", {"no_hrg": [(100, 80, 50)]})
    t3 = rr.load_runs(dirs + [str(tmp_path / "cpu2" / "tail3")])["tail3"]
    name = "-RNF and -HRG degrade the test performance against Proposal, except under the nominal noise"

    def verdict(stats):
        return {n: (e, v) for n, e, v, _ in rr.ablation_claims(t3, stats)}[name]

    full = lambda task, c, d: tuple(t3["summary"]["stats"].get(c, {}).get(d, (np.nan, np.nan)))  # noqa: E731
    assert verdict(full)[1] == "holds"
    # no k = 6 score of -HRG: not judged as "does not hold" but as missing
    ev, v = verdict(lambda task, c, d: (np.nan, np.nan) if (c, d) == ("no_hrg", "brownian6") else full(task, c, d))
    assert v == "not run" and "no_hrg: no brownian6 test score" in ev, ev
    # Proposal not tested: nothing to compare with
    for r in t3["evals"]:
        r["labels"] = [dict(lab, condition="nominal") if lab["condition"] == "proposal" else lab for lab in r["labels"]]
    t3.update(rr._summaries(t3["evals"]))
    ev, v = verdict(full)
    assert v == "not run" and "no_rnf: tested, but Proposal is not" in ev, ev


def test_a_test_with_a_changed_planner_is_reported_beside_the_papers_and_moves_no_claim(tmp_path):
    """eval_planner-*.json (python -m lira_jax.sweep --eval-planner): a table of its own, paper's test → this test
    per condition, its evaluation time in the compute total; the claims are those of the paper's test alone."""
    import json

    dirs = _main_and_ablation(tmp_path, "no_lira", [(-10, -12, -15)])
    before = rr.claims(rr.load_runs(dirs))
    main = tmp_path / "gpu" / "tail3" / "main"
    better = {c: [tuple(v + 100 for v in m) for m in models] for c, models in MAIN_SCORES.items()}
    _write_eval(str(main), "tail3", better)
    os.replace(main / "eval.json", main / "eval_planner-warm_start_ratio-1.0.json")
    _write_eval(str(main), "tail3", MAIN_SCORES)  # the paper's test again
    with open(main / "eval_planner-warm_start_ratio-1.0.json") as f:
        ev = json.load(f)
    ev.update(planner_overrides={"warm_start_ratio": 1.0},
              timing=dict(device="NVIDIA H100 80GB HBM3", platform="gpu", agents=15, eval_wall_s=70.0))
    with open(main / "eval_planner-warm_start_ratio-1.0.json", "w") as f:
        json.dump(ev, f)
    runs = rr.load_runs(dirs)
    assert rr.claims(runs) == before
    v = runs["tail3"]["variants"]["eval_planner-warm_start_ratio-1.0.json"]
    assert v["summary"]["stats"]["proposal"]["nominal"][0] == pytest.approx(
        runs["tail3"]["summary"]["stats"]["proposal"]["nominal"][0] + 100)
    text = open(rr.write(runs, str(tmp_path / "R.md"))).read()
    assert "## Tests with a changed planner" in text and "**tail3**, test with warm_start_ratio = 1.0" in text
    assert text.index("## Tests with a changed planner") < text.index("## Claims")
    assert "| proposal | 150 ± 12 → 250 ± 12 |" in text
    assert ("| tail3 | nominal, full, proposal | NVIDIA H100 80GB HBM3 | 15 | test with warm_start_ratio = 1.0 | — "
            "| 70 |") in text
    assert "Total: 70 s of GPU time" in text
    # without such a file there is no such section
    os.remove(main / "eval_planner-warm_start_ratio-1.0.json")
    text = open(rr.write(rr.load_runs(dirs), str(tmp_path / "R.md"))).read()
    assert "changed planner" not in text
