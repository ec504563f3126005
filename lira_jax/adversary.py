"""The adversary ϖ(d | s; φ) of LiRA, its prior ϖ(d), and the hindsight reparameterization gradient.

Paper §"Hindsight reparameterization gradient (HRG)" and appendix "Learning conditions":
the common architecture extracts state features, the small architecture turns them into the
parameters of a conditional linear-rational-spline flow (transformability 0.99) whose base is the
uniform distribution U(−d_max, d_max); the box spline maps the box onto itself, so every disturbance
is bounded by d_max.

d_max may be a traced per-agent number (conditions that differ only in d_max share one program).

- ``sample``      z ~ U(−d_max, d_max), d = g(z)                            (data collection)
- ``log_prob``    ln ϖ(d | s; φ) = Σ_j [−ln(2 d_max) − ln g'(z_j)],  z = g⁻¹(d)
- ``hrg``         d̂ = g(sg(g⁻¹(d)); s, φ)   (eq:hrg) — numerically d, with a gradient path to φ
- ``prior_*``     the Gaussian prior N(0, σ0) ("nominal noise"), clipped to the box when sampled
"""
from __future__ import annotations

from typing import NamedTuple

import flax.linen as linen
import jax
import jax.numpy as jnp
from jax.scipy.stats import norm

from lira_jax import flows
from lira_jax.nn import common_mlp, small_mlp

sg = jax.lax.stop_gradient


class Adversary(linen.Module):
    """State → raw box-spline parameters [..., disturbance_dim, 4K+1].

    Fields: disturbance_dim (k), num_bins (K), transformability (α, paper 0.99), feature_dim (width of
    the common architecture's output, fed to the small architecture).
    """

    disturbance_dim: int
    num_bins: int = 8
    transformability: float = 0.99
    feature_dim: int = 100

    @linen.compact
    def __call__(self, s):
        features = common_mlp(self.feature_dim).clone(parent=self, name="features")(s)
        p = flows.num_params("box", self.num_bins)
        raw = small_mlp(self.disturbance_dim * p).clone(parent=self, name="flow_params")(features)
        return raw.reshape(raw.shape[:-1] + (self.disturbance_dim, p))


class HRGOut(NamedTuple):
    d_hat: jax.Array  # numerically equal to d, differentiable w.r.t. φ
    log_prob: jax.Array  # ln ϖ(d̂ | s; φ), summed over disturbance dims


def sample(adv: Adversary, raw, key, d_max):
    """d ~ ϖ(d | s; φ): z ~ U(−d_max, d_max)^k, d = g(z). Returns (d, ln ϖ(d | s; φ))."""
    return flows.box_flow_sample_and_log_prob(key, raw, d_max=d_max, num_bins=adv.num_bins,
                                              alpha=adv.transformability)


def log_prob(adv: Adversary, raw, d, d_max):
    """ln ϖ(d | s; φ) for given d (gradient w.r.t. φ through the density parameters only)."""
    return flows.box_flow_log_prob(d, raw, d_max=d_max, num_bins=adv.num_bins,
                                   alpha=adv.transformability)


def hrg(adv: Adversary, raw, d, d_max) -> HRGOut:
    """Hindsight reparameterization gradient, eq:hrg: d̂ = g(sg(g⁻¹(d; s, φ)); s, φ).

    The base sample must be stop-gradient: without it d̂ ≡ d as a function of φ and the gradient is
    zero. The uniform base contributes no gradient, so ln ϖ(d̂|s;φ) = Σ[−ln(2 d_max) − ln g'(z)].
    """
    z, _ = flows.transform(d, raw, inverse=True, **_box_kw(adv, d_max))
    return reparameterized(adv, raw, sg(z), d_max)


def _box_kw(adv: Adversary, d_max) -> dict:
    return dict(kind="box", num_bins=adv.num_bins, bound=d_max, alpha=adv.transformability)


def reparameterized(adv: Adversary, raw, z, d_max) -> HRGOut:
    """d = g(z; s, φ) for given base points z ∈ [−d_max, d_max]^k, with ln ϖ(d | s; φ); the gradient reaches φ
    through d and the density (the reparameterization gradient of fresh samples; ``kl_samples="fresh"``)."""
    d, logdet = flows.transform(z, raw, **_box_kw(adv, d_max))
    return HRGOut(d, jnp.sum(-logdet - jnp.log(2.0 * d_max), axis=-1))


# Rank-1 lattice over the minibatch rows (the R_k sequence: 1/φ_k^j for the generalized golden ratio φ_k)
# and a Cranley-Patterson shift per train step (Weyl steps of √2, √3, √5, √7, √11, √13 fractional parts).
_WEYL = (0.41421356237, 0.73205080757, 0.2360679775, 0.64575131106, 0.31662479036, 0.60555127546)


def base_points(shape, step, d_max):
    """Deterministic, well-spread points of the uniform base U(−d_max, d_max)^k: ``shape`` = [..., N, k] (k ≤ 6).

    Row i of train step t gets frac(shift_t + i α) with α the R_k lattice generator and shift_t = frac(t w):
    each minibatch covers the box evenly, and successive steps move the lattice, so the estimate is not tied
    to fixed points."""
    *lead, n, k = shape
    if k > len(_WEYL):
        raise ValueError(f"base_points: at most {len(_WEYL)} disturbance dimensions, got {k}")
    phi = 2.0
    for _ in range(30):  # φ_k: the positive root of x^(k+1) = x + 1
        phi = (1.0 + phi) ** (1.0 / (k + 1))
    alpha = jnp.asarray([phi ** -(j + 1) for j in range(k)], jnp.float32)
    t = jnp.mod(jnp.asarray(step, jnp.int32), 4096).astype(jnp.float32)  # keeps t·w exact enough in float32
    shift = jnp.mod(t * jnp.asarray(_WEYL[:k], jnp.float32), 1.0)
    u = jnp.mod(shift + jnp.arange(n, dtype=jnp.float32)[:, None] * alpha, 1.0)
    u = jnp.broadcast_to(u, tuple(lead) + (n, k))
    return (2.0 * u - 1.0) * d_max


def prior_log_prob(d, sigma0):
    """ln ϖ(d) of the Gaussian prior N(0, σ0²) per dimension, summed over the last axis."""
    return jnp.sum(norm.logpdf(d, 0.0, sigma0), axis=-1)


def prior_sample(key, shape, sigma0, d_max):
    """d ~ N(0, σ0²) clipped to [−d_max, d_max] (the Nominal condition's disturbance)."""
    return jnp.clip(sigma0 * jax.random.normal(key, shape), -d_max, d_max)


def kl_monte_carlo(log_q, log_prior):
    """Per-sample Monte-Carlo term ln ϖ(d̂|s;φ) − ln ϖ(d̂) of L^φ (Alg. 1)."""
    return log_q - log_prior
