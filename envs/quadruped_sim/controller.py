"""The robot's base controller of app:quad, as pure numpy functions over an explicit state.

One call of :func:`controller_tick` is one tick of the robot's internal 100 Hz loop:

1. **Action smoothing** (paper: exponential moving average): ``ā <- ā + α (a - ā)``.
2. **Walking generator** (paper: one step per 0.2 s): stride ``s = s_max ⊙ dz(ā^stp)`` with the dead
   zone ``dz(v) = 0 if |v| < 0.05 else v`` (paper); if both strides are zero the robot stands upright
   (all legs stance, no lift). Otherwise a trot: leg l has the phase ``φ_l = frac(t / T_cycle + o_l)``
   (T_cycle = two steps, o = 0 for FL/RR and 0.5 for FR/RL); stance for φ < 1/2 with the foot moving
   linearly from +s/2 to −s/2 relative to its neutral point (so the body travels +s per step), swing
   for φ ≥ 1/2 back to +s/2 along a cosine profile lifted by ``h sin(π u)``; the lift h grows from
   ``min_lift`` to ``max_lift`` (paper: 0.05 m) with the normalized stride magnitude.
3. **Virtual impedance model** per leg and axis (paper): a spring of stiffness K (k_x, k_y =
   ``mid + half-range · ā^imp`` ∈ [1000, 2000] N/m; a stiff ``k_z``) whose equilibrium is the reference
   foot position, and a damper D common to all axes, driven by the observed leg force plus the virtual
   disturbance d on the legs that are ideally in stance::

       D dΔ/dt + K Δ = −u,    u = f_leg + [d_x, d_y, 0] · 1[stance],    p_cmd = p_ref + Δ

   ``f_leg = J^{-T} τ`` is the force the foot exerts on the ground (body frame), so a push on the body
   toward +x (which makes the feet push the ground toward +x) and a virtual d toward +x both let the
   stance feet yield toward −x relative to the body: the body gives way in the direction of d, by
   ``|d| / k`` at rest. Massless first order, integrated exactly over the tick (zero-order hold on u).
4. **Analytical inverse kinematics** of ``p_cmd`` to the joint targets (joint PD runs in the
   actuators, like the moteus drivers).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .model import TROT_OFFSETS, QuadrupedConfig, hip_positions, leg_fk, leg_ik, leg_jacobian, neutral_feet


class ControllerState(NamedTuple):
    t: float                 # internal time of the episode, s (drives the walking phase)
    a_bar: np.ndarray        # [4] smoothed action ā = [stp_x, stp_y, imp_x, imp_y]
    delta: np.ndarray        # [4, 3] impedance offsets Δ of the foot commands, body frame, m


class LegState(NamedTuple):
    pos: np.ndarray          # [4, 3] foot positions, body frame, m
    vel: np.ndarray          # [4, 3] foot velocities, body frame, m/s
    force: np.ndarray        # [4, 3] force each foot exerts on its surroundings (J^{-T} τ), N


def controller_init(config: QuadrupedConfig) -> ControllerState:
    del config
    return ControllerState(t=0.0, a_bar=np.zeros(4), delta=np.zeros((4, 3)))


def dead_zone(v: np.ndarray, width: float) -> np.ndarray:
    """Paper: a stride scale with |v| below the dead zone is forced to 0 (no rescaling above it)."""
    v = np.asarray(v, dtype=float)
    return np.where(np.abs(v) < width, 0.0, v)


def stride_of(config: QuadrupedConfig, a_bar_stp: np.ndarray) -> np.ndarray:
    """[2] target stride (m per step) from the smoothed stride scales ā^stp ∈ [−1, 1]."""
    return np.asarray(config.max_stride) * dead_zone(np.clip(a_bar_stp, -1.0, 1.0), config.dead_zone)


def stiffness_of(config: QuadrupedConfig, a_bar_imp: np.ndarray) -> np.ndarray:
    """[2] horizontal stiffness (k_x, k_y) in N/m from ā^imp ∈ [−1, 1]: −1 -> low, +1 -> high."""
    lo, hi = config.stiffness_range
    return 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.clip(a_bar_imp, -1.0, 1.0)


def lift_of(config: QuadrupedConfig, stride: np.ndarray) -> float:
    """Leg lift (m): 0 when standing, else min_lift..max_lift growing with the normalized stride."""
    if not np.any(stride != 0.0):
        return 0.0
    m = min(1.0, float(np.linalg.norm(stride / np.asarray(config.max_stride))))
    return config.min_lift + (config.max_lift - config.min_lift) * m


def leg_phases(config: QuadrupedConfig, t: float) -> np.ndarray:
    """[4] phases φ_l ∈ [0, 1) of the trot (FL/RR together, FR/RL half a cycle later)."""
    return np.mod(t / config.cycle_period + TROT_OFFSETS, 1.0)


def walking_phase(config: QuadrupedConfig, t: float) -> np.ndarray:
    """Observation entry 78:80: [sin, cos] of 2π t / T_cycle."""
    w = 2.0 * np.pi * t / config.cycle_period
    return np.array([np.sin(w), np.cos(w)])


def reference_feet(config: QuadrupedConfig, t: float, stride: np.ndarray):
    """Walking trajectory: ([4, 3] reference foot positions in the body frame, [4] ideal stance flags)."""
    ref = neutral_feet(config)
    if not np.any(stride != 0.0):
        return ref, np.ones(4, dtype=bool)          # stand still upright, every leg in stance
    phi = leg_phases(config, t)
    stance = phi < 0.5
    u = np.where(stance, phi, phi - 0.5) * 2.0      # progress within the stance / swing half
    frac = np.where(stance, 0.5 - u, -0.5 + 0.5 * (1.0 - np.cos(np.pi * u)))
    ref[:, :2] += frac[:, None] * stride[None, :]
    ref[:, 2] += np.where(stance, 0.0, lift_of(config, stride) * np.sin(np.pi * u))
    return ref, stance


def leg_state(config: QuadrupedConfig, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> LegState:
    """Forward kinematics and Jacobian of the measured joints (q, dq, τ as [12], leg-major)."""
    q, dq, tau = (np.asarray(x, dtype=float).reshape(4, 3) for x in (q, dq, tau))
    l1, l2 = config.thigh_length, config.shank_length
    jac = leg_jacobian(q, l1, l2)
    pos = hip_positions(config) + leg_fk(q, l1, l2)
    vel = np.einsum("lij,lj->li", jac, dq)
    # f = J^{-T} τ as damped least squares (J J^T + ε² I)^{-1} J τ: ε = 1 mm keeps a straightened leg finite
    jjt = np.einsum("lij,lkj->lik", jac, jac) + (1e-3 ** 2) * np.eye(3)
    force = np.linalg.solve(jjt, np.einsum("lij,lj->li", jac, tau)[..., None])[..., 0]
    return LegState(pos, vel, force)


def controller_tick(config: QuadrupedConfig, state: ControllerState, legs: LegState, action: np.ndarray,
                    force_xy: np.ndarray):
    """One 100 Hz tick: returns (joint targets [12], new state, info dict).

    ``action`` ∈ [−1, 1]^4 and ``force_xy`` (N, virtual force on the body) are clipped here.
    """
    c = config
    action = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    force_xy = np.clip(np.asarray(force_xy, dtype=float), -c.max_force, c.max_force)
    a_bar = state.a_bar + c.ema_alpha * (action - state.a_bar)
    stride = stride_of(c, a_bar[:2])
    k = np.concatenate([stiffness_of(c, a_bar[2:]), [c.stiffness_z]])
    ref, stance = reference_feet(c, state.t, stride)
    u = legs.force.copy()
    u[:, :2] += stance[:, None] * force_xy[None, :]
    decay = np.exp(-k * c.control_timestep / c.damping)
    rest = -u / k
    delta = rest + (state.delta - rest) * decay[None, :]
    cmd = ref + delta
    q_target = leg_ik(cmd - hip_positions(c), c.thigh_length, c.shank_length, c.knee_range).reshape(12)
    info = {"stride": stride, "stiffness": k[:2], "stance": stance, "foot_ref": ref, "foot_cmd": cmd,
            "force_xy": force_xy}
    return q_target, ControllerState(state.t + c.control_timestep, a_bar, delta), info
