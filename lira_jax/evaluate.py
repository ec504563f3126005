"""Evaluation of learned agents (paper: "Numerical verification").

Test disturbances, in the adversary's normalized units (1 = the tail's maximum torque):

* :func:`nominal_disturbance`: the prior N(0, σ0), σ0 = 0.2/3 (up to 20 % of the maximum torque = 3σ0).
* :func:`brownian_disturbance`: the softmax mixture of Brownian processes (the equation before
  "where K = 2"), rescaled so that its sample standard deviation over the episode is ``scale · σ0`` in
  every dimension (k = 3 and k = 6 in the paper).

The protocol (:func:`test_disturbances`, :func:`evaluate_models`, :func:`summarize`): every model is tested
without exploration noise on the three disturbances for ``trials`` episodes each; per model the IQM of the
returns, per condition the robust statistic over models (:mod:`lira_jax.statistics`: drop best/worst and
1.5-IQR outliers, mean ± 95 % CI) and the eq:metric score.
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


# ----------------------------------------------------------------------------------------------------
# The test protocol: 3 test disturbances × trials per model, IQM per model, robust statistic per condition
# ----------------------------------------------------------------------------------------------------
from lira_jax.statistics import iqm, performance_metric, robust_mean_ci, robust_stat  # noqa: E402, F401  (re-exported)

#: The paper's three test disturbances, weakest first.
TEST_DISTURBANCES = ("nominal", "brownian3", "brownian6")


def test_disturbances(key: jax.Array, trials: int, steps: int, dim: int, sigma0: float = SIGMA0,
                      names=TEST_DISTURBANCES) -> dict:
    """Pre-generated test disturbance sequences ``{name: [trials, steps, dim]}`` (clipped to [-1, 1]).

    "nominal" is the prior N(0, σ0) (clipped at 3σ0, the 20 % the paper allows for nominal noise);
    "brownianK" is the Brownian mixture scaled to K σ0. Trial i of a name is the same for every model.
    """
    if not (isinstance(trials, int) and trials >= 1):
        raise ValueError(f"test_disturbances: trials={trials!r}; allowed: an int >= 1")
    out = {}
    for j, name in enumerate(names):
        keys = jax.random.split(jax.random.fold_in(key, j), trials)
        if name == "nominal":
            seq = jax.vmap(lambda k: nominal_disturbance(k, steps, dim, sigma0, d_max=3 * sigma0))(keys)
        elif name.startswith("brownian"):
            scale = float(name[len("brownian"):])
            seq = jax.vmap(lambda k: brownian_disturbance(k, steps, dim, scale, sigma0))(keys)
        else:
            raise ValueError(f"test_disturbances: unknown disturbance {name!r}; allowed: 'nominal', "
                             "'brownian<k>' (e.g. brownian3)")
        out[name] = jnp.clip(seq, -1.0, 1.0)
    return out


def test_episode_keys(keys, trials: int, names=TEST_DISTURBANCES) -> dict:
    """``{name: [A, trials]}``: the keys of every model's test episodes (initial state, planner samples) as
    :func:`evaluate_models` uses them, ``split(keys[i], len(names) × trials)`` in blocks of ``trials`` in the
    order of ``names``. ``keys`` [A]: one key per model."""
    episode = jax.vmap(lambda k: jax.random.split(k, len(names) * trials))(keys)
    return {n: episode[:, i * trials:(i + 1) * trials] for i, n in enumerate(names)}


def evaluate_models(evaluate_fn, params, hyper, disturbances: dict, keys, progress=None) -> dict:
    """Returns ``{name: [A, trials]}`` of episode returns for every model (A agents) and test disturbance.

    ``evaluate_fn`` is ``lira_jax.train.make_evaluator(...)``; all trials of all disturbances and models
    run as one batch of A × (names × trials) episodes. ``keys`` [A]: one key per model; its episodes use
    ``split(keys[i], names × trials)`` (initial states and planner samples), so a model's test returns do
    not depend on the other models of the batch.
    """
    import numpy as np

    names = list(disturbances)
    a = jax.tree.leaves(hyper)[0].shape[0]
    seq = np.concatenate([np.asarray(disturbances[n]) for n in names], axis=0)  # [names*trials, T, k]
    batch = np.broadcast_to(seq[None], (a,) + seq.shape)
    if tuple(keys.shape) != (a,):
        raise ValueError(f"evaluate_models: keys of shape {tuple(keys.shape)}, expected one per model ({a},)")
    trials = seq.shape[0] // len(names)
    episode_keys = jnp.concatenate(list(test_episode_keys(keys, trials, names).values()), axis=1)  # [A, names*trials]
    returns = evaluate_fn(params, hyper, batch, episode_keys, progress)  # [A, names*trials]
    return {n: returns[:, i * trials:(i + 1) * trials] for i, n in enumerate(names)}


def summarize(returns: dict, conditions) -> dict:
    """Per-model IQM, per-condition robust statistics and the eq:metric score.

    ``returns[name]`` is [A, trials]; ``conditions[i]`` names agent i's condition. Returns a JSON-able
    dict with ``iqm[cond][name]`` (list over that condition's models), ``stats[cond][name]`` (mean,
    half_width), ``metric[cond]`` (per-model values) and ``metric_stats[cond]`` (mean, half_width).
    """
    import numpy as np

    conds = list(dict.fromkeys(conditions))
    idx = {c: [i for i, ci in enumerate(conditions) if ci == c] for c in conds}
    per_model = {c: {n: [float(v) for v in iqm(np.asarray(r)[idx[c]], axis=-1)] for n, r in returns.items()}
                 for c in conds}
    stats = {c: {n: list(robust_mean_ci(v)) for n, v in per_model[c].items()} for c in conds}
    out = {"iqm": per_model, "stats": stats}
    if all("nominal" in per_model[c] for c in conds):
        metric = performance_metric(per_model)
        out["metric"] = {c: [float(x) for x in metric[c]] for c in conds}
        out["metric_stats"] = {c: list(robust_mean_ci(metric[c])) for c in conds}
    return out
