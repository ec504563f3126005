"""Tests of lira_jax.quadruped.host and its CLI against the simulated robot (envs.quadruped_sim) over UDP
on 127.0.0.1: lock-step episodes with learning in between (the stored data, the replay, the metrics),
resume after an interruption = an uninterrupted run, a checkpoint of another configuration refused,
fault injection (loss, delay spikes, duplicates, reordering, garbage, wrong tokens, a foreign sender, a
robot restart mid-episode), the CLI's exit codes, Ctrl-C (ESTOP, checkpoint, exit 130, --resume), and
that nothing in the host loop imports torch.

Tiny sizes (16 candidates, H = 6, K = 2, episodes of 12 steps, minibatches of 8) keep the compiles small;
all in-process runs share one HostLoop (one compile of each program) and the JAX persistent compilation
cache (a temporary directory) serves the CLI subprocesses, whose flags give the same programs.
"""
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EPISODES, LENGTH = 3, 12
TINY = dict(num_candidates=16, horizon=6, iterations=2, batch_size=8, buffer_capacity=512, replay_chunk=4)
CLI_TINY = ["--candidates", "16", "--horizon", "6", "--iterations", "2", "--batch-size", "8",
            "--buffer-capacity", "512", "--replay-chunk", "4", "--lockstep", "--episode-length", str(LENGTH)]
VOLATILE = ("collect_s", "learn_s", "checkpoint_s", "deadline_misses", "over_budget", "link", "link_total")


def _stable(row):
    return {k: v for k, v in row.items() if k not in VOLATILE and not k.startswith(("cycle_ms", "mpc_ms",
                                                                                    "observe_ms"))}


@pytest.fixture(scope="module")
def cli_matmul_precision():
    """Matmul precision as the CLI sets it while this module's tests run (so the in-process loop compiles the
    CLI subprocess's programs into the session's compilation cache, tests/conftest.py)."""
    import jax

    old = jax.config.jax_default_matmul_precision
    jax.config.update("jax_default_matmul_precision", "highest")  # what the CLI sets
    yield
    jax.config.update("jax_default_matmul_precision", old)


class Robot:
    """The simulated robot served in a thread (lock-step unless ``mode="realtime"``, no initial joint noise:
    every episode starts identically, so runs are reproducible whatever the robot's episode counter; the demo's
    smoothing ema_alpha = 0.02, with which random strides do not end an episode within a few steps)."""

    def __init__(self, mode="lockstep", **kw):
        from envs.quadruped_sim import QuadrupedConfig, serve

        self.stop = threading.Event()
        ready = threading.Event()
        self.address = None
        self.stats = None

        def on_ready(addr):
            self.address = addr
            ready.set()

        def target():
            self.stats = serve(port=0, mode=mode, seed=0, config=QuadrupedConfig(init_joint_noise=0.0, ema_alpha=0.02),
                               stop=self.stop, on_ready=on_ready, **kw)

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()
        assert ready.wait(30)

    def close(self):
        time.sleep(0.3)  # let the server read what the host sent last (ESTOP, BYE)
        self.stop.set()
        self.thread.join(10)
        return self.stats

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@pytest.fixture(scope="module")
def loop(cli_matmul_precision):
    from lira_jax.quadruped import host as H

    return H.HostLoop(H.HostConfig(episodes=EPISODES, episode_length=LENGTH, lockstep=True, **TINY), log=None)


def _restore(loop, out):
    """(learner state, planner state, buffer, meta) of the latest checkpoint in ``out``."""
    from lira_jax.checkpoint import RunCheckpointer
    from lira_jax.quadruped import host as H
    from lira_jax.quadruped import learner as QL

    ck = RunCheckpointer(os.path.join(out, "checkpoints"), H.checkpoint_config(loop.config))
    state, buf, _ = loop.init()
    saved, group, _, meta = ck.restore(ck.latest_episode(), {"learner": state, "planner": loop.controller.planner_init()},
                                       QL.as_group(buf))
    ck.close()
    return saved["learner"], saved["planner"], QL.from_group(group), meta


def _leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.fixture(scope="module")
def reference_run(loop, tmp_path_factory):
    from lira_jax.runio import read_jsonl

    out = str(tmp_path_factory.mktemp("ref"))
    with Robot() as robot:
        summary = loop.run(robot.address, out, handle_signals=False)
    return out, summary, read_jsonl(os.path.join(out, "metrics.jsonl")), robot.stats


# --------------------------------------------------------------------------------------------------
def test_config_validation():
    from lira_jax.quadruped import host as H

    for bad, field in ((dict(episodes=0), "episodes"), (dict(condition="full"), "condition"),
                       (dict(num_candidates=6), "num_candidates"), (dict(obs_scale=(1.0,) * 3), "obs_scale"),
                       (dict(planner_reset="never"), "planner_reset"), (dict(send_margin_s=0.05), "send_margin_s"),
                       (dict(min_iterations=5), "min_iterations"), (dict(lockstep=1), "lockstep"),
                       (dict(episode_length=700, buffer_capacity=600), "episode_length"),
                       (dict(obs_shift=(0.0,) * 84), "obs_shift"), (dict(rho=0.0), "rho"),
                       (dict(rho=float("nan")), "rho")):
        with pytest.raises(ValueError, match=field):
            H.HostConfig(**bad)
    cfg = H.HostConfig()
    assert (cfg.episode_length, cfg.num_candidates, cfg.horizon, cfg.iterations) == (600, 256, 12, 4)
    assert cfg.mpc_config().num_candidates == 256 and cfg.learner_config().lira.beta == 5e-3
    assert cfg.learner_config().lira.state_dependent_lambda and cfg.learner_config().lira.rho == 1.5
    assert H.HostConfig(rho=0.5).learner_config().lira.rho == 0.5
    nominal = H.HostConfig(condition="nominal").learner_config().lira
    assert nominal.lam == 1.0 and math.isinf(nominal.beta)
    from lira_jax.quadruped import __main__ as cli

    assert cli.CONDITIONS == H.CONDITIONS


def test_observation_statistics(tmp_path):
    from lira_jax.quadruped import host as H

    x = np.random.default_rng(0).normal(3.0, 2.0, (500, 84))
    x[:, 5] = 1.0  # a constant dimension gets the floor
    st = H.observation_statistics(x)
    assert np.allclose(st["obs_mean"], x.mean(0)) and st["obs_std"][5] == 1e-3 and st["count"] == 500
    p = tmp_path / "st.json"
    p.write_text(json.dumps(st))
    shift, scale = H.load_obs_statistics(str(p))
    assert len(shift) == len(scale) == 84 and scale[0] == pytest.approx(x[:, 0].std())
    p.write_text(json.dumps({"obs_mean": [0.0] * 84, "obs_std": [0.0] * 84}))
    with pytest.raises(ValueError, match="std"):
        H.load_obs_statistics(str(p))


def test_lockstep_episodes_learning_and_stored_data(loop, reference_run):
    """Short lock-step episodes with learning in between: every valid transition is stored, replayed once
    per episode, and the metrics agree with the stored data."""
    from lira_jax.quadruped import rewards as R

    out, summary, rows, robot_stats = reference_run
    assert [r["episode"] for r in rows] == [1, 2, 3] and summary["episodes"] == EPISODES
    state, planner, buf, meta = _restore(loop, out)
    assert meta["episode"] == EPISODES and len(meta["history"]) == EPISODES
    size = int(buf.size)
    assert size == sum(r["transitions"] for r in rows) == rows[-1]["buffer_size"] >= EPISODES
    s, s_next, r = (np.asarray(x[:size]) for x in (buf.data.s, buf.data.s_next, buf.data.r))
    np.testing.assert_allclose(r, R.rewards(s_next, np), rtol=1e-5, atol=1e-6)  # r1..r4 from o'
    start = 0
    cum = 0
    for row in rows:
        n = row["transitions"]
        # lock-step: every step's next observation answers its command, so all transitions are valid
        assert row["invalid_transitions"] == 0 and n == row["steps"] >= 1
        seg = slice(start, start + n)
        np.testing.assert_array_equal(s_next[seg][:-1], s[seg][1:])  # one chain o0 -> o1 -> ... per episode
        assert row["score"] == pytest.approx(float(r[seg].sum()), rel=1e-5, abs=1e-4)
        clipped = bool(R.terminated(s_next[seg][-1], np))
        if row["end_reason"] in ("clip_r1", "clip_r2"):
            assert clipped and row["first_clip_step"] == n
            pos, force = R.clip_ratios(s_next[seg][-1], np)
            assert (pos >= 1.0) == (row["end_reason"] == "clip_r1")
        else:  # the full length, or the robot ended it (fell)
            assert not clipped and (n == LENGTH) == (row["end_reason"] == "length")
            assert row["end_reason"] in ("length", "robot_terminated")
        cum += n
        # the learning phase replays the whole buffer once, in minibatches of 8
        assert row["learn_train_steps"] == math.ceil(cum / 8) and row["buffer_size"] == cum
        assert row["iterations_hist"] == [0, 0, row["steps"]] and row["iterations_mean"] == 2.0  # all K, no deadline
        assert 0.0 < row["lambda_mean"] < 1.0 and row["dscale_N"] > 0 and row["learn_loss"] == row["learn_loss"]
        assert row["link"]["cmds_sent"] == row["steps"] and row["robot_time_s"] == pytest.approx(cum * 0.05)
        start += n
    assert rows[-1]["link_total"].get("internal_errors", 0) == 0
    assert robot_stats["episodes"] == EPISODES  # ESTOP after every episode (unless the robot ended it itself)
    assert robot_stats["estops"] == EPISODES - robot_stats["falls"] - robot_stats["out_of_field"]
    fresh, _, _ = loop.init()
    changed = [not np.array_equal(a, b) for a, b in zip(_leaves(fresh.lira.params), _leaves(state.lira.params))]
    assert sum(changed) > 0.5 * len(changed)
    assert int(state.step) == sum(r["learn_train_steps"] for r in rows)
    assert not np.allclose(np.asarray(planner.scale), 1.0)  # the warm-started prior carried across episodes


def test_resume_after_interruption_equals_uninterrupted(loop, reference_run, tmp_path):
    """Stop in the middle of episode 3 (ESTOP, the episode is dropped; with checkpoint_every=5 the stop
    itself writes the checkpoint of episode 2), then resume: the
    metrics and the final parameters and buffer equal the uninterrupted run's."""
    from lira_jax.checkpoint import ConfigMismatchError
    from lira_jax.quadruped import host as H
    from lira_jax.runio import read_jsonl

    ref_out, _, ref_rows, _ = reference_run
    out = str(tmp_path / "resumed")
    stop = threading.Event()

    def on_step(episode, t):
        if episode == 2 and t == 2:
            stop.set()

    with Robot() as robot:
        with pytest.raises(H.Interrupted) as err:
            loop.replace(checkpoint_every=5).run(robot.address, out, stop=stop, on_step=on_step, handle_signals=False)
    assert err.value.episodes_done == 2
    assert sorted(os.listdir(os.path.join(out, "checkpoints"))) == ["2"]  # written at the stop
    st = robot.stats
    assert st["episodes"] == 3 and st["estops"] == 3 - st["falls"] - st["out_of_field"]  # the interrupted one too
    assert [r["episode"] for r in read_jsonl(os.path.join(out, "metrics.jsonl"))] == [1, 2]
    with Robot() as robot:
        with pytest.raises(H.RunExistsError):
            loop.run(robot.address, out, handle_signals=False)
        other = H.HostLoop(H.HostConfig(episodes=EPISODES, episode_length=LENGTH, lockstep=True, seed=1, **TINY),
                           log=None)
        with pytest.raises(ConfigMismatchError, match="seed"):
            other.run(robot.address, out, resume=True, handle_signals=False)
        loop.run(robot.address, out, resume=True, handle_signals=False)
    rows = read_jsonl(os.path.join(out, "metrics.jsonl"))
    assert [_stable(r) for r in rows] == [_stable(r) for r in ref_rows]
    a, b = _restore(loop, out), _restore(loop, ref_out)
    for x, y in zip(_leaves(a[:3]), _leaves(b[:3])):
        np.testing.assert_array_equal(x, y)


def test_fault_injection_loop_survives_and_counts(loop, tmp_path):
    """20 % loss, delay spikes, duplicates, reordering, garbage, wrong tokens, a foreign sender, and a
    robot reboot mid-episode: every episode and learning phase completes, no transition is stored without
    its observation, and the counters report the faults."""
    from lira_jax.quadruped import faults as F
    from lira_jax.quadruped import rewards as R
    from lira_jax.runio import read_jsonl

    out = str(tmp_path / "faults")
    # max_duration_s (the proxy's safety stop; it is stopped below anyway) must outlast a cold compile of the
    # loop: under `-k` this test compiles it, 100+ s on a loaded 2-core machine, and a proxy that stopped
    # mid-run made the loop fail ("did not answer 3 RESETs") or see no wrong token. ensure_each_by makes every
    # fault happen at least once whatever the timing.
    cfg = F.FaultConfig(seed=5, loss=0.2, delay_spike_prob=0.05, delay_spike_s=(0.05, 0.15), duplicate_prob=0.08,
                        reorder_prob=0.08, reorder_hold_s=0.01, garbage_prob=0.1, wrong_token_prob=0.05,
                        foreign_prob=0.08, max_duration_s=900.0, ensure_each_by=40)
    # The reboot comes at the robot's 5th control step (in the first episode, or the second if the first ended
    # sooner), so that a later episode needs a new session. It came at the 16th before: on CI's loaded machine the
    # first episode once ended after a few steps on the safe-stop rule (no OBS for obs_timeout_s = 0.5 s while the
    # other test worker compiled), the reboot then fell into the last episode, nothing needed a new session, and
    # the robot counted one. obs_timeout_s = 2 s (the delay spikes are 0.15 s at most) makes such stops rare.
    link_cfg = dict(cmd_resend_s=0.01, obs_timeout_s=2.0, rehandshake_after_s=0.3, hello_retry_s=0.02,
                    reset_retry_s=0.02, handshake_timeout_s=10.0)
    with Robot(restart_after_steps=5) as robot:
        proxy = F.FaultProxy(robot.address, cfg).start()
        try:
            summary = loop.run(proxy.address, out, link_config=link_cfg, handle_signals=False,
                               bind=("127.0.0.1", 0))
        finally:
            proxy.stop()
    ps, rs = proxy.stats, robot.stats
    assert proxy.error is None and proxy.stop_reason == "stopped", (proxy.error, proxy.stop_reason)
    rows = read_jsonl(os.path.join(out, "metrics.jsonl"))
    assert len(rows) == EPISODES and summary["episodes"] == EPISODES
    for k in ("dropped", "delayed", "duplicated", "garbage", "wrong_token", "foreign"):
        assert ps[k] > 0, (k, ps)
    episodes = [(r["steps"], r["end_reason"]) for r in rows]
    assert rs["restarts"] == 1 and rs["link_counters"]["sessions"] >= 2, (episodes, rs)
    hc = summary["link_counters"]
    assert hc.get("internal_errors", 0) == 0
    rc = rs["link_counters"]
    g = lambda c, k: c.get(k, 0)  # noqa: E731  (only non-zero counters are reported)
    info = f"host {hc}\nrobot {rc}\nproxy {ps}"
    assert g(hc, "malformed") + g(hc, "oversized") > 0 and g(rc, "malformed") + g(rc, "oversized") > 0, info
    assert g(hc, "foreign_sender") + g(rc, "foreign_sender") > 0 and g(hc, "bad_token") + g(rc, "bad_token") > 0, info
    assert g(hc, "duplicate") + g(hc, "out_of_order") + g(hc, "stale") > 0 and g(hc, "cmds_resent") > 0, info
    assert g(hc, "session_changes") >= 1 or g(hc, "bye_received") >= 1, info
    # the per-episode deltas of the counters are reported with each episode; they add up to at most the totals
    for k in ("malformed", "foreign_sender", "cmds_sent", "duplicate"):
        assert sum(r["link"].get(k, 0) for r in rows) <= g(hc, k), info
    assert sum(r["link"].get("cmds_sent", 0) for r in rows) >= sum(r["steps"] for r in rows)
    assert any(r["end_reason"] not in ("length", "clip_r1", "clip_r2") for r in rows)  # the reboot ended one
    _, _, buf, _ = _restore(loop, out)
    size = int(buf.size)
    assert size == sum(r["transitions"] for r in rows) and size >= 0.7 * sum(r["steps"] for r in rows)
    np.testing.assert_allclose(np.asarray(buf.data.r[:size]), R.rewards(np.asarray(buf.data.s_next[:size]), np),
                               rtol=1e-5, atol=1e-6)


def test_lockstep_episodes_complete_at_20_percent_loss_with_the_default_link_settings(loop, tmp_path):
    """The CLI's link defaults (command resend 0.02 s, observation timeout 0.25 s: 12 resends fit) carry
    lock-step episodes through 20 % loss each way: 8 episodes of 25 steps (no end at the reward clips) all end
    at their length or when the robot falls, never in a safe stop, and every step's transition is valid."""
    from lira_jax.quadruped import __main__ as cli
    from lira_jax.quadruped import faults as F
    from lira_jax.quadruped import link as L
    from lira_jax.runio import read_jsonl

    args, default = cli.build_parser().parse_args(["--robot", "127.0.0.1:1"]), L.HostLinkConfig()
    assert (args.cmd_resend, args.obs_timeout, args.cmd_stall_steps) == (0.02, 0.25, 5) == (
        default.cmd_resend_s, default.obs_timeout_s, default.cmd_stall_steps)
    out = str(tmp_path / "loss20")
    episodes, length = 8, 25
    run = loop.replace(episodes=episodes, episode_length=length, terminate_on_clip=False, checkpoint_every=episodes)
    with Robot() as robot:
        # max_duration_s outlasts a cold compile of the loop (under -k this test compiles it)
        proxy = F.FaultProxy(robot.address, F.FaultConfig(seed=7, loss=0.2, max_duration_s=900.0)).start()
        try:
            summary = run.run(proxy.address, out, handle_signals=False, bind=("127.0.0.1", 0))  # no link_config
        finally:
            proxy.stop()
    ps = proxy.stats
    assert proxy.error is None and ps["dropped"] >= 0.15 * (ps["from_host"] + ps["from_robot"]), ps
    rows = read_jsonl(os.path.join(out, "metrics.jsonl"))
    ends = [(r["steps"], r["end_reason"]) for r in rows]
    info = f"{ends}\nhost {summary['link_counters']}\nproxy {ps}"
    assert len(rows) == episodes and all(e in ("length", "robot_terminated") for _, e in ends), info
    assert all(n == length for n, e in ends if e == "length") and sum(n for n, _ in ends) >= 4 * length, info
    assert all(r["invalid_transitions"] == 0 and r["transitions"] == r["steps"] for r in rows), info
    hc = summary["link_counters"]
    assert hc.get("cmds_resent", 0) > 0 and hc.get("safe_stops", 0) == 0 and hc.get("sessions") == 1, info


def test_realtime_robot_that_gets_no_commands_is_stopped(loop, tmp_path):
    """The real-time robot keeps observing but no command reaches it (the proxy drops every CMD): after 5
    observations in a row that report no newer command, the host stops (ESTOP COMMANDS_IGNORED) and the next
    episode opens a new session. No transition is stored."""
    from lira_jax.quadruped import faults as F
    from lira_jax.runio import read_jsonl

    out = str(tmp_path / "ignored")
    run = loop.replace(episodes=2, lockstep=False, checkpoint_every=2)
    with Robot(mode="realtime") as robot:
        proxy = F.FaultProxy(robot.address, F.FaultConfig(cmd_loss=1.0, max_duration_s=900.0)).start()
        try:
            summary = run.run(proxy.address, out, handle_signals=False, bind=("127.0.0.1", 0))
        finally:
            proxy.stop()
    rows = read_jsonl(os.path.join(out, "metrics.jsonl"))
    hc, rs = summary["link_counters"], robot.stats
    info = f"host {hc}\nrobot {rs}\nproxy {proxy.stats}"
    # OBS 0 comes with the RESET; OBS 1-4 are delivered (steps), the fifth stall stops the episode
    assert [(r["steps"], r["end_reason"], r["transitions"], r["invalid_transitions"]) for r in rows] == [
        (4, "commands_ignored", 0, 4)] * 2, info
    assert hc["commands_ignored"] == 2 and hc["safe_stops"] == 2 and hc["sessions"] == 2, info
    assert summary["transitions"] == 0 and rs["estops"] == 2 and rs["link_counters"]["sessions"] == 2, info
    assert proxy.stats["cmds_dropped"] >= 8 and rs["link_counters"].get("cmds", 0) == 0, info


# --------------------------------------------------------------------------------------------------
# The CLI
# --------------------------------------------------------------------------------------------------
def test_cli_bad_arguments_exit_2_before_compiling(tmp_path, capsys, loop, reference_run):
    from lira_jax.quadruped.__main__ import main

    ref_out = reference_run[0]
    cases = [[], ["--robot", "127.0.0.1"], ["--robot", "127.0.0.1:0"], ["--robot", "127.0.0.1:99999"],
             ["--robot", "::1:47211"], ["--robot", "bad host:1"], ["--robot", "127.0.0.1:1", "--episodes", "0"],
             ["--robot", "127.0.0.1:1", "--candidates", "6"], ["--robot", "127.0.0.1:1", "--condition", "full"],
             ["--robot", "127.0.0.1:1", "--obs-stats", str(tmp_path / "missing.json")],
             ["--robot", "127.0.0.1:1", "--send-margin-ms", "60"], ["--robot", "127.0.0.1:1", "--rho", "0"],
             ["--robot", "127.0.0.1:1", "--cmd-resend", "0"], ["--robot", "127.0.0.1:1", "--cmd-resend", "nan"],
             ["--robot", "127.0.0.1:1", "--cmd-resend", "0.3"],  # not below --obs-timeout 0.25
             ["--robot", "127.0.0.1:1", "--obs-timeout", "0.01"],  # below the default --cmd-resend 0.02
             ["--robot", "127.0.0.1:1", "--cmd-stall-steps", "-1"],
             ["--robot", "127.0.0.1:1", "--out", ref_out, *CLI_TINY],  # a checkpoint exists, no --resume
             ["--robot", "127.0.0.1:1", "--out", ref_out, "--resume", "--seed", "3", *CLI_TINY]]  # another config
    for argv in cases:
        t0 = time.perf_counter()
        assert main(argv) == 2, argv
        assert time.perf_counter() - t0 < 20.0  # refused before any compile
        err = capsys.readouterr().err
        assert "error" in err, (argv, err)
    assert main(["--help"]) == 0
    proc = subprocess.run([sys.executable, "-m", "lira_jax.quadruped", "--robot", "nowhere"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=ROOT))
    assert proc.returncode == 2 and "HOST:PORT" in proc.stderr


def _free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


_CHILD = r"""
import importlib.abc, json, sys
attempts = []
class Spy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            attempts.append(name)
        return None
sys.meta_path.insert(0, Spy())
from lira_jax.quadruped.__main__ import main
code = main(sys.argv[1:])
print("TORCHCHECK " + json.dumps({"attempts": attempts, "loaded": [m for m in sys.modules if m.split(".")[0] == "torch"]}))
sys.exit(code)
"""


def test_cli_ctrl_c_resume_and_no_torch(loop, reference_run, tmp_path):
    """The CLI in a subprocess (nothing tries to import torch): SIGINT after two episodes -> ESTOP, exit 130,
    checkpoint of the last complete episode; --resume finishes the run."""
    from lira_jax.runio import read_jsonl

    out = str(tmp_path / "cli")
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)  # with the session's compilation cache
    server = subprocess.Popen([sys.executable, "-m", "envs.quadruped_sim", "--port", str(port), "--mode", "lockstep"],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        args = ["--robot", f"127.0.0.1:{port}", "--out", out, "--quiet", *CLI_TINY]
        host = subprocess.Popen([sys.executable, "-c", _CHILD, *args, "--episodes", "1000"], cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        metrics = os.path.join(out, "metrics.jsonl")
        deadline = time.time() + 240
        while time.time() < deadline and host.poll() is None and len(read_jsonl(metrics)) < 2:
            time.sleep(0.05)
        assert host.poll() is None, host.communicate()[1][-3000:]
        host.send_signal(signal.SIGINT)
        stdout, stderr = host.communicate(timeout=120)
        assert host.returncode == 130, stderr[-3000:]
        assert "interrupted" in stderr and "--resume" in stderr
        check = json.loads(stdout.split("TORCHCHECK ", 1)[1])
        assert check == {"attempts": [], "loaded": []}
        done = len(read_jsonl(metrics))
        assert done >= 2 and os.path.isdir(os.path.join(out, "checkpoints", str(done)))
        proc = subprocess.run([sys.executable, "-c", _CHILD, *args, "--episodes", str(done + 1), "--resume"], cwd=ROOT,
                              env=env, capture_output=True, text=True, timeout=240)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert json.loads(proc.stdout.split("TORCHCHECK ", 1)[1]) == {"attempts": [], "loaded": []}
        rows = read_jsonl(metrics)
        assert [r["episode"] for r in rows] == list(range(1, done + 2))
        with open(os.path.join(out, "summary.json")) as f:
            assert json.load(f)["episodes"] == done + 1
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server_out = server.communicate(timeout=60)[0]  # generous: CI machines can be heavily loaded
        except subprocess.TimeoutExpired:
            server.kill()
            server_out = server.communicate()[0] + "\n[killed after 60 s]"
    lines = [line for line in server_out.splitlines() if line.startswith("{")]
    assert lines, f"the simulated robot printed no statistics after SIGINT (exit {server.returncode}):\n{server_out[-3000:]}"
    stats = json.loads(lines[-1])
    # every episode the robot started was stopped by an ESTOP, the interrupted one included
    assert stats["episodes"] in (done + 1, done + 2), stats  # + the interrupted one if SIGINT came mid-episode
    assert stats["estops"] == stats["episodes"] - stats["falls"] - stats["out_of_field"], stats
