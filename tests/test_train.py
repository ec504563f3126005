"""The training loop (lira_jax.train, lira_jax.rollout) end to end on the smoke preset with native MuJoCo.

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

from conftest import ROOT, SMOKE_ARGS, SMOKE_EPISODES, smoke_sweep

VOLATILE = ("wall_collect_s", "wall_learn_s", "env_steps_per_s", "wall_policy_s", "wall_env_s")


def _rows(out):
    from lira_jax.runio import read_jsonl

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


def test_smoke_end_to_end(reference_run):
    out, summary = reference_run
    task = os.path.join(out, "tail3")
    rows = _rows(out)
    agents = 2  # nominal + proposal, 1 seed each
    assert len(rows) == SMOKE_EPISODES * agents
    assert {r["condition"] for r in rows} == {"nominal", "proposal"}
    # every stored transition is replayed exactly once per episode: ceil(16 e / 32) minibatches
    for r in rows:
        assert r["train_steps"] == math.ceil(16 * r["episode"] / 32)
        assert r["nonfinite_steps"] == 0 and r["skipped_steps"] == 0  # LiRAConfig.skip_nonfinite had nothing to do
        assert all(np.isfinite(r[k]) for k in ("score", "l_m", "l_a", "gap", "lambda", "kl"))
    # the host driver splits its collection time into policy and native physics
    from lira_jax.runio import read_jsonl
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
    from lira_jax.runio import RunExistsError

    out, _ = reference_run
    before = open(os.path.join(out, "sweep.json")).read()
    with pytest.raises(RunExistsError, match="--resume"):
        smoke_sweep(out, "--no-eval")
    with pytest.raises(ConfigMismatchError, match="different configuration"):
        smoke_sweep(out, "--resume", "--seed", "7", "--no-eval")
    # a refused invocation leaves the run's record alone
    assert open(os.path.join(out, "sweep.json")).read() == before


def test_resume_equals_uninterrupted(reference_run, tmp_path):
    ref_out, _ = reference_run
    out = tmp_path / "resumed"
    shutil.copytree(ref_out, out)
    main = os.path.join(out, "tail3", "main")
    # "interrupted" after episode 2: the last checkpoint is gone, and the metrics file holds episode 3 of
    # the crashed attempt plus a torn line
    shutil.rmtree(os.path.join(main, "checkpoints", str(SMOKE_EPISODES)))
    from lira_jax.runio import append_jsonl
    append_jsonl(os.path.join(main, "metrics.jsonl"), [{"episode": 3, "bogus": True}])
    with open(os.path.join(main, "metrics.jsonl"), "a") as f:
        f.write('{"episode": 3, "torn')
    smoke_sweep(out, "--resume", "--no-eval")
    assert _rows(out) == _rows(ref_out)
    s1, p1 = _final_params(ref_out)
    s2, p2 = _final_params(out)
    assert s1 == s2 == SMOKE_EPISODES
    assert len(p1) == len(p2)
    for a, b in zip(p1, p2):
        np.testing.assert_array_equal(a, b)


def test_extend_a_finished_run(reference_run, tmp_path):
    """--resume with more --episodes continues a finished run (the buffer grows)."""
    ref_out, _ = reference_run
    out = tmp_path / "extended"
    shutil.copytree(ref_out, out)
    smoke_sweep(out, "--resume", "--no-eval", episodes=SMOKE_EPISODES + 1)
    rows = _rows(out)
    assert rows[: 2 * SMOKE_EPISODES] == _rows(ref_out)
    assert [r["episode"] for r in rows[2 * SMOKE_EPISODES:]] == [SMOKE_EPISODES + 1] * 2
    assert all(r["train_steps"] == math.ceil(16 * (SMOKE_EPISODES + 1) / 32) for r in rows[2 * SMOKE_EPISODES:])


def test_an_agent_trains_and_tests_the_same_alone_as_in_its_group(reference_run, tmp_path):
    """Every random number of an agent derives from its own label (task, condition, seed): proposal run
    alone draws the same initial states, planner samples, exploration, disturbances and replay order as in
    the nominal+proposal group, so its numbers agree to float rounding (XLA's arithmetic differs in the last
    bits between batch sizes, and a 3-episode closed loop amplifies that to ~1e-5). Before, the agents'
    keys were split by position in the group, and the same agent alone was a different random run. This is
    what lets a group be split over several programs, hosts or sessions."""
    ref_out, _ = reference_run
    out = tmp_path / "alone"
    smoke_sweep(out, "--conditions", "proposal")
    alone = _rows(out)
    group = [r for r in _rows(ref_out) if r["condition"] == "proposal"]
    assert {r["condition"] for r in alone} == {"proposal"} and len(alone) == len(group) == SMOKE_EPISODES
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
    cmd = [sys.executable, "-m", "lira_jax.sweep", *SMOKE_ARGS, "--out", str(out), "--episodes", str(SMOKE_EPISODES),
           "--no-eval"]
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
    smoke_sweep(out, "--resume", "--no-eval")
    assert _rows(out) == _rows(ref_out)
    for a, b in zip(_final_params(ref_out)[1], _final_params(out)[1]):
        np.testing.assert_array_equal(a, b)


def test_tensorboard_scalars(tmp_path):
    pytest.importorskip("tensorboardX")
    out = tmp_path / "tb"
    smoke_sweep(out, "--tensorboard", "--no-eval", episodes=1)
    tb = os.path.join(out, "tail3", "main", "tensorboard")
    events = [f for f in os.listdir(tb) if f.startswith("events.out.tfevents")]
    assert events and os.path.getsize(os.path.join(tb, events[0])) > 200


def test_time_limit_checkpoints_and_resumes(reference_run, tmp_path):
    """--time-limit stops after the running episode with a checkpoint (exit code 3); --resume finishes it."""
    from lira_jax import sweep

    ref_out, _ = reference_run
    out = tmp_path / "limited"
    argv = SMOKE_ARGS + ["--out", str(out), "--episodes", str(SMOKE_EPISODES), "--no-eval",
                         "--time-limit", "1e-6"]
    with pytest.raises(SystemExit) as e:
        sweep.main(argv)
    assert e.value.code == 3
    assert len(_rows(out)) == 2  # one episode of two agents, then the stop
    assert _final_params(out)[0] == 1
    smoke_sweep(out, "--resume", "--no-eval")
    assert _rows(out) == _rows(ref_out)
    inv = [json.loads(l) for l in open(os.path.join(out, "tail3", "main", "invocations.jsonl"))]
    assert len(inv) == 2 and all(r["wall_s"] > 0 for r in inv)
    import jax  # each invocation names the host and software its wall time came from

    assert all(r["machine"]["jax"] == jax.__version__ and r["machine"]["cpu_count"] == os.cpu_count()
               and r["machine"]["host"] and r["machine"]["cpu"] for r in inv)


def test_eval_reserve_defers_the_evaluation_to_resume(reference_run, tmp_path):
    """With too little time left for --eval-reserve the finished run stops (exit 3) before evaluating;
    --resume then evaluates without training again, and the results equal the uninterrupted run's."""
    from lira_jax import sweep

    ref_out, _ = reference_run
    out = tmp_path / "reserve"
    argv = SMOKE_ARGS + ["--out", str(out), "--episodes", str(SMOKE_EPISODES), "--time-limit", "3600",
                         "--eval-reserve", "7200"]
    with pytest.raises(SystemExit) as e:
        sweep.main(argv)
    assert e.value.code == 3
    main = os.path.join(out, "tail3", "main")
    assert len(_rows(out)) == SMOKE_EPISODES * 2 and not os.path.exists(os.path.join(main, "eval.json"))
    smoke_sweep(out, "--resume")
    assert _rows(out) == _rows(ref_out)
    with open(os.path.join(main, "eval.json")) as f, \
            open(os.path.join(ref_out, "tail3", "main", "eval.json")) as g:
        assert json.load(f)["returns"] == json.load(g)["returns"]
    with pytest.raises(SystemExit) as e:
        sweep.parse_args(SMOKE_ARGS + ["--eval-reserve", "-1"])
    assert e.value.code == 2


def test_an_evaluation_only_copy_evaluates_like_the_full_run_and_refuses_to_train(reference_run, tmp_path, capsys):
    """checkpoint.slim_run: the copy drops the buffers and optimizer states; --resume on it evaluates and reports
    without training, with the full run's test returns; asking it for more episodes is refused."""
    from lira_jax import checkpoint

    ref_out, _ = reference_run
    out = tmp_path / "slim"
    assert checkpoint.slim_run(str(ref_out), str(out)) == [(os.path.join("tail3", "main"), SMOKE_EPISODES)]
    with pytest.raises(FileExistsError, match="not empty"):
        checkpoint.slim_run(str(ref_out), str(out))
    ck = os.path.join(out, "tail3", "main", "checkpoints", str(SMOKE_EPISODES))
    assert os.path.isdir(os.path.join(ck, "state")) and not os.path.exists(os.path.join(ck, "buffers"))
    main = os.path.join(out, "tail3", "main")
    os.remove(os.path.join(main, "eval.json"))
    smoke_sweep(out, "--resume", report=True)
    assert _rows(out) == _rows(ref_out)
    with open(os.path.join(main, "eval.json")) as f, \
            open(os.path.join(ref_out, "tail3", "main", "eval.json")) as g:
        assert json.load(f)["returns"] == json.load(g)["returns"]
    assert os.path.exists(os.path.join(out, "tail3", "summary.md"))
    from lira_jax import sweep

    with pytest.raises(SystemExit) as e:  # a clear error and exit code 2, not a traceback
        sweep.main(SMOKE_ARGS + ["--out", str(out), "--episodes", str(SMOKE_EPISODES + 1), "--resume", "--no-eval"])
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
            smoke_sweep(out, "--resume", "--no-eval")
        return
    smoke_sweep(out, "--resume", "--no-eval")
    assert _rows(out) == _rows(ref_out)
    args = sweep.parse_args(SMOKE_ARGS + ["--out", str(out)])
    g = next(sweep.group_setups(args.config))
    assert tuple(g.fingerprint["lira"]["proposal"]["input_scale"]) == tuple(mine("tail3")["input_scale"])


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


def test_host_driver_on_a_two_axis_batch_with_test_disturbances():
    """``rollout_host`` on an [agents, episodes] batch with given disturbances (the evaluator's shape): the policy
    sees the whole batch at every step, the given d are the ones applied, and no step means no call."""
    import jax
    import jax.numpy as jnp

    import envs.worm as worm
    from lira_jax import rollout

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
    carry, ro = rollout.rollout_host(env, step_fn, jnp.zeros(a), keys, (a, e), steps, disturbances=dist)
    assert shapes == [(a, e)] * steps
    np.testing.assert_array_equal(ro.disturbance, np.swapaxes(dist, 0, 1))  # the given d were applied
    assert np.abs(ro.action).max() > 0.05 and np.all(np.asarray(carry) != 0)
    shapes.clear()
    carry, ro = rollout.rollout_host(env, step_fn, jnp.ones(a), keys, (a, e), 0)
    assert shapes == [] and np.all(np.asarray(carry) == 1) and ro.obs.shape == (1, a * e, env.obs_size)
    with pytest.raises(ValueError, match="one key per episode"):
        rollout.rollout_host(env, step_fn, jnp.ones(a), keys[:, :2], (a, e), 1)


def test_a_checkpoint_from_before_a_hyperparameter_existed_takes_its_value_from_the_run():
    """Restoring fills hyperparameter leaves the saved state lacks (added to LiRAHyper since) from the fresh state,
    whose config the fingerprint matched at their defaults; nothing else is filled."""
    from lira_jax.checkpoint import _with_new_hypers

    like = {"lira": {"hyper": {"rho": 1.5, "clip_bounded": 0.0}, "params": {"w": 1}}, "planner": {"m": 0}}
    saved = {"lira": {"hyper": {"rho": 2.0}, "params": {"w": 3}}, "planner": {"m": 5}}
    assert _with_new_hypers(like, saved) == {"lira": {"hyper": {"rho": 2.0, "clip_bounded": 0.0}, "params": {"w": 3}},
                                             "planner": {"m": 5}}
    assert _with_new_hypers(like, {"lira": {"params": {}}}) == {"lira": {"params": {}}}  # no other key appears
