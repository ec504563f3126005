"""q-VAE with the Tsallis q-logarithm (appendix "Learning conditions", app:learn; spec building-blocks.md §5).

In the real-robot demonstration the 84-dim observation is compressed to a 28-dim latent state by a q-VAE
with q = 0.95 ("which makes the state sparse and reconstructs the observation fairly"). Encoder and
decoder are the common architecture (``nn.common_mlp``), both output diagonal Gaussians, and the state fed
to the other modules is the encoder mean with its gradient stopped (app:learn: "after removing its
computational graph").

Math (spec §5, [DERIVED]; q ∈ (0, 1], q = 1 is the ordinary VAE):

- q-logarithm ``ln_q(a) = (a^{1-q} - 1)/(1-q) = expm1((1-q) ln a)/(1-q)`` (→ ln a as q → 1), with the
  product rule ``ln_q(ab) = ln_q(a) + a^{1-q} ln_q(b)``.
- With r(z) = P(z)/q(z|x) and w(z) = r^{1-q} (prior P = N(0, I)), Jensen on the concave ln_q plus the
  product rule give the exact q-ELBO ``ln_q p(x) >= E_q[w ln_q p(x|z)] - D_q(q(z|x) || P)`` with the
  Tsallis relative entropy ``D_q = (1 - ∫ q^q P^{1-q} dz)/(1-q)`` (→ KL as q → 1).
- Practical bound (the default, spec §5.2): ln_q p(x|z) replaced by ln p(x|z) (still a lower bound since
  ln_q >= ln for q < 1 and w > 0): ``L = E_q[w ln p(x|z)] - D_q``. Read as an adaptive β-VAE, β(z) = 1/w(z).
  By default w is a weight without gradient (``QVAEConfig.stop_gradient_w``; the bound's value is the same,
  its gradient is not): see docs/deviations.md, "Quadruped".
- Diagonal Gaussians (spec §5.3): D_q in closed form, the product over dimensions done as a sum of logs
  and one ``expm1``; log w = (1-q) Σ_d [log N(z_d; 0, 1) - log N(z_d; μ_d, σ_d)] at the reparameterized
  z = μ + σ ε, clipped to ``[-log_w_clip, log_w_clip]`` before ``exp``.

Everything is a pure function of explicit parameters; :func:`make` returns a :class:`QVAE` NamedTuple of
``init`` / ``loss`` / ``encode`` / ``decode`` / ``latent``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.scipy.stats import norm

from lira_jax import checks
from lira_jax.nn import common_mlp, masked_mean, squareplus

sg = jax.lax.stop_gradient

BOUNDS = ("practical", "exact")

__all__ = ["BOUNDS", "QVAEConfig", "QVAE", "make", "ln_q", "ln_q_of_log", "tsallis_divergence",
           "kl_divergence", "log_weight", "q_elbo"]


# --------------------------------------------------------------------------------------------------
# The q-logarithm and the bound's pieces (spec §5.1-5.3)
# --------------------------------------------------------------------------------------------------
def _check_q(q) -> float:
    if not (isinstance(q, (int, float)) and not isinstance(q, bool) and 0.0 < q <= 1.0):
        raise ValueError(f"q: got {q!r}; allowed: a number in (0, 1] (q = 1 is the ordinary logarithm/VAE)")
    return float(q)


def ln_q_of_log(log_a, q: float):
    """ln_q(a) from ln a: ``expm1((1-q) ln a)/(1-q)`` (spec §5.1), exact ``ln a`` for q = 1.

    Working from ln a keeps densities in log space (a = p(x|z) of an 84-dim Gaussian under/overflows).
    """
    q = _check_q(q)
    if q == 1.0:
        return log_a
    return jnp.expm1((1.0 - q) * log_a) / (1.0 - q)


def ln_q(a, q: float):
    """Tsallis q-logarithm ``(a^{1-q} - 1)/(1-q)`` for a > 0 (spec §5.1); ``ln a`` for q = 1."""
    return ln_q_of_log(jnp.log(a), q)


def kl_divergence(mu1, s1, mu2=0.0, s2=1.0):
    """KL(N(mu1, s1²) || N(mu2, s2²)) of diagonal Gaussians, summed over the last axis (the q → 1 limit)."""
    mu1, s1, mu2, s2 = jnp.broadcast_arrays(mu1, s1, jnp.asarray(mu2, s1.dtype), jnp.asarray(s2, s1.dtype))
    per = jnp.log(s2 / s1) + (s1 ** 2 + (mu1 - mu2) ** 2) / (2.0 * s2 ** 2) - 0.5
    return jnp.sum(per, axis=-1)


def tsallis_divergence(mu1, s1, mu2=0.0, s2=1.0, q: float = 0.95):
    """D_q(N(mu1, s1²) || N(mu2, s2²)) of diagonal Gaussians over the last axis (spec §5.3, closed form).

    ``D_q = (1 - ∫ q^q P^{1-q})/(1-q)`` with, per dimension, v = q s2² + (1-q) s1² and
    log I_d = (1-q) log s1 + q log s2 - ½ log v - q(1-q)(mu1-mu2)²/(2v). The integral over all dimensions is
    the product of the I_d, so the log I_d are summed and D_q = -expm1(Σ log I_d)/(1-q) (no loss of
    precision when D_q is small). q = 1 gives the KL divergence.
    """
    q = _check_q(q)
    if q == 1.0:
        return kl_divergence(mu1, s1, mu2, s2)
    mu1, s1, mu2, s2 = jnp.broadcast_arrays(mu1, s1, jnp.asarray(mu2, s1.dtype), jnp.asarray(s2, s1.dtype))
    v = q * s2 ** 2 + (1.0 - q) * s1 ** 2
    log_i = ((1.0 - q) * jnp.log(s1) + q * jnp.log(s2) - 0.5 * jnp.log(v)
             - q * (1.0 - q) * (mu1 - mu2) ** 2 / (2.0 * v))
    return -jnp.expm1(jnp.sum(log_i, axis=-1)) / (1.0 - q)


def log_weight(z, mu1, s1, mu2=0.0, s2=1.0, q: float = 0.95):
    """log w(z) = (1-q) Σ_d [log P(z_d) - log q(z_d|x)] (spec §5.3), P = N(mu2, s2²), q(z|x) = N(mu1, s1²).

    Keeps the gradient (w is part of the bound, spec §5.4). Zero for q = 1.
    """
    q = _check_q(q)
    log_r = jnp.sum(norm.logpdf(z, mu2, s2) - norm.logpdf(z, mu1, s1), axis=-1)
    return (1.0 - q) * log_r


def q_elbo(log_px_z, log_w, d_q, q: float = 0.95, bound: str = "practical", log_w_clip: float = 30.0,
           stop_gradient_w: bool = False):
    """The q-ELBO integrand minus D_q, per sample: ``w * ln p(x|z) - D_q`` (practical, the default) or
    ``w * ln_q p(x|z) - D_q`` (exact), with w = exp(clip(log w)) (spec §5.2, §5.4).

    Averaging over z ~ q(z|x) gives the bound (one reparameterized sample per datum in :func:`make`'s loss).
    """
    if bound not in BOUNDS:
        raise ValueError(f"bound: got {bound!r}; allowed: {BOUNDS}")
    w = jnp.exp(jnp.clip(log_w, -log_w_clip, log_w_clip))
    if stop_gradient_w:
        w = sg(w)
    rec = log_px_z if bound == "practical" else ln_q_of_log(log_px_z, q)
    return w * rec - d_q


# --------------------------------------------------------------------------------------------------
# Configuration and the model
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class QVAEConfig:
    """q-VAE hyperparameters; the defaults are the paper's quadruped (app:quad, app:learn; spec §5).

    obs_dim, latent_dim: observation (84) and latent state (28) sizes.
    q: the Tsallis index in (0, 1] (paper 0.95; 1 = ordinary VAE).
    bound: "practical" (E[w ln p(x|z)] - D_q, the default) or "exact" (E[w ln_q p(x|z)] - D_q), spec §5.2.
    log_w_clip: log w is clipped to [-log_w_clip, log_w_clip] before exp (spec §5.4: "about 30").
    num_samples: reparameterized z samples per observation in the loss (spec §5.4: 1).
    stop_gradient_w: treat w = r^{1-q} as a weight without gradient (the adaptive-β reading, spec §5.4's
      option; the default here, docs/deviations.md): with the gradient kept, whenever ln p(x|z) < 0 the bound
      is maximised by pushing w → 0 (posterior far from the prior), which stalls the decoder on 84-dim data.
    min_scale: floor added to both Gaussians' scales (scale = squareplus(raw) + min_scale).
    input_shift, input_scale: fixed per-dimension statistics of the observation (tuples of obs_dim, or
      empty = none). Both networks work on x̃ = (x - shift)/scale: the encoder reads it and the decoder
      models it; :meth:`QVAE.decode` maps back to physical units. docs/deviations.md (Quadruped).
    """

    obs_dim: int = 84
    latent_dim: int = 28
    q: float = 0.95
    bound: str = "practical"
    log_w_clip: float = 30.0
    num_samples: int = 1
    stop_gradient_w: bool = True
    min_scale: float = 1e-3
    input_shift: tuple = ()
    input_scale: tuple = ()

    def __post_init__(self):
        need = checks.fields(self)

        for f in ("obs_dim", "latent_dim", "num_samples"):
            need(checks.is_int(getattr(self, f)) and getattr(self, f) >= 1, f, "an integer >= 1")
        need(checks.is_real(self.q) and 0.0 < self.q <= 1.0, "q", "a number in (0, 1] (1 = ordinary VAE)")
        need(self.bound in BOUNDS, "bound", BOUNDS)
        need(checks.is_real(self.log_w_clip) and self.log_w_clip > 0, "log_w_clip", "a finite number > 0")
        need(checks.is_real(self.min_scale) and self.min_scale > 0, "min_scale", "a finite number > 0")
        for f in ("input_shift", "input_scale"):
            v = getattr(self, f)
            need(isinstance(v, tuple) and (len(v) == 0 or len(v) == self.obs_dim) and all(checks.is_real(x) for x in v),
                 f, f"an empty tuple or a tuple of {self.obs_dim} finite numbers")
        need(all(x > 0 for x in self.input_scale), "input_scale", "positive numbers")
        need(not self.input_shift or self.input_scale, "input_shift", "empty unless input_scale is given")


class QVAE(NamedTuple):
    """The q-VAE as pure functions (optax-style factory output of :func:`make`)."""

    config: QVAEConfig
    init: Callable  # (key) -> params {"encoder", "decoder"}
    loss: Callable  # (params, obs [N, obs_dim], key, mask=None) -> (loss, metrics)
    encode: Callable  # (params, obs [..., obs_dim]) -> (mean, scale) [..., latent_dim]
    decode: Callable  # (params, z [..., latent_dim]) -> (loc, scale) [..., obs_dim], physical units
    latent: Callable  # (params, obs) -> stop_gradient(encoder mean): the state for the other modules


def make(config: QVAEConfig = QVAEConfig()) -> QVAE:
    """Build the q-VAE of ``config`` (encoder and decoder: the common architecture, app:learn)."""
    if not isinstance(config, QVAEConfig):
        raise TypeError(f"qvae.make: expected a QVAEConfig, got {type(config).__name__}")
    cfg = config
    encoder = common_mlp(2 * cfg.latent_dim)
    decoder = common_mlp(2 * cfg.obs_dim)

    def normalize(obs):
        if cfg.input_scale:
            shift = jnp.asarray(cfg.input_shift, obs.dtype) if cfg.input_shift else 0.0
            return (obs - shift) / jnp.asarray(cfg.input_scale, obs.dtype)
        return obs

    def gaussian(h):
        loc, raw = jnp.split(h, 2, axis=-1)
        return loc, squareplus(raw) + cfg.min_scale

    def init(key):
        k_enc, k_dec = jax.random.split(key)
        return {"encoder": encoder.init(k_enc, jnp.zeros((1, cfg.obs_dim))),
                "decoder": decoder.init(k_dec, jnp.zeros((1, cfg.latent_dim)))}

    def encode_normalized(params, x):
        return gaussian(encoder.apply(params["encoder"], x))

    def encode(params, obs):
        """(mean, scale) of q(z | x) (diagonal Gaussian)."""
        return encode_normalized(params, normalize(jnp.asarray(obs)))

    def decode(params, z):
        """(loc, scale) of p(x | z) in physical units (diagonal Gaussian)."""
        loc, scale = gaussian(decoder.apply(params["decoder"], z))
        if cfg.input_scale:
            s = jnp.asarray(cfg.input_scale, loc.dtype)
            shift = jnp.asarray(cfg.input_shift, loc.dtype) if cfg.input_shift else 0.0
            loc, scale = loc * s + shift, scale * s
        return loc, scale

    def latent(params, obs):
        """The latent state passed to the world model, adversary, Δ and λ: sg(encoder mean) (app:learn)."""
        return sg(encode(params, obs)[0])

    def loss(params, obs, key, mask: Optional[jax.Array] = None):
        """-q-ELBO averaged over the (valid rows of the) batch, spec §5.4; metrics are batch means."""
        x = normalize(jnp.asarray(obs))
        mu1, s1 = encode_normalized(params, x)  # [N, L]
        eps = jax.random.normal(key, (cfg.num_samples,) + mu1.shape, mu1.dtype)
        z = mu1 + s1 * eps  # [S, N, L], reparameterized
        loc, scale = gaussian(decoder.apply(params["decoder"], z))
        rec = jnp.sum(norm.logpdf(x, loc, scale), axis=-1)  # ln p(x̃|z), [S, N]
        log_w = log_weight(z, mu1, s1, 0.0, 1.0, cfg.q)  # [S, N]
        d_q = tsallis_divergence(mu1, s1, 0.0, 1.0, cfg.q)  # [N]
        per_sample = jnp.mean(q_elbo(rec, log_w, d_q, cfg.q, cfg.bound, cfg.log_w_clip,
                                            cfg.stop_gradient_w), axis=0)  # [N]
        total = -masked_mean(per_sample, mask)

        m = jnp.ones(mu1.shape[0], mu1.dtype) if mask is None else mask.astype(mu1.dtype)
        n = jnp.maximum(jnp.sum(m), 1.0)
        counted = (m != 0)[:, None]  # selected, not multiplied: 0 · NaN in an uncounted row would be NaN (masked_mean)
        mu_mean = jnp.sum(jnp.where(counted, mu1 * m[:, None], 0.0), axis=0) / n
        mu_var = jnp.sum(jnp.where(counted, jnp.square(mu1 - mu_mean) * m[:, None], 0.0), axis=0) / n
        metrics = {
            "qvae_loss": total,
            "qvae_rec": masked_mean(jnp.mean(rec, axis=0), mask),
            "qvae_dq": masked_mean(d_q, mask),
            "qvae_kl": masked_mean(kl_divergence(mu1, s1), mask),
            "qvae_log_w": masked_mean(jnp.mean(log_w, axis=0), mask),
            "qvae_w": masked_mean(jnp.mean(jnp.exp(jnp.clip(log_w, -cfg.log_w_clip, cfg.log_w_clip)), 0), mask),
            "qvae_scale": masked_mean(jnp.mean(s1, axis=-1), mask),
            # "active units" (Burda et al. 2016): latent dimensions whose mean varies over the batch.
            "qvae_active": jnp.sum((mu_var > 1e-2).astype(mu1.dtype)),
            "qvae_rmse": jnp.sqrt(masked_mean(jnp.mean(jnp.square(jnp.mean(loc, 0) - x), axis=-1), mask)),
        }
        return total, metrics

    return QVAE(config=cfg, init=init, loss=loss, encode=encode, decode=decode, latent=latent)
