"""experiments/failure_modes/failure_modes.py: which models barely move at test, the paired and count tests, and the
seed clustering."""
import importlib.util
import json
import os

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
_spec = importlib.util.spec_from_file_location("failure_modes", os.path.join(HERE, "failure_modes.py"))
fm = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fm)

DISTS = ("nominal", "brownian3", "brownian6")


def _group(root, task, cond, levels, gamma, seeds=None, score=None):
    """A tested group: per seed seeds[i] (default 0, 1, ...), 30 test returns around levels[i] on each disturbance
    (IQM = levels[i] exactly: symmetric noise), and metrics rows with γ = gamma[i] over 100 episodes (a γ of None:
    rows without the field)."""
    os.makedirs(root, exist_ok=True)
    rng = np.random.default_rng(0)
    seeds = list(range(len(levels))) if seeds is None else seeds
    ev = {"labels": [dict(task=task, condition=cond, seed=s) for s in seeds], "returns": {}}
    for j, d in enumerate(DISTS):
        per = []
        for lv in levels:
            noise = rng.normal(size=15)
            per.append((lv * (1 - 0.2 * j) + np.concatenate([noise, -noise])).tolist())
        ev["returns"][d] = per
    with open(os.path.join(root, "eval.json"), "w") as f:
        json.dump(ev, f)
    with open(os.path.join(root, "metrics.jsonl"), "w") as f:
        for i, (s, g) in enumerate(zip(seeds, gamma)):
            for e in range(1, 101):
                row = dict(task=task, condition=cond, seed=s, episode=e)
                if score is not None:  # a training return that grows by score[i] per episode
                    row["score"] = score[i] * e
                f.write(json.dumps(row if g is None else dict(row, gamma=g)) + "\n")


def test_barely_moving_counts_pairs_clustering_and_the_gamma_marker(tmp_path):
    walk, fail = 150.0, 0.0
    # seeds 0 and 1 fail in both conditions that can walk (clustering); Proposal fails also on seed 2
    prop = [fail, fail, fail] + [walk] * 9
    abl = [fail, fail] + [walk + 20] * 10
    start = [0.0, 0.0, 1.0] + [2.0 + 0.1 * s for s in range(9)]  # the failing seeds start slowly in both
    _group(str(tmp_path / "a" / "tail3" / "main"), "tail3", "proposal", prop, [0.5, 0.5, 0.0] + [0.0] * 9,
           score=start)
    _group(str(tmp_path / "a" / "tail3" / "full"), "tail3", "full", [-2.0] * 12, [0.0] * 12, score=[0.0] * 12)
    _group(str(tmp_path / "b" / "tail3" / "no_rnf"), "tail3", "no_rnf", abl, [0.4, 0.4] + [0.01] * 10,
           score=start)
    task, scores, rows = fm.load([str(tmp_path / "a" / "tail3"), str(tmp_path / "b" / "tail3")])
    assert task == "tail3" and scores["proposal"][3] == pytest.approx([150, 120, 90])
    rec = fm.analyse(scores, rows, threshold=30, gamma_window=(21, 100), gamma_cut=0.25, permutations=2000)
    c = rec["conditions"]
    assert list(c) == ["full", "proposal", "no_rnf"]  # the paper's order
    assert c["proposal"]["barely_moving"] == [0, 1, 2] and c["no_rnf"]["barely_moving"] == [0, 1]
    assert len(c["full"]["barely_moving"]) == 12 and c["full"]["walking_mean"]["nominal"] is None
    assert c["no_rnf"]["walking_mean"]["nominal"] == pytest.approx(170)
    pair = rec["pairs"]["no_rnf"]["nominal"]
    assert "full" not in rec["pairs"]  # no walking model: no comparison
    assert pair["higher"] == 10 and pair["of"] == 12 and pair["median_diff"] == pytest.approx(20)
    assert pair["wilcoxon_p"] < 0.01
    assert 0.5 < rec["fisher"]["no_rnf"] <= 1.0 and rec["fisher"]["pooled:no_rnf"] == rec["fisher"]["no_rnf"]
    sc = rec["seed_clustering"]
    assert sc["conditions"] == ["proposal", "no_rnf"] and sc["failures_per_seed"][:3] == [2, 2, 1]
    # failing together on both of no_rnf's failing seeds: by chance C(3,2) / C(12,2) = 3/66 of the shuffles
    assert sc["statistic"] == 2 and sc["p"] == pytest.approx(3 / 66, abs=0.015)
    er = rec["early_return"]  # the mean over episodes 1-10 of score[i] * e is 5.5 * score[i]
    assert er["conditions"] == ["proposal", "no_rnf"] and er["per_model"]["proposal"][2] == pytest.approx(5.5)
    assert er["mean_return"]["barely_moving"] == pytest.approx(5.5 / 5) and er["mannwhitney_p"] < 0.01
    assert er["by_seed"]["seed_mean"][:3] == pytest.approx([0.0, 0.0, 5.5]) and er["by_seed"]["friedman_p"] < 0.05
    gm = rec["gamma_marker"]
    assert set(gm["mean_gamma"]) == {"proposal", "no_rnf"}  # Full stands still: left out
    assert gm["high_gamma"] == dict(barely_moving=4, walking=0) and gm["low_gamma"] == dict(barely_moving=1, walking=19)


def test_scattered_failures_do_not_cluster(tmp_path):
    walk, fail = 150.0, 0.0
    p = [fail if s in (0, 1) else walk for s in range(12)]
    a = [fail if s in (5, 6) else walk for s in range(12)]
    _group(str(tmp_path / "tail3" / "main"), "tail3", "proposal", p, [0.0] * 12)
    _group(str(tmp_path / "tail3" / "no_hrg"), "tail3", "no_hrg", a, [0.0] * 12)
    task, scores, rows = fm.load([str(tmp_path / "tail3")])
    rec = fm.analyse(scores, rows, threshold=30, gamma_window=(21, 100), gamma_cut=0.25, permutations=2000)
    assert rec["seed_clustering"]["statistic"] == 0 and rec["seed_clustering"]["p"] == 1.0
    assert "gamma_marker" not in rec  # γ identically 0: no MMB


def test_a_condition_split_over_seed_ranges_unequal_seed_sets_and_missing_or_nonfinite_gamma(tmp_path):
    walk, fail = 150.0, 0.0
    # Proposal as two seed ranges (two commands, --seed-offset 3); -HRG has seeds 0-3 only, -MMB shares none
    _group(str(tmp_path / "a" / "tail3" / "main"), "tail3", "proposal", [fail, walk, walk], [0.5, 0.0, float("nan")])
    _group(str(tmp_path / "b" / "tail3" / "main"), "tail3", "proposal", [walk, fail, walk], [0.0, 0.6, 0.0],
           seeds=[3, 4, 5])
    _group(str(tmp_path / "c" / "tail3" / "no_hrg"), "tail3", "no_hrg", [fail, walk, walk, walk], [None] * 4)
    _group(str(tmp_path / "d" / "tail3" / "main"), "tail3", "no_mmb", [walk, walk], [0.0, 0.0], seeds=[8, 9])
    dirs = [str(tmp_path / x / "tail3") for x in "abcd"]
    task, scores, rows = fm.load(dirs)
    assert sorted(scores["proposal"]) == [0, 1, 2, 3, 4, 5]
    rec = fm.analyse(scores, rows, threshold=30, gamma_window=(21, 100), gamma_cut=0.25, permutations=200)
    assert rec["conditions"]["proposal"]["barely_moving"] == [0, 4]
    assert rec["pairs"]["no_hrg"]["nominal"]["of"] == 4 and rec["pairs"]["no_mmb"]["nominal"]["of"] == 0
    assert "seed_clustering" not in rec  # no seed that all three walking conditions share: no test
    assert "early_return" not in rec  # no training returns in these rows
    gm = rec["gamma_marker"]
    assert set(gm["mean_gamma"]) == {"proposal"}  # -HRG's rows have no γ; -MMB's is 0: no MMB
    assert "2" not in gm["mean_gamma"]["proposal"] and 2 not in gm["mean_gamma"]["proposal"]  # NaN: left out
    assert gm["high_gamma"] == dict(barely_moving=2, walking=0) and gm["low_gamma"] == dict(barely_moving=0, walking=3)
    md = "\n".join(fm.markdown(task, rec, dirs))
    header = next(line for line in md.splitlines() if line.startswith("| condition | seed 0"))
    assert header.count("seed ") == 8  # the union of the seeds: 0-5, 8, 9
    mmb = next(line for line in md.splitlines() if line.startswith("| no_mmb | "))
    assert mmb.count("|") == header.count("|") and "no shared seeds" in md


def test_bad_input_is_refused(tmp_path, capsys):
    _group(str(tmp_path / "x" / "tail3" / "main"), "tail3", "proposal", [1.0] * 3, [0.0] * 3)
    _group(str(tmp_path / "y" / "tail3" / "main"), "tail3", "proposal", [1.0] * 3, [0.0] * 3)
    with pytest.raises(SystemExit, match="was tested in .* already"):
        fm.load([str(tmp_path / "x" / "tail3"), str(tmp_path / "y" / "tail3")])
    _group(str(tmp_path / "z" / "tail2" / "main"), "tail2", "nominal", [1.0] * 3, [0.0] * 3)
    with pytest.raises(SystemExit, match="mixes tasks"):
        fm.load([str(tmp_path / "x" / "tail3"), str(tmp_path / "z" / "tail2")])
    with pytest.raises(SystemExit, match="no such directory"):
        fm.load([str(tmp_path / "nowhere")])
    for argv, msg in ((["--permutations", "0"], "--permutations"), (["--gamma-window", "50", "10"], "--gamma-window"),
                      (["--early-window", "0", "10"], "--early-window"),
                      (["--out", "x.md"], "--out")):
        with pytest.raises(SystemExit) as e:
            fm.main(argv)
        assert e.value.code == 2 and msg in capsys.readouterr().err


def test_the_committed_tables_are_what_the_script_writes(tmp_path):
    """results/failure_modes_tail3.json (beside the script) is regenerated from the committed runs (the numbers in
    the notes)."""
    committed = os.path.join(HERE, "results", "failure_modes_tail3.json")
    with open(committed) as f:
        rec = json.load(f)
    cwd = os.getcwd()
    try:
        os.chdir(ROOT)
        fm.main(["--out", str(tmp_path / "f.json"), "--permutations", str(rec["seed_clustering"]["permutations"])])
    finally:
        os.chdir(cwd)
    with open(tmp_path / "f.json") as f:
        again = json.load(f)
    assert again == rec
