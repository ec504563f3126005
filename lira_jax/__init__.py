"""lira_jax: LiRA (Light-Robust Adversary for model-based RL, T. Kobayashi) in JAX/MJX.

Submodules are imported lazily by name (``from lira_jax import flows, mpc``) so that importing the
package does not pull in MuJoCo or matplotlib.
"""

__version__ = "0.1.0"
