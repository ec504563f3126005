"""scripts/readings_table.py: the readings' screening table is what the script makes of the committed runs."""
import importlib.util
import json
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("readings_table", os.path.join(ROOT, "scripts", "readings_table.py"))
rt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rt)


def test_the_committed_screening_table_regenerates(tmp_path):
    out = tmp_path / "S.md"
    rt.main(["--baseline", os.path.join(ROOT, "results/tail3_paper/tail3"),
             "--runs", os.path.join(ROOT, "results/tail3_readings/tail3"), "--out", str(out)])
    got = json.load(open(tmp_path / "S.json"))["rows"]
    want = json.load(open(os.path.join(ROOT, "results/tail3_readings/SCREENING.json")))["rows"]
    assert [r["arm"] for r in got] == ["proposal", "proposal@clip", "proposal@clip+mean", "proposal@mean"]
    for g, w in zip(got, want):
        for k in ("lambda", "gap", "dscale", "metric", "seeds"):
            assert g[k] == pytest.approx(w[k]), (g["arm"], k)
    base = got[0]
    assert base["lambda"][0] == pytest.approx(1.0, abs=1e-3) and base["gap"] > base["rho"]  # the default saturates
    mean = next(r for r in got if r["arm"] == "proposal@mean")
    assert 0.05 < mean["lambda"][0] < 0.5 and mean["gap"] < mean["rho"]  # balance, with the gap under rho
