"""scripts/xla_flags_report.py: the GPU checks of XLA runtime options and host slices, as one table (issue 5)."""
import importlib.util
import json
import os
import shutil

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("xla_flags_report", os.path.join(ROOT, "scripts", "xla_flags_report.py"))
xfr = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(xfr)
DATA = os.path.join(ROOT, "results", "xla_flags_gpu")


def test_committed_table_regenerates(tmp_path):
    """results/xla_flags_gpu.json is what the script makes of the committed outputs; its ratios are per command."""
    xfr.main(["--dir", DATA, "--out", str(tmp_path / "t")])
    got = json.load(open(tmp_path / "t.json"))
    assert got == json.load(open(os.path.join(ROOT, "results", "xla_flags_gpu.json")))
    first = [r for r in got["rows"] if r["vs_first"] == 1.0]
    assert [r["command"] for r in first] == [1, 2, 3]
    r = got["rows"][1]  # command 1, two host slices: collection + learning scaled to 50k rows, over the first row's
    assert r["slices"] == 2 and r["episode_50k_s"] == pytest.approx(r["collect_s"] + r["learn_s"])
    assert r["vs_first"] == pytest.approx(r["episode_50k_s"] / got["rows"][0]["episode_50k_s"])
    assert got["rows"][6]["episode_50k_s"] == pytest.approx(got["rows"][6]["collect_s"] + 2.5 * got["rows"][6]["learn_s"])


def test_refuses_outputs_without_their_flags_or_from_several_cards(tmp_path):
    d = tmp_path / "d"
    shutil.copytree(DATA, d)
    os.remove(d / "be_graphs.flags")
    with pytest.raises(FileNotFoundError, match="be_graphs.flags"):
        xfr.rows_of(str(d))
    shutil.copy(d / "be_default.flags", d / "be_graphs.flags")
    rec = json.load(open(d / "be_graphs.json"))
    rec["info"]["device_kind"] = "Other card"
    json.dump(rec, open(d / "be_graphs.json", "w"))
    with pytest.raises(ValueError, match="several cards"):
        xfr.rows_of(str(d))
