"""Tests of lira_jax.adversary: box-bounded sampling, log-density, HRG (eq:hrg), prior."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import adversary as A


@pytest.fixture(scope="module")
def adv_and_raw():
    adv = A.Adversary(disturbance_dim=3, num_bins=6)
    s = jax.random.normal(jax.random.key(0), (64, 5))
    params = adv.init(jax.random.key(1), s)
    # make the flow clearly non-identity: scale up the output layer
    params = jax.tree_util.tree_map_with_path(
        lambda p, x: 3.0 * x if "output" in jax.tree_util.keystr(p) else x, params)
    return adv, params, s


def test_samples_bounded_and_log_prob_consistent(adv_and_raw):
    adv, params, s = adv_and_raw
    raw = adv.apply(params, s)
    assert raw.shape == (64, 3, 4 * 6 + 1)
    d_max = 0.7
    d, lp = A.sample(adv, raw, jax.random.key(2), d_max)
    assert d.shape == (64, 3)
    assert float(jnp.max(jnp.abs(d))) <= d_max + 1e-6
    np.testing.assert_allclose(A.log_prob(adv, raw, d, d_max), lp, rtol=1e-4, atol=1e-4)


def test_density_integrates_to_one():
    adv = A.Adversary(disturbance_dim=1, num_bins=5)
    s = jnp.ones((1, 2))
    params = adv.init(jax.random.key(3), s)
    params = jax.tree.map(lambda x: 1.5 * x, params)  # clearly non-uniform, still resolvable
    raw = adv.apply(params, s)[0]  # [1, P]
    d_max = 2.0
    grid = jnp.linspace(-d_max, d_max, 200001)
    dens = jnp.exp(jax.vmap(lambda x: A.log_prob(adv, raw, x[None], d_max))(grid))
    integral = float(jnp.trapezoid(dens, grid))
    assert float(jnp.max(dens)) > 2.0 / (2 * d_max)  # far from the uniform base
    assert integral == pytest.approx(1.0, abs=2e-3)


def test_hrg_returns_d_with_gradient_to_phi(adv_and_raw):
    adv, params, s = adv_and_raw
    d_max = 1.0
    d, _ = A.sample(adv, adv.apply(params, s), jax.random.key(4), d_max)
    d = jax.lax.stop_gradient(d)
    out = A.hrg(adv, adv.apply(params, s), d, d_max)
    np.testing.assert_allclose(out.d_hat, d, atol=1e-5)
    np.testing.assert_allclose(out.log_prob, A.log_prob(adv, adv.apply(params, s), d, d_max),
                               rtol=1e-4, atol=1e-4)

    target = jnp.linspace(-1, 1, d.size).reshape(d.shape)

    def f(p, stop=True):
        raw = adv.apply(p, s)
        if stop:
            d_hat = A.hrg(adv, raw, d, d_max).d_hat
        else:  # the same round trip without stop-gradient: d̂ ≡ d, no gradient at all
            from lira_jax import flows
            kw = dict(kind="box", num_bins=adv.num_bins, bound=d_max, alpha=adv.transformability)
            z, _ = flows.transform(d, raw, inverse=True, **kw)
            d_hat, _ = flows.transform(z, raw, **kw)
        return jnp.sum((d_hat - target) ** 2)

    g = jax.grad(f)(params)
    norm = float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(g))))
    assert np.isfinite(norm) and norm > 1e-3
    g0 = jax.grad(lambda p: f(p, stop=False))(params)
    norm0 = float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(g0))))
    assert norm0 < 1e-4 * norm


def test_hrg_finite_at_box_edges(adv_and_raw):
    adv, params, s = adv_and_raw
    d = jnp.tile(jnp.array([[-1.0, 0.0, 1.0]]), (64, 1))
    g = jax.grad(lambda p: jnp.sum(A.hrg(adv, adv.apply(p, s), d, 1.0).log_prob))(params)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))


def test_prior():
    d = jnp.array([[0.0, 0.1]])
    sigma0 = 0.2 / 3
    expected = -np.log(sigma0 * np.sqrt(2 * np.pi)) * 2 - 0.5 * (0.1 / sigma0) ** 2
    assert float(A.prior_log_prob(d, sigma0)[0]) == pytest.approx(expected, rel=1e-5)
    x = A.prior_sample(jax.random.key(0), (200000,), sigma0, 3 * sigma0)
    assert float(jnp.max(jnp.abs(x))) <= 3 * sigma0 + 1e-7
    assert float(jnp.std(x)) == pytest.approx(sigma0 * 0.986, rel=0.02)  # clipped at 3σ0
