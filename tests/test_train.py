"""End-to-end tests of the training loop and the sweep (issue 5), on the smoke preset with native MuJoCo.

- the smoke preset end to end: train, checkpoint, evaluate, report;
- resume after an interruption equals an uninterrupted run (bitwise on CPU), including a run killed
  with SIGKILL in the middle;
- every stored transition is replayed exactly once per episode;
- the metrics file stays valid after a kill; a checkpoint of another config is refused.

All runs share one configuration so that the JAX persistent compilation cache (a temporary directory,
also used by the subprocess) compiles each program once.
"""
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EPISODES = 3
SMOKE_ARGS = ["--preset", "smoke", "--conditions", "nominal,proposal", "--no-progress"]
VOLATILE = ("wall_collect_s", "wall_learn_s", "env_steps_per_s", "wall_policy_s", "wall_env_s")


def _sweep(out, *extra, episodes=EPISODES):
    from lira_jax import sweep

    args = sweep.parse_args(SMOKE_ARGS + ["--out", str(out), "--episodes", str(episodes), *extra])
    return sweep.run(sweep.resolve(args), resume=args.resume, progress=False,
                     do_eval=not args.no_eval, do_report=not args.no_report)


def _rows(out):
    from lira_jax.train import read_jsonl

    return [{k: v for k, v in r.items() if k not in VOLATILE}
            for r in read_jsonl(os.path.join(out, "tail3", "main", "metrics.jsonl"))]


def _final_params(out):
    """Parameters and buffers restored from the last checkpoint (as flat numpy arrays)."""
    import orbax.checkpoint as ocp

    mgr = ocp.CheckpointManager(os.path.join(out, "tail3", "main", "checkpoints"),
                                item_names=("state", "buffers", "meta"))
    step = mgr.latest_step()
    restored = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                         buffers=ocp.args.StandardRestore()))
    mgr.close()
    import jax

    return step, [np.asarray(x) for x in jax.tree.leaves((restored["state"], restored["buffers"]))]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    summary = _sweep(out)
    return out, summary


def test_smoke_end_to_end(reference_run):
    out, summary = reference_run
    task = os.path.join(out, "tail3")
    rows = _rows(out)
    agents = 2  # nominal + proposal, 1 seed each
    assert len(rows) == EPISODES * agents
    assert {r["condition"] for r in rows} == {"nominal", "proposal"}
    # every stored transition is replayed exactly once per episode: ceil(16 e / 32) minibatches
    for r in rows:
        assert r["train_steps"] == math.ceil(16 * r["episode"] / 32)
        assert r["nonfinite_steps"] == 0 and r["skipped_steps"] == 0  # LiRAConfig.skip_nonfinite had nothing to do
        assert all(np.isfinite(r[k]) for k in ("score", "l_m", "l_a", "gap", "lambda", "kl"))
    # the host driver splits its collection time into policy and native physics
    from lira_jax.train import read_jsonl
    for r in read_jsonl(os.path.join(task, "main", "metrics.jsonl")):
        assert 0 < r["wall_policy_s"] and 0 < r["wall_env_s"]
        assert r["wall_policy_s"] + r["wall_env_s"] <= r["wall_collect_s"]
    nominal = [r for r in rows if r["condition"] == "nominal"]
    assert all(r["lambda"] == 1.0 and r["dscale"] < 0.2 / 3 * 3 for r in nominal)
    assert all(0 < r["dscale_robust"] < 0.2 / 3 * 3 for r in nominal)
    with open(os.path.join(task, "main", "eval.json")) as f:
        ev = json.load(f)
    assert set(ev["returns"]) == {"nominal", "brownian3", "brownian6"}
    assert np.asarray(ev["returns"]["brownian6"]).shape == (agents, 2)
    md = open(os.path.join(task, "summary.md")).read()
    for needle in ("Test performance", "eq:metric", "Table \"balance\"", "learn_lambda.png", "native physics"):
        assert needle in md
    for fig in ("learn_score.png", "learn_gap.png", "learn_lambda.png", "learn_dscale.png",
                "test_performance.png"):
        assert os.path.getsize(os.path.join(task, fig)) > 1000
    with open(os.path.join(task, "summary.json")) as f:
        s = json.load(f)
    assert set(s["eval"]["metric"]) == {"nominal", "proposal"}
    assert "tail3/main" in summary and summary["tail3/main"]["agents"] == agents


def test_existing_run_needs_resume_and_config_must_match(reference_run):
    from lira_jax.checkpoint import ConfigMismatchError
    from lira_jax.train import RunExistsError

    out, _ = reference_run
    before = open(os.path.join(out, "sweep.json")).read()
    with pytest.raises(RunExistsError, match="--resume"):
        _sweep(out, "--no-eval", "--no-report")
    with pytest.raises(ConfigMismatchError, match="different configuration"):
        _sweep(out, "--resume", "--seed", "7", "--no-eval", "--no-report")
    # a refused invocation leaves the run's record alone (tools such as scripts/slim_run.py read it)
    assert open(os.path.join(out, "sweep.json")).read() == before


def test_resume_equals_uninterrupted(reference_run, tmp_path):
    ref_out, _ = reference_run
    out = tmp_path / "resumed"
    shutil.copytree(ref_out, out)
    main = os.path.join(out, "tail3", "main")
    # "interrupted" after episode 2: the last checkpoint is gone, and the metrics file holds episode 3 of
    # the crashed attempt plus a torn line
    shutil.rmtree(os.path.join(main, "checkpoints", str(EPISODES)))
    from lira_jax.train import append_jsonl
    append_jsonl(os.path.join(main, "metrics.jsonl"), [{"episode": 3, "bogus": True}])
    with open(os.path.join(main, "metrics.jsonl"), "a") as f:
        f.write('{"episode": 3, "torn')
    _sweep(out, "--resume", "--no-eval", "--no-report")
    assert _rows(out) == _rows(ref_out)
    s1, p1 = _final_params(ref_out)
    s2, p2 = _final_params(out)
    assert s1 == s2 == EPISODES
    assert len(p1) == len(p2)
    for a, b in zip(p1, p2):
        np.testing.assert_array_equal(a, b)


def test_extend_a_finished_run(reference_run, tmp_path):
    """--resume with more --episodes continues a finished run (the buffer grows)."""
    ref_out, _ = reference_run
    out = tmp_path / "extended"
    shutil.copytree(ref_out, out)
    _sweep(out, "--resume", "--no-eval", "--no-report", episodes=EPISODES + 1)
    rows = _rows(out)
    assert rows[: 2 * EPISODES] == _rows(ref_out)
    assert [r["episode"] for r in rows[2 * EPISODES:]] == [EPISODES + 1] * 2
    assert all(r["train_steps"] == math.ceil(16 * (EPISODES + 1) / 32) for r in rows[2 * EPISODES:])


def test_an_agent_trains_and_tests_the_same_alone_as_in_its_group(reference_run, tmp_path):
    """Every random number of an agent derives from its own label (task, condition, seed): proposal run
    alone draws the same initial states, planner samples, exploration, disturbances and replay order as in
    the nominal+proposal group, so its numbers agree to float rounding (XLA's arithmetic differs in the last
    bits between batch sizes, and a 3-episode closed loop amplifies that to ~1e-5). Before, the agents'
    keys were split by position in the group, and the same agent alone was a different random run. This is
    what lets a group be split over several programs, hosts or sessions."""
    ref_out, _ = reference_run
    out = tmp_path / "alone"
    _sweep(out, "--conditions", "proposal", "--no-report")
    alone = _rows(out)
    group = [r for r in _rows(ref_out) if r["condition"] == "proposal"]
    assert {r["condition"] for r in alone} == {"proposal"} and len(alone) == len(group) == EPISODES
    for a, g in zip(alone, group):
        assert {k: v for k, v in a.items() if not isinstance(v, float)} == \
            {k: v for k, v in g.items() if not isinstance(v, float) and k != "agent"} | {"agent": 0}
        for k in ("score", "dscale", "loss", "l_m", "l_a", "gap", "lambda", "kl"):
            assert a[k] == pytest.approx(g[k], rel=1e-3, abs=1e-4), (k, a["episode"])
    with open(os.path.join(out, "tail3", "main", "eval.json")) as f, \
            open(os.path.join(ref_out, "tail3", "main", "eval.json")) as g:
        ev_alone, ev_group = json.load(f), json.load(g)
    i = [lab["condition"] for lab in ev_group["labels"]].index("proposal")
    for name, r in ev_alone["returns"].items():
        np.testing.assert_allclose(r, [ev_group["returns"][name][i]], rtol=1e-3, atol=1e-3)


@pytest.mark.slow
def test_kill_then_resume(reference_run, tmp_path):
    """SIGKILL a sweep mid-run: the metrics file parses line by line; --resume completes the run and
    gives the uninterrupted run's numbers."""
    ref_out, _ = reference_run
    out = tmp_path / "killed"
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)  # with the session's compilation cache
    cmd = [sys.executable, "-m", "lira_jax.sweep", *SMOKE_ARGS, "--out", str(out), "--episodes", str(EPISODES),
           "--no-eval", "--no-report"]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    metrics = os.path.join(out, "tail3", "main", "metrics.jsonl")
    ckpt1 = os.path.join(out, "tail3", "main", "checkpoints", "1")
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if os.path.exists(os.path.join(ckpt1, "commit_success.txt")) or (
                os.path.isdir(ckpt1) and not any(n.startswith(".") or "tmp" in n for n in os.listdir(ckpt1))):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the sweep ended before it could be killed: " + proc.stderr.read().decode()[-2000:]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with open(metrics) as f:
        lines = f.read().splitlines()
    assert lines, "nothing was written before the kill"
    for line in lines:
        json.loads(line)  # every line is complete JSON
    _sweep(out, "--resume", "--no-eval", "--no-report")
    assert _rows(out) == _rows(ref_out)
    for a, b in zip(_final_params(ref_out)[1], _final_params(out)[1]):
        np.testing.assert_array_equal(a, b)


def test_tensorboard_scalars(tmp_path):
    pytest.importorskip("tensorboardX")
    out = tmp_path / "tb"
    _sweep(out, "--tensorboard", "--no-eval", "--no-report", episodes=1)
    tb = os.path.join(out, "tail3", "main", "tensorboard")
    events = [f for f in os.listdir(tb) if f.startswith("events.out.tfevents")]
    assert events and os.path.getsize(os.path.join(tb, events[0])) > 200


def test_cli_rejects_bad_arguments_before_compiling(capsys):
    from lira_jax import sweep

    for bad, needle in ((["--task", "tail5"], "--task"), (["--conditions", "nominal,adv"], "unknown adv"),
                        (["--seeds", "0"], "--seeds"), (["--preset", "huge"], "--preset"),
                        (["--backend", "gpu"], "--backend"), (["--conditions", "full,full"], "duplicates"),
                        (["--threads", "0"], "--threads"), (["--set", "bogus=1"], "not a settable"),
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
    args = sweep.parse_args(SMOKE_ARGS + ["--out", str(out), "--episodes", str(EPISODES), "--resume",
                                          "--eval-planner", "warm_start_ratio=0.25"])
    assert args.eval_planner == {}
    # the variant code path with the run's own value (set past the CLI, which drops it): eval.json's returns
    resolved = sweep.resolve(args)
    resolved["eval_planner"] = {"warm_start_ratio": 0.25}
    sweep.run(resolved, resume=True, progress=False, do_report=False)
    with open(os.path.join(main, "eval_planner-warm_start_ratio-0.25.json")) as f:
        same = json.load(f)
    assert same["returns"] == paper["returns"] and same["labels"] == paper["labels"]
    os.remove(os.path.join(main, "eval_planner-warm_start_ratio-0.25.json"))
    _sweep(out, "--resume", "--eval-planner", "warm_start_ratio=1.0")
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
    _sweep(out, "--resume", "--eval-planner", "warm_start_ratio=1.0")  # done: not run again
    assert os.path.getmtime(path) == mtime


def test_gap_exclude_part_names_become_each_tasks_indices():
    """--set gap_exclude=prev_disturbance names observation parts; each task gets its own indices of y = [s', r]
    (the tail joints' previous torques, which copy d), and the text is what sweep.json records."""
    from envs import worm
    from lira_jax import sweep

    assert sweep.parse_args(["--set", "gap_exclude=prev_disturbance"]).overrides == {"gap_exclude": "prev_disturbance"}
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
    _sweep(out, "--conditions", "nominal", "--set", "lam=0.0", "--no-eval", "--no-report", episodes=1)
    rows = _rows(out)
    assert {r["condition"] for r in rows} == {"nominal"} and all(r["lambda"] == 0.0 for r in rows)
    with open(os.path.join(out, "sweep.json")) as f:
        assert json.load(f)["lira_overrides"] == {"lam": 0.0}
    with pytest.raises(ConfigMismatchError, match="lam"):
        _sweep(out, "--conditions", "nominal", "--set", "lam=0.5", "--resume", "--no-eval", "--no-report",
               episodes=2)


def test_time_limit_checkpoints_and_resumes(reference_run, tmp_path):
    """--time-limit stops after the running episode with a checkpoint (exit code 3); --resume finishes it."""
    from lira_jax import sweep

    ref_out, _ = reference_run
    out = tmp_path / "limited"
    argv = SMOKE_ARGS + ["--out", str(out), "--episodes", str(EPISODES), "--no-eval", "--no-report",
                         "--time-limit", "1e-6"]
    with pytest.raises(SystemExit) as e:
        sweep.main(argv)
    assert e.value.code == 3
    assert len(_rows(out)) == 2  # one episode of two agents, then the stop
    assert _final_params(out)[0] == 1
    _sweep(out, "--resume", "--no-eval", "--no-report")
    assert _rows(out) == _rows(ref_out)
    inv = [json.loads(l) for l in open(os.path.join(out, "tail3", "main", "invocations.jsonl"))]
    assert len(inv) == 2 and all(r["wall_s"] > 0 for r in inv)
    import jax  # each invocation names the host and software its wall time came from

    assert all(r["machine"]["jax"] == jax.__version__ and r["machine"]["cpu_count"] == os.cpu_count()
               and r["machine"]["host"] and r["machine"]["cpu"] for r in inv)


def test_machine_info_names_the_xla_runtime_options(monkeypatch):
    """XLA_FLAGS (e.g. CUDA-graph options) changes a wall time, not a result: the record of a run names them."""
    from lira_jax import train

    for flags in ("--xla_gpu_graph_min_graph_size=1", None):
        train._machine_info.cache_clear()
        if flags is None:
            monkeypatch.delenv("XLA_FLAGS", raising=False)
        else:
            monkeypatch.setenv("XLA_FLAGS", flags)
        info = train.machine_info()
        assert info.get("xla_flags") == flags and info["jax"]
    train._machine_info.cache_clear()


def test_eval_reserve_defers_the_evaluation_to_resume(reference_run, tmp_path):
    """With too little time left for --eval-reserve the finished run stops (exit 3) before evaluating;
    --resume then evaluates without training again, and the results equal the uninterrupted run's."""
    from lira_jax import sweep

    ref_out, _ = reference_run
    out = tmp_path / "reserve"
    argv = SMOKE_ARGS + ["--out", str(out), "--episodes", str(EPISODES), "--time-limit", "3600",
                         "--eval-reserve", "7200"]
    with pytest.raises(SystemExit) as e:
        sweep.main(argv)
    assert e.value.code == 3
    main = os.path.join(out, "tail3", "main")
    assert len(_rows(out)) == EPISODES * 2 and not os.path.exists(os.path.join(main, "eval.json"))
    _sweep(out, "--resume")
    assert _rows(out) == _rows(ref_out)
    with open(os.path.join(main, "eval.json")) as f, \
            open(os.path.join(ref_out, "tail3", "main", "eval.json")) as g:
        assert json.load(f)["returns"] == json.load(g)["returns"]
    with pytest.raises(SystemExit) as e:
        sweep.parse_args(SMOKE_ARGS + ["--eval-reserve", "-1"])
    assert e.value.code == 2


def test_an_evaluation_only_copy_evaluates_like_the_full_run_and_refuses_to_train(reference_run, tmp_path, capsys):
    """scripts/slim_run.py: the copy drops the buffers and optimizer states; --resume on it evaluates and
    reports without training, with the full run's test returns; asking it for more episodes is refused."""
    ref_out, _ = reference_run
    out = tmp_path / "slim"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "slim_run.py"), str(ref_out), str(out),
                        "--tar", str(tmp_path / "slim.txz")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    import tarfile

    with tarfile.open(tmp_path / "slim.txz", "r:xz") as t:  # xz, by the name; holds the copy
        assert f"./tail3/main/checkpoints/{EPISODES}/state/_METADATA" in t.getnames()
    bad = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "slim_run.py"), str(ref_out),
                          str(tmp_path / "unused"), "--tar", str(tmp_path / "slim.zip")], capture_output=True, text=True)
    assert bad.returncode == 2 and "must end in one of .tgz" in bad.stderr, bad.stderr
    ck = os.path.join(out, "tail3", "main", "checkpoints", str(EPISODES))
    assert os.path.isdir(os.path.join(ck, "state")) and not os.path.exists(os.path.join(ck, "buffers"))
    main = os.path.join(out, "tail3", "main")
    os.remove(os.path.join(main, "eval.json"))
    _sweep(out, "--resume")
    assert _rows(out) == _rows(ref_out)
    with open(os.path.join(main, "eval.json")) as f, \
            open(os.path.join(ref_out, "tail3", "main", "eval.json")) as g:
        assert json.load(f)["returns"] == json.load(g)["returns"]
    assert os.path.exists(os.path.join(out, "tail3", "summary.md"))
    from lira_jax import sweep

    with pytest.raises(SystemExit) as e:  # a clear error and exit code 2, not a traceback
        sweep.main(SMOKE_ARGS + ["--out", str(out), "--episodes", str(EPISODES + 1), "--resume", "--no-eval",
                                 "--no-report"])
    assert e.value.code == 2
    assert "is evaluation-only" in capsys.readouterr().err


@pytest.mark.parametrize("rel, ok", [(1e-9, True), (1e-3, False)])
def test_a_run_resumes_with_its_own_normalization_across_machines(reference_run, tmp_path, monkeypatch,
                                                                 rel, ok):
    """The normalization statistics come from a MuJoCo simulation whose last digits differ between CPUs: another
    machine's values (here: ours × (1 + 1e-9)) resume the run with the checkpoint's values; values 1e-3 apart are
    refused with the differences."""
    import envs.worm as worm
    from lira_jax import sweep
    from lira_jax.checkpoint import ConfigMismatchError

    ref_out, _ = reference_run
    out = tmp_path / "moved"
    shutil.copytree(ref_out, out)
    mine = worm.normalization
    monkeypatch.setattr(worm, "normalization",
                        lambda task: {k: tuple(x * (1 + rel) for x in v) for k, v in mine(task).items()})
    if not ok:
        with pytest.raises(ConfigMismatchError, match="input_scale"):
            _sweep(out, "--resume", "--no-eval", "--no-report")
        return
    _sweep(out, "--resume", "--no-eval", "--no-report")
    assert _rows(out) == _rows(ref_out)
    args = sweep.parse_args(SMOKE_ARGS + ["--out", str(out)])
    g = next(sweep.group_setups(sweep.resolve(args)))
    assert tuple(g.fingerprint["lira"]["proposal"]["input_scale"]) == tuple(mine("tail3")["input_scale"])


def test_report_merges_hosts_seed_ranges(tmp_path):
    """Two hosts' outputs (different --seed-offset) below one directory are merged by the report."""
    from lira_jax import report
    from lira_jax.train import append_jsonl, write_json_atomic

    rng = np.random.default_rng(0)
    for host, seeds in (("host0", (0, 1, 2)), ("host1", (3, 4, 5))):
        g = tmp_path / host / "tail3" / "main"
        g.mkdir(parents=True)
        rows, labels = [], []
        for c in ("nominal", "proposal"):
            for sd in seeds:
                labels.append({"task": "tail3", "condition": c, "seed": sd})
                for ep in (1, 2):
                    rows.append({"task": "tail3", "condition": c, "seed": sd, "agent": len(labels) - 1,
                                 "episode": ep, "score": float(rng.normal()), "gap": 1.0, "lambda": 0.5,
                                 "dscale": 0.1, "l_m": 0.0, "l_a": 0.0, "gamma": 0.0, "kl": 0.0})
        append_jsonl(str(g / "metrics.jsonl"), rows)
        ret = {n: rng.normal(size=(len(labels), 4)).tolist() for n in ("nominal", "brownian3", "brownian6")}
        write_json_atomic(str(g / "eval.json"), {"labels": labels, "returns": ret})
    report.write_summary(str(tmp_path))
    s = json.load(open(tmp_path / "summary.json"))
    assert len(s["eval"]["iqm"]["proposal"]["nominal"]) == 6  # 3 seeds from each host
    md = open(tmp_path / "summary.md").read()
    assert "| proposal | 6 | 2 |" in md


def test_a_one_seed_summary_prints_means_without_a_spread(tmp_path):
    """With one seed there is no spread over seeds: the score and λ cells hold the mean alone (they read
    "± 0.0" and "± nan" before)."""
    from lira_jax import report
    from lira_jax.train import append_jsonl

    g = tmp_path / "main"
    g.mkdir()
    append_jsonl(str(g / "metrics.jsonl"), [
        {"task": "tail4", "condition": "proposal", "seed": 0, "agent": 0, "episode": ep, "score": 10.0 * ep,
         "gap": 2.0, "lambda": 0.9, "dscale": 0.1, "l_m": 0.0, "l_a": 0.0, "gamma": 0.0, "kl": 0.0}
        for ep in (1, 2, 3)])
    report.write_summary(str(tmp_path))
    md = open(tmp_path / "summary.md").read()
    assert "| proposal | 1 | 3 | 30.0 | 0.900 | 2.00 |" in md
    assert "| proposal | 0.900 | 0.000 |" in md
    assert "nan" not in md and "± 0.0" not in md


def test_a_diverged_seed_is_named_and_left_out_of_the_curves_and_lambda_from_its_first_nan(tmp_path):
    """A seed whose training went NaN (e.g. a run with skip_nonfinite=False) does not stop the report: the summary
    names it and the episode it diverged in, and its later rows (even a finite score) leave the seed means."""
    from lira_jax import report
    from lira_jax.train import append_jsonl

    g = tmp_path / "main"
    g.mkdir()
    nan = float("nan")
    rows = [{"task": "tail3", "condition": "no_hrg", "seed": sd, "agent": sd, "episode": ep,
             "score": (0.0 if sd == 1 and ep >= 8 else 100.0), "gap": 2.0,
             "lambda": (nan if sd == 1 and ep >= 9 else 0.9), "dscale": 0.1, "loss": (nan if sd == 1 and ep >= 8
                                                                                      else -1.0),
             "l_m": 0.0, "l_a": 0.0, "gamma": 0.0, "kl": 0.0} for sd in (0, 1, 2) for ep in range(1, 11)]
    append_jsonl(str(g / "metrics.jsonl"), rows)
    assert report.nonfinite_seeds(rows) == {"no_hrg": {1: 8}}
    lam = report.lambda_table(rows)["no_hrg"]
    assert lam["diverged"] == 1 and lam["mean"] == pytest.approx(0.9)
    x, m, _ = report.curves(rows)["no_hrg"]["score"]
    np.testing.assert_array_equal(m, 100.0)  # seed 1's score 0 from episode 8 on is left out
    report.write_summary(str(tmp_path))
    md = open(tmp_path / "summary.md").read()
    assert "- no_hrg: seed 1 from episode 8" in md and "| no_hrg | 3 | 10 | 100.0 ± 0.0 | 0.900 | 2.00 |" in md


def test_episode_stats_robust_scale_follows_the_core_and_std_the_tails():
    """5 % of the disturbances at the box bound lift the standard deviation to ≈ 0.23 while the robust scale
    stays at the core's σ = 0.067."""
    from lira_jax.train import Rollout, episode_stats

    rng = np.random.default_rng(0)
    t, a, k = 2000, 2, 3
    d = rng.normal(0.0, 0.2 / 3, (t, a, k))
    d[:, 1][rng.random((t, k)) < 0.05] = 1.0  # agent 1: 5 % at the bound
    ro = Rollout(obs=np.zeros((t + 1, a, 1)), action=np.zeros((t, a, 1)), disturbance=d, reward=np.ones((t, a)))
    st = episode_stats(ro)
    np.testing.assert_allclose(st["score"], [t, t])
    np.testing.assert_allclose(st["dscale_robust"], [0.2 / 3, 0.2 / 3], rtol=0.08)
    assert abs(st["dscale"][0] - 0.2 / 3) < 0.005 and st["dscale"][1] > 0.2


def test_host_driver_spin_wait_gives_the_same_episode_and_bad_modes_are_refused():
    """The host driver's ``wait="spin"`` (poll the action instead of sleeping in ``device_get``) changes only
    when the loop wakes, not what it computes."""
    import jax
    import jax.numpy as jnp

    import envs.worm as worm
    from lira_jax import train

    env = worm.make("tail3", "mujoco", nthread=1)
    w = jnp.asarray(np.random.default_rng(0).normal(size=(env.obs_size, env.action_size + env.disturbance_size)),
                    jnp.float32) / 5

    @jax.jit
    def step_fn(carry, obs, keys, t):
        y = jnp.tanh(obs @ w) + 0.1 * jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, t), (7,)))(keys)
        return carry + 1, y[:, :env.action_size], 0.3 * y[:, env.action_size:]

    keys = jax.random.split(jax.random.key(3), 2)
    outs = {m: train.rollout_host(env, step_fn, jnp.int32(0), keys, (2,), 20, wait=m)
            for m in ("block", "spin", "auto")}
    for m in ("spin", "auto"):
        assert int(outs[m][0]) == 20
        for x, y in zip(outs["block"][1][:4], outs[m][1][:4]):
            np.testing.assert_array_equal(x, y)
    assert np.abs(outs["block"][1].action).max() > 0.1  # the policy did act
    with pytest.raises(ValueError, match="wait='sleep'; allowed"):
        train.rollout_host(env, step_fn, jnp.int32(0), keys, (2,), 2, wait="sleep")
    with pytest.raises(ValueError, match="host_wait: got 'x'; allowed"):
        train.TrainConfig(host_wait="x")


def test_host_driver_slices_of_a_two_axis_batch_with_test_disturbances():
    """``rollout_host(..., slices=N)`` on an [agents, episodes] batch with given disturbances (the evaluator's
    shape): each call sees its slice of agents, every slice is stepped at every control step, and the episode and
    the carry equal one slice's bit for bit; no step, no call."""
    import jax
    import jax.numpy as jnp

    import envs.worm as worm
    from lira_jax import train

    env = worm.make("tail3", "mujoco", nthread=1)
    w = jnp.asarray(np.random.default_rng(1).normal(size=(env.obs_size, env.action_size)), jnp.float32) / 5
    shapes = []

    @jax.jit
    def policy(carry, obs, keys, t):
        noise = jax.vmap(jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, t), (env.action_size,))))(keys)
        return carry + obs.sum(axis=(1, 2)), jnp.tanh(obs @ w) + 0.1 * noise, jnp.zeros(obs.shape[:2] + (4,))

    def step_fn(carry, obs, keys, t):
        shapes.append(obs.shape[:2])
        return policy(carry, obs, keys, t)

    a, e, steps = 4, 3, 6
    keys = jax.random.split(jax.random.key(5), a * e).reshape(a, e)
    dist = np.random.default_rng(2).uniform(-1, 1, (a * e, steps, env.disturbance_size)).astype(np.float32)
    outs = {}
    for n in (1, 2, 4):
        shapes.clear()
        outs[n] = train.rollout_host(env, step_fn, jnp.zeros(a), keys, (a, e), steps, disturbances=dist, slices=n)
        assert shapes == [(a // n, e)] * (n * steps)
    for n in (2, 4):
        np.testing.assert_array_equal(outs[1][0], outs[n][0])
        for x, y in zip(outs[1][1][:4], outs[n][1][:4]):
            np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(outs[1][1].disturbance, np.swapaxes(dist, 0, 1))  # the given d were applied
    assert np.abs(outs[1][1].action).max() > 0.05
    shapes.clear()
    carry, ro = train.rollout_host(env, step_fn, jnp.ones(a), keys, (a, e), 0, slices=2)
    assert shapes == [] and np.all(np.asarray(carry) == 1) and ro.obs.shape == (1, a * e, env.obs_size)


def test_replay_unroll_gives_the_same_learning_and_is_part_of_the_fingerprint(tmp_path):
    """``--replay-unroll`` (lax.scan unroll of the replay) runs the same minibatch steps in the same order:
    three episodes of collection and replay (chunks of 4 minibatches, not a multiple of 3) give the same
    parameters and metrics up to float32 rounding (the unrolled program is compiled, and so rounded, differently:
    last-bit differences on a CPU). So it is recorded in the fingerprint; bad values are refused."""
    import jax

    from lira_jax import sweep, train

    out = {}
    for u in (1, 3):
        resolved = sweep.resolve(sweep.parse_args(SMOKE_ARGS + ["--out", str(tmp_path / f"u{u}"),
                                                                "--episodes", "3", "--replay-unroll", str(u)]))
        setup = next(sweep.group_setups(resolved))
        assert setup.trainer.config.replay_unroll == u
        state = setup.trainer.init(setup.init_keys, setup.hypers)
        steps = 0
        for ep in range(3):  # 16, 32, 48 stored rows: 1, 1, 2 minibatches of 32
            keys = train._fold_in(setup.run_keys, ep)
            state, _ = setup.trainer.collect(state, keys)
            state, metrics = setup.trainer.learn(state, keys)
            steps += metrics["train_steps"]
        out[u] = (setup.fingerprint, [np.asarray(x) for x in jax.tree.leaves(state.agents.lira)], metrics)
    assert out[1][0]["train"]["replay_unroll"] == 1 and out[3][0]["train"]["replay_unroll"] == 3
    for x, y in zip(out[1][1], out[3][1]):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    for k in out[1][2]:
        np.testing.assert_allclose(out[1][2][k], out[3][2][k], rtol=1e-5, atol=1e-7)
    assert np.all(steps == 4) and np.all(out[3][2]["train_steps"] == 2)
    with pytest.raises(ValueError, match="replay_unroll: got 0; allowed"):
        train.TrainConfig(replay_unroll=0)
    with pytest.raises(SystemExit) as e:
        sweep.parse_args(["--replay-unroll", "0"])
    assert e.value.code == 2


def test_host_slices_collect_and_learn_the_same_and_bad_values_are_refused(tmp_path, capsys, monkeypatch):
    """``--host-slices 2`` (the agents in two slices whose control steps alternate, so that one slice's physics
    overlaps the device's planning of the other) computes exactly what one slice does on a CPU: the same episode,
    bit for bit, and after learning from it the same agents and buffers. It is part of the fingerprint (a GPU may
    round the half-size batch differently); values that cannot slice the group are refused before compiling."""
    import jax

    from lira_jax import sweep, train

    seen = []  # the slices the trainer's collection asked the driver for
    real = train.rollout_host

    def recording(*args, **kwargs):
        seen.append(kwargs.get("slices", 1))
        return real(*args, **kwargs)

    monkeypatch.setattr(train, "rollout_host", recording)
    out = {}
    for n in (1, 2):
        resolved = sweep.resolve(sweep.parse_args(SMOKE_ARGS + ["--out", str(tmp_path / f"s{n}"), "--seeds", "2",
                                                                "--host-slices", str(n)]))
        setup = next(sweep.group_setups(resolved))
        assert setup.trainer.config.host_slices == n and len(setup.labels) == 4
        state = setup.trainer.init(setup.init_keys, setup.hypers)
        keys = train._fold_in(setup.run_keys, 0)
        state, ro = setup.trainer.collect(state, keys)
        state, metrics = setup.trainer.learn(state, keys)
        out[n] = (setup.fingerprint, ro, [np.asarray(x) for x in jax.tree.leaves(state)], metrics)
    assert seen == [1, 2]
    assert out[1][0]["train"]["host_slices"] == 1 and out[2][0]["train"]["host_slices"] == 2
    for x, y in zip(out[1][1][:4], out[2][1][:4]):
        np.testing.assert_array_equal(x, y)
    assert np.abs(out[1][1].action).max() > 0.05 and out[2][1].policy_s > 0 and out[2][1].env_s > 0
    assert len(out[1][2]) == len(out[2][2])
    for x, y in zip(out[1][2], out[2][2]):
        np.testing.assert_array_equal(x, y)
    for k in out[1][3]:
        np.testing.assert_array_equal(out[1][3][k], out[2][3][k])
    for bad, needle in ((["--host-slices", "0"], "--host-slices 0: must be"),
                        (["--host-slices", "3"], "must divide --seeds 2"),
                        (["--host-slices", "2", "--backend", "mjx"], "native-MuJoCo driver"),
                        (["--host-slices", "2", "--devices", "2"], "slices run on one device")):
        with pytest.raises(SystemExit) as e:
            sweep.parse_args(SMOKE_ARGS + ["--seeds", "2"] + bad)
        assert e.value.code == 2 and needle in capsys.readouterr().err
    with pytest.raises(ValueError, match="slices=3 does not divide the 2 agents"):
        train.rollout_host(None, None, None, jax.random.split(jax.random.key(0), 2), (2,), 1, slices=3)
    with pytest.raises(ValueError, match="host_slices: got 0; allowed"):
        train.TrainConfig(host_slices=0)


def test_explore_diagnosis_repeats_the_runs_test_and_switches_one_thing_at_a_time(reference_run):
    """scripts/explore_diagnosis.py: with exploration off and the nominal test noise it replays the run's own test
    episodes (eval.json's nominal returns); exploration changes the executed actions and the adversary mode
    applies the adversary's d instead of the test noise."""
    import importlib.util

    out, _ = reference_run
    spec = importlib.util.spec_from_file_location("explore_diagnosis",
                                                  os.path.join(ROOT, "scripts", "explore_diagnosis.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.diagnose(str(out), None, None, trials=2)
    assert res["episode"] == EPISODES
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
    import importlib.util

    spec = importlib.util.spec_from_file_location("explore_diagnosis",
                                                  os.path.join(ROOT, "scripts", "explore_diagnosis.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ap = argparse.ArgumentParser()
    assert mod._planner_overrides(ap, ["warm_start_ratio=1", "iterations=8", "accelerate=false"]) == {
        "warm_start_ratio": 1.0, "iterations": 8, "accelerate": False}
    assert type(mod._planner_overrides(ap, ["warm_start_ratio=1"])["warm_start_ratio"]) is float
    for bad in ("warm_start_ratio=2", "no_such_field=1", "iterations=x", "warm_start_ratio"):
        with pytest.raises(SystemExit) as e:
            mod._planner_overrides(ap, [bad])
        assert e.value.code == 2
