"""Tests for lira_jax.nn: squareplus-family activations and the paper's two MLP architectures."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import nn

EXTREMES = np.array([-1e30, -1e6, -10.0, -1e-3, 0.0, 1e-3, 10.0, 1e6, 1e30], np.float32)


def _naive(name, x, b):
    r = np.sqrt(x.astype(np.float64) ** 2 + b)
    sqm = (1 + x / r) / 2
    return {"squmoid": sqm, "squaresign": x / r, "squish": x * sqm,
            "squareplus": (x + r) / 2}[name]


def test_values_at_known_points():
    assert float(nn.squmoid(0.0)) == 0.5
    assert float(nn.squaresign(0.0)) == 0.0
    assert float(nn.squish(0.0)) == 0.0
    assert float(nn.squareplus(0.0)) == pytest.approx(1.0)  # sqrt(b)/2 at b = 4
    # slopes at 0: squmoid 1/(2 sqrt b) = 1/4 (b=4, like sigmoid); squaresign 1/sqrt(b) = 1 (b=1, like tanh)
    assert float(jax.grad(nn.squmoid)(0.0)) == pytest.approx(0.25, rel=1e-6)
    assert float(jax.grad(nn.squaresign)(0.0)) == pytest.approx(1.0, rel=1e-6)
    assert float(jax.grad(nn.squish)(0.0)) == pytest.approx(0.5, rel=1e-6)
    # squmoid = d/dx squareplus
    xs = jnp.linspace(-4.0, 4.0, 17)
    np.testing.assert_allclose(jax.vmap(jax.grad(nn.squareplus))(xs), nn.squmoid(xs), atol=1e-6)


def test_squish_minimum():
    x = jnp.linspace(-3.0, 0.0, 300_001)
    y = jax.jit(nn.squish)(x)
    i = int(jnp.argmin(y))
    assert float(x[i]) == pytest.approx(-1.572, abs=2e-3)
    assert float(y[i]) == pytest.approx(-0.3003, abs=1e-4)
    # the only stationary point: slope < 0 left of it, > 0 right of it
    g = jax.vmap(jax.grad(nn.squish))(jnp.linspace(-50.0, 50.0, 2001))
    xs = jnp.linspace(-50.0, 50.0, 2001)
    assert bool(jnp.all(jnp.where(xs < -1.58, g < 0, True)))
    assert bool(jnp.all(jnp.where(xs > -1.56, g > 0, True)))


def test_ranges_and_limits():
    x = jnp.asarray(EXTREMES)
    s = nn.squaresign(x)
    assert bool(jnp.all(jnp.abs(s) <= 1.0))
    assert float(s[-1]) == pytest.approx(1.0) and float(s[0]) == pytest.approx(-1.0)
    m = nn.squmoid(x)
    assert bool(jnp.all((m >= 0) & (m <= 1)))
    # squmoid keeps relative precision for very negative x: b / (4 x^2) at b = 4
    assert float(nn.squmoid(-1e3)) == pytest.approx(1e-6, rel=1e-4)
    # squish -> x for x -> +inf, -> b / (4 x) for x -> -inf
    assert float(nn.squish(1e6)) == pytest.approx(1e6, rel=1e-6)
    assert float(nn.squish(-1e4)) == pytest.approx(-1e-4, rel=1e-3)


@pytest.mark.parametrize("name,b", [("squmoid", 4.0), ("squaresign", 1.0), ("squish", 4.0),
                                    ("squmoid", 0.3), ("squish", 9.0), ("squareplus", 4.0)])
def test_stable_form_equals_naive(name, b):
    x = np.linspace(-20.0, 20.0, 4001).astype(np.float32)
    got = np.asarray(getattr(nn, name)(jnp.asarray(x), b))
    want = _naive(name, x, b)
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=2e-6)


@pytest.mark.parametrize("name", ["squmoid", "squaresign", "squish", "squareplus"])
@pytest.mark.parametrize("b", [4.0, 1.0, 1e-8])
def test_gradients_finite_everywhere(name, b):
    f = getattr(nn, name)
    gx = jax.jit(jax.vmap(jax.grad(lambda x: f(x, b))))(jnp.asarray(EXTREMES[1:-1]))
    assert bool(jnp.all(jnp.isfinite(gx))), gx
    gb = jax.vmap(jax.grad(f, argnums=1), in_axes=(0, None))(jnp.asarray(EXTREMES[1:-1]), b)
    assert bool(jnp.all(jnp.isfinite(gb))), gb
    if name != "squareplus":  # own forms also survive |x| = 1e30 (x**2 would overflow)
        g = jax.vmap(jax.grad(lambda x: f(x, b)))(jnp.asarray(EXTREMES))
        assert bool(jnp.all(jnp.isfinite(g))), g
    # derivative sign: squmoid/squaresign increasing; squish slope -> 1 at +inf, -> 0 at -inf
    if name in ("squmoid", "squaresign"):
        assert bool(jnp.all(gx >= 0))


def test_squish_gradient_at_infinity_is_exact():
    assert float(jax.grad(nn.squish)(1e30)) == pytest.approx(1.0)
    assert float(jax.grad(nn.squish)(-1e30)) == pytest.approx(0.0, abs=1e-12)


def test_unknown_activation_raises():
    with pytest.raises(ValueError, match="activation"):
        nn.MLP(hidden=(4,), out=2, activation="softsignx").init(jax.random.PRNGKey(0), jnp.zeros(3))


def _count(params):
    return sum(int(np.prod(p.shape)) for p in jax.tree_util.tree_leaves(params))


def test_mlp_shapes_and_param_counts():
    key = jax.random.PRNGKey(0)
    x = jnp.ones((5, 7, 30))
    net = nn.common_mlp(out=27)
    params = jax.jit(net.init)(key, x)
    y = jax.jit(net.apply)(params, x)
    assert y.shape == (5, 7, 27)
    # Dense(30,100) + RMSNorm(100) + Dense(100,100) + RMSNorm(100) + Dense(100,27)
    assert _count(params) == (30 * 100 + 100) + 100 + (100 * 100 + 100) + 100 + (100 * 27 + 27)
    assert set(params["params"]) == {"dense_0", "norm_0", "dense_1", "norm_1", "output"}

    small = nn.small_mlp(out=3 * 15)
    sp = jax.jit(small.init)(key, jnp.ones((3,)))
    assert jax.jit(small.apply)(sp, jnp.ones((3,))).shape == (45,)
    assert _count(sp) == (3 * 32 + 32) + (32 * 32 + 32) + (32 * 45 + 45)
    assert set(sp["params"]) == {"dense_0", "dense_1", "output"}


def test_norm_applied_before_activation():
    # With RMSNorm before Squish, scaling the input of a bias-free first layer by c > 0 leaves the
    # hidden activations unchanged (up to RMSNorm's epsilon): the output must not change.
    net = nn.MLP(hidden=(16,), out=3, activation="squish", norm=True)
    params = jax.jit(net.init)(jax.random.PRNGKey(1), jnp.ones(4))
    x = np.random.default_rng(2).standard_normal((8, 4)).astype(np.float32)
    xs = np.stack([x, 50.0 * x])
    y = jax.jit(jax.vmap(net.apply, in_axes=(None, 0)))(params, xs)
    np.testing.assert_allclose(y[0], y[1], rtol=1e-4, atol=1e-4)
    plain = nn.MLP(hidden=(16,), out=3, activation="squish", norm=False)
    yp = jax.jit(jax.vmap(plain.apply, in_axes=(None, 0)))(params, xs)
    assert not np.allclose(yp[0], yp[1], atol=1e-2)


@pytest.mark.parametrize("factory", [nn.common_mlp, nn.small_mlp])
def test_zero_init_output_is_exactly_zero(factory):
    net = factory(11, zero_init_output=True)
    other = factory(11)  # without the flag the output is not zero
    x = np.random.default_rng(3).standard_normal((6, 9)).astype(np.float32)

    @jax.jit
    def run(key):
        params = net.init(key, x)
        # gradients w.r.t. the output layer are non-zero, so it learns
        g = jax.grad(lambda p: jnp.sum(net.apply(p, x) * jnp.arange(11.0)))(params)
        return net.apply(params, x), g["params"]["output"]["kernel"], other.apply(other.init(key, x), x)

    y, g_out, y_other = run(jax.random.PRNGKey(4))
    assert np.all(np.asarray(y) == 0.0)
    assert np.abs(np.asarray(g_out)).sum() > 0
    assert np.abs(np.asarray(y_other)).max() > 1e-3


def test_masked_mean_ignores_unused_rows():
    x = jnp.array([1.0, 2.0, 3.0, jnp.nan, jnp.inf, -jnp.inf])
    mask = jnp.array([1, 1, 1, 0, 0, 0], bool)
    assert float(nn.masked_mean(x, mask)) == pytest.approx(2.0)
    assert float(nn.masked_mean(x[:3])) == pytest.approx(2.0)  # mask=None: the plain mean
    g = jax.grad(lambda v: nn.masked_mean(v, mask))(x)
    np.testing.assert_allclose(g, [1 / 3, 1 / 3, 1 / 3, 0.0, 0.0, 0.0], rtol=1e-6, atol=0)
    assert float(nn.masked_mean(x, jnp.zeros(6, bool))) == 0.0  # no valid row: 0, not 0/0
    w = jnp.array([2.0, 1.0, 1.0, 0.0, 0.0, 0.0])  # float weights: Σ w x / Σ w
    assert float(nn.masked_mean(x, w)) == pytest.approx((2 + 2 + 3) / 4)
