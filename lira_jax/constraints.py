"""Constraint machinery of LiRA: gradient reversal, the light-robust residual, the slack, λ and MMB.

Every function is pure and works per sample or per batch with an optional validity ``mask`` (a
minibatch of the one-epoch replay may be only partly filled; padded rows must not count).

Equation labels refer to the paper (arXiv 2409.19617):
- eq:light_robust — δ = ln p_w(s',r|s,a;d,θ) − ln p_w(s',r|s,a;θ) − ρ + Δ(s;η)
- eq:slack        — the ε-insensitive loss ℓ^Δ of the slack (appendix "Auto-tuning of λ")
- eq:mmb          — midrange-mean balancing: L^{θ,φ} = γ L^mid + (1−γ) L^mea, L^γ = γ (L^mea − L^mid)
- Alg. 1          — L^λ = −(1/N) Σ_i λ δ_i

Each loss carries gradient only into its own variables (Alg. 1: "L^x has the computational graph only
for x"): the functions below stop the gradient of every other input explicitly, so that one total
loss can be differentiated once with respect to all parameters.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from lira_jax.nn import masked_mean, squmoid

sg = jax.lax.stop_gradient


# --------------------------------------------------------------------------------------------------
# Gradient reversal (Ganin et al. 2016; building-blocks.md §6)
# --------------------------------------------------------------------------------------------------
@jax.custom_vjp
def grl(x, scale=1.0):
    """Gradient reversal layer: identity forward, cotangent multiplied by ``-scale`` backward.

    ``scale`` is an ordinary (possibly traced) argument; it receives a zero cotangent. Works on any
    pytree ``x``.
    """
    return x


def _grl_fwd(x, scale):
    return x, scale


def _grl_bwd(scale, g):
    return jax.tree.map(lambda t: -scale * t, g), jnp.zeros_like(scale)


grl.defvjp(_grl_fwd, _grl_bwd)


# --------------------------------------------------------------------------------------------------
# Bounded scalars: λ, γ ∈ [0, 1] and the slack Δ ∈ [0, Δ_max], all through Squmoid
# --------------------------------------------------------------------------------------------------
SQUMOID_B = 4.0


def bounded(raw, upper=1.0):
    """Map an unconstrained value to (0, upper) with Squmoid (the paper bounds Δ with Squmoid)."""
    return upper * squmoid(raw, SQUMOID_B)


def bounded_inverse(value, upper=1.0):
    """Inverse of :func:`bounded`: the raw value whose image is ``value`` (0 < value < upper)."""
    t = 2.0 * jnp.asarray(value) / upper - 1.0
    return t * jnp.sqrt(SQUMOID_B / (1.0 - t * t))


def slack(raw, delta_max):
    """Slack Δ(s; η) ∈ (0, Δ_max) of eq:light_robust, bounded by Squmoid (appendix "Learning conditions")."""
    return bounded(raw, delta_max)


# --------------------------------------------------------------------------------------------------
# Light robustness (eq:light_robust, eq:slack, Alg. 1)
# --------------------------------------------------------------------------------------------------
def light_robust_gap(log_p_aware, log_p_marginal):
    """Per-sample gap ln p_w(s',r|s,a;d,θ) − ln p_w(s',r|s,a;θ) (the quantity the constraint bounds by ρ)."""
    return log_p_aware - log_p_marginal


def light_robust_residual(gap, rho, delta):
    """δ = gap − ρ + Δ (eq:light_robust, second line). Zero when the inequality is met with slack Δ."""
    return gap - rho + delta


def lambda_loss(lam, residual, mask=None):
    """L^λ = −(1/N) Σ_i λ_i δ_i (Alg. 1, appendix "Auto-tuning of λ"); gradient only into λ.

    λ rises when δ > 0 on average (the disturbance degrades prediction by more than ρ) and falls when
    δ < 0. ``lam`` may be a scalar or per-sample (state-dependent λ(s; ζ)).
    """
    lam = jnp.broadcast_to(lam, residual.shape)
    return -masked_mean(lam * sg(residual), mask)


def in_band(residual, epsilon):
    """|δ| ≤ ε: the rows where eq:slack's loss is λΔ (shrink the slack) instead of |δ|."""
    return jnp.abs(residual) <= epsilon


def slack_loss(gap, rho, delta, lam, epsilon, mask=None):
    """L^η = (1/N) Σ_i ℓ^Δ_i with the ε-insensitive loss of eq:slack; gradient only into Δ (i.e. η).

    ℓ^Δ = λ Δ          if |δ| ≤ ε   (inside the band: shrink the slack, weighted by λ)
        = |δ|          otherwise    (outside: make the equality δ = 0 hold through Δ)
    """
    residual = light_robust_residual(sg(gap), rho, delta)
    inside = in_band(sg(residual), epsilon)
    lam = jnp.broadcast_to(sg(lam), residual.shape)
    per_sample = jnp.where(inside, lam * delta, jnp.abs(residual))
    return masked_mean(per_sample, mask)


# --------------------------------------------------------------------------------------------------
# Midrange-mean balancing (eq:mmb)
# --------------------------------------------------------------------------------------------------
class MMBOut(NamedTuple):
    loss: jax.Array  # L^{θ,φ}: gradient into the per-sample losses (θ, φ), γ stopped
    gamma_loss: jax.Array  # L^γ: gradient only into γ
    mean: jax.Array  # L^mea (value)
    midrange: jax.Array  # L^mid (value)


def mmb(losses, gamma, mask=None):
    """Midrange-mean balancing, eq:mmb.

    L^mea = mean_i ℓ_i, L^mid = (min_i ℓ_i + max_i ℓ_i) / 2 over the valid samples;
    L^{θ,φ} = γ L^mid + (1 − γ) L^mea with γ stopped; L^γ = γ (L^mea − L^mid) with the losses stopped.
    Minimising L^γ moves γ → 1 when L^mid > L^mea (emphasise the worst cases) and γ → 0 when
    L^mid < L^mea (the paper's itemised behaviours under eq:mmb, which write β for γ).
    """
    if mask is None:
        mask = jnp.ones(losses.shape, bool)
    mask = mask.astype(bool)
    mean = masked_mean(losses, mask)
    lo = jnp.min(jnp.where(mask, losses, jnp.inf))
    hi = jnp.max(jnp.where(mask, losses, -jnp.inf))
    any_valid = jnp.any(mask)
    midrange = jnp.where(any_valid, 0.5 * (lo + hi), 0.0)
    mean = jnp.where(any_valid, mean, 0.0)
    g = sg(gamma)
    loss = g * midrange + (1.0 - g) * mean
    gamma_loss = gamma * (sg(mean) - sg(midrange))
    return MMBOut(loss, gamma_loss, mean, midrange)


def mmb_weights(losses, gamma, mask=None):
    """The per-sample weights w_i = ∂L^{θ,φ}/∂ℓ_i of eq:mmb (used by the score-function −HRG ablation)."""
    return jax.grad(lambda l: mmb(l, gamma, mask).loss)(losses)
