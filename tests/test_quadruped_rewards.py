"""Tests of lira_jax.quadruped (constants) and lira_jax.quadruped.rewards: r1–r4 of app:quad and the
termination rule, with hand-computed numbers, in numpy and in jax (jit, batched)."""
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import quadruped as Q
from lira_jax.quadruped import rewards as R


def test_layout_is_contiguous_and_matches_sizes():
    parts = list(Q.OBS_LAYOUT.values())
    assert parts[0].start == 0 and parts[-1].stop == Q.OBS_DIM == 84
    assert all(a.stop == b.start for a, b in zip(parts, parts[1:]))
    sizes = {k: v.stop - v.start for k, v in Q.OBS_LAYOUT.items()}
    assert sizes == {"joint_pos": 12, "joint_vel": 12, "joint_torque": 12, "leg_pos": 12, "leg_vel": 12,
                     "leg_force": 12, "imu_gyro": 3, "imu_acc": 3, "phase": 2, "prev_action": 4}
    pa = Q.OBS_LAYOUT["prev_action"]
    assert (Q.PREV_STRIDE.start, Q.PREV_STRIDE.stop, Q.PREV_IMPEDANCE.start, Q.PREV_IMPEDANCE.stop) == (
        pa.start, pa.start + 2, pa.start + 2, pa.stop)
    assert (Q.ACTION_DIM, Q.DISTURBANCE_DIM, Q.LATENT_DIM, Q.REWARD_DIM, Q.MAX_FORCE_N) == (4, 2, 28, 4, 150.0)


def test_no_jax_import_for_constants_and_numpy_rewards():
    code = ("import sys, numpy as np; import lira_jax.quadruped as q; from lira_jax.quadruped import rewards; "
            "r = rewards.rewards(np.zeros(84), np); assert 'jax' not in sys.modules, 'jax imported'; print(r.tolist())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    # at rest: r1 = r2 = 1, r3 = 0.1, r4 = 0.1 - ‖0 + 1‖₁/40 = 0.05
    np.testing.assert_allclose(eval(out.stdout), [1.0, 1.0, 0.1, 0.05], rtol=1e-12)


def _obs(leg_pos=None, leg_force=None, stride=(0.0, 0.0), imp=(0.0, 0.0)):
    o = np.zeros(84)
    if leg_pos is not None:
        o[Q.OBS_LAYOUT["leg_pos"]] = np.asarray(leg_pos, float).ravel()
    if leg_force is not None:
        o[Q.OBS_LAYOUT["leg_force"]] = np.asarray(leg_force, float).ravel()
    o[Q.PREV_STRIDE] = stride
    o[Q.PREV_IMPEDANCE] = imp
    return o


# Hand-computed case: Σ p_xy = (0.02, 0) -> r1 = 1 - 0.02/0.2 = 0.9; Σ ‖f_xy‖ = 5 + 10 + 0 + 13 = 28 ->
# r2 = 0.72; ‖ā^stp‖₁ = 0.6 -> r3 = 0.1 - 0.03 = 0.07; ‖ā^imp + 1‖₁ = 0 + 1.5 -> r4 = 0.1 - 0.0375 = 0.0625.
CASE = _obs(leg_pos=[[0.20, 0.15, -0.3], [0.20, -0.15, -0.3], [-0.20, 0.15, -0.3], [-0.18, -0.15, -0.3]],
            leg_force=[[3, 4, 50], [6, 8, 50], [0, 0, 50], [-5, 12, 40]], stride=(0.2, -0.4), imp=(-1.0, 0.5))
CASE_R = [0.9, 0.72, 0.07, 0.0625]


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_rewards_hand_computed(xp):
    r = np.asarray(R.rewards(xp.asarray(CASE), xp))
    np.testing.assert_allclose(r, CASE_R, rtol=1e-5, atol=1e-6)
    assert not bool(R.terminated(xp.asarray(CASE), xp))
    # extremes of r3 and r4: full strides and full stiffness give 0; zero stride and minimum stiffness 0.1
    r = np.asarray(R.rewards(xp.asarray(_obs(stride=(1.0, -1.0), imp=(1.0, 1.0))), xp))
    np.testing.assert_allclose(r, [1.0, 1.0, 0.0, 0.0], atol=1e-7)
    r = np.asarray(R.rewards(xp.asarray(_obs(stride=(0.0, 0.0), imp=(-1.0, -1.0))), xp))
    np.testing.assert_allclose(r, [1.0, 1.0, 0.1, 0.1], atol=1e-7)


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_termination_exactly_when_a_clip_activates(xp):
    # ‖Σ p_xy‖ = 0.2 exactly (one foot at y = 0.2): r1 clipped to 0, terminated
    at_pos = _obs(leg_pos=[[0.0, 0.2, -0.3], [0, 0, -0.3], [0, 0, -0.3], [0, 0, -0.3]])
    below_pos = _obs(leg_pos=[[0.0, 0.199, -0.3], [0, 0, -0.3], [0, 0, -0.3], [0, 0, -0.3]])
    # Σ ‖f_xy‖ = ‖(60, 80)‖ = 100 exactly: r2 clipped to 0, terminated; (59.9, 80) is not
    at_force = _obs(leg_force=[[60, 80, 10], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    below_force = _obs(leg_force=[[59.9, 80, 10], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    far = _obs(leg_force=[[300, 400, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    batch = xp.asarray(np.stack([at_pos, below_pos, at_force, below_force, far, CASE]))
    r, done = R.reward_and_done(batch, xp)
    np.testing.assert_array_equal(np.asarray(done), [True, False, True, False, True, False])
    np.testing.assert_array_equal(np.asarray(R.terminated(batch, xp)), np.asarray(done))
    r = np.asarray(r)
    assert r[0, 0] == 0.0 and r[1, 0] == pytest.approx(0.005, rel=1e-4)
    assert r[2, 1] == 0.0 and r[4, 1] == 0.0 and r[3, 1] > 0.0  # clipped at 0, never negative
    pos, force = R.clip_ratios(batch, xp)
    np.testing.assert_allclose(np.asarray(pos)[:2], [1.0, 0.995], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(force)[2:5], [1.0, np.hypot(59.9, 80) / 100, 5.0], rtol=1e-6)


def test_rewards_jit_and_batch_shapes():
    batch = jnp.asarray(np.broadcast_to(CASE, (2, 3, 84)).astype(np.float32))
    r, done = jax.jit(R.reward_and_done)(batch)
    assert r.shape == (2, 3, 4) and done.shape == (2, 3) and r.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(r)[1, 2], CASE_R, rtol=1e-5, atol=1e-6)
