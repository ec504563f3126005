"""The simulated quadruped's constants, its MJCF and its analytical leg kinematics.

Frames and conventions (used by the controller, the observation and the tests):

* **Body frame**: origin at the centre of the four hip joints, x forward, y left, z up (the torso's own
  frame; the torso's centre of mass is at that origin). Foot positions, velocities and forces of the
  observation are in this frame.
* **Legs** in the order FL, FR, RL, RR (``lira_jax.quadruped.LEG_ORDER``); hip joint l at
  ``hip_positions()[l] = (±hip_x, ±hip_y, 0)``. Each leg has three hinges through the hip point (no
  lateral offset): hip abduction ``q0`` about +x (q0 > 0 moves the foot to +y), hip flexion ``q1``
  about +y (q1 > 0 swings the foot backward), knee ``q2`` about +y; the knee bends backward (q2 < 0).
  The foot point is the centre of the foot sphere, ``thigh + shank`` below the hip when q = 0.
* With ``v = (−l1 sin q1 − l2 sin(q1+q2), 0, −l1 cos q1 − l2 cos(q1+q2))`` the foot relative to its
  hip is ``R_x(q0) v``; :func:`leg_fk`, :func:`leg_jacobian` and :func:`leg_ik` implement it
  in closed form (tested against MuJoCo's own kinematics).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from lira_jax import checks

LEGS = ("FL", "FR", "RL", "RR")
JOINTS = ("abduction", "flexion", "knee")
#: (sign of x, sign of y) of each leg's hip in the body frame
LEG_SIGNS = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
#: trot: the diagonal pairs FL+RR and FR+RL alternate (phase offsets as fractions of the gait cycle)
TROT_OFFSETS = np.array([0.0, 0.5, 0.5, 0.0])
MODES = ("realtime", "lockstep")


@dataclasses.dataclass(frozen=True)
class QuadrupedConfig:
    """Every constant of the simulated robot and of its base controller (app:quad).

    Values marked *paper* are from the appendix "Task configuration of quadrupedal robot"; the others
    are choices of this simulation (docs/quadruped.md "Simulated robot" has the table, and
    docs/deviations.md records why).
    """

    # -- body (paper: ~15 kg so that 150 N is about its weight; stride ratio 0.24 : 0.16 = body ratio) --
    torso_mass: float = 11.0          # kg; + 4 legs x 1.0 kg = 15 kg
    hip_mass: float = 0.4             # kg, the abduction motor housing at the hip
    thigh_mass: float = 0.4           # kg (capsule incl. knee motor share)
    shank_mass: float = 0.15          # kg
    foot_mass: float = 0.05           # kg
    hip_x: float = 0.18               # m, hips at (±hip_x, ±hip_y): 0.36 x 0.24 m footprint, ratio 1.5
    hip_y: float = 0.12
    torso_half_size: tuple = (0.22, 0.09, 0.05)   # m, box (visual + the fall-detecting floor contact)
    thigh_length: float = 0.2         # m
    shank_length: float = 0.2         # m
    foot_radius: float = 0.02         # m
    # -- actuation: moteus-like joint PD as MuJoCo position actuators (force = kp (q* - q) - kv dq) --
    kp: float = 250.0                 # N m / rad
    kv: float = 5.0                   # N m s / rad
    torque_limit: float = 30.0        # N m
    joint_armature: float = 0.01      # kg m^2, reflected rotor inertia
    joint_damping: float = 0.05       # N m s / rad, gearbox friction
    knee_range: tuple = (-2.8, -0.05)  # rad (the knee never straightens: keeps the IK branch)
    # -- contact --
    friction: float = 1.0             # rubber foot on a floor
    # -- timing (paper: internal control 100 Hz, commands every 5 ticks = 20 Hz) --
    physics_timestep: float = 0.002   # s; 5 physics substeps per 0.01 s controller tick
    control_timestep: float = 0.01    # s, the robot's internal 100 Hz loop
    ticks_per_command: int = 5        # 20 Hz commands / observations
    # -- walking generator (paper: one step per 0.2 s, max stride (0.24, 0.16) m, lift <= 0.05 m) --
    step_period: float = 0.2          # s per step; the trot cycle is two steps
    max_stride: tuple = (0.24, 0.16)  # m, foot travel per step relative to the body (= body travel)
    dead_zone: float = 0.05           # |ā^stp| below this -> that stride is 0 (paper)
    max_lift: float = 0.05            # m (paper)
    min_lift: float = 0.02            # m, lift of the smallest non-zero stride (the lift grows to max_lift)
    stand_height: float = 0.28        # m, foot-centre depth below the hips when standing
    # -- virtual impedance model per leg (paper: k_xy in [1000, 2000] N/m, stiff k_z, common damper) --
    stiffness_range: tuple = (1000.0, 2000.0)  # N/m, k_xy = mid + half-range * ā^imp
    stiffness_z: float = 1.0e5        # N/m (tau_z = D / k_z = 4 ms: the foot tracks the reference height)
    damping: float = 400.0            # N s / m, common to x, y, z (tau_xy = D / k_xy = 0.2..0.4 s)
    max_force: float = 150.0          # N, per-component bound of the virtual disturbance d (paper)
    # -- action smoothing (paper: exponential moving average) --
    ema_alpha: float = 0.2            # per 100 Hz tick: ā <- ā + alpha (a - ā)  (time constant ~45 ms)
    # -- episode / safety --
    settle_time: float = 0.5          # s of standing after a reset before the first observation
    fall_tilt_deg: float = 45.0       # body tilt beyond this -> fallen
    fall_height: float = 0.15         # m, torso origin below this -> fallen
    field_radius: float = 3.0         # m from the episode's start -> out of the field (paper: cable)
    watchdog_timeout: float = 0.25    # s without a command (real-time server) -> safe stop
    init_joint_noise: float = 0.02    # rad, uniform initial joint perturbation (seeded)
    sensor_noise_scale: float = 0.0   # x nominal sensor noise stds (0 = noiseless); see SENSOR_NOISE

    def __post_init__(self):
        need = checks.fields(self)
        for name in ("torso_mass", "hip_mass", "thigh_mass", "shank_mass", "foot_mass", "hip_x", "hip_y",
                     "thigh_length", "shank_length", "foot_radius", "kp", "torque_limit",
                     "physics_timestep", "control_timestep", "step_period", "max_lift", "stand_height",
                     "stiffness_z", "damping", "max_force", "fall_height", "field_radius",
                     "watchdog_timeout"):
            v = getattr(self, name)
            need(checks.is_real(v, finite=False) and v > 0, name, "a positive number")
        for name in ("kv", "joint_armature", "joint_damping", "friction", "min_lift", "settle_time",
                     "init_joint_noise", "sensor_noise_scale"):
            need(checks.is_real(getattr(self, name), 0.0, finite=False), name, "a number >= 0")
        need(checks.is_int(self.ticks_per_command, 1), "ticks_per_command", "an integer >= 1")
        substeps = self.control_timestep / self.physics_timestep
        need(abs(substeps - round(substeps)) < 1e-9 and round(substeps) >= 1, "physics_timestep",
             "control_timestep / an integer")
        need(len(self.torso_half_size) == 3 and all(v > 0 for v in self.torso_half_size), "torso_half_size",
             "three positive half sizes")
        need(len(self.max_stride) == 2 and all(v > 0 for v in self.max_stride), "max_stride",
             "two positive lengths (x, y) in m")
        lo, hi = self.stiffness_range
        need(0 < lo <= hi, "stiffness_range", "0 < low <= high (N/m)")
        need(0 <= self.dead_zone < 1, "dead_zone", "0 <= dead_zone < 1")
        need(self.min_lift <= self.max_lift, "min_lift", "<= max_lift")
        need(0 < self.ema_alpha <= 1, "ema_alpha", "0 < alpha <= 1")
        need(0 < self.fall_tilt_deg < 90, "fall_tilt_deg", "0 < deg < 90")
        lo, hi = self.knee_range
        need(-math.pi < lo < hi < 0, "knee_range", "-pi < low < high < 0")
        reach = self.thigh_length + self.shank_length
        need(self.stand_height < 0.95 * reach, "stand_height", f"< 0.95 (thigh + shank) = {0.95 * reach:.3f} m")
        need(self.stand_height + self.foot_radius > self.torso_half_size[2] + 0.05, "stand_height",
             "high enough that the torso clears the floor by 5 cm")

    # -- derived --
    @property
    def substeps(self) -> int:
        return int(round(self.control_timestep / self.physics_timestep))

    @property
    def command_period(self) -> float:
        return self.control_timestep * self.ticks_per_command

    @property
    def cycle_period(self) -> float:
        """Trot cycle T_cycle: each diagonal pair swings once, so two steps."""
        return 2.0 * self.step_period

    @property
    def leg_mass(self) -> float:
        return self.hip_mass + self.thigh_mass + self.shank_mass + self.foot_mass

    @property
    def total_mass(self) -> float:
        return self.torso_mass + 4 * self.leg_mass

    @property
    def stand_body_height(self) -> float:
        """Height of the body-frame origin above the floor with the feet at the neutral stance."""
        return self.stand_height + self.foot_radius


#: nominal sensor noise standard deviations (multiplied by ``sensor_noise_scale``)
SENSOR_NOISE = {"joint_pos": 1e-3, "joint_vel": 2e-2, "joint_torque": 5e-2, "imu_gyro": 1e-2,
                "imu_acc": 5e-2}


def hip_positions(config: QuadrupedConfig) -> np.ndarray:
    """[4, 3] hip joint positions in the body frame."""
    out = np.zeros((4, 3))
    out[:, 0] = LEG_SIGNS[:, 0] * config.hip_x
    out[:, 1] = LEG_SIGNS[:, 1] * config.hip_y
    return out


def neutral_feet(config: QuadrupedConfig) -> np.ndarray:
    """[4, 3] neutral (standing) foot positions in the body frame: straight below the hips."""
    out = hip_positions(config)
    out[:, 2] = -config.stand_height
    return out


# ----------------------------------------------------------------------------------------------------
# analytical kinematics (batched over legs: q [..., 3] -> [..., 3])
# ----------------------------------------------------------------------------------------------------

def leg_fk(q: np.ndarray, l1: float, l2: float) -> np.ndarray:
    """Foot position relative to its hip (body axes) for joint angles q = [q0, q1, q2]."""
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    vx = -l1 * np.sin(q1) - l2 * np.sin(q1 + q2)
    vz = -l1 * np.cos(q1) - l2 * np.cos(q1 + q2)
    return np.stack([vx, -np.sin(q0) * vz, np.cos(q0) * vz], axis=-1)


def leg_jacobian(q: np.ndarray, l1: float, l2: float) -> np.ndarray:
    """d(foot position)/dq, [..., 3 (xyz), 3 (joints)]."""
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    s0, c0 = np.sin(q0), np.cos(q0)
    s1, c1, s12, c12 = np.sin(q1), np.cos(q1), np.sin(q1 + q2), np.cos(q1 + q2)
    vz = -l1 * c1 - l2 * c12
    dvx1, dvz1 = -l1 * c1 - l2 * c12, l1 * s1 + l2 * s12
    dvx2, dvz2 = -l2 * c12, l2 * s12
    zero = np.zeros_like(q0)
    col0 = np.stack([zero, -c0 * vz, -s0 * vz], axis=-1)
    col1 = np.stack([dvx1, -s0 * dvz1, c0 * dvz1], axis=-1)
    col2 = np.stack([dvx2, -s0 * dvz2, c0 * dvz2], axis=-1)
    return np.stack([col0, col1, col2], axis=-1)


def leg_ik(p: np.ndarray, l1: float, l2: float, knee_range=(-2.8, -0.05)) -> np.ndarray:
    """Analytical inverse of :func:`leg_fk` (knee-backward branch, q2 < 0).

    Targets out of reach are projected onto the reachable shell (the leg length is clipped to the
    range the knee limits allow), so the result is always finite.
    """
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    q0 = np.arctan2(y, -z)
    vz = -np.sqrt(y * y + z * z)          # the foot in the leg's sagittal plane: (x, vz)
    r = np.sqrt(x * x + vz * vz)
    # leg length reachable with the knee inside knee_range (q2 = -pi would fold it completely)
    r_min = math.sqrt(l1 * l1 + l2 * l2 + 2 * l1 * l2 * math.cos(knee_range[0]))
    r_max = math.sqrt(l1 * l1 + l2 * l2 + 2 * l1 * l2 * math.cos(knee_range[1]))
    r_c = np.clip(r, r_min, r_max)
    cos_q2 = (r_c * r_c - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    q2 = -np.arccos(np.clip(cos_q2, -1.0, 1.0))
    alpha = np.arctan2(-x, -vz)           # direction of the foot from straight down, + = backward
    q1 = alpha - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
    return np.stack([q0, q1, q2], axis=-1)


# ----------------------------------------------------------------------------------------------------
# MJCF
# ----------------------------------------------------------------------------------------------------

def quadruped_xml(config: QuadrupedConfig) -> str:
    """MJCF of the robot. Only the feet and the torso collide with the floor (legs pass each other)."""
    c = config
    f = lambda v: f"{v:.10g}"  # noqa: E731
    hx, hy, hz = c.torso_half_size
    legs = ""
    for l, name in enumerate(LEGS):
        sx, sy = LEG_SIGNS[l]
        legs += f"""
      <body name="{name}_hip" pos="{f(sx * c.hip_x)} {f(sy * c.hip_y)} 0">
        <joint name="{name}_abduction" axis="1 0 0" range="-0.8 0.8"/>
        <geom class="link" type="cylinder" size="0.035 0.025" euler="90 0 0" mass="{f(c.hip_mass)}"/>
        <body name="{name}_thigh">
          <joint name="{name}_flexion" axis="0 1 0" range="-2.0 2.0"/>
          <geom class="link" type="capsule" size="0.02" fromto="0 0 0 0 0 {f(-c.thigh_length)}"
                mass="{f(c.thigh_mass)}"/>
          <body name="{name}_shank" pos="0 0 {f(-c.thigh_length)}">
            <joint name="{name}_knee" axis="0 1 0" range="{f(c.knee_range[0])} {f(c.knee_range[1])}"/>
            <geom class="link" type="capsule" size="0.015" fromto="0 0 0 0 0 {f(-c.shank_length)}"
                  mass="{f(c.shank_mass)}"/>
            <geom name="{name}_foot" class="foot" pos="0 0 {f(-c.shank_length)}" size="{f(c.foot_radius)}"
                  mass="{f(c.foot_mass)}"/>
            <site name="{name}_foot" pos="0 0 {f(-c.shank_length)}" size="0.005"/>
          </body>
        </body>
      </body>"""
    actuators = "".join(
        f'\n    <position name="{leg}_{j}" joint="{leg}_{j}" kp="{f(c.kp)}" kv="{f(c.kv)}" '
        f'forcerange="{f(-c.torque_limit)} {f(c.torque_limit)}"/>' for leg in LEGS for j in JOINTS)
    return f"""<mujoco model="lira_quadruped">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{f(c.physics_timestep)}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <default>
    <joint armature="{f(c.joint_armature)}" damping="{f(c.joint_damping)}"/>
    <geom contype="0" conaffinity="0" friction="{f(c.friction)} 0.01 0.001"/>
    <default class="link"><geom rgba="0.3 0.3 0.35 1"/></default>
    <default class="foot"><geom type="sphere" contype="1" conaffinity="0" condim="3" rgba="0.1 0.1 0.1 1"/></default>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="20 20 0.1" contype="0" conaffinity="1" rgba="0.8 0.8 0.8 1"/>
    <body name="torso" pos="0 0 {f(c.stand_body_height)}">
      <freejoint name="root"/>
      <geom name="torso" type="box" size="{f(hx)} {f(hy)} {f(hz)}" mass="{f(c.torso_mass)}"
            contype="1" conaffinity="0" rgba="0.8 0.4 0.1 1"/>
      <site name="imu" pos="0 0 0" size="0.01"/>{legs}
    </body>
  </worldbody>
  <actuator>{actuators}
  </actuator>
  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
  </sensor>
</mujoco>
"""
