"""Gymnasium API for the worm tasks: ``lira/WormTail2-v0``, ``lira/WormTail3-v0``, ``lira/WormTail4-v0``.

``import envs`` registers them (:func:`register_worm_envs`). They run the native MuJoCo backend of
:mod:`envs.worm` (same observation, reward and initial-state draw as ``envs.worm.make(task, "mujoco")``);
the tail torques come from a configurable disturbance source, in normalized units (1 = the tail's
maximum torque):

* ``"nominal"`` (default): i.i.d. N(0, sigma0^2), sigma0 = 0.2/3, clipped to ``d_max`` (default 3 sigma0);
* ``"zero"``: no disturbance;
* ``"brownian"``: one episode of :func:`lira_jax.evaluate.brownian_disturbance` with scale
  ``disturbance_scale`` (k, default 3), drawn at every reset;
* a callable ``fn(obs, rng) -> array[disturbance_size]`` (``rng``: the env's ``np_random``).

The disturbance applied at a step is returned in ``info["disturbance"]`` and appears in the next
observation (``prev_disturbance``), as in the paper.
"""

from __future__ import annotations

import atexit
import weakref
from typing import Any, Callable

import gymnasium
import numpy as np
from gymnasium import spaces

from envs import worm
from lira_jax import evaluate
from envs import ENV_IDS, register_worm_envs  # noqa: F401  (re-exported)

DISTURBANCE_KINDS = ("nominal", "zero", "brownian")


def _close_renderer(ref) -> None:
    env = ref()
    if env is not None:
        env.close()


class WormGymEnv(gymnasium.Env):
    """One worm of :mod:`envs.worm` (native MuJoCo) behind the Gymnasium API."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str = "tail3", disturbance: str | Callable = "nominal",
                 disturbance_scale: float = 3.0, sigma0: float = evaluate.SIGMA0,
                 d_max: float | None = None, render_mode: str | None = None,
                 width: int = 480, height: int = 320, **worm_options: Any):
        if not (callable(disturbance) or disturbance in DISTURBANCE_KINDS):
            raise ValueError(f"WormGymEnv: disturbance={disturbance!r}; allowed: {DISTURBANCE_KINDS} or a "
                             "callable fn(obs, rng) -> array[disturbance_size]")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"WormGymEnv: render_mode={render_mode!r}; allowed: None or 'rgb_array'")
        if not sigma0 > 0:
            raise ValueError(f"WormGymEnv: sigma0={sigma0!r}; allowed: a number > 0")
        self._env = worm.make(task, "mujoco", nthread=1, **worm_options)
        self.task = task
        self.disturbance = disturbance
        self.disturbance_scale = float(disturbance_scale)
        self.sigma0 = float(sigma0)
        self.d_max = 3.0 * self.sigma0 if d_max is None else float(d_max)
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self._env.obs_size,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (self._env.action_size,), np.float32)
        self.disturbance_space = spaces.Box(-1.0, 1.0, (self._env.disturbance_size,), np.float32)
        self._state = None
        self._episode_disturbance = None
        self._renderer = None
        self._render_data = None

    @property
    def worm_env(self) -> worm.Env:
        """The underlying ``envs.worm`` Env (native backend)."""
        return self._env

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import jax

        super().reset(seed=seed)
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        init_key, dist_key = jax.random.split(key)
        self._state = self._env.reset(init_key)
        if self.disturbance == "brownian":
            self._episode_disturbance = np.asarray(evaluate.brownian_disturbance(
                dist_key, self._env.episode_length, self._env.disturbance_size, self.disturbance_scale,
                self.sigma0), np.float64)
        return self._state.obs.copy(), self._info(np.zeros(self._env.disturbance_size))

    def _draw_disturbance(self) -> np.ndarray:
        k = self._env.disturbance_size
        if self.disturbance == "zero":
            return np.zeros(k)
        if self.disturbance == "nominal":
            return np.clip(self.np_random.normal(0.0, self.sigma0, k), -self.d_max, self.d_max)
        if self.disturbance == "brownian":
            t = min(int(self._state.info["t"]), self._episode_disturbance.shape[0] - 1)
            return self._episode_disturbance[t]
        d = np.asarray(self.disturbance(self._state.obs.copy(), self.np_random), np.float64).reshape(-1)
        if d.shape != (k,):
            raise ValueError(f"WormGymEnv: the disturbance callable returned shape {d.shape}; expected ({k},)")
        return d

    def step(self, action):
        if self._state is None:
            raise RuntimeError("WormGymEnv.step called before reset")
        d = self._draw_disturbance()
        self._state = self._env.step(self._state, np.asarray(action, np.float64), d)
        truncated = bool(self._state.info["t"] >= self._env.episode_length)
        return (self._state.obs.copy(), float(self._state.reward), False, truncated,
                self._info(np.clip(d, -1.0, 1.0)))

    def _info(self, d) -> dict:
        return {"tip_x": float(self._state.metrics["tip_x"]), "disturbance": d,
                "t": int(self._state.info["t"])}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import mujoco

        model = self._env.mj_model
        if self._renderer is None:
            self._renderer = mujoco.Renderer(model, self.height, self.width)
            self._render_data = mujoco.MjData(model)
            # freed at exit before MuJoCo's EGL teardown (atexit runs last-registered first)
            atexit.register(_close_renderer, weakref.ref(self))
        # draw from a scratch MjData so that rendering cannot change the simulated trajectory
        if self._state is not None:
            self._render_data.qpos[:] = self._state.datas[0].qpos
            self._render_data.qvel[:] = self._state.datas[0].qvel
        mujoco.mj_forward(model, self._render_data)
        self._renderer.update_scene(self._render_data, camera="side")
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
