"""The quadruped of the paper's real-robot demonstration (section "Real-robot demonstration", app:quad).

This package holds the host side: the learning rule on the q-VAE latent (``learner``), the rewards and the
termination rule computed from the observation (``rewards``), the UDP link protocol (``link``) and the
host loop. This module itself only defines the shared constants, and imports nothing heavy (no jax),
so that the simulated robot and the link protocol can import it cheaply.

Observation (84 floats, appendix app:quad's list; every producer and consumer uses ``OBS_LAYOUT``):

=================  =========  =====================================================================
name               slice      content
=================  =========  =====================================================================
``joint_pos``      0:12       joint positions, 4 legs × [hip abduction, hip flexion, knee] (FL, FR,
                              RL, RR), rad
``joint_vel``      12:24      joint velocities, rad/s
``joint_torque``   24:36      joint torques (estimated), N·m
``leg_pos``        36:48      foot positions relative to the body frame, per leg [x, y, z], m
``leg_vel``        48:60      foot velocities (body frame), m/s
``leg_force``      60:72      foot forces (body frame, from the joint torques through the Jacobian), N
``imu_gyro``       72:75      IMU angular velocity (body frame), rad/s
``imu_acc``        75:78      IMU linear acceleration (body frame), m/s²
``phase``          78:80      [sin, cos] of 2π t / T_cycle of the walking trajectory (internal time)
``prev_action``    80:84      previous smoothed actions ā = [ā^stp_x, ā^stp_y, ā^imp_x, ā^imp_y] ∈ [−1, 1]
=================  =========  =====================================================================

Action a ∈ [−1, 1]^4 = [a^stp_x, a^stp_y, a^imp_x, a^imp_y] (stride scales, horizontal stiffness scales).
Disturbance d ∈ [−1, 1]^2 (normalized); the physical virtual force is ``MAX_FORCE_N * d`` (x, y), applied by
the robot's base controller to the impedance model of the stance legs.
"""
from __future__ import annotations

#: Observation layout (name -> slice of the 84-dim observation). Contiguous, in this order.
OBS_LAYOUT = {
    "joint_pos": slice(0, 12),
    "joint_vel": slice(12, 24),
    "joint_torque": slice(24, 36),
    "leg_pos": slice(36, 48),
    "leg_vel": slice(48, 60),
    "leg_force": slice(60, 72),
    "imu_gyro": slice(72, 75),
    "imu_acc": slice(75, 78),
    "phase": slice(78, 80),
    "prev_action": slice(80, 84),
}
#: The two halves of ``prev_action``: smoothed stride scales ā^stp and stiffness scales ā^imp.
PREV_STRIDE = slice(80, 82)
PREV_IMPEDANCE = slice(82, 84)

OBS_DIM = 84
ACTION_DIM = 4
DISTURBANCE_DIM = 2
#: q-VAE latent state size (app:quad: "compresses them to the 28-dimensional latent state space").
LATENT_DIM = 28
#: Rewards r1..r4 are predicted as a vector (utility = their sum).
REWARD_DIM = 4
NUM_LEGS = 4
LEG_ORDER = ("FL", "FR", "RL", "RR")
#: Bound of the virtual horizontal disturbance force, N (app:quad: d ∈ [−150, 150] N).
MAX_FORCE_N = 150.0
#: Control period (20 fps, app:quad) and the episode length (600 steps = 30 s).
CONTROL_PERIOD_S = 0.05
EPISODE_STEPS = 600

__all__ = [
    "OBS_LAYOUT", "PREV_STRIDE", "PREV_IMPEDANCE", "OBS_DIM", "ACTION_DIM", "DISTURBANCE_DIM", "LATENT_DIM",
    "REWARD_DIM", "NUM_LEGS", "LEG_ORDER", "MAX_FORCE_N", "CONTROL_PERIOD_S", "EPISODE_STEPS",
]
