"""The sweep's command line and settings (lira_jax.sweep): arguments checked before anything is written, the typed
SweepConfig and its sweep.json, overrides, test variants."""
import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

from conftest import SMOKE_ARGS, SMOKE_EPISODES, smoke_sweep
from test_train import _rows


def test_cli_rejects_bad_arguments_before_compiling(capsys):
    from lira_jax import sweep

    for bad, needle in ((["--task", "tail5"], "--task"), (["--conditions", "nominal,adv"], "unknown 'adv'"),
                        (["--seeds", "0"], "--seeds"), (["--preset", "huge"], "--preset"),
                        (["--backend", "gpu"], "--backend"), (["--conditions", "full,full"], "duplicates"),
                        (["--time-limit", "nan"], "--time-limit"), (["--time-limit", "inf"], "--time-limit"),
                        (["--eval-reserve", "-1"], "--eval-reserve"), (["--devices", "0"], "--devices"),
                        (["--set", "bogus=1"], "not a settable"),
                        (["--set", "rho=-1"], "LiRAConfig.rho"), (["--set", "rho"], "FIELD=VALUE"),
                        (["--set", "obs_dim=3"], "not a settable"),
                        (["--set", "gap_exclude=prev_torque"], "gap_exclude"),
                        (["--matmul-precision", "TF32_TF32_F32_X3"], "needs a GPU"),
                        (["--matmul-precision", "F16"], "--matmul-precision"),
                        (["--eval-planner", "warm_start=1"], "FIELD one of"),
                        (["--eval-planner", "warm_start_ratio=1.5"], "0 <= warm_start_ratio <= 1"),
                        (["--eval-planner", "iterations=two"], "iterations takes a int"),
                        (["--eval-planner", "warm_start_ratio=1", "--no-eval"], "--no-eval"),
                        (["--preset", "paper", "--eval-planner", "num_candidates=10"], "must be a positive integer")):
        with pytest.raises(SystemExit) as e:
            sweep.parse_args(bad)
        assert e.value.code == 2
        assert needle in capsys.readouterr().err


def test_eval_planner_tests_the_trained_models_with_another_planner_beside_the_papers_test(reference_run, tmp_path):
    """--eval-planner on a trained run: the paper's protocol (disturbances, trials, keys) with planner fields changed,
    in its own file and summary table; the models, eval.json and sweep.json stay as they were. Through the same code
    path with the run's own planner value the returns are eval.json's, bitwise."""
    from lira_jax import sweep

    ref_out, _ = reference_run
    out = tmp_path / "variant"
    shutil.copytree(ref_out, out)
    main = os.path.join(out, "tail3", "main")
    with open(os.path.join(main, "eval.json")) as f:
        paper = json.load(f)
    with open(os.path.join(out, "sweep.json")) as f:
        sweep_json = {k: v for k, v in json.load(f).items() if k != "out"}  # the copy's "out" is its own
    # a field given the value it already has is not a variant: the paper's test, already done, is skipped
    args = sweep.parse_args(SMOKE_ARGS + ["--out", str(out), "--episodes", str(SMOKE_EPISODES), "--resume",
                                          "--eval-planner", "warm_start_ratio=0.25"])
    assert args.config.eval_planner == {}
    # the variant code path with the run's own value (set past the CLI, which drops it): eval.json's returns
    sweep.run(dataclasses.replace(args.config, eval_planner={"warm_start_ratio": 0.25}), resume=True, progress=False,
              do_report=False, log=None)
    with open(os.path.join(main, "eval_planner-warm_start_ratio-0.25.json")) as f:
        same = json.load(f)
    assert same["returns"] == paper["returns"] and same["labels"] == paper["labels"]
    os.remove(os.path.join(main, "eval_planner-warm_start_ratio-0.25.json"))
    smoke_sweep(out, "--resume", "--eval-planner", "warm_start_ratio=1.0", report=True)
    path = os.path.join(main, "eval_planner-warm_start_ratio-1.0.json")
    with open(path) as f:
        ws1 = json.load(f)
    assert ws1["planner_overrides"] == {"warm_start_ratio": 1.0} and ws1["planner"]["warm_start_ratio"] == 1.0
    assert ws1["planner"]["num_candidates"] == sweep.PRESETS["smoke"].num_candidates  # the run's other fields
    assert ws1["labels"] == paper["labels"] and set(ws1["returns"]) == set(paper["returns"])
    assert np.asarray(ws1["returns"]["nominal"]).shape == np.asarray(paper["returns"]["nominal"]).shape
    assert ws1["returns"] != paper["returns"]  # another planner, other actions
    with open(os.path.join(main, "eval.json")) as f:
        assert json.load(f) == paper
    with open(os.path.join(out, "sweep.json")) as f:
        assert {k: v for k, v in json.load(f).items() if k != "out"} == sweep_json  # no eval_planner: the run's
    assert _rows(out) == _rows(ref_out)  # nothing trained
    md = open(os.path.join(out, "tail3", "summary.md")).read()
    paper_at, variant_at = md.index("## Test performance"), md.index("## Test with the planner changed: "
                                                                       "warm_start_ratio = 1.0")
    assert paper_at < variant_at and "eval_planner-warm_start_ratio-1.0.json" in md
    with open(os.path.join(out, "tail3", "summary.json")) as f:
        s = json.load(f)
    v = s["eval_variants"]["eval_planner-warm_start_ratio-1.0.json"]
    assert set(v["metric"]) == {"nominal", "proposal"} and s["eval"]["iqm"] != v["iqm"]
    mtime = os.path.getmtime(path)
    smoke_sweep(out, "--resume", "--eval-planner", "warm_start_ratio=1.0")  # done: not run again
    assert os.path.getmtime(path) == mtime


def test_gap_exclude_part_names_become_each_tasks_indices():
    """--set gap_exclude=prev_disturbance names observation parts; each task gets its own indices of y = [s', r]
    (the tail joints' previous torques, which copy d), and the text is what sweep.json records."""
    from envs import worm
    from lira_jax import sweep

    assert sweep.parse_args(["--set", "gap_exclude=prev_disturbance"]).config.lira_overrides == {"gap_exclude": "prev_disturbance"}
    for task, n in worm.TASK_JOINTS.items():
        got = sweep.task_overrides(task, {"gap_exclude": "prev_disturbance", "rho": 2.0})
        assert got["rho"] == 2.0
        assert got["gap_exclude"] == tuple(range(2 * n + worm.N_HEAD_JOINTS, 3 * n))
        assert len(got["gap_exclude"]) == n - worm.N_HEAD_JOINTS
        assert sweep.gap_exclude_indices(task, "reward,root_vx") == (3 * n + 2, 3 * n + 5)
        assert sweep.gap_exclude_indices(task, "none") == ()


def test_set_overrides_a_field_of_every_condition_and_is_part_of_the_fingerprint(tmp_path):
    """--set lam=0.0 on Nominal: the prior adversary with λ fixed to 0 (the paper's lower bound of ρ: the RNF
    is learned at the nominal noise). The override reaches the agents, is recorded, and a resume with another
    value is refused."""
    from lira_jax.checkpoint import ConfigMismatchError

    out = tmp_path / "set"
    smoke_sweep(out, "--conditions", "nominal", "--set", "lam=0.0", "--no-eval", episodes=1)
    rows = _rows(out)
    assert {r["condition"] for r in rows} == {"nominal"} and all(r["lambda"] == 0.0 for r in rows)
    with open(os.path.join(out, "sweep.json")) as f:
        assert json.load(f)["lira_overrides"] == {"lam": 0.0}
    with pytest.raises(ConfigMismatchError, match="lam"):
        smoke_sweep(out, "--conditions", "nominal", "--set", "lam=0.5", "--resume", "--no-eval",
               episodes=2)




def test_sweep_json_round_trips_and_an_older_record_with_retired_options_reads(tmp_path):
    """sweep.json is the SweepConfig's record; a record written before options were retired reads while they are
    at the values the sweep now behaves as, and is refused with the option named otherwise."""
    from lira_jax import sweep

    cfg = sweep.parse_args(SMOKE_ARGS + ["--out", str(tmp_path), "--seeds", "3", "--set", "rho=2.0",
                                         "--devices", "1"]).config
    rec = json.loads(json.dumps(cfg.record()))
    assert rec["devices"] == 1 and rec["lira_overrides"] == {"rho": 2.0} and "eval_planner" not in rec
    assert sweep.SweepConfig.from_record(rec) == cfg
    old = dict(rec, eval_backend="auto", threads=4, host_wait="spin", rollout="xla", replay_unroll=1, host_slices=1,
               devices="all")
    assert sweep.SweepConfig.from_record(old) == dataclasses.replace(cfg, devices=None)
    for key, value in (("rollout", "pallas"), ("host_slices", 2), ("replay_unroll", 4)):
        with pytest.raises(ValueError, match=f"{key}={value!r}"):
            sweep.SweepConfig.from_record(dict(rec, **{key: value}))
    with pytest.raises(ValueError, match="unknown keys"):
        sweep.SweepConfig.from_record(dict(rec, bogus=1))
    with pytest.raises(ValueError, match="SweepConfig.seed: got -1"):
        dataclasses.replace(cfg, seed=-1)


def test_the_start_block_says_what_will_run(tmp_path):
    from lira_jax import sweep

    cfg = sweep.parse_args(["--preset", "smoke", "--task", "tail2", "--conditions", "nominal,no_rnf",
                            "--out", str(tmp_path / "x")]).config
    text = cfg.describe({"tail2": (2, 2)})
    for needle in ("preset smoke", "tail2", "nominal, no_rnf", "1 seeds, 2 episodes of 16 steps", "2 agents in 2 programs",
                   "native MuJoCo", os.path.abspath(str(tmp_path / "x"))):
        assert needle in text, (needle, text)
    help_text = " ".join(sweep.build_parser().format_help().split())
    assert "paper: 12 seeds, 200 episodes of 500 steps, 1024 candidates" in help_text
    n_options = sum(1 for a in sweep.build_parser()._actions if a.option_strings and a.dest != "help")
    assert n_options <= 24


def test_env_overrides_reach_the_task_and_the_fingerprint(tmp_path, capsys):
    """--env FIELD=VALUE changes an envs.worm.WormConfig field of the task (the disturbance's strength, the observed
    previous disturbance); WormConfig checks it before anything runs; it is part of every group's fingerprint."""
    from lira_jax import sweep

    args = sweep.parse_args(SMOKE_ARGS + ["--out", str(tmp_path), "--env", "tail_torque_ratio=0.25",
                                          "--env", "prev_disturbance=estimate"])
    assert args.config.env_overrides == {"tail_torque_ratio": 0.25, "prev_disturbance": "estimate"}
    g = next(sweep.group_setups(args.config))
    assert g.env.tail_max_torque == pytest.approx(0.25 * g.env.head_max_torque)
    assert g.fingerprint["env"]["tail_torque_ratio"] == 0.25 and g.fingerprint["env"]["prev_disturbance"] == "estimate"
    assert sweep.SweepConfig.from_record(json.loads(json.dumps(args.config.record()))) == args.config
    for bad, needle in ((["--env", "tail_torque_ratio=-1"], "WormConfig.tail_torque_ratio"),
                        (["--env", "task=tail2"], "FIELD one of"), (["--env", "bogus=1"], "FIELD one of")):
        with pytest.raises(SystemExit) as e:
            sweep.parse_args(SMOKE_ARGS + bad)
        assert e.value.code == 2 and needle in capsys.readouterr().err


def test_a_condition_with_readings_shares_the_program_and_the_random_numbers_of_its_base(tmp_path, capsys):
    """proposal@clip+mean is Proposal with the clip and mean readings: one group with plain Proposal (the readings
    are numbers), the same keys (paired seeds: the same initial networks and random streams), its own hypers."""
    import jax

    from lira_jax import lira, sweep

    cfg = sweep.parse_args(SMOKE_ARGS + ["--out", str(tmp_path), "--conditions",
                                         "proposal,proposal@clip,proposal@clip+mean"]).config
    groups = list(sweep.group_setups(cfg))
    assert [g.name for g in groups] == ["main"] and [lab["condition"] for lab in groups[0].labels] == [
        "proposal", "proposal@clip", "proposal@clip+mean"]
    g = groups[0]
    k = jax.random.key_data
    assert (k(g.run_keys[0]) == k(g.run_keys[1])).all() and (k(g.init_keys[0]) == k(g.init_keys[2])).all()
    np.testing.assert_array_equal(np.asarray(g.hypers.clip_bounded), [0.0, 1.0, 1.0])
    assert float(g.hypers.gap_scale[2]) == pytest.approx(1.0 / (g.env.obs_size + 1))
    assert g.fingerprint["lira"]["proposal@clip+mean"]["bounded_repr"] == "clip"
    assert lira.parse_condition("no_rnf@mean") == ("no_rnf", {"gap_reduction": "mean"})
    for bad in ("proposal@", "proposal@tanh", "proposal@clip+clip", "nominal@"):
        with pytest.raises(SystemExit):
            sweep.parse_args(SMOKE_ARGS + ["--conditions", bad])
        assert "readings after '@'" in capsys.readouterr().err
