"""Tests of lira_jax.qvae: the q-logarithm, the Tsallis divergence of diagonal Gaussians against quadrature,
the q-ELBO against the exact ln_q p(x) of a 1-D linear-Gaussian model, and training on synthetic data."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.scipy.stats import norm

from lira_jax import qvae
from lira_jax.optim import adaterm


def x64():
    """Scoped float64 (jax.enable_x64 on jax >= 0.9; jax.experimental.enable_x64 before)."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64  # pragma: no cover

    return enable_x64()


# ------------------------------------------------------------------------------------------------
# q-logarithm
# ------------------------------------------------------------------------------------------------
def test_ln_q_closed_form_limit_and_product_rule():
    a = np.array([1e-6, 0.03, 0.5, 1.0, 2.0, 17.0, 1e4])
    b = np.array([3e-3, 0.7, 1.0, 5.0, 0.2, 40.0, 1e-2])
    with x64():
        for q in (0.5, 0.9, 0.95, 0.999):
            got = np.asarray(qvae.ln_q(jnp.asarray(a), q))
            np.testing.assert_allclose(got, (a ** (1 - q) - 1) / (1 - q), rtol=1e-12)
            assert np.all(got >= np.log(a) - 1e-15)  # ln_q >= ln for q < 1 (spec §5.1)
            # product rule ln_q(ab) = ln_q(a) + a^{1-q} ln_q(b)
            lhs = np.asarray(qvae.ln_q(jnp.asarray(a * b), q))
            rhs = np.asarray(qvae.ln_q(jnp.asarray(a), q) + a ** (1 - q) * qvae.ln_q(jnp.asarray(b), q))
            np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-12)
        # q -> 1: ln_q(a) = ln a + (1-q) (ln a)^2 / 2 + O((1-q)^2)
        q = 1.0 - 1e-7
        got = np.asarray(qvae.ln_q(jnp.asarray(a), q))
        np.testing.assert_allclose(got, np.log(a) + 0.5e-7 * np.log(a) ** 2, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(np.asarray(qvae.ln_q(jnp.asarray(a), 1.0)), np.log(a))
        # from log space: no overflow for ln a = 1e3 (a = e^1000 is not representable)
        assert float(qvae.ln_q_of_log(jnp.asarray(1e3), 0.95)) == pytest.approx(math.expm1(50.0) / 0.05, rel=1e-12)
        assert float(qvae.ln_q_of_log(jnp.asarray(-1e4), 0.95)) == pytest.approx(-20.0, rel=1e-12)
    with pytest.raises(ValueError, match="q"):
        qvae.ln_q(2.0, 1.5)
    with pytest.raises(ValueError, match="q"):
        qvae.ln_q(2.0, 0.0)


# ------------------------------------------------------------------------------------------------
# Tsallis divergence and log w
# ------------------------------------------------------------------------------------------------
CASES = [(0.0, 1.0, 0.0, 1.0), (0.7, 0.4, 0.0, 1.0), (-1.5, 2.0, 0.3, 0.8), (2.0, 0.05, -0.5, 1.3)]


def _quadrature_dq(mu1, s1, mu2, s2, q):
    z = np.linspace(-40.0, 40.0, 400_001)
    f = np.exp(q * norm.logpdf(z, mu1, s1) + (1 - q) * norm.logpdf(z, mu2, s2))
    trapezoid = getattr(np, "trapezoid", None) or np.trapz  # numpy < 2 has only trapz
    return (1.0 - trapezoid(f, z)) / (1.0 - q)


def test_tsallis_divergence_against_quadrature_and_kl_limit():
    with x64():
        for q in (0.5, 0.95):
            for mu1, s1, mu2, s2 in CASES:
                got = float(qvae.tsallis_divergence(jnp.array([mu1]), jnp.array([s1]), mu2, s2, q))
                ref = _quadrature_dq(mu1, s1, mu2, s2, q)
                assert got == pytest.approx(ref, rel=1e-7, abs=1e-10), (q, mu1, s1, mu2, s2)
                assert got >= -1e-15
        # several dimensions: the integral is the product of the per-dimension integrals
        mu1, s1 = jnp.array([c[0] for c in CASES]), jnp.array([c[1] for c in CASES])
        mu2, s2 = jnp.array([c[2] for c in CASES]), jnp.array([c[3] for c in CASES])
        q = 0.95
        prod = np.prod([1.0 - (1 - q) * _quadrature_dq(*c, q) for c in CASES])
        assert float(qvae.tsallis_divergence(mu1, s1, mu2, s2, q)) == pytest.approx((1 - prod) / (1 - q), rel=1e-7)
        # q -> 1: D_q -> KL; D_q(q = 1) is KL exactly
        kl = np.asarray(qvae.kl_divergence(mu1[:, None], s1[:, None], mu2[:, None], s2[:, None]))
        kl_ref = [math.log(c[3] / c[1]) + (c[1] ** 2 + (c[0] - c[2]) ** 2) / (2 * c[3] ** 2) - 0.5 for c in CASES]
        np.testing.assert_allclose(kl, kl_ref, rtol=1e-12, atol=1e-15)
        near = np.asarray(qvae.tsallis_divergence(mu1[:, None], s1[:, None], mu2[:, None], s2[:, None], 1 - 1e-6))
        np.testing.assert_allclose(near, kl_ref, rtol=1e-4, atol=1e-9)
        np.testing.assert_array_equal(
            np.asarray(qvae.tsallis_divergence(mu1[:, None], s1[:, None], mu2[:, None], s2[:, None], 1.0)), kl)


def test_log_weight_numbers():
    with x64():
        z, mu1, s1 = jnp.array([0.3, -1.2]), jnp.array([0.5, -1.0]), jnp.array([0.2, 0.7])
        ref = 0.05 * sum(norm.logpdf(z[i], 0, 1) - norm.logpdf(z[i], mu1[i], s1[i]) for i in range(2))
        assert float(qvae.log_weight(z, mu1, s1, 0.0, 1.0, 0.95)) == pytest.approx(float(ref), rel=1e-12)
        assert float(qvae.log_weight(z, mu1, s1, 0.0, 1.0, 1.0)) == 0.0


# ------------------------------------------------------------------------------------------------
# The bound on a 1-D linear-Gaussian model with a known evidence
# ------------------------------------------------------------------------------------------------
def _bounds(x, a, b, sigma, mu1, s1, q, n=120):
    """(exact, practical) q-ELBO by Gauss-Hermite quadrature over z ~ N(mu1, s1²), built from the module."""
    nodes, weights = np.polynomial.hermite_e.hermegauss(n)
    weights = weights / math.sqrt(2 * math.pi)
    z = jnp.asarray(mu1 + s1 * nodes)[:, None]
    mu1_, s1_ = jnp.full((n, 1), mu1), jnp.full((n, 1), s1)
    log_px_z = norm.logpdf(x, a * z[:, 0] + b, sigma)
    log_w = qvae.log_weight(z, mu1_, s1_, 0.0, 1.0, q)
    d_q = qvae.tsallis_divergence(mu1_[:1], s1_[:1], 0.0, 1.0, q)[0]
    out = []
    for bound in ("exact", "practical"):
        integrand = qvae.q_elbo(log_px_z, log_w, 0.0, q, bound, log_w_clip=1e3)
        out.append(float(jnp.sum(jnp.asarray(weights) * integrand) - d_q))
    return out


def test_q_elbo_below_ln_q_evidence_and_tight_at_posterior():
    """z ~ N(0, 1), x | z ~ N(a z + b, σ²): p(x) = N(x; b, a² + σ²), posterior N(a(x-b)/(a²+σ²), σ²/(a²+σ²))."""
    a, b, sigma = 1.3, 0.2, 0.6
    with x64():
        for x in (-1.0, 0.4, 2.5):
            log_px = float(norm.logpdf(x, b, math.sqrt(a * a + sigma * sigma)))
            post_mu = a * (x - b) / (a * a + sigma * sigma)
            post_s = sigma / math.sqrt(a * a + sigma * sigma)
            for q in (0.8, 0.95):
                evidence = float(qvae.ln_q_of_log(jnp.asarray(log_px), q))
                for mu1, s1 in ((post_mu, post_s), (post_mu + 0.5, post_s), (post_mu, 2 * post_s),
                                (-post_mu, 0.3 * post_s), (0.0, 1.0)):
                    exact, practical = _bounds(x, a, b, sigma, mu1, s1, q)
                    assert practical <= exact + 1e-12 <= evidence + 2e-12, (x, q, mu1, s1)
                    if (mu1, s1) != (post_mu, post_s):
                        assert exact < evidence - 1e-4  # strictly below away from the posterior
                exact, practical = _bounds(x, a, b, sigma, post_mu, post_s, q)
                assert exact == pytest.approx(evidence, abs=1e-10)  # tight at the true posterior
                assert practical < exact - 1e-4
            # q = 1: both are the ordinary ELBO, equal to ln p(x) at the posterior
            exact, practical = _bounds(x, a, b, sigma, post_mu, post_s, 1.0)
            assert exact == pytest.approx(log_px, abs=1e-10) and practical == pytest.approx(log_px, abs=1e-10)
            exact, _ = _bounds(x, a, b, sigma, post_mu + 0.5, post_s, 1.0)
            kl = 0.5 * (0.5 / post_s) ** 2  # KL(q || posterior) for a shifted mean
            assert exact == pytest.approx(log_px - kl, abs=1e-10)


def test_stop_gradient_w_and_clip():
    log_px_z, log_w = jnp.array([-50.0, 30.0]), jnp.array([-2.0, 40.0])
    g_full = jax.grad(lambda lw: jnp.sum(qvae.q_elbo(log_px_z, lw, 0.0)))(log_w)
    g_sg = jax.grad(lambda lw: jnp.sum(qvae.q_elbo(log_px_z, lw, 0.0, stop_gradient_w=True)))(log_w)
    np.testing.assert_allclose(np.asarray(g_full), [math.exp(-2.0) * -50.0, 0.0], rtol=1e-6)  # clipped at 30
    np.testing.assert_array_equal(np.asarray(g_sg), [0.0, 0.0])
    assert float(qvae.q_elbo(log_px_z, log_w, 0.0)[1]) == pytest.approx(math.exp(30.0) * 30.0, rel=1e-6)


# ------------------------------------------------------------------------------------------------
# The model: config, encode/decode, loss, training
# ------------------------------------------------------------------------------------------------
def test_config_validation():
    assert qvae.QVAEConfig() == qvae.QVAEConfig(obs_dim=84, latent_dim=28, q=0.95, bound="practical")
    for bad, field in ((dict(q=1.2), "q"), (dict(q=0.0), "q"), (dict(bound="tight"), "bound"),
                       (dict(latent_dim=0), "latent_dim"), (dict(log_w_clip=-1.0), "log_w_clip"),
                       (dict(obs_dim=2, input_scale=(1.0,)), "input_scale"),
                       (dict(obs_dim=2, input_scale=(1.0, 0.0)), "input_scale"),
                       (dict(obs_dim=2, input_shift=(1.0, 0.0)), "input_shift")):
        with pytest.raises(ValueError, match=field):
            qvae.QVAEConfig(**bad)
    with pytest.raises(TypeError):
        qvae.make(dict(q=0.95))


def test_encode_decode_shapes_normalization_and_latent_stop_gradient():
    cfg = qvae.QVAEConfig(obs_dim=3, latent_dim=2, input_shift=(1.0, -2.0, 0.0), input_scale=(2.0, 0.5, 10.0))
    m, plain = qvae.make(cfg), qvae.make(qvae.QVAEConfig(obs_dim=3, latent_dim=2))
    shift, scale_in = jnp.array(cfg.input_shift), jnp.array(cfg.input_scale)

    @jax.jit
    def run(key, obs):
        params = m.init(key)
        mean, scale = m.encode(params, obs)
        loc, s = m.decode(params, mean)
        g_latent = jax.grad(lambda p: jnp.sum(m.latent(p, obs)))(params)
        g_mean = jax.grad(lambda p: jnp.sum(m.encode(p, obs)[0]))(params)
        return (mean, scale, loc, s, plain.encode(params, (obs - shift) / scale_in)[0], plain.decode(params, mean),
                g_latent, g_mean)

    obs = jnp.array([[1.0, -2.0, 0.0], [3.0, -1.0, 5.0]])
    mean, scale, loc, s, mean_plain, (loc_plain, s_plain), g_latent, g_mean = run(jax.random.key(0), obs)
    assert mean.shape == scale.shape == (2, 2) and bool(jnp.all(scale > 0))
    np.testing.assert_allclose(np.asarray(mean), np.asarray(mean_plain), rtol=1e-6)  # reads (x - shift)/scale
    np.testing.assert_allclose(np.asarray(loc), np.asarray(loc_plain * scale_in + shift), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s), np.asarray(s_plain * scale_in), rtol=1e-6)
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree.leaves(g_latent))  # sg(encoder mean)
    assert sum(float(jnp.sum(jnp.abs(x))) for x in jax.tree.leaves(g_mean)) > 0.0


def test_loss_ignores_masked_rows():
    m = qvae.make(qvae.QVAEConfig(obs_dim=5, latent_dim=2))
    obs = jax.random.normal(jax.random.key(2), (6, 5))
    mask = jnp.array([True, True, True, True, False, False])
    loss = jax.jit(lambda o: m.loss(m.init(jax.random.key(1)), o, jax.random.key(3), mask)[0])
    l1, l2 = float(loss(obs)), float(loss(obs.at[4:].set(1e3)))
    assert l1 == pytest.approx(l2, rel=1e-6) and math.isfinite(l1)
    # nor do its metrics, with a NaN in the masked rows (padding never holds one, but a metric must not turn NaN
    # from a row it does not count)
    metrics = jax.jit(lambda o: m.loss(m.init(jax.random.key(1)), o, jax.random.key(3), mask)[1])
    clean, dirty = metrics(obs), metrics(obs.at[4:].set(jnp.nan))
    for k in clean:
        assert math.isfinite(float(dirty[k])), k
        assert float(dirty[k]) == pytest.approx(float(clean[k]), rel=1e-5, abs=1e-7), k


def _train(cfg, steps=300, seed=0):
    """AdaTerm on data x = tanh(s) E + 0.05 ε with a 2-dim factor s (obs_dim 12)."""
    m = qvae.make(cfg)
    emb = jax.random.normal(jax.random.key(10), (2, cfg.obs_dim))
    opt = adaterm()

    def data(k):
        k1, k2 = jax.random.split(k)
        return jnp.tanh(jax.random.normal(k1, (32, 2))) @ emb + 0.05 * jax.random.normal(k2, (32, cfg.obs_dim))

    @jax.jit
    def run(key):
        p = m.init(jax.random.key(seed))

        def body(c, k):
            p, o = c
            k1, k2 = jax.random.split(k)
            (_, met), g = jax.value_and_grad(m.loss, has_aux=True)(p, data(k1), k2)
            u, o = opt.update(g, o, p)
            return (optax.apply_updates(p, u), o), met

        return jax.lax.scan(body, (p, opt.init(p)), jax.random.split(key, steps))[1]

    return {k: np.asarray(v) for k, v in run(jax.random.key(seed + 100)).items()}


def test_loss_decreases_on_synthetic_data():
    met = _train(qvae.QVAEConfig(obs_dim=12, latent_dim=4), steps=400)
    first, last = slice(0, 20), slice(-50, None)
    assert np.all(np.isfinite(met["qvae_loss"]))
    assert met["qvae_loss"][last].mean() < met["qvae_loss"][first].mean() - 10.0, met["qvae_loss"][[0, -1]]
    assert met["qvae_rec"][last].mean() > 0.0 > met["qvae_rec"][first].mean()  # ln p(x̃|z) > 0: scales < 0.4
    assert met["qvae_rmse"][last].mean() < 0.5 * met["qvae_rmse"][first].mean()
    assert 0.0 < met["qvae_w"][last].mean() < 1.0  # w = r^{1-q}: the adaptive β = 1/w exceeds 1
