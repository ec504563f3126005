"""experiments/explore_diagnosis/explore_diagnosis.py on the shared smoke run."""
import importlib.util
import json
import os

import pytest

from conftest import SMOKE_EPISODES

HERE = os.path.dirname(os.path.abspath(__file__))


def _module():
    spec = importlib.util.spec_from_file_location("explore_diagnosis", os.path.join(HERE, "explore_diagnosis.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_explore_diagnosis_repeats_the_runs_test_and_switches_one_thing_at_a_time(reference_run):
    """explore_diagnosis.py: with exploration off and the nominal test noise it replays the run's own test
    episodes (eval.json's nominal returns); exploration changes the executed actions and the adversary mode
    applies the adversary's d instead of the test noise."""
    out, _ = reference_run
    mod = _module()
    res = mod.diagnose(str(out), None, None, trials=2)
    assert res["episode"] == SMOKE_EPISODES
    with open(os.path.join(out, "tail3", "main", "eval.json")) as f:
        ev = json.load(f)
    rows = {(r["condition"], r["seed"], r["explore"], r["disturbance"]): r for r in res["rows"]}
    assert len(rows) == len(ev["labels"]) * len(mod.MODES)
    for i, lab in enumerate(ev["labels"]):
        test = rows[(lab["condition"], lab["seed"], "off", "nominal")]
        assert test["returns"] == pytest.approx(ev["returns"]["nominal"][i], rel=1e-4, abs=1e-4)
        explored = rows[(lab["condition"], lab["seed"], "on", "nominal")]
        assert explored["mean_scale"] > 0 and explored["returns"] != pytest.approx(test["returns"])
        adversary = rows[(lab["condition"], lab["seed"], "off", "adversary")]
        assert adversary["mean_abs_d"] != pytest.approx(test["mean_abs_d"])
        # the smoke preset's 16-step episodes end within the first 50 steps: "first" explores throughout, with
        # the same noise as "on"
        first = rows[(lab["condition"], lab["seed"], "first", "nominal")]
        assert first["returns"] == pytest.approx(explored["returns"], rel=1e-5, abs=1e-5)
        # the noise moves the executed action between steps: the same plans with it move more than without
        assert explored["mean_abs_action_change"] > test["mean_abs_action_change"] >= 0.0
        assert 0.0 <= test["at_bound"] <= 1.0 and 0.0 <= explored["at_bound"] <= 1.0
    with pytest.raises(SystemExit, match="eval_trials"):
        mod.diagnose(str(out), None, None, trials=3)
    assert {r["explore"] for r in res["rows"]} == {"off", "on", "first"}
    assert "explore first 50 steps, nominal" in "\n".join(mod.to_markdown(res))
    assert res["planner_overrides"] == {} and "planner changed" not in "\n".join(mod.to_markdown(res))


def test_explore_diagnosis_planner_overrides_are_typed_and_checked_before_anything_runs():
    import argparse
    mod = _module()
    ap = argparse.ArgumentParser()
    assert mod._planner_overrides(ap, ["warm_start_ratio=1", "iterations=8", "accelerate=false"]) == {
        "warm_start_ratio": 1.0, "iterations": 8, "accelerate": False}
    assert type(mod._planner_overrides(ap, ["warm_start_ratio=1"])["warm_start_ratio"]) is float
    for bad in ("warm_start_ratio=2", "no_such_field=1", "iterations=x", "warm_start_ratio"):
        with pytest.raises(SystemExit) as e:
            mod._planner_overrides(ap, [bad])
        assert e.value.code == 2
