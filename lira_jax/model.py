"""World models of LiRA (paper §"Restricted normalizing flows", appendix "Learning conditions").

- Disturbance-marginalized model p_w(s', r | s, a; θ): the common architecture maps [s, a] to the
  location and scale of a diagonal Gaussian over y = [s', r] (``marginal``).
- Disturbance-aware model p_w(s', r | s, a; d, θ): that Gaussian pushed through a restricted
  normalizing flow (RNF) whose linear-rational-spline parameters come from the small architecture
  conditioned on the disturbance d (``rnf_params``). The spline is odd and acts in the standardized
  coordinates z = (y − loc)/scale of the Gaussian, so both models share the same mean
  (the RNF property the paper relies on). ``flow="transformable"`` swaps in the ordinary (non-odd)
  conditional spline for the paper's −RNF ablation.

Only functions of explicit parameters; ``WorldModel`` is a flax module whose ``apply`` is used with
``method=``.
"""
from __future__ import annotations

import flax.linen as linen
import jax
import jax.numpy as jnp
from jax.scipy.stats import norm

from lira_jax import flows
from lira_jax.nn import common_mlp, small_mlp, squareplus

FLOW_KINDS = ("odd", "transformable")


class WorldModel(linen.Module):
    """Both models in one module (they share the Gaussian base, as in the paper).

    Fields:
      obs_dim: size of s (and of the s' part of y).
      reward_dim: number of reward components (1 for the worm, 4 for the quadruped).
      num_bins: spline bins K of the RNF.
      flow: "odd" (RNF, the paper) or "transformable" (standard CNF, −RNF ablation).
      bound: spline half-width B in standardized coordinates (identity tails outside).
      transformability: α of the RNF (paper: 0.99).
      residual: predict s' as s + f(s, a) (a deviation, docs/deviations.md); rewards are never residual.
      min_scale: floor added to the Gaussian scale.
      input_shift, input_scale: fixed per-dimension statistics of s ([obs_dim] tuples, or empty for
        none); the network sees (s − shift) / scale (a deviation, docs/deviations.md).
      output_scale: fixed per-dimension scale of the outputs ([obs_dim + reward_dim], or empty): the
        network's location (residual s' − s and r) and scale outputs are multiplied by it.
    """

    obs_dim: int
    reward_dim: int = 1
    num_bins: int = 8
    flow: str = "odd"
    bound: float = 3.0
    transformability: float = 0.99
    residual: bool = True
    min_scale: float = 1e-3
    input_shift: tuple = ()
    input_scale: tuple = ()
    output_scale: tuple = ()

    @property
    def out_dim(self) -> int:
        return self.obs_dim + self.reward_dim

    @property
    def spline_kind(self) -> str:
        return self.flow

    def setup(self):
        if self.flow not in FLOW_KINDS:
            raise ValueError(f"WorldModel.flow: got {self.flow!r}; allowed: {FLOW_KINDS}")
        self.base = common_mlp(2 * self.out_dim)
        self.conditioner = small_mlp(self.out_dim * flows.num_params(self.flow, self.num_bins))

    def marginal(self, s, a):
        """(loc, scale) of p_w(y | s, a; θ), y = [s', r]; shapes [..., obs_dim + reward_dim]."""
        h = self.base(jnp.concatenate([normalize_state(self, s), a], axis=-1))
        loc, raw_scale = jnp.split(h, 2, axis=-1)
        scale = squareplus(raw_scale)
        if self.output_scale:
            out_scale = jnp.asarray(self.output_scale, loc.dtype)
            loc, scale = loc * out_scale, scale * out_scale
        if self.residual:
            pad = jnp.zeros(s.shape[:-1] + (self.reward_dim,), s.dtype)
            loc = loc + jnp.concatenate([s, pad], axis=-1)
        return loc, scale + self.min_scale

    def rnf_params(self, d):
        """Raw spline parameters [..., out_dim, P] of the RNF conditioned on the disturbance d."""
        raw = self.conditioner(d)
        return raw.reshape(raw.shape[:-1] + (self.out_dim, -1))

    def __call__(self, s, a, d):
        loc, scale = self.marginal(s, a)
        return loc, scale, self.rnf_params(d)


def normalize_state(stats, s):
    """(s − input_shift) / input_scale with the fixed statistics of ``stats`` (identity when empty)."""
    if stats.input_scale:
        shift = jnp.asarray(stats.input_shift, s.dtype) if stats.input_shift else 0.0
        return (s - shift) / jnp.asarray(stats.input_scale, s.dtype)
    return s


def split_target(model: WorldModel, y):
    """Split y = [s', r] into (s', r)."""
    return y[..., : model.obs_dim], y[..., model.obs_dim:]


def log_prob_marginal(y, loc, scale):
    """ln p_w(s', r | s, a; θ): diagonal Gaussian, summed over the event axis."""
    return jnp.sum(norm.logpdf(y, loc, scale), axis=-1)


def log_prob_aware(model: WorldModel, y, loc, scale, raw):
    """ln p_w(s', r | s, a; d, θ): the Gaussian pushed through the (restricted) spline flow."""
    return flows.rnf_log_prob(
        y, loc, scale, raw, kind=model.spline_kind, num_bins=model.num_bins,
        bound=model.bound, alpha=model.transformability)


def gap_per_dim(model: WorldModel, y, loc, scale, raw):
    """ln p_w(y | s, a; d, θ) − ln p_w(y | s, a; θ) per dimension of y = [s', r], shape [..., D].

    Both models factorize over the dimensions (diagonal Gaussian; the RNF's spline acts on each standardized
    dimension, conditioned on d), so this sums to the light-robust gap of eq:light_robust:
    ``gap_per_dim(...).sum(-1) == log_prob_aware(...) - log_prob_marginal(...)``. It shows which parts of
    the state the gap comes from.
    """
    e, ld = flows.transform((y - loc) / scale, raw, kind=model.spline_kind, num_bins=model.num_bins,
                            bound=model.bound, alpha=model.transformability, inverse=True)
    return norm.logpdf(e) + ld - norm.logpdf((y - loc) / scale)


def sample_aware(model: WorldModel, key, loc, scale, raw):
    """A sample of p_w(s', r | s, a; d, θ) (reparameterized)."""
    return flows.rnf_sample(
        key, loc, scale, raw, kind=model.spline_kind, num_bins=model.num_bins,
        bound=model.bound, alpha=model.transformability)


def mean_step(model: WorldModel, params, s, a):
    """The mean prediction used by MPC: (s'_mean, r_mean) of the disturbance-marginalized model.

    With an odd flow this is also the mean of the disturbance-aware model (RNF keeps the mean).
    """
    loc, _ = model.apply(params, s, a, method=WorldModel.marginal)
    return split_target(model, loc)


def mean_rollout_return(model: WorldModel, params, s0, actions, unroll: bool = False):
    """Sum of predicted rewards (all components, utility = sum) along the mean rollout.

    s0: [obs_dim]; actions: [N, H, action_dim] → returns [N]. This is AccelMPPI's ``returns_fn``.
    ``unroll``: the H steps as straight-line code (``lax.scan(unroll=True)``), same arithmetic.
    """
    def step(s, a):
        s_next, r = mean_step(model, params, s, a)
        return s_next, jnp.sum(r, axis=-1)

    s = jnp.broadcast_to(s0, (actions.shape[0],) + s0.shape)
    _, rewards = jax.lax.scan(step, s, jnp.swapaxes(actions, 0, 1), unroll=bool(unroll))
    return jnp.sum(rewards, axis=0)
