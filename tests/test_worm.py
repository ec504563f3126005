"""Tests of envs.worm (both backends) and envs.gym (the Gymnasium registration).

Native-MuJoCo tests are cheap; MJX on CPU compiles slowly, so only two MJX programs are compiled
here (the float64 and float32 backend-agreement scans, 50 control steps each); the MJX sizes for all
tasks come from ``jax.eval_shape`` (tracing only).
"""

import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs  # registers the Gymnasium ids
from envs import worm
from lira_jax import evaluate

TASKS = ("tail2", "tail3", "tail4")
N_JOINTS = {"tail2": 6, "tail3": 7, "tail4": 8}


@pytest.fixture(scope="module")
def native():
    return {t: worm.make(t, "mujoco", nthread=1) for t in TASKS}


# ----------------------------------------------------------------------------------------------------
# model and sizes
# ----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("task", TASKS)
def test_sizes_and_layout(native, task):
    env = native[task]
    n = N_JOINTS[task]
    assert (env.obs_size, env.action_size, env.disturbance_size) == (3 * n + 5, 4, n - 4)
    assert env.obs_size == {"tail2": 23, "tail3": 26, "tail4": 29}[task]
    assert (env.episode_length, env.control_dt, env.backend, env.task) == (500, 0.05, "mujoco", task)
    s = env.reset_batch(jax.random.PRNGKey(0), 3)
    assert s.obs.shape == (3, env.obs_size) and s.reward.shape == (3,) and len(s.datas) == 3
    s1 = env.reset(jax.random.PRNGKey(0))
    assert s1.obs.shape == (env.obs_size,)
    # the layout covers every observation index exactly once
    covered = np.concatenate([np.arange(env.obs_size)[sl] for sl in worm.observation_layout(task).values()])
    np.testing.assert_array_equal(np.sort(covered), np.arange(env.obs_size))


@pytest.mark.parametrize("task", TASKS)
def test_mjx_sizes_by_tracing(task):
    env = worm.make(task, "mjx")
    key = jax.random.PRNGKey(0)
    s = jax.eval_shape(env.reset, key)
    s2 = jax.eval_shape(env.step, s, jnp.zeros(4), jnp.zeros(env.disturbance_size))
    assert s.obs.shape == s2.obs.shape == (3 * N_JOINTS[task] + 5,)
    assert s2.reward.shape == () and s2.done.shape == ()
    sb = jax.eval_shape(lambda k: env.reset_batch(k, 5), key)
    assert sb.obs.shape == (5, env.obs_size)


@pytest.mark.parametrize("task", TASKS)
def test_physical_parameters(native, task):
    env = native[task]
    m, c = env.mj_model, env.config
    n = N_JOINTS[task]
    assert m.nbody == n + 2 and m.nu == n and m.ngeom == n + 2  # world, n+1 segments; floor + capsules
    np.testing.assert_allclose(m.body_mass.sum(), 10.0, rtol=1e-9)
    np.testing.assert_allclose(m.body_mass[1:], 10.0 / (n + 1), rtol=1e-9)
    # total length 1 m: extent of the straight body along x (capsule caps included)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    caps = [i for i in range(m.ngeom) if m.geom_type[i] == mujoco.mjtGeom.mjGEOM_CAPSULE]
    ends = np.concatenate([d.geom_xpos[caps, 0] + m.geom_size[caps, 1] + m.geom_size[caps, 0],
                           d.geom_xpos[caps, 0] - m.geom_size[caps, 1] - m.geom_size[caps, 0]])
    np.testing.assert_allclose(ends.max() - ends.min(), 1.0, atol=1e-9)
    np.testing.assert_allclose(m.geom_size[caps, 1], m.geom_size[caps[0], 1])  # equal segments
    # hinge limits ±30°
    hinges = [j for j in range(m.njnt) if m.jnt_limited[j]]
    assert len(hinges) == n
    np.testing.assert_allclose(m.jnt_range[hinges], np.tile([-math.pi / 6, math.pi / 6], (n, 1)))
    # no self-collision: no worm-worm geom pair passes the contype/conaffinity filter
    for i in caps:
        for j in caps:
            assert not (m.geom_contype[i] & m.geom_conaffinity[j])
    assert (m.opt.timestep, c.frame_skip) == (0.01, 5)


@pytest.mark.parametrize("task", TASKS)
def test_tail_torque_is_half_head_torque(native, task):
    env = native[task]
    m = env.mj_model
    assert env.tail_max_torque == pytest.approx(0.5 * env.head_max_torque)
    d = mujoco.MjData(m)
    d.ctrl[:] = 5.0  # beyond the range: MuJoCo clamps to 1 (normalized), gear = maximum torque
    mujoco.mj_forward(m, d)
    idx = worm.build_model(env.config)[1]
    tau = d.qfrc_actuator[idx.joint_qvel]
    np.testing.assert_allclose(tau[:4], env.head_max_torque)
    np.testing.assert_allclose(tau[4:], env.tail_max_torque)


def test_tip_x_matches_site():
    for task in TASKS:
        for root in (None, 0, 2):
            c = worm.WormConfig(task=task, root_segment=root)
            m, idx = worm.build_model(c)
            d = mujoco.MjData(m)
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "head_tip")
            rng = np.random.default_rng(0)
            for _ in range(5):
                d.qpos[:] = rng.uniform(-0.5, 0.5, m.nq)
                mujoco.mj_kinematics(m, d)
                assert abs(worm.head_tip_x(np, c, d.qpos, idx) - d.site_xpos[sid, 0]) < 1e-12


def test_config_validation():
    with pytest.raises(ValueError, match="task"):
        worm.make("tail5", "mujoco")
    with pytest.raises(ValueError, match="backend"):
        worm.make("tail3", "brax")
    with pytest.raises(ValueError, match="head_max_torque"):
        worm.WormConfig(head_max_torque=-1.0)
    with pytest.raises(ValueError, match="iterations"):
        worm.WormConfig(iterations=0)
    with pytest.raises(ValueError, match="solver"):
        worm.WormConfig(solver="pgs")
    with pytest.raises(ValueError, match="nthread"):
        worm.make("tail3", "mjx", nthread=2)


# ----------------------------------------------------------------------------------------------------
# dynamics, reward, bounds, determinism (native backend)
# ----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("task", TASKS)
def test_bounds_under_random_bang_bang(native, task):
    env = native[task]
    rng = np.random.default_rng(1)
    s = env.reset_batch(jax.random.PRNGKey(1), 6)
    lay = worm.observation_layout(task)
    # MuJoCo's joint limits are soft constraints (time constant 2 dt): joints slamming into them at
    # full torque (25 N·m head, 12.5 N·m tail) overshoot to ~44° for a moment (measured: 43.8° over the
    # three tasks; docs/worm.md); statically they hold 30°
    limit = math.radians(46.0)
    worst = 0.0
    for _ in range(200):
        a = rng.choice([-1.5, 1.5], (6, 4))  # beyond the range on purpose: clipped to ±1
        d = rng.choice([-1.0, 1.0], (6, env.disturbance_size))
        s = env.step_batch(s, a, d)
        assert np.isfinite(s.obs).all() and np.isfinite(s.reward).all()
        worst = max(worst, np.abs(s.obs[:, lay["joint_angle"]]).max())
        np.testing.assert_array_equal(s.obs[:, lay["prev_action"]], np.clip(a, -1, 1))
        np.testing.assert_array_equal(s.obs[:, lay["prev_disturbance"]], d)
    assert worst < limit, worst
    assert worst > math.radians(25.0)  # bang-bang torques do reach the limits
    heights = s.obs[:, lay["root_height"]]
    assert (heights > 0.0).all() and (heights < 0.6).all()
    # constant full torque on every joint for 2 s: the joints rest at the limit, within 1° (the soft
    # limit yields ~0.5° under 25 N·m; a joint whose bending the floor blocks may stay inside the range)
    s = env.reset_batch(jax.random.PRNGKey(1), 2)
    for _ in range(40):
        s = env.step_batch(s, np.ones((2, 4)), -np.ones((2, env.disturbance_size)))
    q = np.abs(s.obs[:, lay["joint_angle"]])
    assert q.max() < math.radians(31.0) and np.median(q) > math.radians(29.5), np.degrees(q)


def test_reward_is_scaled_tip_displacement_and_sign_of_push(native):
    env = native["tail3"]
    for direction in (+1.0, -1.0):
        s = env.reset_batch(jax.random.PRNGKey(2), 2)
        total = np.zeros(2)
        for t in range(20):
            for d in s.datas:  # push every segment horizontally (N); the worm slides along x
                d.xfrc_applied[1:, 0] = direction * 30.0
            x_before = s.metrics["tip_x"].copy()
            s = env.step_batch(s, np.zeros((2, 4)), np.zeros((2, 3)))
            np.testing.assert_allclose(s.reward, 100.0 * (s.metrics["tip_x"] - x_before), rtol=1e-12)
            total += s.reward
        assert (direction * total > 20.0).all(), total  # > 20 cm in the pushed direction


def test_gait_beats_zero_action(native):
    """A hand-written traveling wave crawls forward; zero action stays put (5 s, nominal noise)."""
    key = jax.random.PRNGKey(3)
    for task in TASKS:
        env = native[task]
        dist = np.asarray(evaluate.nominal_disturbance(key, 100, env.disturbance_size, d_max=0.2))
        out = {}
        for name in ("gait", "zero"):
            s = env.reset(key)
            for t in range(100):
                a = worm.traveling_wave_gait(t, env.control_dt) if name == "gait" else np.zeros(4)
                s = env.step(s, a, dist[t])
            out[name] = s.metrics["tip_x"] - s.metrics["tip_x0"]
        assert out["gait"] > 0.4, (task, out)  # > 8 cm/s
        assert abs(out["zero"]) < 0.02, (task, out)


def test_done_flag_at_episode_end(native):
    env = native["tail2"]
    s = env.reset(jax.random.PRNGKey(0))
    s = worm.NativeWormState(datas=s.datas, obs=s.obs, reward=s.reward, done=s.done, metrics=s.metrics,
                             info={"t": np.int32(498)})
    s = env.step(s, np.zeros(4), np.zeros(2))
    assert s.done == 0.0 and s.info["t"] == 499
    s = env.step(s, np.zeros(4), np.zeros(2))
    assert s.done == 1.0 and s.info["t"] == 500


def _native_rollout(env, key, actions, disturbances):
    s = env.reset_batch(key, actions.shape[1])
    qpos, obs, rew = [], [], []
    for t in range(actions.shape[0]):
        s = env.step_batch(s, actions[t], disturbances[t])
        qpos.append(np.stack([d.qpos.copy() for d in s.datas]))
        obs.append(s.obs)
        rew.append(s.reward)
    return np.array(qpos), np.array(obs), np.array(rew)


def test_determinism_and_threads():
    env1 = worm.make("tail3", "mujoco", nthread=1)
    env2 = worm.make("tail3", "mujoco", nthread=2)
    env4 = worm.make("tail3", "mujoco", nthread=4)
    rng = np.random.default_rng(4)
    a = rng.uniform(-1, 1, (30, 16, 4))
    d = rng.uniform(-1, 1, (30, 16, 3))
    key = jax.random.PRNGKey(5)
    q1, o1, r1 = _native_rollout(env1, key, a, d)
    q2, o2, r2 = _native_rollout(env1, key, a, d)
    q3, o3, r3 = _native_rollout(env2, key, a, d)  # the calling thread + 1 worker: same numbers
    q4, o4, r4 = _native_rollout(env4, key, a, d)  # the calling thread + 3 workers
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(o1, o3)
    np.testing.assert_array_equal(r1, r3)
    np.testing.assert_array_equal(o1, o4)
    np.testing.assert_array_equal(r1, r4)
    # a different key gives a different initial state; worm i of a batch = reset(split(key, n)[i])
    s_other = env1.reset_batch(jax.random.PRNGKey(6), 8)
    s_same = env1.reset_batch(key, 8)
    assert np.abs(s_other.obs - s_same.obs).max() > 1e-3
    single = env1.reset(jax.random.split(key, 8)[3])
    np.testing.assert_array_equal(single.obs, s_same.obs[3])


# ----------------------------------------------------------------------------------------------------
# backend agreement (MJX vs native MuJoCo)
# ----------------------------------------------------------------------------------------------------

STEPS, BATCH = 50, 4


def _agreement_inputs(env):
    rng = np.random.default_rng(7)
    t = np.arange(STEPS)
    a = np.asarray(worm.traveling_wave_gait(t, env.control_dt))[:, None, :] * np.ones((1, BATCH, 1))
    a = np.clip(a + 0.3 * rng.standard_normal(a.shape), -1, 1)
    d = np.clip(0.3 * rng.standard_normal((STEPS, BATCH, env.disturbance_size)), -1, 1)
    return a, d


def _mjx_rollout(env, key, a, d, t0=0):
    def body(s, ad):
        s = jax.vmap(env.step)(s, ad[0], ad[1])
        return s, (s.data.qpos, s.obs, s.reward, s.done)

    def run(key, a, d):
        s = env.reset_batch(key, BATCH)
        s = s.replace(info={**s.info, "t": s.info["t"] + t0})
        return jax.lax.scan(body, s, (a, d))[1]

    return [np.asarray(x) for x in jax.jit(run)(key, a, d)]


def _enable_x64():
    if hasattr(jax, "enable_x64"):  # jax >= 0.8
        return jax.enable_x64(True)
    from jax.experimental import enable_x64  # older jax

    return enable_x64()


def test_backend_agreement_float64():
    """Identical semantics: in float64 with a converged constraint solver the two backends agree to
    round-off (measured ~1e-13) for 50 control steps; tolerance 1e-9 on qpos. (With the default 6 Newton
    iterations the solvers stop at slightly different points under full-torque contacts: ~2e-7 after one
    step; the float32 test below covers the default settings.)"""
    key = jax.random.PRNGKey(8)
    converged = dict(iterations=30, ls_iterations=20, tolerance=1e-12)
    with _enable_x64():
        envm = worm.make("tail3", "mjx", **converged)
        envn = worm.make("tail3", "mujoco", nthread=1, **converged)
        a, d = _agreement_inputs(envn)
        qm, om, rm, _ = _mjx_rollout(envm, key, a, d)
        qn, on, rn = _native_rollout(envn, key, a, d)
    assert qm.dtype == np.float64
    np.testing.assert_allclose(qm, qn, rtol=0, atol=1e-9)
    np.testing.assert_allclose(om, on, rtol=0, atol=1e-8)
    np.testing.assert_allclose(rm, rn, rtol=0, atol=1e-7)  # reward = 100 × displacement (cm)
    assert np.abs(qn[-1, :, 0]).max() > 0.05  # the worms did move


def test_backend_agreement_float32():
    """Default float32 MJX against float64 MuJoCo: round-off grows through contact events (measured
    ~6e-5 after 50 steps), so the tolerance is 1e-3 (m, rad) on every qpos coordinate for 50 control
    steps and 0.05 cm on the returns; also checks MJX ``done``."""
    key = jax.random.PRNGKey(8)
    envm = worm.make("tail3", "mjx")
    envn = worm.make("tail3", "mujoco", nthread=1)
    a, d = _agreement_inputs(envn)
    qm, om, rm, done = _mjx_rollout(envm, key, a, d, t0=470)
    qn, on, rn = _native_rollout(envn, key, a, d)
    assert qm.dtype == np.float32
    err = np.abs(qm - qn).max(axis=(1, 2))
    assert err.max() < 1e-3, err
    np.testing.assert_allclose(rm.sum(0), rn.sum(0), rtol=0, atol=0.05)  # returns (cm)
    np.testing.assert_array_equal(done[:, 0], (np.arange(STEPS) + 471 >= 500).astype(np.float32))


def test_mjx_reset_deterministic():
    env = worm.make("tail2", "mjx")
    s1 = env.reset_batch(jax.random.PRNGKey(9), 3)
    s2 = env.reset_batch(jax.random.PRNGKey(9), 3)
    s3 = env.reset_batch(jax.random.PRNGKey(10), 3)
    np.testing.assert_array_equal(np.asarray(s1.obs), np.asarray(s2.obs))
    assert np.abs(np.asarray(s1.obs) - np.asarray(s3.obs)).max() > 1e-3
    n = worm.make("tail2", "mujoco", nthread=1).reset_batch(jax.random.PRNGKey(9), 3)
    np.testing.assert_allclose(np.asarray(s1.obs), n.obs, atol=1e-7)  # same initial state


# ----------------------------------------------------------------------------------------------------
# Gymnasium
# ----------------------------------------------------------------------------------------------------

@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum):UserWarning")
@pytest.mark.parametrize("task", TASKS)
def test_gymnasium_check_env(task):
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(envs.ENV_IDS[task])
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3 * N_JOINTS[task] + 5,) and env.action_space.shape == (4,)
    env.close()


def test_gymnasium_disturbance_sources():
    import gymnasium

    # nominal (default): N(0, σ0) clipped to 3σ0, reported in info and in the next observation
    env = gymnasium.make("lira/WormTail3-v0")
    obs, _ = env.reset(seed=0)
    lay = worm.observation_layout("tail3")
    ds = []
    for t in range(500):
        obs, r, term, trunc, info = env.step(worm.traveling_wave_gait(t))
        ds.append(info["disturbance"])
        np.testing.assert_array_equal(obs[lay["prev_disturbance"]], info["disturbance"])
        assert not term and trunc == (t == 499)
    ds = np.array(ds)
    assert np.abs(ds).max() <= 0.2 + 1e-12 and 0.055 < ds.std() < 0.075
    assert info["tip_x"] > 2.0  # the gait crawled > 2 m in 25 s
    # the same seed gives the same episode
    env2 = gymnasium.make("lira/WormTail3-v0")
    obs2, _ = env2.reset(seed=0)
    obs1, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs1, obs2)
    # zero, a callable, and a Brownian episode (std over the episode = k σ0 before clipping)
    env = gymnasium.make("lira/WormTail2-v0", disturbance="zero")
    env.reset(seed=1)
    assert np.all(env.step(np.zeros(4))[4]["disturbance"] == 0.0)
    env = gymnasium.make("lira/WormTail2-v0", disturbance=lambda obs, rng: np.array([0.5, -0.25]))
    env.reset(seed=1)
    np.testing.assert_array_equal(env.step(np.zeros(4))[4]["disturbance"], [0.5, -0.25])
    env = gymnasium.make("lira/WormTail4-v0", disturbance="brownian", disturbance_scale=3.0)
    env.reset(seed=2)
    ds = np.array([env.step(np.zeros(4))[4]["disturbance"] for _ in range(500)])
    np.testing.assert_allclose(ds.std(axis=0, ddof=1), 3 * evaluate.SIGMA0, rtol=0.05)
    with pytest.raises(ValueError, match="disturbance"):
        gymnasium.make("lira/WormTail2-v0", disturbance="uniform")


RENDER_SCRIPT = """
import gymnasium, numpy as np, envs
from gymnasium.utils.env_checker import check_env
env = gymnasium.make("lira/WormTail3-v0", render_mode="rgb_array", width=160, height=120)
check_env(env.unwrapped)
env.reset(seed=0)
for t in range(10):
    env.step(np.zeros(4))
frame = env.render()
assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8, (frame.shape, frame.dtype)
assert frame.std() > 5.0, frame.std()  # not a blank image
env.close()
print("RENDER_OK")
"""


def test_gymnasium_render_rgb_array():
    """Renders offscreen in a subprocess with MUJOCO_GL=egl (needs libegl1 + Mesa; see docs/worm.md),
    so a missing GL stack fails only this test."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "JAX_PLATFORMS": "cpu"}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", RENDER_SCRIPT], env=env, capture_output=True, text=True,
                         timeout=300, cwd=root)
    assert "RENDER_OK" in out.stdout, (
        "offscreen rendering failed (headless Linux needs MUJOCO_GL=egl and "
        "`apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri`):\n" + out.stderr[-3000:])


def test_gymnasium_check_env_passes_headless_with_mujoco_gl_unset():
    """On a display-less machine with MUJOCO_GL unset, ``import envs`` chooses EGL, so Gymnasium's checker (which
    renders an rgb_array env) passes without the user knowing about MuJoCo's GL backends; nothing is printed at exit."""
    code = """
import gymnasium, envs
from gymnasium.utils.env_checker import check_env
for kw in ({"render_mode": "rgb_array", "width": 64, "height": 48}, {}):
    env = gymnasium.make("lira/WormTail3-v0", **kw)
    check_env(env.unwrapped)
    if kw:
        env.reset(seed=0)
        assert env.render().shape == (48, 64, 3)
print("CHECKED", __import__("os").environ["MUJOCO_GL"])
"""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "CHECKED egl" in proc.stdout
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr, proc.stderr[-2000:]


@pytest.mark.parametrize("backend", ["mujoco", "mjx"])
def test_the_estimated_previous_disturbance_follows_the_applied_one(backend):
    """prev_disturbance="estimate": the observation's tail torques come from inverse dynamics over the control
    step's last physics step; on random commands they equal the applied ones to ~1e-5 (native, float64) or ~1e-3
    (MJX, float32) of the maximum torque; everything else in the observation is the command mode's."""
    envs_ = {m: worm.make("tail3", backend, prev_disturbance=m) for m in ("command", "estimate")}
    sl = worm.observation_layout("tail3")["prev_disturbance"]
    rng = np.random.default_rng(0)
    n = 4
    states = {m: e.reset_batch(jax.random.key(0), n) for m, e in envs_.items()}
    errs = []
    for t in range(30):
        a = rng.uniform(-1, 1, (n, 4))
        d = np.clip(rng.normal(0, 0.3, (n, 3)), -1, 1)
        states = {m: envs_[m].step_batch(states[m], a, d) for m in states}
        est, cmd = np.asarray(states["estimate"].obs), np.asarray(states["command"].obs)
        tol = 1e-9 if backend == "mujoco" else 1e-4  # MJX: float32, the control step compiled in two parts
        np.testing.assert_allclose(np.delete(est, np.r_[sl], axis=1), np.delete(cmd, np.r_[sl], axis=1),
                                   rtol=tol, atol=tol)
        np.testing.assert_allclose(cmd[:, sl], d, rtol=1e-6, atol=1e-6)
        errs.append(est[:, sl] - d)
    rmse = float(np.sqrt(np.mean(np.square(errs))))
    assert rmse < (1e-4 if backend == "mujoco" else 2e-2), rmse
    assert rmse > 0  # an estimate, not a copy
    with pytest.raises(ValueError, match="WormConfig.prev_disturbance"):
        worm.make("tail3", backend, prev_disturbance="sensor")
