"""Environments for lira_jax: the worm tasks (``envs.worm``) and the simulated quadruped.

Importing ``envs`` registers the Gymnasium ids ``lira/WormTail2-v0``, ``lira/WormTail3-v0`` and
``lira/WormTail4-v0`` (entry point ``envs.gym:WormGymEnv``; MuJoCo and JAX load only on ``make``).

On a Linux machine without a display, importing ``envs`` before MuJoCo selects MuJoCo's EGL backend for offscreen
rendering (``MUJOCO_GL=egl``) unless ``MUJOCO_GL`` is already set, so ``render_mode="rgb_array"`` works headless.
"""
import os
import platform
import sys

ENV_IDS = {"tail2": "lira/WormTail2-v0", "tail3": "lira/WormTail3-v0", "tail4": "lira/WormTail4-v0"}


def register_worm_envs() -> None:
    """Register the worm tasks with Gymnasium (idempotent; a no-op without gymnasium)."""
    try:
        import gymnasium
    except ImportError:  # gymnasium is a dependency, but keep `import envs` usable without it
        return
    for task, env_id in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="envs.gym:WormGymEnv", kwargs={"task": task})


def _headless_gl() -> None:
    """``MUJOCO_GL=egl`` on a display-less Linux when unset and MuJoCo has not chosen its backend yet (it reads the
    variable once, when its renderer module is imported)."""
    if (platform.system() == "Linux" and "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY")
            and not os.environ.get("WAYLAND_DISPLAY") and "mujoco.rendering.classic.gl_context" not in sys.modules):
        os.environ["MUJOCO_GL"] = "egl"


_headless_gl()
register_worm_envs()
