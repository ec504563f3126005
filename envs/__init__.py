"""Environments for lira_jax: the worm tasks (``envs.worm``) and the simulated quadruped.

Importing ``envs`` registers the Gymnasium ids ``lira/WormTail2-v0``, ``lira/WormTail3-v0`` and
``lira/WormTail4-v0`` (entry point ``envs.gym:WormGymEnv``; MuJoCo and JAX load only on ``make``).
"""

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


register_worm_envs()
