"""scripts/target_estimate.py: issue 5's 15-minute target against the measured 36-agent training episodes."""
import importlib.util
import json
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("target_estimate", os.path.join(ROOT, "scripts", "target_estimate.py"))
te = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(te)


def test_committed_table_regenerates(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    te.main(["--out", str(tmp_path / "t")])
    got = json.load(open(tmp_path / "t.json"))
    assert got == json.load(open(os.path.join(ROOT, "results", "target_estimate.json")))
    # the run's own mean episode is the first row; every other row is a 36-agent paper episode of a benchmark
    assert got["rows"][0]["source"] == "results/tail3_paper" and len(got["rows"]) > 10


def test_estimate_arithmetic():
    """200 episodes + start-up + evaluation; the episode the target needs; the best row per card."""
    rows = [dict(card="A", episode_s=4.0, source="a"), dict(card="A", episode_s=5.0, source="b"),
            dict(card="B", episode_s=3.0, source="c")]
    res = te.estimate(rows, startup_s=40.0, eval_s=60.0)
    assert [r["run_estimate_s"] for r in rows] == [900.0, 1100.0, 700.0]
    assert res["episode_needed_s"] == pytest.approx(4.0)
    assert res["best"]["A"]["source"] == "a" and res["best"]["A"]["speedup_needed"] == pytest.approx(1.0)
    assert res["best"]["B"]["speedup_needed"] == pytest.approx(0.75)


def test_episode_rows_scale_learning_to_the_mean_buffer(tmp_path):
    """A bench_episode output: 36-agent rows only, learning scaled from its buffer to 50,000 rows; a flags-report
    output: its own episode_50k_s."""
    p = tmp_path / "be.json"
    json.dump({"info": {"device_kind": "Card"}, "rows": [
        {"agents": 1, "collect": "host", "collect_s": 1.0, "learn_s": 0.1, "buffer_rows": 10_000},
        {"agents": 36, "collect": "host", "collect_s": 3.0, "learn_s": 0.2, "buffer_rows": 10_000}]}, open(p, "w"))
    (r,) = te.episodes_of(str(p), "x")
    assert r["episode_s"] == pytest.approx(3.0 + 1.0) and r["learn_50k_s"] == pytest.approx(1.0)
    q = tmp_path / "fr.json"
    json.dump({"card": "Card", "rows": [{"bench": "policy", "median_ms": 4.0},
                                        {"bench": "episode", "driver": "jit", "options": "graphs", "slices": 1,
                                         "collect_s": 2.0, "learn_s": 0.5, "buffer_rows": 20_000,
                                         "episode_50k_s": 3.25}]}, open(q, "w"))
    (r,) = te.episodes_of(str(q), "y")
    assert (r["driver"], r["options"], r["episode_s"]) == ("jit", "graphs", 3.25)
