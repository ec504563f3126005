"""experiments/run_time_budget/target_estimate.py: the 15-minute target against the measured 36-agent training
episodes."""
import importlib.util
import json
import os

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
_spec = importlib.util.spec_from_file_location("target_estimate", os.path.join(HERE, "target_estimate.py"))
te = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(te)


def test_committed_table_regenerates(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    te.main(["--out", str(tmp_path / "t")])
    got = json.load(open(tmp_path / "t.json"))
    assert got == json.load(open(os.path.join(HERE, "results", "target_estimate.json")))
    # the run's own mean episode is the first row; every other row is a 36-agent paper episode of a benchmark
    assert got["rows"][0]["source"] == "results/tail3_paper" and len(got["rows"]) > 10


def test_estimate_arithmetic():
    """200 episodes + start-up + the card's evaluation; the episode the target needs per card; the fastest float32
    row per card (a faster row of another dot precision is listed but not taken); an unknown card is refused."""
    row = lambda card, ep, src, prec="highest": dict(card=card, episode_s=ep, source=src, precision=prec, label=src)  # noqa: E731
    rows = [row("A", 4.0, "a"), row("A", 5.0, "b"), row("A", 3.5, "bf16", "BF16_BF16_F32_X6"), row("B", 3.0, "c")]
    res = te.estimate(rows, startup_s=40.0, eval_s={"A": 60.0, "B": 20.0})
    assert [r["run_estimate_s"] for r in rows] == [900.0, 1100.0, 800.0, 660.0]
    assert res["episode_needed_s"] == {"A": pytest.approx(4.0), "B": pytest.approx(4.2)}
    assert res["best"]["A"]["source"] == "a" and res["best"]["A"]["row"] == 1
    assert res["best"]["A"]["speedup_needed"] == pytest.approx(1.0)
    assert res["best"]["B"]["speedup_needed"] == pytest.approx(3.0 / 4.2)
    with pytest.raises(ValueError, match="no evaluation time for card 'C'"):
        te.estimate([row("C", 1.0, "x")], startup_s=40.0, eval_s={"A": 60.0})


def test_episode_rows_scale_learning_to_the_mean_buffer(tmp_path):
    """A bench_episode output: 36-agent rows only, learning scaled from its buffer to 50,000 rows, the precision from
    its info; a flags-report output: its own episode_50k_s."""
    p = tmp_path / "be.json"
    json.dump({"info": {"device_kind": "Card", "matmul_precision": "BF16_BF16_F32_X6"}, "rows": [
        {"agents": 1, "collect": "host", "collect_s": 1.0, "learn_s": 0.1, "buffer_rows": 10_000},
        {"agents": 36, "collect": "host", "collect_s": 3.0, "learn_s": 0.2, "buffer_rows": 10_000}]}, open(p, "w"))
    (r,) = te.episodes_of(str(p), "x")
    assert r["episode_s"] == pytest.approx(3.0 + 1.0) and r["learn_50k_s"] == pytest.approx(1.0)
    assert r["precision"] == "BF16_BF16_F32_X6"  # a bench_episode output's dots are named in its info
    q = tmp_path / "fr.json"
    json.dump({"card": "Card", "rows": [{"bench": "policy", "median_ms": 4.0},
                                        {"bench": "episode", "driver": "jit", "options": "graphs", "slices": 1,
                                         "collect_s": 2.0, "learn_s": 0.5, "buffer_rows": 20_000,
                                         "episode_50k_s": 9.0}]}, open(q, "w"))
    (r,) = te.episodes_of(str(q), "y")  # its own number, not collect + learning rescaled (3.25)
    assert (r["driver"], r["options"], r["episode_s"]) == ("jit", "graphs", 9.0)
