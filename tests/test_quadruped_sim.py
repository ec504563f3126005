"""Tests of envs.quadruped_sim: physics, base controller (app:quad), observation, test forces, server."""

import json
import math
import subprocess
import sys
import threading
import time

import mujoco
import numpy as np
import pytest

from envs.quadruped_sim import LARGE_TEST_FORCE, NOMINAL_TEST_FORCE, PeriodicForce, QuadrupedConfig, QuadrupedSim
from envs.quadruped_sim.controller import dead_zone, lift_of, reference_feet, stiffness_of, stride_of
from envs.quadruped_sim.model import LEGS, hip_positions, leg_fk, leg_ik, leg_jacobian
from lira_jax.quadruped import OBS_DIM, OBS_LAYOUT

L = OBS_LAYOUT


def run(sim, steps, action=(0.0, 0.0, 0.0, 0.0), force=(0.0, 0.0)):
    obs, info = sim.observation, sim.info
    for _ in range(steps):
        obs, info = sim.step(action, force)
    return obs, info


def body_offset(obs):
    """Mean foot position relative to the body (xy): the body's offset is minus this."""
    return obs[L["leg_pos"]].reshape(4, 3)[:, :2].mean(0)


# ----------------------------------------------------------------------------------------------------
# robot
# ----------------------------------------------------------------------------------------------------

def test_mass_geometry_and_timing():
    sim = QuadrupedSim(seed=0)
    c = sim.config
    assert sim.total_mass == pytest.approx(15.0, abs=0.1)          # 150 N ≈ its weight (147 N)
    assert c.hip_x / c.hip_y == pytest.approx(c.max_stride[0] / c.max_stride[1])  # body ratio = stride ratio
    assert (c.thigh_length, c.shank_length) == (0.2, 0.2)
    assert c.control_timestep == 0.01 and c.ticks_per_command == 5 and c.command_period == pytest.approx(0.05)
    assert sim.model.opt.timestep * c.substeps == pytest.approx(0.01)
    assert sim.model.nu == 12 and sim.model.njnt == 13               # free joint + 12 hinges


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="QuadrupedConfig.stiffness_range"):
        QuadrupedConfig(stiffness_range=(2000.0, 1000.0))
    with pytest.raises(ValueError, match="QuadrupedConfig.physics_timestep"):
        QuadrupedConfig(physics_timestep=0.003)
    with pytest.raises(ValueError, match="QuadrupedConfig.dead_zone"):
        QuadrupedConfig(dead_zone=1.5)


def test_kinematics_match_mujoco():
    """Analytical FK / Jacobian (used for the observation) equal MuJoCo's; IK inverts FK."""
    c = QuadrupedConfig()
    sim = QuadrupedSim(seed=0)
    m, d = sim.model, mujoco.MjData(sim.model)
    rng = np.random.default_rng(1)
    q = np.stack([rng.uniform(-0.5, 0.5, 4), rng.uniform(-1, 1, 4), rng.uniform(-2.5, -0.2, 4)], 1)
    d.qpos[:3] = [0.3, -0.2, 1.0]
    d.qpos[3:7] = [math.cos(0.2), math.sin(0.2) * 0.6, 0.0, math.sin(0.2) * 0.8]   # tilted body
    d.qpos[7:] = q.ravel()
    mujoco.mj_forward(m, d)
    rot = d.xmat[1].reshape(3, 3)
    for l, name in enumerate(LEGS):
        sid = m.site(f"{name}_foot").id
        p_body = rot.T @ (d.site_xpos[sid] - d.xpos[1])
        np.testing.assert_allclose(p_body, hip_positions(c)[l] + leg_fk(q[l], 0.2, 0.2), atol=1e-12)
        jp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, None, sid)
        np.testing.assert_allclose(rot.T @ jp[:, 6 + 3 * l:9 + 3 * l], leg_jacobian(q[l], 0.2, 0.2), atol=1e-12)
        np.testing.assert_allclose(leg_ik(leg_fk(q[l], 0.2, 0.2), 0.2, 0.2), q[l], atol=1e-9)
    # out of reach: projected, finite, knee inside its range
    far = leg_ik(np.array([0.0, 0.0, -1.0]), 0.2, 0.2)
    assert np.all(np.isfinite(far)) and c.knee_range[0] <= far[2] <= c.knee_range[1] + 1e-12


def test_observation_layout_and_values():
    sim = QuadrupedSim(seed=0)
    obs = sim.reset()
    assert obs.shape == (OBS_DIM,) and obs.dtype == np.float32 and np.all(np.isfinite(obs))
    obs, _ = run(sim, 7, action=(0.3, 0.0, 0.2, -0.4))
    assert np.all(np.isfinite(obs))
    d, m = sim.data, sim.model
    np.testing.assert_allclose(obs[L["joint_pos"]], d.qpos[7:], atol=1e-6)
    np.testing.assert_allclose(obs[L["joint_vel"]], d.qvel[6:], atol=1e-4)
    np.testing.assert_allclose(obs[L["joint_torque"]], d.actuator_force, atol=1e-4)
    mujoco.mj_kinematics(m, d)    # site positions of the current qpos (mj_step leaves them one substep old)
    rot = d.xmat[1].reshape(3, 3)
    feet = np.stack([rot.T @ (d.site_xpos[m.site(f"{n}_foot").id] - d.xpos[1]) for n in LEGS])
    np.testing.assert_allclose(obs[L["leg_pos"]].reshape(4, 3), feet, atol=1e-6)
    t = sim.time
    assert t == pytest.approx(7 * 0.05)
    w = 2 * math.pi * t / sim.config.cycle_period
    np.testing.assert_allclose(obs[L["phase"]], [math.sin(w), math.cos(w)], atol=1e-6)
    np.testing.assert_allclose(obs[L["prev_action"]], sim.smoothed_action, atol=1e-7)
    # EMA: after 35 ticks at alpha 0.2 the smoothed action is within 0.8^35 of the command
    np.testing.assert_allclose(sim.smoothed_action, [0.3, 0.0, 0.2, -0.4], atol=1e-3)


def test_standing_forces_and_imu():
    """Standing still: the feet push the weight into the floor, the IMU reads +g, nothing moves."""
    sim = QuadrupedSim(seed=0)
    obs, info = run(sim, 20)
    f = obs[L["leg_force"]].reshape(4, 3)
    weight = sim.total_mass * 9.81
    # J^{-T} τ sees the load above the joints: the weight minus part of the legs' own (shank, foot)
    assert 0.9 * weight < -f[:, 2].sum() < weight
    assert np.linalg.norm(f[:, :2], axis=1).sum() < 10.0               # r2 of app:quad ≈ 0.9 at rest
    assert obs[L["imu_acc"]][2] == pytest.approx(9.81, abs=0.1)
    assert np.abs(obs[L["imu_gyro"]]).max() < 0.01
    assert np.abs(obs[L["leg_vel"]]).max() < 0.01
    assert info["foot_contact"].all() and info["stance"].all()
    np.testing.assert_allclose(info["contact_force"][:, 2].sum(), weight, rtol=0.01)


def test_stand_still_10s_upright_in_place():
    sim = QuadrupedSim(seed=3)
    sim.reset()
    z0 = sim.body_position[2]
    obs, info = run(sim, 200)
    assert not info["fallen"] and not info["terminated"]
    assert np.linalg.norm(info["displacement_xy"]) < 0.02
    assert info["tilt_deg"] < 2.0
    assert abs(info["body_pos"][2] - z0) < 0.005
    assert np.linalg.norm(obs[L["leg_pos"]].reshape(4, 3)[:, :2].sum(0)) < 0.05   # r1 of app:quad > 0.75
    np.testing.assert_allclose(info["stride"], 0.0)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_forward_stride_moves_the_body_forward(sign):
    """a^stp_x = ±0.5: stride ±0.12 m per 0.2 s step -> about ±0.6 m/s along the body's x."""
    sim = QuadrupedSim(seed=0)
    obs, info = run(sim, 60, action=(0.5 * sign, 0.0, 0.0, 0.0))       # 3 s
    dx, dy = info["displacement_xy"]
    assert not info["fallen"]
    assert 1.0 < sign * dx < 2.2                                        # ideal 1.8 m (slip, yaw drift)
    assert abs(dy) < 0.3 * abs(dx)
    np.testing.assert_allclose(info["stride"], [0.12 * sign, 0.0], atol=1e-3)
    assert not info["stance"].all()                                     # a trot: one pair swings


def test_sideways_stride_moves_the_body_sideways():
    sim = QuadrupedSim(seed=0)
    _, info = run(sim, 40, action=(0.0, 0.5, 0.0, 0.0))                # 2 s, stride 0.08 m
    assert not info["fallen"] and info["displacement_xy"][1] > 0.4


def test_dead_zone():
    c = QuadrupedConfig()
    np.testing.assert_allclose(dead_zone([0.049, -0.049, 0.05, -0.3], 0.05), [0.0, 0.0, 0.05, -0.3])
    np.testing.assert_allclose(stride_of(c, np.array([0.04, -0.06])), [0.0, -0.06 * 0.16])
    np.testing.assert_allclose(stride_of(c, np.array([1.0, -1.0])), [0.24, -0.16])
    # both strides zero -> stand upright: neutral feet, every leg in stance, no lift
    ref, stance = reference_feet(c, 0.13, np.zeros(2))
    assert stance.all() and lift_of(c, np.zeros(2)) == 0.0
    np.testing.assert_allclose(ref[:, 2], -c.stand_height)
    # lift grows with the stride up to 0.05 m
    assert lift_of(c, np.array([0.012, 0.0])) < lift_of(c, np.array([0.12, 0.0])) < lift_of(c, np.array([0.24, 0.0]))
    assert lift_of(c, np.array([0.24, 0.16])) == pytest.approx(0.05)
    # in the simulator: 0.04 stands (feet on the floor, no drift), 0.06 walks
    sim = QuadrupedSim(seed=0)
    lifted = 0
    for _ in range(40):
        _, info = sim.step((0.04, -0.04, 0.0, 0.0))
        lifted += int(not info["foot_contact"].all()) + int(not info["stance"].all())
    assert lifted == 0 and np.linalg.norm(info["displacement_xy"]) < 0.01
    for _ in range(40):
        _, info = sim.step((0.06, 0.0, 0.0, 0.0))
        lifted += int(not info["stance"].all())
    assert lifted > 10


def test_trot_pairs_alternate():
    c = QuadrupedConfig()
    s = np.array([0.1, 0.0])
    for t in np.arange(0.0, 0.4, 0.01) + 0.005:
        _, stance = reference_feet(c, t, s)
        assert stance[0] == stance[3] and stance[1] == stance[2] and stance[0] != stance[1]
    # one step per 0.2 s: the stance pair changes after 0.2 s
    assert reference_feet(c, 0.05, s)[1][0] != reference_feet(c, 0.25, s)[1][0]
    # stance feet move backward relative to the body at stride / step_period
    r0, _ = reference_feet(c, 0.05, s)
    r1, _ = reference_feet(c, 0.10, s)
    assert (r1 - r0)[0, 0] == pytest.approx(-0.1 * 0.05 / 0.2)


def test_stiffness_range_and_static_compliance():
    c = QuadrupedConfig()
    np.testing.assert_allclose(stiffness_of(c, np.array([-1.0, 1.0])), [1000.0, 2000.0])
    np.testing.assert_allclose(stiffness_of(c, np.array([0.0, -3.0])), [1500.0, 1000.0])   # clipped
    # closed loop: a constant virtual force d on the stance legs offsets the body by ≈ d / k_x toward +d
    # (relative to d = 0: the legs' own weight biases the force estimate by ~1.5 N per leg)
    for a_imp in (-1.0, 1.0):
        off = []
        for f in (0.0, 30.0):
            sim = QuadrupedSim(seed=0)
            obs, info = run(sim, 60, action=(0.0, 0.0, a_imp, 0.0), force=(f, 0.0))
            off.append(-body_offset(obs)[0])
            assert not info["fallen"] and info["stiffness"][0] == pytest.approx(1500 + 500 * a_imp)
        assert off[1] - off[0] == pytest.approx(30.0 / (1500 + 500 * a_imp), rel=0.1)


def test_150N_tips_while_30N_barely_moves():
    """app:quad: 30 N nominal noise has little effect, 150 N (≈ its weight) can topple a standing robot."""
    res = {}
    for f in (30.0, 150.0):
        sim = QuadrupedSim(seed=0)
        _, info = run(sim, 60, force=(0.0, f))                         # 3 s sideways, mid stiffness
        res[f] = info
    assert not res[30.0]["fallen"]
    assert np.linalg.norm(res[30.0]["displacement_xy"]) < 0.03 and res[30.0]["tilt_deg"] < 3.0
    big = res[150.0]
    assert big["fallen"] and big["terminated"] or np.linalg.norm(big["displacement_xy"]) > 0.08
    assert big["displacement_xy"][1] > 0.05                             # pushed toward +y
    # the virtual force reaches only the stance legs: a forced clip at ±150 N
    sim = QuadrupedSim(seed=0)
    _, info = sim.step((0, 0, 0, 0), (400.0, -900.0))
    np.testing.assert_allclose(info["force_xy"], [150.0, -150.0])


def test_fall_is_flagged_and_obs_stays_finite():
    sim = QuadrupedSim(seed=0)
    fell_at = None
    for k in range(100):
        obs, info = sim.step((0.0, 0.0, -1.0, -1.0), (0.0, 150.0))
        assert np.all(np.isfinite(obs))
        if info["fallen"] and fell_at is None:
            fell_at = k
    assert fell_at is not None and info["terminated"] and info["fallen"]   # latched until reset
    sim.reset()
    assert not sim.fallen and not sim.info["terminated"]


def test_estop_stops_walking():
    sim = QuadrupedSim(seed=0)
    sim.estop(True)
    _, info = run(sim, 30, action=(1.0, 0.0, 0.0, 0.0))
    assert info["estop"] and np.linalg.norm(info["displacement_xy"]) < 0.02
    np.testing.assert_allclose(info["stride"], 0.0)


def test_deterministic_for_a_seed_and_seed_changes_the_start():
    obs = []
    for seed in (5, 5, 6):
        sim = QuadrupedSim(seed=seed)
        sim.reset(seed=seed)
        obs.append(run(sim, 10, action=(0.3, 0.1, 0.0, 0.0), force=(20.0, 0.0))[0])
    np.testing.assert_array_equal(obs[0], obs[1])
    assert np.abs(obs[0] - obs[2]).max() > 1e-4


def test_sensor_noise_option():
    clean = QuadrupedSim(seed=0).reset(seed=0)
    noisy = QuadrupedSim(seed=0, config=QuadrupedConfig(sensor_noise_scale=1.0)).reset(seed=0)
    diff = np.abs(noisy - clean)
    assert 0 < diff[L["joint_pos"]].max() < 0.01 and diff[L["imu_acc"]].max() > 0


# ----------------------------------------------------------------------------------------------------
# periodic test forces
# ----------------------------------------------------------------------------------------------------

def test_periodic_force_pulse_and_rotating():
    pf = PeriodicForce(30.0, period_s=4.0)
    np.testing.assert_allclose(pf(2.0), [30.0, 0.0], atol=1e-9)          # peak of the first push: +x
    np.testing.assert_allclose(pf(6.0), [0.0, 30.0], atol=1e-9)          # then +y, -x, -y
    np.testing.assert_allclose(pf(10.0), [-30.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(pf(14.0), [0.0, -30.0], atol=1e-9)
    np.testing.assert_allclose(pf(18.0), pf(2.0), atol=1e-9)             # period 16 s over 4 directions
    assert np.linalg.norm(pf(0.0)) < 1e-9 and np.linalg.norm(pf(4.0)) < 1e-9
    seq = pf.sequence(600)                                               # one 30 s episode at 20 Hz
    assert seq.shape == (600, 2) and np.linalg.norm(seq, axis=1).max() == pytest.approx(30.0)
    np.testing.assert_allclose(pf.sequence(10, normalized_by=150.0), pf.sequence(10) / 150.0)
    rot = PeriodicForce(150.0, shape="rotating")
    mags = np.linalg.norm(rot.sequence(300), axis=1)
    np.testing.assert_allclose(mags, 150.0)
    np.testing.assert_allclose(rot(4.0), [0.0, 150.0], atol=1e-9)        # a quarter turn per period
    assert NOMINAL_TEST_FORCE.amplitude_n == 30.0 and LARGE_TEST_FORCE.amplitude_n == 150.0
    with pytest.raises(ValueError, match="amplitude_n"):
        PeriodicForce(200.0)
    with pytest.raises(ValueError, match="shape"):
        PeriodicForce(30.0, shape="square")


def test_periodic_forces_30N_vs_150N_standing():
    """The paper's two test forces with a fixed standing controller (mid stiffness), 12 s."""
    out = {}
    for pf in (NOMINAL_TEST_FORCE, LARGE_TEST_FORCE):
        sim = QuadrupedSim(seed=0)
        max_sum_p = 0.0
        for k in range(240):
            obs, info = sim.step((0.0, 0.0, 0.0, 0.0), pf(k * 0.05))
            max_sum_p = max(max_sum_p, np.linalg.norm(obs[L["leg_pos"]].reshape(4, 3)[:, :2].sum(0)))
        out[pf.amplitude_n] = (max_sum_p, info["fallen"])
    assert out[30.0][0] < 0.2 and not out[30.0][1]          # r1's clip (0.2) never reached at 30 N
    assert out[150.0][0] > 0.3                              # at 150 N it is, by far


# ----------------------------------------------------------------------------------------------------
# server (needs lira_jax.quadruped.link)
# ----------------------------------------------------------------------------------------------------

def _link():
    return pytest.importorskip("lira_jax.quadruped.link",
                               reason="lira_jax.quadruped.link (RobotLink/HostLink) is not available")


def _start_server(**kw):
    from envs.quadruped_sim import serve
    ready, stop, result = [], threading.Event(), {}
    th = threading.Thread(target=lambda: result.update(serve(0, stop=stop, on_ready=ready.append, **kw)),
                          daemon=True)
    th.start()
    t0 = time.monotonic()
    while not ready and time.monotonic() - t0 < 10:
        time.sleep(0.005)
    assert ready, "server did not start"
    return ready[0], stop, th, result


def test_server_lockstep_answers_cmds_with_obs():
    link = _link()
    addr, stop, th, result = _start_server(mode="lockstep", seed=7)
    commands = [((0.4, 0.1, 0.5, -0.5), (20.0, -10.0))] * 10 + [((0.0, 0.0, 0.0, 0.0), (0.0, 0.0))] * 5
    try:
        with link.HostLink(addr) as host:
            host.connect(timeout=5)
            obs = host.reset(timeout=5)
            assert obs is not None and obs.first and obs.step == 0 and obs.obs.shape == (OBS_DIM,)
            got = [obs]
            for a, f in commands:
                host.send_cmd(a, f, answers_seq=obs.seq)
                nxt = host.recv_obs(timeout=5)
                assert nxt is not None and host.transition_valid(obs, nxt)
                assert nxt.step == obs.step + 1 and nxt.robot_time == pytest.approx(0.05 * nxt.step)
                obs = nxt
                got.append(obs)
            host.estop(link.Reason.EPISODE_END)
            # a second episode starts from step 0 again
            obs2 = host.reset(timeout=5)
            assert obs2 is not None and obs2.first and obs2.step == 0
    finally:
        stop.set()
        th.join(10)
    assert result["episodes"] == 2 and result["steps"] >= len(commands)
    # the served observations are exactly the Python API's (same seed; float32 on the wire)
    sim = QuadrupedSim(seed=7)
    f32 = lambda v: np.asarray(v, np.float32).astype(float)  # noqa: E731 - commands are float32 on the wire
    ref = [sim.reset(seed=7)] + [sim.step(f32(a), f32(f))[0] for a, f in commands]
    np.testing.assert_array_equal(np.stack([o.obs for o in got]).astype(np.float32), np.stack(ref))


def test_server_realtime_streams_and_watchdog_stops():
    link = _link()
    addr, stop, th, result = _start_server(mode="realtime", seed=0)
    try:
        with link.HostLink(addr) as host:
            host.connect(timeout=5)
            obs = host.reset(timeout=5)
            assert obs is not None
            n = 0
            while n < 12 and obs is not None:                       # ~0.6 s at 20 Hz, walking
                host.send_cmd((0.5, 0.0, 0.0, 0.0), (0.0, 0.0), answers_seq=obs.seq)
                obs = host.recv_obs(timeout=2)
                n += 1
            assert obs is not None and obs.step >= 12
            time.sleep(0.6)                                          # the host goes silent
    finally:
        stop.set()
        th.join(10)
    assert result["watchdog_stops"] >= 1                             # the robot's watchdog fired
    assert result["ticks"] >= 5 * 12 and result["episodes"] == 1


def test_server_simulated_reboot_then_new_session():
    """restart_after_steps: the robot forgets its session mid-episode; the host re-handshakes on RESET."""
    link = _link()
    addr, stop, th, result = _start_server(mode="lockstep", seed=0, restart_after_steps=5)
    try:
        with link.HostLink(addr) as host:
            host.connect(timeout=5)
            token = host.session_token
            obs, steps = host.reset(timeout=5), 0
            while obs is not None and steps < 20:
                host.send_cmd((0.0, 0.0, 0.0, 0.0), (0.0, 0.0), answers_seq=obs.seq)
                obs = host.recv_obs(timeout=3)
                steps += obs is not None
            assert obs is None and steps == 5 and not host.episode_active      # lost after step 5
            obs = host.reset(timeout=5)
            assert obs is not None and obs.first and obs.step == 0 and host.session_token != token
    finally:
        stop.set()
        th.join(10)
    assert result["restarts"] == 1 and result["episodes"] == 2


def test_cli_serves_lockstep_and_prints_stats():
    _link()
    proc = subprocess.run([sys.executable, "-m", "envs.quadruped_sim", "--port", "0", "--mode", "lockstep",
                           "--duration", "0.3", "--quiet"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout.strip().splitlines()[-1])
    assert stats["mode"] == "lockstep" and stats["episodes"] == 0
    bad = subprocess.run([sys.executable, "-m", "envs.quadruped_sim", "--mode", "fast"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "invalid choice" in bad.stderr
