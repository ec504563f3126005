"""experiments/xla_flags/xla_flags_report.py: the GPU checks of XLA runtime options and host slices, as one table."""
import importlib.util
import json
import os
import shutil

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
_spec = importlib.util.spec_from_file_location("xla_flags_report", os.path.join(HERE, "xla_flags_report.py"))
xfr = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(xfr)
DATA = os.path.join(RESULTS, "xla_flags_gpu")


def test_committed_table_regenerates(tmp_path):
    """results/xla_flags_gpu.json (beside the script) is what the script makes of the committed outputs; its ratios
    are per command."""
    xfr.main(["--dir", DATA, "--out", str(tmp_path / "t")])
    got = json.load(open(tmp_path / "t.json"))
    assert got == json.load(open(os.path.join(RESULTS, "xla_flags_gpu.json")))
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


def test_policy_rows_compare_medians_and_actions_with_the_first_variant(tmp_path):
    """BENCH=policy outputs: the 36-agent act rows only, each median over the command's first row, and each
    variant's executed actions against the first variant's (act_<variant>.npz; none saved: no difference given)."""
    import numpy as np

    d = tmp_path / "p"
    d.mkdir()
    files = ["bp_default_r1.json", "bp_triton_any_r1.json", "bp_default_r2.json", "bp_graphs_r2.json"]
    json.dump([{"command": 1, "bench": "policy", "run": "x", "files": files}], open(d / "commands.json", "w"))
    medians = [4.0, 3.0, 5.0, 4.5]
    for name, m in zip(files, medians):
        json.dump({"info": {"device_kind": "Card X", "matmul_precision": "highest"},
                   "rows": [{"agents": 1, "case": "act", "unroll": True, "median_ms": 1.0, "p99_ms": 1.1},
                            {"agents": 36, "case": "act", "unroll": True, "median_ms": m, "p99_ms": m + 1}]},
                  open(d / name, "w"))
        (d / (name[:-5] + ".flags")).write_text(xfr.GRAPHS + "\n" if "graphs" in name else
                                                 ("--xla_gpu_triton_gemm_any=true\n" if "triton" in name else "\n"))
    np.savez(d / "act_default.npz", agents36_unrolled=np.zeros((36, 4)))
    np.savez(d / "act_triton_any.npz", agents36_unrolled=np.full((36, 4), 2e-6))
    xfr.main(["--dir", str(d), "--out", str(tmp_path / "t")])
    rows = json.load(open(tmp_path / "t.json"))["rows"]
    assert [r["variant"] for r in rows] == ["default", "triton_any", "default", "graphs"]
    assert [r["options"] for r in rows] == ["default", "--xla_gpu_triton_gemm_any=true", "default", "graphs"]
    assert [r["vs_first"] for r in rows] == pytest.approx([1.0, 0.75, 1.25, 1.125])
    assert rows[1]["max_action_diff"] == pytest.approx(2e-6) and rows[0]["max_action_diff"] == 0.0
    assert rows[3]["max_action_diff"] is None
    assert "| 1 | triton_any | --xla_gpu_triton_gemm_any=true | highest | 3.000 | 4.000 | 0.75× | 2.0e-06 |" in \
        open(tmp_path / "t.md").read()
    json.dump([{"command": 1, "bench": "kernel", "run": "x", "files": files}], open(d / "commands.json", "w"))
    with pytest.raises(ValueError, match="bench 'kernel'"):
        xfr.rows_of(str(d))


def test_jit_driver_rows_have_no_policy_physics_split(tmp_path):
    """COLLECT=jit outputs (the whole episode as one MJX program): the driver column says jit, and the policy and
    physics cells, which that driver cannot time apart (NaN in the outputs), are dashes, not 'nan'."""
    src = os.path.join(RESULTS, "xla_flags_jit_h200")
    xfr.main(["--dir", src, "--out", str(tmp_path / "j")])
    got = json.load(open(tmp_path / "j.json"))
    assert got == json.load(open(os.path.join(src, "summary.json")))
    assert [(r["variant"], r["driver"]) for r in got["rows"]] == [("graphs", "jit"), ("default", "jit")]
    md = open(tmp_path / "j.md").read()
    rows = [line for line in md.splitlines() if line.startswith("| 1 |")]
    assert len(rows) == 2 and all("| jit | 1 | " in line and "| – | – |" in line for line in rows)
    assert "nan" not in md


def test_drivers_compare_within_their_own_rows(tmp_path):
    """With host and jit rows in each process: a jit row's ratio is to the command's first jit row, and the
    drift sentence counts the host driver's default episodes only."""
    d = tmp_path / "hj"
    d.mkdir()
    files = ["be_default.json", "be_graphs.json", "be_default_r2.json"]
    json.dump([{"command": 1, "bench": "episode", "run": "x", "files": files}], open(d / "commands.json", "w"))
    times = {"be_default.json": (4.0, 8.0), "be_graphs.json": (5.0, 6.0), "be_default_r2.json": (4.4, 8.8)}
    for name, (host, jit) in times.items():
        rows = [dict(agents=36, collect=c, steps=500, buffer_rows=50_000, collect_s=t - 1.0, learn_s=1.0,
                     policy_s=float("nan") if c == "jit" else 2.0, env_s=float("nan") if c == "jit" else 1.0,
                     train_steps_per_s=1000.0, slices=1) for c, t in (("host", host), ("jit", jit))]
        json.dump({"info": {"device_kind": "Card X", "matmul_precision": "highest"}, "rows": rows}, open(d / name, "w"))
        (d / (name[:-5] + ".flags")).write_text(xfr.GRAPHS + "\n" if "graphs" in name else "\n")
    xfr.main(["--dir", str(d), "--out", str(tmp_path / "o")])
    got = json.load(open(tmp_path / "o.json"))["rows"]
    ratio = {(r["file"], r["driver"]): r["vs_first"] for r in got}
    assert ratio[("be_graphs.json", "host")] == pytest.approx(5.0 / 4.0)
    assert ratio[("be_graphs.json", "jit")] == pytest.approx(6.0 / 8.0)  # not 6.0 / 4.0 (the host default)
    assert ratio[("be_default.json", "jit")] == 1.0
    md = open(tmp_path / "o.md").read()
    assert "took 4.00–4.40 s in the 2 processes" in md
