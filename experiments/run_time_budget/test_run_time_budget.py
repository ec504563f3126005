"""experiments/run_time_budget/run_time_budget.py: a run's wall time by part against each part's floor."""
import importlib.util
import json
import os

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
_spec = importlib.util.spec_from_file_location("run_time_budget", os.path.join(HERE, "run_time_budget.py"))
rtb = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rtb)

DEV = "Card X"


def _run(root, episodes=6, steps=10, agents=2, eval_s=7.0, invocations=(30.0, 20.0)):
    """A one-group run: episode e takes collect 1 s (policy 0.6 + physics 0.3) and learns e train steps in 0.1·e s;
    episode 1 has 5 s more (the compile)."""
    g = os.path.join(root, "tail3", "main")
    os.makedirs(g)
    with open(os.path.join(g, "metrics.jsonl"), "w") as f:
        for e in range(1, episodes + 1):
            for a in range(agents):
                f.write(json.dumps(dict(episode=e, agent=a, wall_collect_s=1.0 + 5.0 * (e == 1), wall_policy_s=0.6,
                                        wall_env_s=0.3, wall_learn_s=0.1 * e, train_steps=float(e))) + "\n")
    with open(os.path.join(g, "eval.json"), "w") as f:
        json.dump(dict(episode_length=steps, timing=dict(eval_wall_s=eval_s, agents=agents, device=DEV)), f)
    with open(os.path.join(g, "invocations.jsonl"), "w") as f:
        for w in invocations:
            f.write(json.dumps(dict(wall_s=w)) + "\n")
    return g


def _benchmarks(root, agents=2):
    prof = os.path.join(root, "profile.jsonl")
    with open(prof, "w") as f:
        f.write(json.dumps(dict(label="default", agents=agents, device_kind=DEV, busy_ms_per_call=20.0,
                                kernels_per_call=100)) + "\n")
    phys = os.path.join(root, "phys.json")
    json.dump(dict(device_kind=DEV, runs=[dict(batch=agents, nthread=1, ms_per_control_step=15.0),
                                          dict(batch=agents, nthread=4, ms_per_control_step=10.0)]), open(phys, "w"))
    ts = os.path.join(root, "ts.json")
    json.dump(dict(info=dict(device_kind=DEV), rows=[dict(agents=agents, ms_per_step=50.0)]), open(ts, "w"))
    return ["--profile", prof, "--physics", phys, "--train-step", ts]


def test_parts_and_floors(tmp_path):
    _run(str(tmp_path / "run"))
    out = str(tmp_path / "budget.json")
    rtb.main(["--run", str(tmp_path / "run"), "--out", out] + _benchmarks(str(tmp_path)))
    rec = json.load(open(out))
    parts = {p["part"].split(" ")[0]: p for p in rec["parts"]}
    assert rec["control_steps"] == 60 and rec["train_steps"] == 21
    assert parts["policy"]["measured_s"] == pytest.approx(3.6) and parts["policy"]["floor_s"] == pytest.approx(1.2)
    assert parts["physics"]["floor_s"] == pytest.approx(0.6)  # the fastest thread count
    assert parts["collection"]["measured_s"] == pytest.approx(11.0 - 5.4)
    assert parts["learning"]["measured_s"] == pytest.approx(2.1) and parts["learning"]["floor_s"] == pytest.approx(1.05)
    # invocations 50 s = collect 11 + learn 2.1 + the rest; the start-up floor is episode 1's excess over the median
    assert parts["start-up,"]["measured_s"] == pytest.approx(50.0 - 13.1)
    assert parts["start-up,"]["floor_s"] == pytest.approx(6.1 - 1.4)  # episodes 2-6: 1.2 ... 1.6 s
    assert rec["total_s"] == pytest.approx(50.0 + 7.0)
    assert rec["floor_s"] == pytest.approx(1.2 + 0.6 + 1.05 + 4.7 + 7.0)
    assert "| **whole run** | **57**" in open(out[:-5] + ".md").read()


def test_refuses_what_it_cannot_read(tmp_path):
    bench = _benchmarks(str(tmp_path))
    with pytest.raises(SystemExit, match="no group"):
        rtb.main(["--run", str(tmp_path), "--out", str(tmp_path / "o.json")] + bench)
    _run(str(tmp_path / "run"), agents=3)  # the benchmarks hold 2-agent records only
    with pytest.raises(SystemExit, match="no 'default' record of 3 agents"):
        rtb.main(["--run", str(tmp_path / "run"), "--out", str(tmp_path / "o.json")] + bench)


def test_committed_table_regenerates(tmp_path):
    """results/run_time_budget_tail3.json (beside the script) is what the script makes of the committed run and
    benchmarks."""
    out = str(tmp_path / "b.json")
    diagnosis = os.path.join(ROOT, "experiments", "collect_diagnosis", "results")
    rtb.main(["--out", out, "--run", os.path.join(ROOT, "results", "tail3_paper"),
              "--profile", os.path.join(diagnosis, "profile_policy_gpu.jsonl"),
              "--physics", os.path.join(diagnosis, "collect_diagnosis_gpu", "env_threads.json"),
              "--train-step", os.path.join(ROOT, "results", "bench", "train_step_gpu.json")])
    got, want = json.load(open(out)), json.load(open(os.path.join(HERE, "results", "run_time_budget_tail3.json")))
    got["run"] = want["run"]
    assert got == want
