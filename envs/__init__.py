"""Environments for lira_jax: the worm tasks (``envs.worm``) and the simulated quadruped."""
