"""The worm-type robot tasks Tail2 / Tail3 / Tail4 (paper: "Numerical verification", appendix app:worm).

A planar (forward x, vertical z, gravity) chain of ``n_joints + 1`` equal capsule segments, 1 m long
in total and 10 kg, with ``n_joints`` = 6 / 7 / 8 torque-actuated hinges limited to ±30°. The 4 joints on
the head side (+x end) take the agent's action; the remaining 2–4 tail-side joints take the disturbance,
whose maximum torque is half the head's. Physics runs at 100 Hz; every command is held for 5 physics
steps (control at 20 Hz); an episode is 500 control steps (no early termination); the reward is
``r = 100 (x' - x)`` for the forward position ``x`` of the head tip.

Two backends share one ``mujoco.MjModel`` (same options, so they agree):

* ``backend="mjx"``: pure-JAX ``reset(key) -> WormState`` / ``step(state, action, disturbance)`` for one
  worm (vmap them over thousands and run them in ``lax.scan``), plus jitted ``reset_batch`` /
  ``step_batch`` conveniences.
* ``backend="mujoco"``: native MuJoCo on the host. ``reset_batch(key, n)`` (one key, split into n, or an
  [n] key array: one per worm) / ``step_batch(state,
  actions, disturbances)`` on numpy arrays; the state holds ``mujoco.MjData`` objects that are
  **advanced in place** (the returned state shares them with the one passed in). ``reset`` / ``step``
  are the single-worm versions.

Actions and disturbances are in normalized units: they are clipped to [-1, 1] and multiplied by the
head / tail maximum torque (the actuator gear). The observation (size ``3 n_joints + 5``) is
``[joint angles (n), joint velocities (n), previous normalized torques (n): head = previous action,
tail = previous disturbance (``prev_disturbance="command"``: the applied command; ``"estimate"``: the tail torques
estimated by inverse dynamics from the joints' motion, as a robot would), root height, root pitch, root forward
velocity, root vertical velocity, root pitch velocity]``; see :func:`observation_layout`. The root body is the middle segment.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, NamedTuple

import numpy as np

from lira_jax import checks

TASK_JOINTS = {"tail2": 6, "tail3": 7, "tail4": 8}
N_HEAD_JOINTS = 4
N_ROOT_OBS = 5
SOLVERS = ("newton", "cg")
CONES = ("pyramidal", "elliptic")
BACKENDS = ("mjx", "mujoco")
PREV_DISTURBANCES = ("command", "estimate")


def _check(cond: bool, field: str, given: Any, allowed: str) -> None:
    checks.require(cond, "WormConfig", field, given, allowed)


@dataclasses.dataclass(frozen=True)
class WormConfig:
    """Every physical and numerical parameter of the worm tasks (docs/worm.md has the table).

    Defaults marked "paper" come from the appendix app:worm; the rest are choices recorded in
    docs/deviations.md ("Worm tasks").
    """

    task: str = "tail3"
    # -- body (paper: 1 m, 10 kg, 6/7/8 joints within ±30°) --
    length: float = 1.0
    mass: float = 10.0
    radius: float = 0.04
    joint_range_deg: float = 30.0
    # -- actuation (paper: tail max torque = half the head's) --
    head_max_torque: float = 25.0
    tail_torque_ratio: float = 0.5
    joint_damping: float = 1.0
    joint_armature: float = 0.05

    # -- contact --
    friction: float = 1.0
    # -- timing (paper: 100 Hz physics, each command held 5 steps, 500 control steps) --
    timestep: float = 0.01
    frame_skip: int = 5
    episode_length: int = 500
    reward_scale: float = 100.0
    # -- initial state: uniform noise on the joint angles, U(-init_joint_noise, +init_joint_noise) rad --
    init_joint_noise: float = 0.05
    # the body starts this far above the floor and drops: lying exactly on it (distance 0) would let
    # float rounding decide which contacts are active, so float32 MJX and float64 MuJoCo would differ
    init_height: float = 0.005
    # -- root body: index of the segment (0 = head) carrying the planar root joints; None = middle --
    root_segment: int | None = None
    # -- constraint solver (identical for both backends) --
    solver: str = "newton"
    iterations: int = 6
    ls_iterations: int = 4
    tolerance: float = 1e-6
    cone: str = "pyramidal"
    # -- the previous disturbance in the observation (app:worm: "estimated based on the dynamics") --
    # "command": the tail torques applied; "estimate": inverse dynamics over the control step's last physics
    # step (finite-difference accelerations of the measured joint velocities, MuJoCo's mj_inverse)
    prev_disturbance: str = "command"

    def __post_init__(self):
        _check(self.task in TASK_JOINTS, "task", self.task, f"one of {sorted(TASK_JOINTS)}")
        for name in ("length", "mass", "radius", "head_max_torque", "tail_torque_ratio", "timestep"):
            v = getattr(self, name)
            _check(isinstance(v, (int, float)) and v > 0, name, v, "a positive number")
        for name in ("joint_damping", "joint_armature", "friction", "init_joint_noise", "init_height",
                     "reward_scale"):
            v = getattr(self, name)
            _check(isinstance(v, (int, float)) and v >= 0, name, v, "a number >= 0")
        _check(0 < self.joint_range_deg < 90, "joint_range_deg", self.joint_range_deg, "0 < deg < 90")
        _check(2 * self.radius < self.length / (TASK_JOINTS[self.task] + 1), "radius", self.radius,
               "2 * radius < segment length (length / (n_joints + 1))")
        for name in ("frame_skip", "episode_length", "iterations", "ls_iterations"):
            v = getattr(self, name)
            _check(isinstance(v, int) and v >= 1, name, v, "an int >= 1")
        _check(self.tolerance >= 0, "tolerance", self.tolerance, "a number >= 0")
        _check(self.solver in SOLVERS, "solver", self.solver, f"one of {SOLVERS}")
        _check(self.cone in CONES, "cone", self.cone, f"one of {CONES}")
        _check(self.prev_disturbance in PREV_DISTURBANCES, "prev_disturbance", self.prev_disturbance,
               f"one of {PREV_DISTURBANCES}")
        if self.root_segment is not None:
            _check(isinstance(self.root_segment, int) and 0 <= self.root_segment <= self.n_joints,
                   "root_segment", self.root_segment, f"None or an int in [0, {self.n_joints}]")
        _check(self.init_joint_noise < math.radians(self.joint_range_deg), "init_joint_noise",
               self.init_joint_noise, "less than the joint range in radians")

    # -- derived sizes --
    @property
    def n_joints(self) -> int:
        return TASK_JOINTS[self.task]

    @property
    def n_segments(self) -> int:
        return self.n_joints + 1

    @property
    def n_tail_joints(self) -> int:
        return self.n_joints - N_HEAD_JOINTS

    @property
    def obs_size(self) -> int:
        return 3 * self.n_joints + N_ROOT_OBS

    @property
    def segment_length(self) -> float:
        """Joint-to-joint pitch; the capsule caps add ``radius`` at both ends, so the body is ``length``."""
        return (self.length - 2 * self.radius) / self.n_segments

    @property
    def segment_mass(self) -> float:
        return self.mass / self.n_segments

    @property
    def tail_max_torque(self) -> float:
        return self.tail_torque_ratio * self.head_max_torque

    @property
    def control_dt(self) -> float:
        return self.timestep * self.frame_skip

    @property
    def root(self) -> int:
        return (self.n_segments - 1) // 2 if self.root_segment is None else self.root_segment


def observation_layout(task: str = "tail3") -> dict[str, slice]:
    """Index ranges of the observation vector (same for both backends and the Gymnasium env)."""
    n = TASK_JOINTS[task]
    layout = {
        "joint_angle": slice(0, n),
        "joint_velocity": slice(n, 2 * n),
        "prev_action": slice(2 * n, 2 * n + N_HEAD_JOINTS),
        "prev_disturbance": slice(2 * n + N_HEAD_JOINTS, 3 * n),
    }
    for i, name in enumerate(("root_height", "root_pitch", "root_vx", "root_vz", "root_pitch_velocity")):
        layout[name] = slice(3 * n + i, 3 * n + i + 1)
    return layout


def output_layout(task: str = "tail3") -> dict[str, slice]:
    """Index ranges of a world model's output y = [s', r]: :func:`observation_layout`, then ``reward``."""
    layout = observation_layout(task)
    n_obs = max(sl.stop for sl in layout.values())
    layout["reward"] = slice(n_obs, n_obs + 1)
    return layout


# ----------------------------------------------------------------------------------------------------
# MJCF
# ----------------------------------------------------------------------------------------------------

def worm_xml(config: WormConfig) -> str:
    """MJCF of the worm. Segment k = 0 (head, +x end) … n (tail); joint j_i links segments i-1 and i.

    Joint angle convention (both branches): q_i > 0 rotates segment i counterclockwise (seen from -y,
    x right, z up) relative to segment i-1. The root segment carries slide-x, slide-z and a pitch
    hinge; it is the middle segment so that the kinematic tree is about half as deep as a head-rooted
    chain (MJX walks the tree level by level, so depth is latency).
    """
    c = config
    L, r, S, R = c.segment_length, c.radius, c.n_segments, c.root
    mass = c.segment_mass

    def geom(k: int, frm: float, to: float) -> str:
        return (f'<geom name="seg{k}" class="body" fromto="{frm:.17g} 0 0 {to:.17g} 0 0" '
                f'size="{r:.17g}" mass="{mass:.17g}"/>')

    # tail branch: child frame at its front end (joint), capsule extends to -x; axis -y: +q = ccw
    tail = ""
    for k in range(R + 1, S):
        pos = -L / 2 if k == R + 1 else -L
        tail += (f'<body name="seg{k}" pos="{pos:.17g} 0 0"><joint name="j{k}" axis="0 -1 0"/>'
                 + geom(k, 0.0, -L))
    tail += "</body>" * (S - R - 1)
    # head branch: child frame at its rear end (joint), capsule extends to +x; axis +y because the
    # child is the *front* segment: theta_{k-1} = theta_k - q_k
    head = ""
    for k in range(R - 1, -1, -1):
        pos = L / 2 if k == R - 1 else L
        head += (f'<body name="seg{k}" pos="{pos:.17g} 0 0"><joint name="j{k + 1}" axis="0 1 0"/>'
                 + geom(k, 0.0, L))
        if k == 0:
            head += f'<site name="head_tip" pos="{L + r:.17g} 0 0" size="{r / 2:.17g}" rgba="1 0.3 0.2 1"/>'
    head += "</body>" * R
    root_tip = (f'<site name="head_tip" pos="{L / 2 + r:.17g} 0 0" size="{r / 2:.17g}" rgba="1 0.3 0.2 1"/>'
                if R == 0 else "")
    motors = "".join(
        f'<motor name="m{i}" joint="j{i}" gear="{(c.head_max_torque if i <= N_HEAD_JOINTS else c.tail_max_torque):.17g}" '
        'ctrllimited="true" ctrlrange="-1 1"/>'
        for i in range(1, c.n_joints + 1))
    # the root segment's center starts at x such that the head tip is at x = 0
    x0 = -(L * R + L / 2 + r)
    return f"""<mujoco model="worm_{c.task}">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="{c.timestep:.17g}" solver="{c.solver.upper() if c.solver == 'cg' else 'Newton'}"
          iterations="{c.iterations}" ls_iterations="{c.ls_iterations}" tolerance="{c.tolerance:.17g}"
          cone="{c.cone}" jacobian="dense" integrator="Euler">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".3 .35 .4" rgb2=".2 .25 .3" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" texuniform="true" reflectance="0.1"/>
  </asset>
  <default>
    <joint type="hinge" limited="true" range="-{c.joint_range_deg:.17g} {c.joint_range_deg:.17g}"
           damping="{c.joint_damping:.17g}" armature="{c.joint_armature:.17g}"/>
    <!-- worm geoms collide only with the floor: contype 1 & floor conaffinity 1; worm-worm 1 & 0 -->
    <default class="body"><geom type="capsule" contype="1" conaffinity="0" condim="3"
        friction="{c.friction:.17g} 0.005 0.0001" rgba="0.85 0.65 0.3 1"/></default>
  </default>
  <worldbody>
    <light name="sun" pos="0 -2 4" dir="0 0.4 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="0" conaffinity="1"
          condim="3" friction="{c.friction:.17g} 0.005 0.0001"/>
    <body name="seg{R}" pos="{x0:.17g} 0 {r:.17g}">
      <camera name="side" pos="0 -2.2 0.35" xyaxes="1 0 0 0 0.2 1" mode="trackcom"/>
      <joint name="root_x" type="slide" axis="1 0 0" limited="false" damping="0" armature="0"/>
      <joint name="root_z" type="slide" axis="0 0 1" limited="false" damping="0" armature="0"/>
      <joint name="root_pitch" type="hinge" axis="0 -1 0" limited="false" damping="0" armature="0"/>
      {geom(R, L / 2, -L / 2)}{root_tip}
      {head}
      {tail}
    </body>
  </worldbody>
  <actuator>{motors}</actuator>
</mujoco>
"""


class _Indices(NamedTuple):
    """qpos/qvel addresses, in joint order j1..jn (MuJoCo orders them by tree traversal)."""
    root_qpos: np.ndarray  # [3]: x, z, pitch
    root_qvel: np.ndarray
    joint_qpos: np.ndarray  # [n]
    joint_qvel: np.ndarray


def build_model(config: WormConfig):
    """The MjModel shared by both backends, and the qpos/qvel addresses in paper order."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(worm_xml(config))
    names = ["root_x", "root_z", "root_pitch"] + [f"j{i}" for i in range(1, config.n_joints + 1)]
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
    qpos = np.array([model.jnt_qposadr[i] for i in ids])
    qvel = np.array([model.jnt_dofadr[i] for i in ids])
    idx = _Indices(qpos[:3], qvel[:3], qpos[3:], qvel[3:])
    # actuators are declared j1..jn, so ctrl = concat(action, disturbance)
    return model, idx


# ----------------------------------------------------------------------------------------------------
# Backend-agnostic task math (xp = numpy or jax.numpy)
# ----------------------------------------------------------------------------------------------------

def head_tip_x(xp, config: WormConfig, qpos, idx: _Indices):
    """Forward position of the head tip from qpos (planar forward kinematics; equals the ``head_tip``
    site's x after ``mj_kinematics``). Segment angles: theta_{k-1} = theta_k - q_k towards the head."""
    L, r, R = config.segment_length, config.radius, config.root
    x0 = -(L * R + L / 2 + r)
    x = x0 + qpos[..., idx.root_qpos[0]]
    theta = qpos[..., idx.root_qpos[2]]
    if R == 0:
        return x + (L / 2 + r) * xp.cos(theta)
    x = x + (L / 2) * xp.cos(theta)
    for k in range(R - 1, -1, -1):
        theta = theta - qpos[..., idx.joint_qpos[k]]  # joint j_{k+1} links segments k and k+1
        x = x + (L + (r if k == 0 else 0.0)) * xp.cos(theta)
    return x


def observe(xp, config: WormConfig, qpos, qvel, prev_ctrl, idx: _Indices):
    """Observation of size 3 n_joints + 5 (layout: :func:`observation_layout`)."""
    root = xp.stack([
        config.radius + qpos[..., idx.root_qpos[1]],  # root height above the floor (starts at radius)
        qpos[..., idx.root_qpos[2]],                  # root pitch (+ = head up)
        qvel[..., idx.root_qvel[0]],
        qvel[..., idx.root_qvel[1]],
        qvel[..., idx.root_qvel[2]],
    ], axis=-1)
    return xp.concatenate([qpos[..., idx.joint_qpos], qvel[..., idx.joint_qvel], prev_ctrl, root], axis=-1)


def initial_joint_noise(key, config: WormConfig):
    """Initial joint angles ~ U(-init_joint_noise, +init_joint_noise) [n_joints], from a jax key.

    Both backends draw the initial state from this function (the native one per worm with
    ``jax.random.split(key, n)``, like ``vmap(reset)``), so one key gives one initial state.
    """
    import jax

    return jax.random.uniform(key, (config.n_joints,), minval=-config.init_joint_noise,
                              maxval=config.init_joint_noise)


def _batch_keys(key, n: int):
    """``n`` keys for ``reset_batch``: ``split(key, n)`` for one key, or the given ``[n]`` key array itself
    (one key per worm, e.g. per agent of a training group)."""
    import jax

    if getattr(key, "ndim", 0) == 1 and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape[0] != n:
            raise ValueError(f"reset_batch: {key.shape[0]} keys for n = {n} worms")
        return key
    return jax.random.split(key, n)


# ----------------------------------------------------------------------------------------------------
# Env container
# ----------------------------------------------------------------------------------------------------

class Env(NamedTuple):
    """A worm task. ``reset``/``step`` act on one worm, ``reset_batch``/``step_batch`` on ``n``."""

    reset: Callable
    step: Callable
    reset_batch: Callable
    step_batch: Callable
    obs_size: int
    action_size: int
    disturbance_size: int
    task: str
    backend: str
    control_dt: float
    episode_length: int
    head_max_torque: float
    tail_max_torque: float
    config: WormConfig
    mj_model: Any
    tip_x: Callable  # qpos -> head tip x (xp chosen by backend)


def make(task: str = "tail3", backend: str = "mjx", *, nthread: int | None = None, **options) -> Env:
    """Build a worm task: ``task`` in tail2/tail3/tail4, ``backend`` in "mjx" / "mujoco".

    ``options`` are :class:`WormConfig` fields (e.g. ``head_max_torque=5.0, iterations=4``).
    ``nthread`` (native backend only): worker threads for ``step_batch`` (default: a quarter
    of the CPU count, 1 to 4; every thread gets at least 4 worms, so batches below 8 run on the calling
    thread).
    """
    if backend not in BACKENDS:
        raise ValueError(f"make: backend={backend!r}; allowed: {BACKENDS}")
    config = WormConfig(task=task, **options)
    if backend == "mjx":
        if nthread is not None:
            raise ValueError("make: nthread applies to backend='mujoco' only")
        return _make_mjx(config)
    return _make_native(config, nthread)


# ----------------------------------------------------------------------------------------------------
# MJX backend
# ----------------------------------------------------------------------------------------------------

def _state_class():
    from flax import struct

    @struct.dataclass
    class WormState:
        """One worm (or a batch, leading axis): mjx Data, obs, reward, done, metrics, info."""

        data: Any
        obs: Any
        reward: Any
        done: Any
        metrics: dict
        info: dict

    return WormState


_WORM_STATE = None


def worm_state_class():
    """The flax.struct ``WormState`` dataclass (created on first use so that importing envs.worm
    does not import flax)."""
    global _WORM_STATE
    if _WORM_STATE is None:
        _WORM_STATE = _state_class()
    return _WORM_STATE


def _make_mjx(config: WormConfig) -> Env:
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    mj_model, idx = build_model(config)
    device = jax.local_devices()[0]  # this process's (MJX's default, jax.devices()[0], may be another process's)
    m = mjx.put_model(mj_model, impl="jax", device=device)
    # uncommitted copies: otherwise an eager reset() returns committed arrays and the first jitted
    # step after it compiles a second time (jit keys on committed-ness)
    template = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)) if isinstance(x, jax.Array) else x,
                                      mjx.make_data(m, impl="jax", device=device))
    qpos0 = jnp.asarray(mj_model.qpos0, dtype=template.qpos.dtype)
    WormState = worm_state_class()
    nu = config.n_joints
    dtype = template.qpos.dtype

    def reset(key):
        noise = initial_joint_noise(key, config).astype(dtype)
        qpos = qpos0.at[idx.joint_qpos].add(noise).at[idx.root_qpos[1]].add(config.init_height)
        data = template.replace(qpos=qpos)
        prev = jnp.zeros((nu,), dtype)
        tip = head_tip_x(jnp, config, qpos, idx)
        return WormState(
            data=data,
            obs=observe(jnp, config, qpos, data.qvel, prev, idx),
            reward=jnp.zeros((), dtype),
            done=jnp.zeros((), dtype),
            metrics={"tip_x": tip, "tip_x0": tip},
            info={"t": jnp.zeros((), jnp.int32)},
        )

    tail_dofs = jnp.asarray(idx.joint_qvel[N_HEAD_JOINTS:])

    def step(state, action, disturbance):
        ctrl = jnp.concatenate([jnp.clip(action, -1.0, 1.0), jnp.clip(disturbance, -1.0, 1.0)]).astype(dtype)
        data = state.data.replace(ctrl=ctrl)
        if config.prev_disturbance == "command":
            data = jax.lax.fori_loop(0, config.frame_skip, lambda _, d: mjx.step(m, d), data)
            prev = ctrl
        else:  # the last physics step's acceleration from the velocities, through inverse dynamics
            before = jax.lax.fori_loop(0, config.frame_skip - 1, lambda _, d: mjx.step(m, d), data)
            data = mjx.step(m, before)
            inv = mjx.inverse(m, before.replace(qacc=(data.qvel - before.qvel) / config.timestep))
            prev = ctrl.at[N_HEAD_JOINTS:].set(inv.qfrc_inverse[tail_dofs] / config.tail_max_torque)
        tip = head_tip_x(jnp, config, data.qpos, idx)
        t = state.info["t"] + 1
        return state.replace(
            data=data,
            obs=observe(jnp, config, data.qpos, data.qvel, prev, idx),
            reward=(config.reward_scale * (tip - state.metrics["tip_x"])).astype(dtype),
            done=(t >= config.episode_length).astype(dtype),
            metrics={**state.metrics, "tip_x": tip},
            info={**state.info, "t": t},
        )

    def _reset_batch(key, n):
        return jax.vmap(reset)(_batch_keys(key, n))

    reset_batch = jax.jit(_reset_batch, static_argnums=1)
    step_batch = jax.jit(jax.vmap(step))
    return Env(reset=reset, step=step, reset_batch=reset_batch, step_batch=step_batch,
               obs_size=config.obs_size, action_size=N_HEAD_JOINTS,
               disturbance_size=config.n_tail_joints, task=config.task, backend="mjx",
               control_dt=config.control_dt, episode_length=config.episode_length,
               head_max_torque=config.head_max_torque, tail_max_torque=config.tail_max_torque,
               config=config, mj_model=mj_model,
               tip_x=lambda qpos: head_tip_x(jnp, config, qpos, idx))


# ----------------------------------------------------------------------------------------------------
# Native MuJoCo backend
# ----------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class NativeWormState:
    """Host state of ``n`` worms (or one worm: unbatched arrays, one MjData).

    ``datas`` are advanced **in place** by ``step_batch``; the returned state shares them.
    """

    datas: tuple
    obs: np.ndarray
    reward: np.ndarray
    done: np.ndarray
    metrics: dict
    info: dict


def _make_native(config: WormConfig, nthread: int | None) -> Env:
    import mujoco

    mj_model, idx = build_model(config)
    if nthread is None:
        # the physics alternates with the wait for the planner and idle workers are slow to wake: few threads win
        cpus = os.cpu_count() or 1
        nthread = 1 if cpus < 4 else min(cpus // 4, 4)
    if not (isinstance(nthread, int) and nthread >= 1):
        raise ValueError(f"make: nthread={nthread!r}; allowed: an int >= 1")
    nu = config.n_joints
    nq, nv = mj_model.nq, mj_model.nv
    pool: list = []  # lazily created ThreadPoolExecutor (kept for the env's lifetime)

    def _gather(datas):
        qpos = np.empty((len(datas), nq))
        qvel = np.empty((len(datas), nv))
        for i, d in enumerate(datas):
            qpos[i] = d.qpos
            qvel[i] = d.qvel
        return qpos, qvel

    def reset_batch(key, n: int) -> NativeWormState:
        import jax

        noise = np.asarray(jax.vmap(lambda k: initial_joint_noise(k, config))(_batch_keys(key, n)), np.float64)
        datas = []
        for i in range(n):
            d = mujoco.MjData(mj_model)
            d.qpos[idx.joint_qpos] += noise[i]
            d.qpos[idx.root_qpos[1]] += config.init_height
            datas.append(d)
        qpos, qvel = _gather(datas)
        tip = head_tip_x(np, config, qpos, idx)
        return NativeWormState(
            datas=tuple(datas),
            obs=observe(np, config, qpos, qvel, np.zeros((n, nu)), idx),
            reward=np.zeros(n), done=np.zeros(n),
            metrics={"tip_x": tip, "tip_x0": tip.copy()}, info={"t": np.zeros(n, np.int32)})

    tail_dofs = idx.joint_qvel[N_HEAD_JOINTS:]
    scratch = threading.local()  # one MjData per thread for the inverse dynamics

    def _estimate(d, v_before, q_before) -> np.ndarray:
        """The tail torques (normalized) that explain the last physics step's motion: mj_inverse at the state
        before it with the finite-difference acceleration."""
        s = getattr(scratch, "data", None)
        if s is None:
            s = scratch.data = mujoco.MjData(mj_model)
        s.qpos[:], s.qvel[:] = q_before, v_before
        s.qacc[:] = (d.qvel - v_before) / config.timestep
        mujoco.mj_inverse(mj_model, s)
        return s.qfrc_inverse[tail_dofs] / config.tail_max_torque

    def _advance(datas, ctrl, qpos, qvel, prev, lo, hi):
        for i in range(lo, hi):
            d = datas[i]
            d.ctrl[:] = ctrl[i]
            if config.prev_disturbance == "command":
                mujoco.mj_step(mj_model, d, config.frame_skip)
            else:
                mujoco.mj_step(mj_model, d, config.frame_skip - 1)
                q_before, v_before = d.qpos.copy(), d.qvel.copy()
                mujoco.mj_step(mj_model, d)
                prev[i, N_HEAD_JOINTS:] = _estimate(d, v_before, q_before)
            qpos[i] = d.qpos
            qvel[i] = d.qvel

    def step_batch(state: NativeWormState, actions, disturbances) -> NativeWormState:
        datas = state.datas
        n = len(datas)
        ctrl = np.concatenate([np.clip(np.asarray(actions, np.float64).reshape(n, N_HEAD_JOINTS), -1, 1),
                               np.clip(np.asarray(disturbances, np.float64).reshape(n, nu - N_HEAD_JOINTS), -1, 1)],
                              axis=1)
        qpos = np.empty((n, nq))
        qvel = np.empty((n, nv))
        prev = ctrl.copy()  # the observed previous torques (the tail's replaced by estimates if asked)
        # mj_step releases the GIL; at least 4 worms per task, or the handoff costs more than it saves
        workers = min(nthread, n // 4)
        if workers <= 1:
            _advance(datas, ctrl, qpos, qvel, prev, 0, n)
        else:
            if not pool:
                pool.append(ThreadPoolExecutor(max_workers=nthread - 1, thread_name_prefix="worm"))
            bounds = np.linspace(0, n, workers + 1).astype(int)
            futures = [pool[0].submit(_advance, datas, ctrl, qpos, qvel, prev, bounds[j], bounds[j + 1])
                       for j in range(1, workers)]
            # the calling thread takes the first share: its work hides the workers' wake-up
            _advance(datas, ctrl, qpos, qvel, prev, bounds[0], bounds[1])
            for f in futures:
                f.result()
        tip = head_tip_x(np, config, qpos, idx)
        t = state.info["t"] + 1
        return NativeWormState(
            datas=datas,
            obs=observe(np, config, qpos, qvel, prev, idx),
            reward=config.reward_scale * (tip - state.metrics["tip_x"]),
            done=(t >= config.episode_length).astype(np.float64),
            metrics={**state.metrics, "tip_x": tip}, info={**state.info, "t": t})

    def _squeeze(s: NativeWormState) -> NativeWormState:
        return NativeWormState(datas=s.datas, obs=s.obs[0], reward=s.reward[0], done=s.done[0],
                               metrics={k: v[0] for k, v in s.metrics.items()},
                               info={k: v[0] for k, v in s.info.items()})

    def _expand(s: NativeWormState) -> NativeWormState:
        return NativeWormState(datas=s.datas, obs=s.obs[None], reward=np.atleast_1d(s.reward),
                               done=np.atleast_1d(s.done),
                               metrics={k: np.atleast_1d(v) for k, v in s.metrics.items()},
                               info={k: np.atleast_1d(v) for k, v in s.info.items()})

    def reset(key) -> NativeWormState:
        # same initial state as the MJX backend's reset(key): noise drawn from `key` itself
        noise = np.asarray(initial_joint_noise(key, config), np.float64)
        d = mujoco.MjData(mj_model)
        d.qpos[idx.joint_qpos] += noise
        d.qpos[idx.root_qpos[1]] += config.init_height
        qpos, qvel = _gather([d])
        tip = head_tip_x(np, config, qpos, idx)
        return _squeeze(NativeWormState(
            datas=(d,), obs=observe(np, config, qpos, qvel, np.zeros((1, nu)), idx),
            reward=np.zeros(1), done=np.zeros(1), metrics={"tip_x": tip, "tip_x0": tip.copy()},
            info={"t": np.zeros(1, np.int32)}))

    def step(state: NativeWormState, action, disturbance) -> NativeWormState:
        return _squeeze(step_batch(_expand(state), np.asarray(action)[None], np.asarray(disturbance)[None]))

    return Env(reset=reset, step=step, reset_batch=reset_batch, step_batch=step_batch,
               obs_size=config.obs_size, action_size=N_HEAD_JOINTS,
               disturbance_size=config.n_tail_joints, task=config.task, backend="mujoco",
               control_dt=config.control_dt, episode_length=config.episode_length,
               head_max_torque=config.head_max_torque, tail_max_torque=config.tail_max_torque,
               config=config, mj_model=mj_model,
               tip_x=lambda qpos: head_tip_x(np, config, qpos, idx))


# ----------------------------------------------------------------------------------------------------
# A hand-written gait (for demonstrations and tests; not used by the learning loop)
# ----------------------------------------------------------------------------------------------------

def traveling_wave_gait(step, control_dt: float = 0.05, frequency: float = 2.0, phase_lag: float = 0.8,
                        amplitude: float = 1.5):
    """Open-loop head action at control step ``step``: ``clip(A sin(2 pi f t + phase_lag * i), -1, 1)``
    for head joints i = 0..3 (t = step * control_dt). The phase grows towards the tail, so the
    bending wave runs from the tail towards the head; with the defaults the worm crawls forward at
    about 0.13-0.23 m/s (docs/worm.md). Works with numpy or jax inputs."""
    xp = np if isinstance(step, (int, float, np.ndarray, np.generic)) else _jnp()
    t = xp.asarray(step) * control_dt
    phase = 2 * np.pi * frequency * xp.asarray(t)[..., None] + phase_lag * xp.arange(N_HEAD_JOINTS)
    return xp.clip(amplitude * xp.sin(phase), -1.0, 1.0)


def _jnp():
    import jax.numpy as jnp

    return jnp


# ----------------------------------------------------------------------------------------------------
# Fixed data statistics for input/output normalization of learned models
# ----------------------------------------------------------------------------------------------------

_STATS_CACHE: dict = {}


def normalization(task: str = "tail3") -> dict:
    """The sweep's fixed network normalization for ``task`` as ``lira.preset`` / ``LiRAConfig`` overrides
    (``input_shift``, ``input_scale``, ``output_scale``) from :func:`data_statistics`."""
    st = data_statistics(task)
    return dict(input_shift=tuple(st["obs_mean"]), input_scale=tuple(st["obs_std"]),
                output_scale=tuple(st["delta_std"]))


def data_statistics(task: str = "tail3", *, worms: int = 16, steps: int = 300, seed: int = 0,
                    **options) -> dict:
    """Per-dimension statistics of the task's data under smooth random actions and nominal noise.

    A fixed, deterministic rollout (native MuJoCo; ``worms`` × ``steps`` control steps of
    a_t = clip(0.7 a_{t-1} + 0.5 ε), d ~ N(0, σ0) clipped to 3σ0) gives ``obs_mean``, ``obs_std`` (of s)
    and ``delta_std`` (of s' − s and of r, concatenated: the output scale of a residual model). Used
    to normalize the world model's inputs and outputs (a deviation, docs/deviations.md); cached.
    """
    key = (task, worms, steps, seed, tuple(sorted(options.items())))
    if key in _STATS_CACHE:
        return _STATS_CACHE[key]
    import jax

    env = make(task, "mujoco", nthread=1, **options)
    rng = np.random.default_rng(seed)
    s = env.reset_batch(jax.random.PRNGKey(seed), worms)
    a = np.zeros((worms, env.action_size))
    obs, deltas = [], []
    sigma0 = 0.2 / 3
    for _ in range(steps):
        a = np.clip(0.7 * a + 0.5 * rng.standard_normal(a.shape), -1, 1)
        d = np.clip(sigma0 * rng.standard_normal((worms, env.disturbance_size)), -3 * sigma0, 3 * sigma0)
        o = s.obs.copy()
        s = env.step_batch(s, a, d)
        obs.append(o)
        deltas.append(np.concatenate([s.obs - o, s.reward[:, None]], axis=1))
    obs, deltas = np.concatenate(obs), np.concatenate(deltas)
    floor = 1e-3
    out = {"obs_mean": obs.mean(0).tolist(), "obs_std": np.maximum(obs.std(0), floor).tolist(),
           "delta_std": np.maximum(deltas.std(0), floor).tolist()}
    _STATS_CACHE[key] = out
    return out
