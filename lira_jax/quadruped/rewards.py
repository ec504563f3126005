"""Rewards r1–r4 and the termination rule of the quadruped task (appendix "Task configuration of
quadrupedal robot", app:quad), computed from one 84-dim observation (``lira_jax.quadruped.OBS_LAYOUT``).

    r1 = 1 − min(1, ‖Σ_l p_{l,xy}‖₂ / 0.2)        body centre stays in place (p: foot positions, body frame)
    r2 = 1 − min(1, Σ_l ‖f_{l,xy}‖₂ / 100)        small horizontal leg forces (f: foot forces, body frame)
    r3 = 1/10 − ‖ā^stp‖₁ / 20                       small strides (ā: the smoothed actions in the observation)
    r4 = 1/10 − ‖ā^imp + 1‖₁ / 40                   low stiffness

"When the min operators in r_{1,2} are activated to clip them, the current episode is terminated":
:func:`terminated` is true when ‖Σ p_xy‖₂/0.2 ≥ 1 or Σ‖f_xy‖₂/100 ≥ 1 (at equality min(1, ·) already equals
its clip value 1, so the rule uses ≥).

The reward of a transition (s, a, s') is computed from the next observation s' (its ā includes the action
just applied). Every function takes an array namespace ``xp``: ``jax.numpy`` (the default; jit- and
vmap-able, e.g. inside a model rollout) or ``numpy`` (no jax dispatch, for a host loop or the simulator).
"""
from __future__ import annotations

from lira_jax.quadruped import NUM_LEGS, OBS_LAYOUT, PREV_IMPEDANCE, PREV_STRIDE

#: The clip scales of r1 (m) and r2 (N): "empirically determined to avoid tipping over".
POSITION_SCALE = 0.2
FORCE_SCALE = 100.0

__all__ = ["POSITION_SCALE", "FORCE_SCALE", "clip_ratios", "rewards", "terminated", "reward_and_done"]


def _xp(xp):
    if xp is None:
        import jax.numpy as jnp

        return jnp
    return xp


def _legs_xy(obs, name, xp):
    v = obs[..., OBS_LAYOUT[name]]
    return xp.reshape(v, v.shape[:-1] + (NUM_LEGS, 3))[..., :2]  # [..., 4, (x, y)]


def clip_ratios(obs, xp=None):
    """The arguments of the two min(1, ·) of r1 and r2: (‖Σ_l p_{l,xy}‖₂ / 0.2, Σ_l ‖f_{l,xy}‖₂ / 100)."""
    xp = _xp(xp)
    obs = xp.asarray(obs)
    p_sum = xp.sum(_legs_xy(obs, "leg_pos", xp), axis=-2)  # [..., 2]
    pos = xp.sqrt(xp.sum(p_sum * p_sum, axis=-1)) / POSITION_SCALE
    f = _legs_xy(obs, "leg_force", xp)
    force = xp.sum(xp.sqrt(xp.sum(f * f, axis=-1)), axis=-1) / FORCE_SCALE
    return pos, force


def rewards(obs, xp=None):
    """[..., 4] = (r1, r2, r3, r4) of app:quad from observations [..., 84]."""
    xp = _xp(xp)
    obs = xp.asarray(obs)
    return _rewards(obs, *clip_ratios(obs, xp), xp)


def _rewards(obs, pos, force, xp):
    r1 = 1.0 - xp.minimum(1.0, pos)
    r2 = 1.0 - xp.minimum(1.0, force)
    r3 = 0.1 - xp.sum(xp.abs(obs[..., PREV_STRIDE]), axis=-1) / 20.0
    r4 = 0.1 - xp.sum(xp.abs(obs[..., PREV_IMPEDANCE] + 1.0), axis=-1) / 40.0
    return xp.stack([r1, r2, r3, r4], axis=-1)


def terminated(obs, xp=None):
    """True where the clip of r1 or r2 is active (app:quad's termination rule); shape [...]."""
    xp = _xp(xp)
    pos, force = clip_ratios(obs, xp)
    return (pos >= 1.0) | (force >= 1.0)


def reward_and_done(obs, xp=None):
    """(rewards [..., 4], terminated [...]) in one pass."""
    xp = _xp(xp)
    obs = xp.asarray(obs)
    pos, force = clip_ratios(obs, xp)
    return _rewards(obs, pos, force, xp), (pos >= 1.0) | (force >= 1.0)
