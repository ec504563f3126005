"""Tests for lira_jax.flows: LRS, odd/box/transformable splines, RNF, distrax wrappers (float32, CPU)."""
import functools
import json
import pathlib

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import flows as F

K = 5
B = 3.0
N = 32   # parameter sets (rows)
M = 128  # points per row
ALPHA = F.DEFAULT_ALPHA
FIXTURE = pathlib.Path(__file__).parent / "fixtures" / "lrs_reference.json"

# Speed on a shared 2-core CPU: the spline work runs in a few jitted programs on fixed shapes
# (x [N, M], raw [N, P]; alpha traced), so each (program, kind) compiles once, and the checks are
# done in numpy (eager jnp would compile every primitive again for every new shape).


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _apply(kind, x, raw, inverse, alpha=ALPHA):
    return F.transform(x, raw[:, None, :], kind=kind, num_bins=K, bound=B, alpha=alpha,
                       inverse=inverse)


def _slopes(kind, x, raw, inverse, alpha=ALPHA):
    """Autodiff slope of the map, jax.jacfwd per scalar; x [N, M], raw [N, P]."""
    f = lambda a, p: F.transform(a, p, kind=kind, num_bins=K, bound=B, alpha=alpha, inverse=inverse)
    return jax.vmap(jax.vmap(jax.jacfwd(lambda a, p: f(a, p)[0]), in_axes=(0, None)))(x, raw)


@functools.partial(jax.jit, static_argnames=("kind", "inverse"))
def _fwd_j(kind, x, raw, inverse=False, alpha=ALPHA):
    return _apply(kind, x, raw, inverse, alpha)


@functools.partial(jax.jit, static_argnames=("kind",))
def _analysis_j(kind, x, raw, alpha=ALPHA):
    """Forward at x, inverse at x, inverse at y = g(x), both autodiff slopes and the vmapped map."""
    y, ld = _apply(kind, x, raw, False, alpha)
    xi, ldi_x = _apply(kind, x, raw, True, alpha)
    xr, ldi = _apply(kind, y, raw, True, alpha)
    scalar = lambda a, p: F.transform(a, p, kind=kind, num_bins=K, bound=B, alpha=alpha)
    y_vm, ld_vm = jax.vmap(jax.vmap(scalar, in_axes=(0, None)))(x, raw)
    return dict(y=y, ld=ld, xi=xi, ldi_x=ldi_x, xr=xr, ldi=ldi,
                slope=_slopes(kind, x, raw, False, alpha), slope_inv=_slopes(kind, y, raw, True, alpha),
                y_vmap=y_vm, ld_vmap=ld_vm)


def _analysis(kind, x, raw, alpha=ALPHA):
    return _np(_analysis_j(kind, x, raw, alpha))


def _fwd(kind, x, raw, inverse=False, alpha=ALPHA):
    """(y, log-det) of the map (or its inverse) at x [N, M], via the shared analysis program."""
    a = _analysis(kind, x, raw, alpha)
    return (a["xi"], a["ldi_x"]) if inverse else (a["y"], a["ld"])


@functools.partial(jax.jit, static_argnames=("kind",))
def _knots_j(kind, raw, alpha=ALPHA):
    return F.spline_knots(raw, kind=kind, num_bins=K, bound=B, alpha=alpha)


def _knots(kind, raw, alpha=ALPHA):
    return _np(_knots_j(kind, raw, alpha))


def _raw(kind, n=N, std=0.5, seed=0):
    rng = np.random.default_rng(seed)
    return (std * rng.standard_normal((n, F.num_params(kind, K)))).astype(np.float32)


def _lambdas(kind, raw):
    lam_raw = raw[:, 2 * K:3 * K]  # split_params layout: widths | heights | lambdas | derivatives
    sig = 1 / (1 + np.exp(-lam_raw.astype(np.float64)))
    return (0.95 * sig + 0.025) if kind == "lrs" else ((1 - ALPHA) / 2 + ALPHA * sig)


def _points(kind, raw, seed=1):
    """Test points per parameter row, [N, M] float32, and the column slice of each group: every
    x-knot and y-knot (mirrored for the odd spline), theta == lambda in every bin and 1e-5 bin
    widths either side of it, -B, B, 0, +-1.5B, then random points in [-1.3B, 1.3B] up to M."""
    xk, yk, _ = _knots(kind, raw)
    lam, wk = _lambdas(kind, raw), np.diff(xk, axis=1)
    groups = {"knots": xk, "y_knots": yk}
    for name, off in (("at_lambda", 0.0), ("lambda_left", -1e-5), ("lambda_right", 1e-5)):
        groups[name] = xk[:, :-1] + (lam + off) * wk
    if kind == "odd":  # mirror (skipping the knot at 0)
        groups = {n: np.concatenate([g, -g[:, 1:] if "knots" in n else -g], 1) for n, g in groups.items()}
    groups["fixed"] = np.broadcast_to(np.array([-B, B, 0.0, -1.5 * B, 1.5 * B]), (raw.shape[0], 5))
    used = sum(g.shape[1] for g in groups.values())
    rng = np.random.default_rng(seed)
    groups["random"] = rng.uniform(-1.3 * B, 1.3 * B, (raw.shape[0], M - used))
    slices, start = {}, 0
    for n, g in groups.items():
        slices[n] = slice(start, start + g.shape[1])
        start += g.shape[1]
    return np.concatenate(list(groups.values()), axis=1).astype(np.float32), slices


# ------------------------------------------------------------------------------------------------
# LRS against the reference implementation (numbers generated from hmdolatabadi/LRS_NF, see fixture)


def _fixture(dtype):
    data = json.loads(FIXTURE.read_text())
    assert data["source"]["repo"] == "hmdolatabadi/LRS_NF"
    names = ("x", "y", "widths", "heights", "derivatives", "lambdas")
    args = [tuple(np.asarray(c[n], dtype) for n in names) for c in data["cases"]]
    return data["cases"], args


@functools.partial(jax.jit, static_argnames=("bounds",))
def _lrs_cases(args, bounds):
    # all reference cases in one program (one compile)
    return [(F.lrs(x, w, h, d, lam, bound=b), F.lrs(y, w, h, d, lam, bound=b, inverse=True))
            for (x, y, w, h, d, lam), b in zip(args, bounds)]


def _check_fixture(dtype, atol_x, atol_ld):
    cases, args = _fixture(dtype)
    out = _np(_lrs_cases(args, tuple(c["bound"] for c in cases)))
    for c, ((y, ld), (x, ldi)) in zip(cases, out):
        assert y.dtype == dtype
        np.testing.assert_allclose(y, c["forward_y"], atol=atol_x)
        np.testing.assert_allclose(ld, c["forward_logabsdet"], atol=atol_ld)
        np.testing.assert_allclose(x, c["inverse_x"], atol=3 * atol_x)
        np.testing.assert_allclose(ldi, c["inverse_logabsdet"], atol=atol_ld)


def test_lrs_matches_reference_fixture_float32():
    _check_fixture(np.float32, 3e-6, 3e-5)


@pytest.mark.skipif(not hasattr(jax, "enable_x64"), reason="jax.enable_x64 context manager missing")
def test_lrs_matches_reference_fixture_float64():
    with jax.enable_x64(True):
        _check_fixture(np.float64, 1e-12, 1e-11)


def test_lrs_tail_constant_gives_unit_end_slopes():
    _, _, d = _knots("lrs", _raw("lrs", std=2.0))
    np.testing.assert_allclose(d[:, 0], 1.0, atol=1e-6)
    np.testing.assert_allclose(d[:, -1], 1.0, atol=1e-6)
    assert d.min() >= 1e-3


# ------------------------------------------------------------------------------------------------
# properties shared by every kind (one analysis program per kind)


@pytest.mark.parametrize("kind", F.KINDS)
def test_round_trip_and_logdet_consistency(kind):
    raw = _raw(kind, std=0.5)
    x, _ = _points(kind, raw)
    a = _analysis(kind, x, raw)
    want = np.clip(x, -B, B) if kind == "box" else x
    assert np.abs(a["xr"] - want).max() < 1e-5
    assert np.abs(a["ld"] + a["ldi"]).max() < 1e-4
    if kind != "box":  # identity (and log-det 0) in the tails
        out = np.abs(x) > B
        assert np.all(a["y"][out] == x[out]) and np.all(a["ld"][out] == 0)
    # steep parameters (slopes down to ~1e-3): the round trip can only be ~ulp(y)/slope in float32;
    # the implementation must stay within a small multiple of that
    raw = _raw(kind, std=1.5, seed=3)
    x = np.random.default_rng(4).uniform(-B, B, (N, M)).astype(np.float32)
    a = _analysis(kind, x, raw)
    cond = 32 * np.spacing(np.abs(a["y"]) + 1e-3) / np.exp(a["ld"]) + 1e-6
    assert np.all(np.abs(a["xr"] - x) <= cond)


@pytest.mark.parametrize("kind", F.KINDS)
def test_logdet_equals_autodiff_and_c1_at_knots(kind):
    # moderate parameters (slopes up to ~40): in float32 a steep bin amplifies the ~1e-7 rounding of
    # its knots into the log-slope, whichever way it is computed (float64 test below: std 1.5)
    raw = _raw(kind, std=0.5, seed=5)
    x, sl = _points(kind, raw)
    if kind == "box":
        x = np.clip(x, -B, B)  # outside the box the clamped map is flat (tested elsewhere)
    a = _analysis(kind, x, raw)
    for slope, ld in ((a["slope"], a["ld"]), (a["slope_inv"], a["ldi"])):
        assert np.all(slope > 0)
        assert np.abs(np.log(slope) - ld).max() < 1e-4
    # slope at every knot equals its derivative parameter d_k (C^1 spline, spec §1.5)
    xk, yk, d = _knots(kind, raw)
    nk = xk.shape[1]
    np.testing.assert_allclose(a["slope"][:, sl["knots"]][:, :nk], d, rtol=2e-4)
    np.testing.assert_allclose(a["y"][:, sl["knots"]][:, :nk], yk, atol=1e-5)
    # theta == lambda: the two rational pieces meet with the same slope
    for other in ("lambda_right", "at_lambda"):
        np.testing.assert_allclose(a["slope"][:, sl["lambda_left"]], a["slope"][:, sl[other]], rtol=1e-2)


@jax.jit
def _max_autodiff_errors(x, raw):
    out = {}
    for kind in F.KINDS:
        y, ld = _apply(kind, x[kind], raw[kind], False)
        _, ldi = _apply(kind, y, raw[kind], True)
        out[kind] = (jnp.max(jnp.abs(jnp.log(_slopes(kind, x[kind], raw[kind], False)) - ld)),
                     jnp.max(jnp.abs(jnp.log(_slopes(kind, y, raw[kind], True)) - ldi)))
    return out


@pytest.mark.skipif(not hasattr(jax, "enable_x64"), reason="jax.enable_x64 context manager missing")
def test_logdet_equals_autodiff_float64():
    # in float64 the analytic log-dets must agree with autodiff to round-off, for steep parameters,
    # every kind and both directions (one compile for all)
    raws = {k: _raw(k, std=1.5, seed=5) for k in F.KINDS}
    pts = {k: _points(k, raws[k])[0].astype(np.float64) for k in F.KINDS}
    pts["box"] = np.clip(pts["box"], -B, B)
    with jax.enable_x64(True):
        errs = _np(_max_autodiff_errors(pts, {k: r.astype(np.float64) for k, r in raws.items()}))
    for kind, (ef, ei) in errs.items():
        assert ef.dtype == np.float64
        assert ef < 1e-9 and ei < 1e-9, (kind, ef, ei)


@pytest.mark.parametrize("kind", F.KINDS)
def test_monotone(kind):
    raw = _raw(kind, std=1.5, seed=6)
    grid = np.broadcast_to(np.linspace(-1.2 * B, 1.2 * B, M, dtype=np.float32), (N, M))
    for x in (grid, np.sort(_points(kind, raw)[0], axis=1)):
        for inverse in (False, True):
            y, _ = _fwd(kind, x, raw, inverse=inverse)
            assert np.all(np.diff(y, axis=1) >= 0)
            assert np.all(y[:, -1] > y[:, 0])


@functools.partial(jax.jit, static_argnames=("kind",))
def _grads(kind, x, raw):
    def loss(x, raw):
        y, ld = _apply(kind, x, raw, False)
        xi, ldi = _apply(kind, x, raw, True)
        return jnp.sum((y + xi) * jnp.cos(x)) + jnp.sum(ld) + jnp.sum(ldi)
    return jax.grad(loss, argnums=(0, 1))(x, raw)


@pytest.mark.parametrize("kind", F.KINDS)
def test_gradients_finite_everywhere(kind):
    # ordinary, all-zero and saturated (|raw| ~ 30) parameter rows; points at x- and y-knots,
    # theta == lambda, +-B, 0 and in the tails; forward and inverse
    raw = _raw(kind, std=1.0, seed=7)
    raw[:2] = 0.0
    raw[2:4] *= 30.0
    x, _ = _points(kind, raw)
    gx, gr = _np(_grads(kind, x, raw))
    assert np.all(np.isfinite(gx)) and np.all(np.isfinite(gr))
    assert np.abs(gr).sum() > 0  # the parameters do get a gradient
    for inverse in (False, True):
        y, ld = _fwd(kind, x, raw, inverse=inverse)
        assert np.all(np.isfinite(y)) and np.all(np.isfinite(ld))


@pytest.mark.parametrize("kind", F.KINDS)
def test_inverse_finite_within_ulps_of_the_interior_point(kind):
    # y a few ulps either side of each bin's interior point y_c = g(x_k + lambda w), on saturated rows
    # (|raw| ~ 30, so wc and the bin aspect ratios are extreme): the piece test and the distance that enters
    # the piece must agree, or a denominator goes negative (the -HRG NaN of tests/fixtures/box_knot_nan.json)
    raw = _raw(kind, std=1.0, seed=11) * 30.0
    xk, _, _ = _knots(kind, raw)
    x_lam = (xk[:, :-1] + _lambdas(kind, raw) * np.diff(xk, axis=1)).astype(np.float32)
    filler = np.zeros((N, M - x_lam.shape[1]), np.float32)
    yc, _ = _fwd(kind, np.concatenate([x_lam, filler], 1), raw)
    yc = yc[:, :x_lam.shape[1]]
    shifted = [yc]
    for _ in range(4):
        shifted = [np.nextafter(shifted[0], -np.inf, dtype=np.float32)] + shifted
        shifted.append(np.nextafter(shifted[-1], np.inf, dtype=np.float32))
    pts = np.concatenate(shifted, 1)[:, :M]
    pts = np.concatenate([pts, np.zeros((N, M - pts.shape[1]), np.float32)], 1)
    a = _analysis(kind, pts, raw)
    assert np.all(np.isfinite(a["xi"])) and np.all(np.isfinite(a["ldi_x"]))
    # the inverse still inverts there: g(g^{-1}(y)) = y up to the map's slope (exp(-log|dx/dy|)) times a few
    # ulps of x -- saturated rows have slopes of 1e6 and more, where one ulp of x moves y visibly
    y_back, _ = _fwd(kind, a["xi"], raw)
    slope = np.exp(-a["ldi_x"].astype(np.float64))
    tol = slope * 8.0 * np.spacing(np.abs(a["xi"]) + 1e-3) + 1e-5 * B
    assert np.all(np.abs(y_back - pts) <= tol)


def test_box_inverse_regression_degenerate_bin():
    # the stored disturbance of the -HRG run that went NaN in episode 158 (tests/fixtures/README.md)
    fx = json.loads((pathlib.Path(__file__).parent / "fixtures" / "box_knot_nan.json").read_text())
    raw, d = np.asarray(fx["raw_adversary"], np.float32), np.asarray(fx["d"], np.float32)
    kw = dict(kind="box", num_bins=fx["num_bins"], bound=fx["d_max"], alpha=fx["alpha"])
    x, ld = F.transform(d, raw, inverse=True, **kw)
    assert np.all(np.isfinite(np.asarray(ld))), ld
    y, ld_fwd = F.transform(x, raw, **kw)
    np.testing.assert_allclose(np.asarray(y), d, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ld), -np.asarray(ld_fwd), rtol=1e-3)
    grad = jax.grad(lambda r: F.box_flow_log_prob(d, r, d_max=fx["d_max"], num_bins=fx["num_bins"],
                                                   alpha=fx["alpha"]))(raw)
    assert np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.parametrize("kind", F.KINDS)
def test_jit_and_vmap_match_eager(kind):
    # (XLA fuses differently under jit, eager and vmap: float32 results agree to a few ulps times
    # the local slope)
    raw = _raw(kind, std=0.5, seed=9)
    x = np.random.default_rng(10).uniform(-4.0, 4.0, (N, M)).astype(np.float32)
    eager = _np(_apply(kind, x, raw, False))  # parameters [N, 1, P] broadcast against x [N, M]
    a = _analysis(kind, x, raw)
    assert eager[0].shape == eager[1].shape == (N, M)
    for y, ld in ((a["y"], a["ld"]), (a["y_vmap"], a["ld_vmap"])):
        np.testing.assert_allclose(y, eager[0], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ld, eager[1], rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# odd, identity, box


def test_odd_spline_is_odd():
    raw = _raw("odd", std=1.5, seed=11)
    x, _ = _points("odd", raw)
    y, ld = _fwd("odd", x, raw)
    ym, ldm = _fwd("odd", -x, raw)
    assert np.abs(ym + y).max() <= 1e-6
    assert np.abs(ldm - ld).max() <= 1e-6
    assert np.all(_fwd("odd", np.zeros((N, M), np.float32), raw)[0] == 0.0)
    xi, _ = _fwd("odd", y, raw, inverse=True)
    xim, _ = _fwd("odd", -y, raw, inverse=True)
    assert np.abs(xim + xi).max() <= 1e-6
    # the ordinary splines are not odd for the same kind of parameters (the test can fail)
    for kind in ("lrs", "transformable"):
        rk = _raw(kind, std=1.5, seed=11)
        xk, _ = _points(kind, rk)
        assert np.abs(_fwd(kind, -xk, rk)[0] + _fwd(kind, xk, rk)[0]).max() > 1e-2


@pytest.mark.parametrize("kind", ("odd", "box", "transformable"))
def test_identity_at_raw_zero_and_alpha_zero(kind):
    x = np.linspace(-1.3 * B, 1.3 * B, N * M, dtype=np.float32).reshape(N, M)
    want = np.clip(x, -B, B) if kind == "box" else x
    for raw, alpha in ((np.zeros((N, F.num_params(kind, K)), np.float32), ALPHA),
                       (_raw(kind, std=2.0, seed=12), 0.0)):
        for inverse in (False, True):
            y, ld = _fwd(kind, x, raw, inverse=inverse, alpha=alpha)
            assert np.abs(y - want).max() < 1e-6
            assert np.abs(ld).max() < 1e-6
    # and not the identity otherwise
    assert np.abs(_fwd(kind, x, _raw(kind, std=2.0, seed=12))[0] - want).max() > 0.1


def test_transformability_bounds_the_spline():
    # knot slopes >= 1 - alpha and bin sizes >= 2B (1 - alpha)/K, whatever the raw parameters
    for alpha in (0.5, ALPHA):
        xk, yk, d = _knots("box", _raw("box", std=4.0, seed=13), alpha=alpha)
        assert d.min() >= (1 - alpha) * (1 - 1e-6)
        assert np.diff(xk).min() >= 2 * B * (1 - alpha) / K * (1 - 1e-4)
        assert np.diff(yk).min() >= 2 * B * (1 - alpha) / K * (1 - 1e-4)
    with pytest.raises(ValueError, match="alpha"):
        F.odd_lrs(0.0, np.zeros(K), np.zeros(K), np.zeros(K), np.zeros(K), bound=B, alpha=1.0)


@jax.jit
def _box_edge_grads(ends, raw):
    return jax.grad(lambda e, r: jnp.sum(F.box_flow_log_prob(e[..., None], r[:, None, None], d_max=B,
                                                             num_bins=K)), argnums=(0, 1))(ends, raw)


def test_box_spline_maps_box_onto_itself():
    raw = _raw("box", std=1.5, seed=14)
    x, sl = _points("box", raw)
    ends = x[:, sl["fixed"]][:, :2]  # -B, B
    y, _ = _fwd("box", x, raw)
    assert np.all(y[:, sl["fixed"]][:, :2] == ends)  # endpoints map exactly onto endpoints
    xe, _ = _fwd("box", x, raw, inverse=True)
    assert np.all(xe[:, sl["fixed"]][:, :2] == ends)
    for v in (y, xe):
        assert np.all((v >= -B) & (v <= B))
    assert y.max() == B and y.min() == -B  # inputs outside are clamped to the edges
    # gradients finite at the box edges, w.r.t. d and the raw parameters
    assert all(np.all(np.isfinite(g)) for g in _np(_box_edge_grads(ends, raw)))


@jax.jit
def _box_density_on_grid(x, raw):
    """Quadrature nodes d = sorted(uniform grid U g(uniform grid)) (g puts nodes where the density
    is peaked) and the density log p(d) there, from box_flow_log_prob (inverse + log-det)."""
    def one(r):
        d = jnp.sort(jnp.concatenate([x, F.transform(x, r, kind="box", num_bins=K, bound=B)[0]]))
        return d, F.box_flow_log_prob(d[:, None], r[None], d_max=B, num_bins=K)
    return jax.vmap(one)(raw)


def test_box_flow_density_integrates_to_one():
    raw = _raw("box", n=4, std=1.5, seed=15)  # 4 one-dimensional distributions
    d, lp = _np(_box_density_on_grid(np.linspace(-B, B, 20001, dtype=np.float32), raw))
    mass = [np.trapezoid(np.exp(lp[i].astype(np.float64)), d[i].astype(np.float64)) for i in range(4)]
    np.testing.assert_allclose(mass, 1.0, atol=2e-5)
    assert np.abs(lp + np.log(2 * B)).max() > 0.1  # and it is not the uniform density


# ------------------------------------------------------------------------------------------------
# RNF on a diagonal Gaussian

LOC = np.array([0.5, -2.0, 10.0], np.float32)
SCALE = np.array([1.0, 0.3, 4.0], np.float32)


def _rnf_raw(kind, d=3, seed=7):
    return np.random.default_rng(seed).standard_normal((d, F.num_params(kind, K))).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("kind", "n"))
def _rnf_moments(key, raw, kind, n):
    y = F.rnf_sample(key, jnp.broadcast_to(LOC, (n, 3)), SCALE, raw, kind=kind, num_bins=K, bound=B)
    return jnp.mean(y, 0), jnp.var(y, 0), y.shape


@pytest.mark.parametrize("kind", ["odd", "transformable"])
def test_rnf_mean_monte_carlo(kind):
    n = 200_000
    mean, var, shape = _np(_rnf_moments(jax.random.PRNGKey(0), _rnf_raw(kind), kind, n))
    assert tuple(shape) == (n, 3)
    z = np.abs(mean - LOC) / np.sqrt(var / n)
    if kind == "odd":  # keeps the mean of the Gaussian ...
        assert np.all(z < 4), z
    else:  # ... the standard (non-odd) CNF does not
        assert z.max() > 20, z
    # both change the variance by a clear margin
    assert np.all(np.abs(var / SCALE**2 - 1) > 0.1), var / SCALE**2


def test_rnf_mean_by_quadrature():
    # E[g(e)], e ~ N(0, 1): 0 for the odd spline (to quadrature error), clearly not for the
    # transformable one
    e = np.linspace(-12.0, 12.0, 48001)
    phi = np.exp(-0.5 * e**2) / np.sqrt(2 * np.pi)
    for kind, is_odd in (("odd", True), ("transformable", False)):
        u, _ = _np(_fwd_j(kind, np.broadcast_to(e.astype(np.float32), (3, e.size)), _rnf_raw(kind)))
        m = np.abs(np.trapezoid(u * phi, e, axis=1)).max()
        assert (m < 1e-5) if is_odd else (m > 0.1), (kind, m)


@functools.partial(jax.jit, static_argnames=("kind",))
def _rnf_check(key, y, raw, kind):
    loc, scale = LOC[:1], SCALE[:1]
    lp = F.rnf_log_prob(y[:, None], loc, scale, raw, kind=kind, num_bins=K, bound=B)
    ys, lps = F.rnf_sample_and_log_prob(key, jnp.broadcast_to(loc, (256, 1)), scale, raw, kind=kind,
                                        num_bins=K, bound=B)
    return lp, lps, F.rnf_log_prob(ys, loc, scale, raw, kind=kind, num_bins=K, bound=B)


@pytest.mark.parametrize("kind", ["odd", "transformable", "lrs"])
def test_rnf_density_integrates_to_one_and_matches_sampler(kind):
    y = np.linspace(LOC[0] - 12 * SCALE[0], LOC[0] + 12 * SCALE[0], 40001)
    lp, lps, lps_again = _np(_rnf_check(jax.random.PRNGKey(2), y.astype(np.float32),
                                        _rnf_raw(kind, d=1), kind))
    np.testing.assert_allclose(np.trapezoid(np.exp(lp.astype(np.float64)), y), 1.0, atol=1e-4)
    np.testing.assert_allclose(lps, lps_again, atol=2e-4)


def test_rnf_identity_at_zero_params_is_the_gaussian():
    raw = np.zeros((3, F.num_params("odd", K)), np.float32)
    y = (np.random.default_rng(3).standard_normal((50, 3)) * 3 + 1).astype(np.float32)
    got = np.asarray(jax.jit(lambda y: F.rnf_log_prob(y, LOC, SCALE, raw, kind="odd", num_bins=K,
                                                      bound=B))(y))
    want = np.sum(-0.5 * ((y - LOC) / SCALE) ** 2 - np.log(SCALE) - 0.5 * np.log(2 * np.pi), -1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_rnf_rejects_box_kind():
    with pytest.raises(ValueError, match="kind"):
        F.rnf_log_prob(np.zeros(2), 0.0, 1.0, np.zeros((2, F.num_params("box", K))), kind="box",
                       num_bins=K)


# ------------------------------------------------------------------------------------------------
# distrax wrappers


@functools.partial(jax.jit, static_argnames=("kind",))
def _bijector_vs_functions(x, raw, kind):
    bij = F.make_bijector(kind, raw, num_bins=K, bound=B)
    y, ld = F.transform(x, raw, kind=kind, num_bins=K, bound=B)
    xi, ldi = F.transform(y, raw, kind=kind, num_bins=K, bound=B, inverse=True)
    chain = distrax.Chain([distrax.Inverse(bij), bij])
    return ((bij.forward(x), y), (bij.forward_log_det_jacobian(x), ld),
            (bij.inverse_and_log_det(y)[0], xi), (bij.inverse_and_log_det(y)[1], ldi),
            (bij.inverse_log_det_jacobian(y), ldi), (chain.forward_and_log_det(x)[1], 0.0 * ld))


@pytest.mark.parametrize("kind", F.KINDS)
def test_bijectors_equal_functions(kind):
    raw = _raw(kind, n=12, std=0.5, seed=16)
    bij = F.make_bijector(kind, raw, num_bins=K, bound=B)
    assert isinstance(bij, distrax.Bijector) and bij.event_ndims_in == 0
    want_cls = {"lrs": F.LRSBijector, "odd": F.OddLRSBijector, "box": F.BoxLRSBijector,
                "transformable": F.TransformableLRSBijector}[kind]
    assert type(bij) is want_cls
    pairs = _np(_bijector_vs_functions(np.linspace(-1.2 * B, 1.2 * B, 12, dtype=np.float32), raw,
                                       kind))
    for got, want in pairs[:-1]:
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(*pairs[-1], atol=1e-4)  # Inverse(bij) o bij has log-det 0


@pytest.mark.parametrize("kind", ["odd", "transformable"])
def test_rnf_distribution_equals_functional(kind):
    raw = _rnf_raw(kind)
    loc = np.broadcast_to(LOC, (4, 3))  # a batch of 4 conditionings
    y = (np.random.default_rng(4).standard_normal((4, 3)) * SCALE + loc).astype(np.float32)
    key = jax.random.PRNGKey(5)

    @jax.jit
    def both(y, key):
        d = F.rnf_distribution(loc, SCALE, raw, kind=kind, num_bins=K, bound=B)
        s_d, lp_d = d.sample_and_log_prob(seed=key)
        s_f, lp_f = F.rnf_sample_and_log_prob(key, loc, SCALE, raw, kind=kind, num_bins=K, bound=B)
        pairs = ((d.log_prob(y), F.rnf_log_prob(y, loc, SCALE, raw, kind=kind, num_bins=K, bound=B)),
                 (s_d, s_f), (lp_d, lp_f), (d.log_prob(s_d), lp_f))
        return pairs, (d.event_shape, d.batch_shape, isinstance(d, distrax.Distribution))

    pairs, (event, batch, is_dist) = both(y, key)
    assert tuple(event) == (3,) and tuple(batch) == (4,) and is_dist
    for got, want in _np(pairs):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)


def test_box_flow_distribution_equals_functional():
    raw = _raw("box", n=6, std=0.5, seed=17).reshape(2, 3, -1)  # batch 2, event dim 3
    key = jax.random.PRNGKey(6)

    @jax.jit
    def both(raw, key):
        dist = F.box_flow_distribution(raw, d_max=B, num_bins=K)
        d_d, lp_d = dist.sample_and_log_prob(seed=key)
        d_f, lp_f = F.box_flow_sample_and_log_prob(key, raw, d_max=B, num_bins=K)

        # HRG (eq:hrg): g(sg(g^-1(d))) reproduces d and carries a gradient to the parameters
        def hrg(r):
            x, _ = F.transform(d_f, r, kind="box", num_bins=K, bound=B, inverse=True)
            return F.transform(jax.lax.stop_gradient(x), r, kind="box", num_bins=K, bound=B)[0]

        g = jax.grad(lambda r: jnp.sum(hrg(r) ** 2))(raw)
        out = (d_d, d_f, lp_d, lp_f, dist.log_prob(d_d), F.box_flow_log_prob(d_d, raw, d_max=B, num_bins=K),
               F.box_flow_sample(key, raw, d_max=B, num_bins=K), hrg(raw), g)
        return out, (dist.event_shape, dist.batch_shape)

    out, (event, batch) = both(raw, key)
    assert tuple(event) == (3,) and tuple(batch) == (2,)
    d_d, d_f, lp_d, lp_f, lp_dd, lp_fd, d_s, d_hrg, g = _np(out)
    np.testing.assert_allclose(d_d, d_f, atol=1e-6)
    np.testing.assert_allclose(lp_d, lp_f, atol=1e-5)
    assert np.all(np.abs(d_d) <= B)
    np.testing.assert_allclose(lp_dd, lp_fd, atol=1e-5)
    np.testing.assert_allclose(lp_dd, lp_f, atol=1e-4)
    np.testing.assert_allclose(d_s, d_f)
    np.testing.assert_allclose(d_hrg, d_f, atol=1e-5)
    assert np.abs(g).sum() > 0 and np.all(np.isfinite(g))


@jax.jit
def _vmapped_numbers(keys, d_max, alpha, bound, raw_box, raw_odd):
    # conditions that differ only in numbers (d_max, alpha, bound) run as one vmapped program
    def one(key, dm, a, b):
        d, lp = F.box_flow_sample_and_log_prob(key, raw_box, d_max=dm, num_bins=K, alpha=a)
        y = F.rnf_sample(key, 0.0, 1.0, raw_odd, kind="odd", num_bins=K, bound=b, alpha=a)
        return d, lp - F.box_flow_log_prob(d, raw_box, d_max=dm, num_bins=K, alpha=a), y
    return jax.vmap(one)(keys, d_max, alpha, bound)


def test_traced_bound_and_alpha_vmap():
    raw_box = _raw("box", n=3, std=1.0, seed=18)
    raw_odd = _raw("odd", n=3, std=1.0, seed=19)
    d_max = np.array([0.5, 2.0, 7.0], np.float32)
    alpha = np.array([0.99, 0.5, 0.0], np.float32)
    d, dlp, y = _np(_vmapped_numbers(jax.random.split(jax.random.PRNGKey(8), 3), d_max, alpha,
                                     np.array([3.0, 2.0, 1.0], np.float32), raw_box, raw_odd))
    assert d.shape == (3, 3) and y.shape == (3, 3)
    assert np.all(np.abs(d) <= d_max[:, None])
    np.testing.assert_allclose(dlp, 0.0, atol=1e-4)
    # alpha = 0 is the identity: the sample is the base draw U(-7, 7) itself
    z = np.asarray(jax.random.uniform(jax.random.split(jax.random.PRNGKey(8), 3)[2], (3,),
                                      minval=-7.0, maxval=7.0))
    np.testing.assert_allclose(d[2], z, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# bookkeeping


def test_num_params_split_and_validation():
    assert [F.num_params(k, 8) for k in F.KINDS] == [31, 32, 33, 31]
    for kind in F.KINDS:
        raw = np.arange(F.num_params(kind, 4), dtype=np.float32)[None].repeat(2, 0)
        w, h, d, lam = F.split_params(raw, kind, 4)
        assert w.shape == h.shape == lam.shape == (2, 4)
        assert d.shape == (2, F.num_params(kind, 4) - 12)
        # LRS_NF order: widths | heights | lambdas | derivatives
        assert (float(w[0, 0]), float(h[0, 0]), float(lam[0, 0]), float(d[0, 0])) == (0, 4, 8, 12)
        assert F.spline(kind) is {"lrs": F.lrs, "odd": F.odd_lrs, "box": F.box_lrs,
                                  "transformable": F.transformable_lrs}[kind]
    with pytest.raises(ValueError, match="kind"):
        F.num_params("rq", 4)
    with pytest.raises(ValueError, match="needs 16"):
        F.split_params(np.zeros(15), "odd", 4)
    with pytest.raises(ValueError, match="derivatives"):
        F.lrs(0.0, np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4), bound=B)
    with pytest.raises(ValueError, match="bound"):
        F.box_lrs(0.0, np.zeros(4), np.zeros(4), np.zeros(5), np.zeros(4), bound=0.0)
    with pytest.raises(ValueError, match="min_bin_width"):
        F.lrs(0.0, np.zeros(4), np.zeros(4), np.zeros(3), np.zeros(4), bound=B, min_bin_width=0.3)
