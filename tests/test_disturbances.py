"""Tests of the test disturbances in lira_jax.evaluate (paper: "Numerical verification")."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import evaluate

SIGMA0 = 0.2 / 3
# one compiled program per (steps, dim, mixtures); scale and sigma0 are traced (eager dispatch is slow)
brownian = jax.jit(evaluate.brownian_disturbance, static_argnums=(1, 2, 5), static_argnames=("ddof",))


def test_sigma0_is_the_papers():
    assert evaluate.SIGMA0 == pytest.approx(0.2 / 3)
    assert evaluate.BROWNIAN_SCALES == (3.0, 6.0)


def test_nominal_statistics_and_clipping():
    key = jax.random.PRNGKey(0)
    d = np.asarray(jax.jit(evaluate.nominal_disturbance, static_argnums=(1, 2))(key, 20000, 3))
    assert d.shape == (20000, 3)
    np.testing.assert_allclose(d.std(axis=0), SIGMA0, rtol=0.02)
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=4 * SIGMA0 / np.sqrt(20000))
    # i.i.d. over time and across dimensions
    assert abs(np.corrcoef(d[1:, 0], d[:-1, 0])[0, 1]) < 0.03
    assert abs(np.corrcoef(d[:, 0], d[:, 1])[0, 1]) < 0.03
    # clipped to d_max = 3 σ0 (20 % of the maximum torque): the rare tails are cut, the rest unchanged
    c = np.asarray(jax.jit(evaluate.nominal_disturbance, static_argnums=(1, 2))(key, 20000, 3, SIGMA0, 3 * SIGMA0))
    assert np.abs(c).max() <= 3 * SIGMA0 + 1e-7
    inside = np.abs(d) < 3 * SIGMA0
    np.testing.assert_allclose(c[inside], d[inside], rtol=1e-6)  # (jit vs eager: ulp differences)
    assert 0.001 < (~inside).mean() < 0.005  # P(|z| > 3) ≈ 0.27 %


def test_nominal_determinism_and_validation():
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    a = evaluate.nominal_disturbance(k1, 50, 2)
    np.testing.assert_array_equal(a, evaluate.nominal_disturbance(k1, 50, 2))
    assert np.abs(np.asarray(a - evaluate.nominal_disturbance(k2, 50, 2))).max() > 1e-3
    with pytest.raises(ValueError, match="steps"):
        evaluate.nominal_disturbance(k1, 0, 2)
    with pytest.raises(ValueError, match="d_max"):
        evaluate.nominal_disturbance(k1, 5, 2, d_max=0.0)


def test_brownian_std_over_time_is_k_sigma0_per_dimension():
    """k = 3 and k = 6, disturbance sizes 2 / 3 / 4 (Tail2/3/4), 500 steps, 3 keys each."""
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    scales = jnp.array([3.0, 6.0])
    for dim in (2, 3, 4):
        f = jax.jit(jax.vmap(jax.vmap(lambda k, c: evaluate.brownian_disturbance(k, 500, dim, c, SIGMA0),
                                      (None, 0)), (0, None)))
        d = np.asarray(f(keys, scales), np.float64)
        assert d.shape == (3, 2, 500, dim)
        std = d.std(axis=2, ddof=1)  # along time, per dimension
        np.testing.assert_allclose(std, np.broadcast_to(np.array([3.0, 6.0])[None, :, None] * SIGMA0, std.shape),
                                   rtol=1e-5)


def test_brownian_normalizes_each_dimension_separately():
    """σ(d~) is taken along time, not across dimensions: rescaling one dimension's raw processes would
    change a joint normalization, and the per-dimension stds would then differ."""
    d = np.asarray(brownian(jax.random.PRNGKey(3), 500, 4, 3.0, SIGMA0))
    stds = d.std(axis=0, ddof=1)
    np.testing.assert_allclose(stds, stds[0], rtol=1e-5)
    # a joint normalization over all entries would leave per-dimension stds unequal in general
    key = jax.random.PRNGKey(3)
    eps = np.cumsum(np.asarray(jax.random.normal(key, (4, 500, 4)), np.float64), axis=1)
    w = np.exp(eps[2:]) / np.exp(eps[2:]).sum(0)
    raw = (w * eps[:2]).sum(0)
    assert raw.std(axis=0).max() / raw.std(axis=0).min() > 1.2  # raw scales differ per dimension


def test_brownian_matches_the_papers_equation():
    """d~_t = sum_k softmax_k(eps_{K+k}) eps_k with eps Brownian (cumulated N(0,1)); d = k σ0 d~/σ(d~)."""
    key = jax.random.PRNGKey(4)
    steps, dim, K = 200, 3, 2
    d = np.asarray(brownian(key, steps, dim, 6.0, SIGMA0, K), np.float64)
    eps = np.cumsum(np.asarray(jax.random.normal(key, (2 * K, steps, dim)), np.float64), axis=1)
    w = np.exp(eps[K:] - eps[K:].max(0)) / np.exp(eps[K:] - eps[K:].max(0)).sum(0)
    d_tilde = (w * eps[:K]).sum(0)
    ref = 6.0 * SIGMA0 * d_tilde / d_tilde.std(axis=0, ddof=1)
    np.testing.assert_allclose(d, ref, rtol=2e-4, atol=2e-6)
    # ddof=0 is the population-std variant (switch documented in docs/deviations.md)
    d0 = np.asarray(brownian(key, steps, dim, 6.0, SIGMA0, K, ddof=0))
    np.testing.assert_allclose(d0.std(axis=0), 6.0 * SIGMA0, rtol=1e-5)


def test_brownian_is_low_frequency_and_independent_across_dims():
    keys = jax.random.split(jax.random.PRNGKey(5), 200)
    d = np.asarray(jax.jit(jax.vmap(lambda k: evaluate.brownian_disturbance(k, 500, 2, 3.0, SIGMA0)))(keys))
    assert d.shape == (200, 500, 2)
    # strong low-frequency content: lag-1 autocorrelation close to 1 (nominal noise: ≈ 0)
    lag1 = [np.corrcoef(x[1:, 0], x[:-1, 0])[0, 1] for x in d]
    assert np.median(lag1) > 0.95
    # independence across dimensions: increments uncorrelated, averaged over 200 episodes
    inc = np.diff(d, axis=1)
    corr = [np.corrcoef(x[:, 0], x[:, 1])[0, 1] for x in inc]
    assert abs(np.mean(corr)) < 0.02 and np.std(corr) < 0.1
    # not a copy of each other in any episode
    assert np.abs(d[:, :, 0] - d[:, :, 1]).max(axis=1).min() > 1e-3


def test_brownian_determinism_jit_and_validation():
    key = jax.random.PRNGKey(6)
    f = brownian
    a = f(key, 100, 3, 3.0, SIGMA0, 2)
    np.testing.assert_array_equal(a, f(key, 100, 3, 3.0, SIGMA0, 2))
    eager = evaluate.brownian_disturbance(key, 100, 3, 3.0, SIGMA0)
    np.testing.assert_allclose(a, eager, rtol=1e-5, atol=1e-7)
    # scale is a traced leaf: k = 3 and k = 6 share one program, d scales linearly with k
    np.testing.assert_allclose(f(key, 100, 3, 6.0, SIGMA0, 2), 2 * a, rtol=1e-6)
    b = f(jax.random.PRNGKey(7), 100, 3, 3.0, SIGMA0, 2)
    assert np.abs(np.asarray(a - b)).max() > 1e-3
    assert jnp.isfinite(a).all()
    with pytest.raises(ValueError, match="mixtures"):
        evaluate.brownian_disturbance(key, 100, 3, 3.0, SIGMA0, mixtures=0)
    with pytest.raises(ValueError, match="steps"):
        evaluate.brownian_disturbance(key, 1, 3, 3.0, SIGMA0)
    with pytest.raises(ValueError, match="dim"):
        evaluate.brownian_disturbance(key, 100, 0, 3.0, SIGMA0)
