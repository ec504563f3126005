"""Activations and network architectures of LiRA (paper appendix "Learning conditions", app:learn).

The paper names three squareplus-family activations (Squish, Squaresign, Squmoid, citing Barron's
squareplus and Kobayashi & Aotani's RNF paper) but never writes them down. The definitions here are
the [PROPOSED] ones of ``spec/building-blocks.md`` §4.2 (recorded in ``docs/deviations.md``), with
``r = sqrt(x^2 + b)``:

- ``squmoid(x; b)    = (1 + x / r) / 2``   algebraic sigmoid, range (0, 1), the derivative of squareplus
- ``squaresign(x; b) = x / r``             algebraic tanh, range (-1, 1)
- ``squish(x; b)     = x * squmoid(x; b)`` swish-like, non-monotone, minimum -0.3003 at x = -1.572 (b = 4)

All are evaluated in forms that neither cancel (``1 + x/r`` for very negative x) nor overflow
(``x^2`` for huge |x|; ``r`` is computed with ``hypot``), so values and gradients stay finite for any
finite input and any ``b > 0``.

Architectures (app:learn):

- ``common_mlp``: "two fully-connected layers with 100 neurons for each", activation "the combination
  of Squish function and RMSNorm" -> Dense(100) -> RMSNorm -> Squish, twice, then a Dense output.
- ``small_mlp``: "two fully-connected layers with 32 neurons for each", Squaresign, no normalisation.

``masked_mean`` is the batch average every loss of the learning rule and the q-VAE uses (Alg. 1's
(1/N) Σ_i over the valid rows of a padded replay batch).
"""
from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as linen
import jax
import jax.numpy as jnp

__all__ = [
    "squareplus",
    "squmoid",
    "squaresign",
    "squish",
    "ACTIVATIONS",
    "get_activation",
    "MLP",
    "common_mlp",
    "small_mlp",
    "masked_mean",
]


def squareplus(x, b=4.0):
    """Squareplus ``(x + sqrt(x^2 + b)) / 2`` (Barron 2021; spec §4.1) via ``jax.nn.squareplus``."""
    return jax.nn.squareplus(x, b)


def _radius(x, b):
    # hypot avoids overflow of x**2 for huge |x| and has the exact gradient x / r everywhere.
    return jnp.hypot(x, jnp.sqrt(jnp.asarray(b, dtype=jnp.result_type(x, float))))


def squmoid(x, b=4.0):
    """Squmoid ``(1 + x / sqrt(x^2 + b)) / 2`` ([PROPOSED], spec §4.2): algebraic sigmoid in (0, 1).

    Evaluated as ``b / (2 r (r - x))`` for x < 0 (keeps relative precision: no cancellation of
    ``1 + x/r``) and as ``1 - b / (2 r (r + x))`` for x >= 0. Both branches are evaluated on clamped arguments so the branch
    that ``where`` discards is finite too (finite gradients). Requires ``b > 0``.
    """
    x = jnp.asarray(x, dtype=jnp.result_type(x, float))
    xn = jnp.where(x < 0, x, 0.0)  # negative branch only ever sees x <= 0: r - xn >= r > 0
    rn = _radius(xn, b)
    neg = (b / (2.0 * rn)) / (rn - xn)
    xp = jnp.where(x < 0, 0.0, x)
    rp = _radius(xp, b)
    # 1 - squmoid(-x): same algebra, keeps the gradient exact (-> 0) even where r**3 would overflow.
    pos = 1.0 - (b / (2.0 * rp)) / (rp + xp)
    return jnp.where(x < 0, neg, pos)


def squaresign(x, b=1.0):
    """Squaresign ``x / sqrt(x^2 + b)`` ([PROPOSED], spec §4.2): algebraic tanh in (-1, 1).

    ``b = 1`` gives slope 1 at 0 like tanh (the ISRU with alpha = 1). Requires ``b > 0``.
    """
    x = jnp.asarray(x, dtype=jnp.result_type(x, float))
    return x / _radius(x, b)


def squish(x, b=4.0):
    """Squish ``x * squmoid(x; b)`` ([PROPOSED], spec §4.2): swish with the sigmoid made algebraic.

    Smooth and non-monotone; for b = 4 its minimum is -0.3003 at x = -1.572; it tends to x as
    x -> +inf and to ``b / (4x) -> 0-`` as x -> -inf.
    """
    x = jnp.asarray(x, dtype=jnp.result_type(x, float))
    return x * squmoid(x, b)


#: Name -> activation (default b). ``MLP.activation`` picks from here.
ACTIVATIONS: dict[str, Callable] = {
    "squish": squish,
    "squaresign": squaresign,
    "squmoid": squmoid,
    "squareplus": squareplus,
    "relu": jax.nn.relu,
    "silu": jax.nn.silu,
    "tanh": jnp.tanh,
    "identity": lambda x: x,
}


def get_activation(name: str) -> Callable:
    """Return the activation called ``name``; ``ValueError`` listing the allowed names otherwise."""
    if name not in ACTIVATIONS:
        raise ValueError(
            f"activation: got {name!r}; allowed: {sorted(ACTIVATIONS)}"
        )
    return ACTIVATIONS[name]


class MLP(linen.Module):
    """Fully-connected network: ``[Dense -> (RMSNorm) -> activation] * len(hidden) -> Dense(out)``.

    Fields:
      hidden: widths of the hidden layers.
      out: output width.
      activation: a key of ``ACTIVATIONS`` ("squish", "squaresign", ...).
      norm: put ``flax.linen.RMSNorm`` (learnable scale, eps = ``norm_epsilon``) after each hidden
        Dense and before the activation. The paper only says "the combination of Squish and RMSNorm";
        this order is a choice (docs/deviations.md).
      zero_init_output: initialise the output Dense kernel and bias to zero, so the network's output
        is exactly 0 at init (a flow fed by it then starts at the identity, spec §2.4).
      norm_epsilon: RMSNorm's epsilon (flax default 1e-6).
      kernel_init: hidden/output kernel initialiser (flax default: LeCun normal; biases start at 0).
    """

    hidden: Sequence[int]
    out: int
    activation: str = "squish"
    norm: bool = False
    zero_init_output: bool = False
    norm_epsilon: float = 1e-6
    kernel_init: Callable = linen.initializers.lecun_normal()

    @linen.compact
    def __call__(self, x):
        act = get_activation(self.activation)
        for i, width in enumerate(self.hidden):
            x = linen.Dense(width, kernel_init=self.kernel_init, name=f"dense_{i}")(x)
            if self.norm:
                x = linen.RMSNorm(epsilon=self.norm_epsilon, name=f"norm_{i}")(x)
            x = act(x)
        if self.zero_init_output:
            out = linen.Dense(
                self.out,
                kernel_init=linen.initializers.zeros_init(),
                bias_init=linen.initializers.zeros_init(),
                name="output",
            )
        else:
            out = linen.Dense(self.out, kernel_init=self.kernel_init, name="output")
        return out(x)


def common_mlp(out: int, zero_init_output: bool = False) -> MLP:
    """The paper's "common architecture" (app:learn): 2 x 100, Dense -> RMSNorm -> Squish (b = 4)."""
    return MLP(hidden=(100, 100), out=out, activation="squish", norm=True,
               zero_init_output=zero_init_output)


def small_mlp(out: int, zero_init_output: bool = False) -> MLP:
    """The paper's "small architecture" (app:learn): 2 x 32, Squaresign (b = 1), no normalisation."""
    return MLP(hidden=(32, 32), out=out, activation="squaresign", norm=False,
               zero_init_output=zero_init_output)


def masked_mean(x, mask=None):
    """Mean of ``x`` over the rows where ``mask`` is non-zero: Σ_i m_i x_i / max(Σ_i m_i, 1).

    ``mask=None`` is the plain mean. Rows with ``m_i = 0`` are selected out with ``jnp.where`` rather
    than multiplied by 0, so a NaN or inf in an unused row reaches neither the value nor its gradient
    with respect to ``x`` (0 · NaN would be NaN). An all-zero mask gives 0, not 0/0. This cannot
    protect gradients *upstream* of ``x``: a row computed from NaN inputs still gives 0 · NaN in the
    chain rule, which is why the replay buffer pads with zeros, not garbage.
    """
    if mask is None:
        return jnp.mean(x)
    m = jnp.asarray(mask).astype(x.dtype)
    weighted = jnp.where(m != 0, x * m, jnp.zeros((), x.dtype))
    return jnp.sum(weighted) / jnp.maximum(jnp.sum(m), 1.0)
