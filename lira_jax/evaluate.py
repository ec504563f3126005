"""Evaluation of learned agents (paper: "Numerical verification").

Test disturbances, in the adversary's normalized units (1 = the tail's maximum torque):

* :func:`nominal_disturbance`: the prior N(0, σ0), σ0 = 0.2/3 (up to 20 % of the maximum torque = 3σ0).
* :func:`brownian_disturbance`: the softmax mixture of Brownian processes (the equation before
  "where K = 2"), rescaled so that its sample standard deviation over the episode is ``scale · σ0`` in
  every dimension (k = 3 and k = 6 in the paper).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

SIGMA0 = 0.2 / 3  # the prior's standard deviation (paper: σ0 = 0.2/3 of the tail's maximum torque)
BROWNIAN_SCALES = (3.0, 6.0)  # k for the paper's second and third test disturbances


def _check_sizes(fn: str, steps, dim) -> None:
    for name, v in (("steps", steps), ("dim", dim)):
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"{fn}: {name}={v!r}; allowed: an int >= 1")


def nominal_disturbance(key: jax.Array, steps: int, dim: int, sigma0: float = SIGMA0,
                        d_max: float | None = None) -> jax.Array:
    """The nominal test noise: ``d_t ~ N(0, sigma0^2 I)`` i.i.d. over time, shape ``[steps, dim]``.

    ``d_max`` (optional) clips every entry to ``[-d_max, d_max]`` (the Nominal condition's bound is
    3σ0, i.e. 20 % of the maximum torque).
    """
    _check_sizes("nominal_disturbance", steps, dim)
    if isinstance(d_max, (int, float)) and not d_max > 0:
        raise ValueError(f"nominal_disturbance: d_max={d_max!r}; allowed: None or a number > 0")
    d = sigma0 * jax.random.normal(key, (steps, dim))
    return d if d_max is None else jnp.clip(d, -d_max, d_max)


def brownian_disturbance(key: jax.Array, steps: int, dim: int, scale: float, sigma0: float = SIGMA0,
                         mixtures: int = 2, *, ddof: int = 1) -> jax.Array:
    """A softmax mixture of Brownian processes, shape ``[steps, dim]`` (paper: the equation before
    "where K = 2", with K = ``mixtures`` and k = ``scale``)::

        d~_t = sum_{k=1..K} softmax_k(eps_{K+1..2K, t}) eps_{k, t}
        d_t  = scale * sigma0 / sigma(d~) * d~_t

    Every ``eps_j`` (j = 1..2K, independently for every dimension) is a Brownian process sampled at the
    control steps: the cumulative sum of i.i.d. N(0, 1) increments, starting from the first increment.
    ``sigma(d~)`` is the sample standard deviation of the pre-generated episode along time, computed per
    dimension (with ``ddof``; 1 = Bessel's correction), so ``d`` has standard deviation exactly
    ``scale * sigma0`` over time in every dimension. The mean is not removed (the paper does not).
    """
    _check_sizes("brownian_disturbance", steps, dim)
    if not (isinstance(mixtures, int) and mixtures >= 1):
        raise ValueError(f"brownian_disturbance: mixtures={mixtures!r}; allowed: an int >= 1")
    if not steps > ddof:
        raise ValueError(f"brownian_disturbance: steps={steps} must exceed ddof={ddof} for a standard deviation")
    for name, v in (("scale", scale), ("sigma0", sigma0)):
        if isinstance(v, (int, float)) and not v > 0:  # traced values (vmapped k or σ0) pass through
            raise ValueError(f"brownian_disturbance: {name}={v!r}; allowed: a number > 0")
    eps = jnp.cumsum(jax.random.normal(key, (2 * mixtures, steps, dim)), axis=1)
    weights = jax.nn.softmax(eps[mixtures:], axis=0)  # over k = 1..K, from the processes K+1..2K
    d_tilde = jnp.sum(weights * eps[:mixtures], axis=0)
    return scale * sigma0 * d_tilde / jnp.std(d_tilde, axis=0, ddof=ddof, keepdims=True)
