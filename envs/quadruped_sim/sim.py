"""``QuadrupedSim``: the MuJoCo robot with its base controller, as a plain Python API (no network).

>>> sim = QuadrupedSim(seed=0)
>>> obs = sim.reset()                                  # [84] float32, after standing up (settle_time)
>>> obs, info = sim.step([0.5, 0, 0, 0], [0.0, 0.0])  # one 20 Hz control step = 5 internal ticks

``step`` applies the command (action a ∈ [−1, 1]^4, virtual horizontal force in N, both clipped) for
``ticks_per_command`` ticks of the 100 Hz controller, each ``substeps`` physics steps, and returns the
observation at the end (layout ``lira_jax.quadruped.OBS_LAYOUT``) and an info dict with the ground truth
(body pose, displacement, contacts, fall flags) that a real robot could not report.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from lira_jax.quadruped import OBS_DIM, OBS_LAYOUT

from .controller import (ControllerState, controller_init, controller_tick, leg_state, stiffness_of, stride_of,
                         walking_phase)
from .model import LEGS, SENSOR_NOISE, QuadrupedConfig, hip_positions, leg_ik, neutral_feet, quadruped_xml


class QuadrupedSim:
    """The simulated robot: MuJoCo physics + the app:quad base controller + the 84-dim observation.

    Stateful (it owns a ``mujoco.MjData``); deterministic for a given ``seed`` and command sequence.

    Args:
      seed: seeds the initial joint perturbation and the sensor noise (reseed with ``reset(seed=...)``).
      config: :class:`QuadrupedConfig` (all constants).
    """

    def __init__(self, seed: int = 0, config: QuadrupedConfig | None = None):
        self.config = config if config is not None else QuadrupedConfig()
        self.model = mujoco.MjModel.from_xml_string(quadruped_xml(self.config))
        self.data = mujoco.MjData(self.model)
        self._torso = self.model.body("torso").id
        self._torso_geom = self.model.geom("torso").id
        self._floor = self.model.geom("floor").id
        self._foot_geoms = np.array([self.model.geom(f"{n}_foot").id for n in LEGS])
        self._gyro = slice(self.model.sensor("imu_gyro").adr[0], self.model.sensor("imu_gyro").adr[0] + 3)
        self._acc = slice(self.model.sensor("imu_acc").adr[0], self.model.sensor("imu_acc").adr[0] + 3)
        self._seed = int(seed)
        self._rng = np.random.default_rng(self._seed)
        self._ctrl: ControllerState = controller_init(self.config)
        self._estop = False
        self._fallen = False
        self._step = 0
        self._start_xy = np.zeros(2)
        self._last_info: dict = {}
        self._tick_info: dict = {}
        self._obs = np.zeros(OBS_DIM, np.float32)
        self.reset()

    # ------------------------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Internal (episode) time of the base controller, s."""
        return self._ctrl.t

    @property
    def episode_step(self) -> int:
        return self._step

    @property
    def fallen(self) -> bool:
        return self._fallen

    @property
    def estopped(self) -> bool:
        return self._estop

    @property
    def phase(self) -> float:
        """Walking-cycle phase t / T_cycle mod 1."""
        return float(np.mod(self._ctrl.t / self.config.cycle_period, 1.0))

    @property
    def body_position(self) -> np.ndarray:
        return self.data.xpos[self._torso].copy()

    @property
    def total_mass(self) -> float:
        return float(np.sum(self.model.body_mass))

    @property
    def observation(self) -> np.ndarray:
        """The latest observation (of ``reset`` or the last ``end_step``)."""
        return self._obs.copy()

    @property
    def info(self) -> dict:
        """The info dict of the latest observation."""
        return dict(self._last_info)

    @property
    def smoothed_action(self) -> np.ndarray:
        """ā, the base controller's smoothed action (updated every tick)."""
        return self._ctrl.a_bar.copy()

    def estop(self, on: bool = True) -> None:
        """Safe stop: the stride commands are replaced by 0 (the robot stands), stiffness/forces still apply.

        Cleared by ``estop(False)`` or ``reset``.
        """
        self._estop = bool(on)

    # ------------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start a new episode: place the robot standing, let it settle, restart the internal time."""
        c = self.config
        if seed is not None:
            self._seed = int(seed)
            self._rng = np.random.default_rng(self._seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q0 = leg_ik(neutral_feet(c) - hip_positions(c), c.thigh_length, c.shank_length, c.knee_range)
        q0 = q0.reshape(12) + self._rng.uniform(-c.init_joint_noise, c.init_joint_noise, 12)
        d.qpos[:3] = [0.0, 0.0, c.stand_body_height + 0.005]
        d.qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
        d.qpos[7:] = q0
        d.ctrl[:] = q0
        mujoco.mj_forward(m, d)
        self._ctrl = controller_init(c)
        self._estop = False
        self._fallen = False
        for _ in range(int(round(c.settle_time / c.control_timestep))):
            self._tick(np.zeros(4), np.zeros(2))
        # the episode starts now: internal time (walking phase) from 0, ā and Δ keep their settled values
        self._ctrl = self._ctrl._replace(t=0.0)
        self._step = 0
        self._start_xy = d.xpos[self._torso, :2].copy()
        self._fallen = False
        self._obs = self._observe()
        self._tick_info = {}
        self._last_info = self._info(self._tick_info)
        return self._obs.copy()

    def step(self, action, force_xy_N=(0.0, 0.0)):
        """Advance one control step (``ticks_per_command`` ticks at 100 Hz) under a held command.

        Args:
          action: [4] = [a^stp_x, a^stp_y, a^imp_x, a^imp_y], clipped to [−1, 1].
          force_xy_N: [2] virtual horizontal force on the body, N, each component clipped to ±max_force;
            added to the impedance model of the legs that are ideally in stance.
        Returns:
          (obs [84] float32, info dict with the keys :meth:`info_keys`).
        """
        for _ in range(self.config.ticks_per_command):
            self.tick(action, force_xy_N)
        return self.end_step()

    def tick(self, action, force_xy_N=(0.0, 0.0)) -> None:
        """One tick of the internal 100 Hz loop (the real-time server calls this on the wall clock)."""
        action = np.asarray(action, dtype=float).reshape(4)
        force = np.asarray(force_xy_N, dtype=float).reshape(2)
        if not (np.all(np.isfinite(action)) and np.all(np.isfinite(force))):
            raise ValueError(f"QuadrupedSim: non-finite command action={action}, force={force}")
        self._tick_info = self._tick(action, force)

    def end_step(self):
        """Close a control step: count it, and return (observation, info) of the current state."""
        self._step += 1
        self._obs = self._observe()
        self._last_info = self._info(self._tick_info)
        return self._obs.copy(), dict(self._last_info)

    @staticmethod
    def info_keys() -> tuple:
        return ("time", "step", "fallen", "out_of_field", "terminated", "estop", "body_pos", "body_quat",
                "body_vel", "tilt_deg", "displacement_xy", "foot_contact", "stance", "stride", "stiffness",
                "force_xy", "contact_force")

    # ------------------------------------------------------------------------------------------------
    def _sensors(self):
        d, c = self.data, self.config
        q, dq, tau = d.qpos[7:].copy(), d.qvel[6:].copy(), d.actuator_force.copy()
        gyro, acc = d.sensordata[self._gyro].copy(), d.sensordata[self._acc].copy()
        if c.sensor_noise_scale > 0:
            s, r = c.sensor_noise_scale, self._rng
            q += r.normal(0, s * SENSOR_NOISE["joint_pos"], 12)
            dq += r.normal(0, s * SENSOR_NOISE["joint_vel"], 12)
            tau += r.normal(0, s * SENSOR_NOISE["joint_torque"], 12)
            gyro += r.normal(0, s * SENSOR_NOISE["imu_gyro"], 3)
            acc += r.normal(0, s * SENSOR_NOISE["imu_acc"], 3)
        return q, dq, tau, gyro, acc

    def _tick(self, action: np.ndarray, force: np.ndarray) -> dict:
        c = self.config
        if self._estop:
            action = np.concatenate([np.zeros(2), np.asarray(action)[2:]])
        q, dq, tau, _, _ = self._sensors()
        legs = leg_state(c, q, dq, tau)
        q_target, self._ctrl, info = controller_tick(c, self._ctrl, legs, action, force)
        self.data.ctrl[:] = q_target
        for _ in range(c.substeps):
            mujoco.mj_step(self.model, self.data)
        if self._check_fall():
            self._fallen = True
        return info

    def _observe(self) -> np.ndarray:
        q, dq, tau, gyro, acc = self._sensors()
        legs = leg_state(self.config, q, dq, tau)
        obs = np.zeros(OBS_DIM)
        L = OBS_LAYOUT
        obs[L["joint_pos"]] = q
        obs[L["joint_vel"]] = dq
        obs[L["joint_torque"]] = tau
        obs[L["leg_pos"]] = legs.pos.reshape(12)
        obs[L["leg_vel"]] = legs.vel.reshape(12)
        obs[L["leg_force"]] = legs.force.reshape(12)
        obs[L["imu_gyro"]] = gyro
        obs[L["imu_acc"]] = acc
        obs[L["phase"]] = walking_phase(self.config, self._ctrl.t)
        obs[L["prev_action"]] = self._ctrl.a_bar
        return obs.astype(np.float32)

    def _tilt_cos(self) -> float:
        return float(self.data.xmat[self._torso].reshape(3, 3)[2, 2])

    def _check_fall(self) -> bool:
        c, d = self.config, self.data
        if self._tilt_cos() < math.cos(math.radians(c.fall_tilt_deg)):
            return True
        if d.xpos[self._torso, 2] < c.fall_height:
            return True
        for i in range(d.ncon):
            g = (d.contact[i].geom1, d.contact[i].geom2)
            if self._torso_geom in g and self._floor in g:
                return True
        return False

    def _foot_contacts(self):
        """([4] bool contact, [4, 3] world contact force on each foot from the floor, N)."""
        d, m = self.data, self.model
        touch = np.zeros(4, bool)
        fw = np.zeros((4, 3))
        buf = np.zeros(6)
        for i in range(d.ncon):
            con = d.contact[i]
            for l, g in enumerate(self._foot_geoms):
                if g in (con.geom1, con.geom2):
                    touch[l] = True
                    mujoco.mj_contactForce(m, d, i, buf)
                    f = con.frame.reshape(3, 3).T @ buf[:3]      # contact frame -> world, on geom2
                    fw[l] += f if con.geom2 == g else -f
        return touch, fw

    def _info(self, tick_info: dict) -> dict:
        d, c = self.data, self.config
        disp = d.xpos[self._torso, :2] - self._start_xy
        out_of_field = bool(np.linalg.norm(disp) > c.field_radius)
        touch, fw = self._foot_contacts()
        return {
            "time": self._ctrl.t,
            "step": self._step,
            "fallen": self._fallen,
            "out_of_field": out_of_field,
            "terminated": self._fallen or out_of_field,
            "estop": self._estop,
            "body_pos": d.xpos[self._torso].copy(),
            "body_quat": d.xquat[self._torso].copy(),
            "body_vel": d.qvel[:3].copy(),
            "tilt_deg": math.degrees(math.acos(max(-1.0, min(1.0, self._tilt_cos())))),
            "displacement_xy": disp,
            "foot_contact": touch,
            "stance": np.asarray(tick_info.get("stance", np.ones(4, bool))).copy(),
            "stride": np.asarray(tick_info.get("stride", stride_of(c, self._ctrl.a_bar[:2]))).copy(),
            "stiffness": np.asarray(tick_info.get("stiffness", stiffness_of(c, self._ctrl.a_bar[2:]))).copy(),
            "force_xy": np.asarray(tick_info.get("force_xy", np.zeros(2))).copy(),
            "contact_force": fw,
        }
