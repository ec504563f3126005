"""Tests of lira_jax.constraints: GRL, light-robust residual, slack loss, λ loss, MMB (eq:mmb)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import constraints as C


def test_grl_identity_forward_reversed_backward():
    x = jnp.array([0.5, -1.0, 2.0])
    assert np.array_equal(np.asarray(C.grl(x, 1.0)), np.asarray(x))
    g = jax.jit(jax.grad(lambda x: jnp.sum(C.grl(x, 0.5) ** 2)))(x)
    np.testing.assert_allclose(g, -x, rtol=1e-6)  # d/dx x² = 2x, reversed and scaled by 0.5
    g1 = jax.grad(lambda x: jnp.sum(3.0 * C.grl(x, 1.0)))(x)
    np.testing.assert_allclose(g1, -3.0 * np.ones(3))
    # traced scale inside jit, pytree input
    f = jax.jit(jax.grad(lambda t, s: jnp.sum(C.grl(t, s)["a"]), argnums=0))
    np.testing.assert_allclose(f({"a": x}, jnp.float32(2.0))["a"], -2.0 * np.ones(3))


def test_bounded_and_inverse():
    v = jnp.array([0.01, 0.25, 0.5, 0.9, 0.999])
    np.testing.assert_allclose(C.bounded(C.bounded_inverse(v)), v, rtol=1e-5)
    assert float(C.bounded(0.0)) == pytest.approx(0.5)
    np.testing.assert_allclose(C.slack(jnp.array([-1e4, 0.0, 1e4]), 1.5), [0.0, 0.75, 1.5], atol=1e-3)


def test_light_robust_residual_and_lambda_direction():
    gap = jnp.array([2.0, 3.0])  # gap above ρ: constraint violated → δ > 0 → λ should rise
    delta = C.light_robust_residual(gap, 1.5, jnp.zeros(2))
    np.testing.assert_allclose(delta, [0.5, 1.5])
    g = jax.grad(lambda lam: C.lambda_loss(lam, delta))(0.5)
    assert g < 0  # gradient descent increases λ
    g2 = jax.grad(lambda lam: C.lambda_loss(lam, -delta))(0.5)
    assert g2 > 0
    # no gradient leaks into δ
    gd = jax.grad(lambda d: C.lambda_loss(0.5, d))(delta)
    np.testing.assert_array_equal(gd, 0.0)


def test_slack_loss_switches_at_epsilon():
    rho, eps, lam = 1.5, 0.1, 0.7
    # inside the band: ℓ = λΔ → dℓ/dΔ = λ; outside: ℓ = |gap − ρ + Δ| → ±1
    gap = jnp.array([1.45, 0.0, 3.0])
    slack = jnp.array([0.0, 0.2, 0.1])
    per = jax.grad(lambda s: C.slack_loss(gap, rho, s, lam, eps) * 3)(slack)
    np.testing.assert_allclose(per, [lam, -1.0, 1.0], rtol=1e-6)
    # the gap and λ receive no gradient from L^η
    assert float(jax.grad(lambda g: C.slack_loss(g, rho, slack, lam, eps))(gap).sum()) == 0.0
    assert float(jax.grad(lambda l: C.slack_loss(gap, rho, slack, l, eps))(lam)) == 0.0


def test_mmb_values_and_gamma_direction():
    # midrange (0 + 10)/2 = 5 > mean 3.25: γ must move toward 1 (L^γ gradient negative)
    losses = jnp.array([0.0, 1.0, 2.0, 10.0])
    out = C.mmb(losses, 0.2)
    assert float(out.mean) == pytest.approx(3.25)
    assert float(out.midrange) == pytest.approx(5.0)
    assert float(out.loss) == pytest.approx(0.2 * 5 + 0.8 * 3.25)
    assert jax.grad(lambda g: C.mmb(losses, g).gamma_loss)(0.2) < 0
    # midrange < mean: γ → 0
    losses2 = jnp.array([0.0, 9.0, 9.5, 10.0])
    assert jax.grad(lambda g: C.mmb(losses2, g).gamma_loss)(0.2) > 0
    # L^{θ,φ} does not push γ; L^γ does not push the losses
    assert float(jax.grad(lambda g: C.mmb(losses, g).loss)(0.2)) == 0.0
    np.testing.assert_array_equal(jax.grad(lambda l: C.mmb(l, 0.2).gamma_loss)(losses), 0.0)


def test_mmb_weights_and_mask():
    losses = jnp.array([0.0, 1.0, 2.0, 100.0])
    mask = jnp.array([True, True, True, False])  # the padded 100 must be ignored
    out = C.mmb(losses, 0.5, mask)
    assert float(out.mean) == pytest.approx(1.0)
    assert float(out.midrange) == pytest.approx(1.0)
    w = C.mmb_weights(losses, 0.5, mask)
    np.testing.assert_allclose(w, [0.5 / 3 + 0.25, 0.5 / 3, 0.5 / 3 + 0.25, 0.0], rtol=1e-6)
    assert float(jnp.sum(w)) == pytest.approx(1.0)
    empty = C.mmb(losses, 0.5, jnp.zeros(4, bool))
    assert np.isfinite(float(empty.loss)) and float(empty.loss) == 0.0
