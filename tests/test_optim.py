"""Tests for lira_jax.optim.adaterm against numbers from the authors' torch AdaTerm.

Fixture provenance: tests/fixtures/README.md (kbys-t/adaterm @ 9397e10, torch 2.13.0 CPU).
"""
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from lira_jax.optim import AdaTermState, adaterm

FIXTURE = Path(__file__).parent / "fixtures" / "adaterm_reference.npz"
Z = np.load(FIXTURE)
META = json.loads(str(Z["meta_json"]))
SHAPES = [tuple(s) for s in META["leaf_shapes"]]
NAMES = META["leaves"]
OFFSETS = np.cumsum([0] + [int(np.prod(s)) for s in SHAPES])
STEPS = META["steps"]


def x64():
    """Scoped float64 (jax.enable_x64 on jax >= 0.9; jax.experimental.enable_x64 before)."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64  # pragma: no cover

    return enable_x64()


def unflat(x, dtype):
    """Fixture rows [..., 30] -> {'p0': scalar, 'p1': (5,), 'p2': (3, 4), 'p3': (2, 3, 2)}."""
    x = np.asarray(x)
    lead = x.shape[:-1]
    return {k: jnp.asarray(x[..., OFFSETS[i]:OFFSETS[i + 1]].reshape(lead + SHAPES[i]), dtype)
            for i, k in enumerate(NAMES)}


def flat(tree, lead=0):
    leaves = [np.asarray(tree[k]) for k in NAMES]
    return np.concatenate([lf.reshape(lf.shape[:lead] + (-1,)) for lf in leaves], axis=-1)


def run_problem(opt, name, dtype, params=None):
    """Runs `opt` on the fixture problem of config `name` with lax.scan; returns (params[21], nu[21], state)."""
    problem = META["configs"][name]["problem"]
    p0 = unflat(Z["init"], dtype) if params is None else params
    if problem == "fixed":
        xs = unflat(Z["grads"], dtype)
    else:
        xs = unflat(Z["quad_noise"], dtype)
        a, c = unflat(Z["quad_a"], dtype), unflat(Z["quad_c"], dtype)
        # grad of 0.5 * a * (p - c)^2 plus fixed Student-t noise: the gradient depends on the params.
        loss = lambda p: sum(jnp.sum(0.5 * a[k] * (p[k] - c[k]) ** 2) for k in NAMES)  # noqa: E731

    def body(carry, x):
        p, st = carry
        g = x if problem == "fixed" else jax.tree.map(jnp.add, jax.grad(loss)(p), x)
        u, st = opt.update(g, st, p)
        p = optax.apply_updates(p, u)
        return (p, st), (p, st.nu)

    st0 = opt.init(p0)
    (_, st), (traj, nus) = jax.jit(lambda p, s, xs: jax.lax.scan(body, (p, s), xs))(p0, st0, xs)
    traj = np.concatenate([flat(p0)[None], flat(traj, 1)], axis=0)
    if st0.nu is None:
        nu = np.full((STEPS + 1, len(NAMES)), np.nan)
    else:
        nu = np.concatenate([np.array([[st0.nu[k] for k in NAMES]]),
                             np.stack([np.asarray(nus[k]) for k in NAMES], axis=1)], axis=0)
    return traj, nu, st


def scan_updates(opt, p0, grads):
    """Final params and state after applying `opt` to the gradient sequence `grads` (leading axis = step)."""

    def body(carry, g):
        p, st = carry
        u, st = opt.update(g, st, p)
        return (optax.apply_updates(p, u), st), None

    return jax.lax.scan(body, (p0, opt.init(p0)), grads)[0]


def assert_close_rel(actual, ref, rtol, what):
    scale = np.max(np.abs(ref))
    err = np.max(np.abs(np.asarray(actual, np.float64) - ref)) / scale
    assert err <= rtol, f"{what}: max error {err:.3g} of max |ref| {scale:.3g} > {rtol}"


@pytest.mark.parametrize("name", list(META["configs"]))
def test_float64_equals_reference(name):
    cfg = META["configs"][name]["kwargs"]
    with x64():
        traj, nu, st = run_problem(adaterm(**cfg), name, jnp.float64)
    ref = Z[f"f64/{name}/params"]
    assert traj.dtype == np.float64
    np.testing.assert_allclose(traj, ref, rtol=0, atol=1e-10)
    # The parameters move by ~1e-4..1e-1 in 20 steps, so also compare the increments themselves.
    assert np.abs(np.diff(ref, axis=0)).max() > 1e-5
    assert_close_rel(np.diff(traj, axis=0), np.diff(ref, axis=0), 1e-9, "param increments")
    np.testing.assert_allclose(nu, Z[f"f64/{name}/nu"], rtol=1e-10, atol=0)  # NaN where k_dof = inf
    for field in ("m", "v", "s", "vmax"):
        key = f"f64/{name}/{field}"
        if key in Z:
            assert_close_rel(flat(getattr(st, field)), Z[key], 1e-10, field)
        else:
            assert getattr(st, field) is None
    assert int(st.count) == STEPS


@pytest.mark.parametrize("name", META["float32_configs"])
def test_float32_matches_reference(name):
    cfg = META["configs"][name]["kwargs"]
    traj, nu, st = run_problem(adaterm(**cfg), name, jnp.float32)
    assert traj.dtype == np.float32 and st.m["p2"].dtype == jnp.float32
    # Against the torch float32 run (like for like) and the float64 run.
    np.testing.assert_allclose(traj, Z[f"f32/{name}/params"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(traj, Z[f"f64/{name}/params"], rtol=1e-4, atol=1e-6)
    for field in ("m", "v", "s"):
        assert_close_rel(flat(getattr(st, field)), Z[f"f32/{name}/{field}"], 1e-5, field)
    if st.nu is not None:
        assert st.nu["p0"].dtype == jnp.float32
        np.testing.assert_allclose(nu, Z[f"f64/{name}/nu"], rtol=1e-5)


def test_statistics_are_per_leaf():
    """The fixture leaves have gradient scales 1, 1e-3, 1e2, 1: D, tau and nu are separate per leaf."""
    assert META["grad_scales"] == [1.0, 1e-3, 1e2, 1.0]
    name = "wd_ini_dof_k_dof"
    cfg = META["configs"][name]["kwargs"]
    with x64():
        joint, nu, _ = run_problem(adaterm(**cfg), name, jnp.float64)
        opt = adaterm(**cfg)
        run = jax.jit(lambda p0, grads: scan_updates(opt, p0, grads))
        init, grads = unflat(Z["init"], jnp.float64), unflat(Z["grads"], jnp.float64)
        # Each leaf alone, with its own optimizer state, gives the same numbers: no cross-leaf coupling.
        for i, k in enumerate(NAMES):
            p, st = run(init[k], grads[k])
            np.testing.assert_allclose(np.ravel(p), joint[-1, OFFSETS[i]:OFFSETS[i + 1]], rtol=0, atol=1e-14)
            np.testing.assert_allclose(st.nu, nu[-1, i], rtol=1e-14)
        # The reference's nu differ from leaf to leaf.
        assert np.ptp(Z[f"f64/{name}/nu"][-1]) > 0.5
        # One global statistic (all leaves concatenated into one) would not reproduce the reference.
        p, _ = run(jnp.asarray(Z["init"]), jnp.asarray(Z["grads"]))
        ref = Z[f"f64/{name}/params"]
        assert np.abs(np.asarray(p) - ref[-1]).max() > 1e3 * np.abs(joint[-1] - ref[-1]).max() + 1e-8


def test_layout_does_not_change_statistics():
    """A torch (out, in) weight and a flax (in, out) kernel get the same D, hence transposed numbers."""
    opt = adaterm(**META["configs"]["all_options"]["kwargs"])
    with x64():
        g, p0 = unflat(Z["grads"], jnp.float64)["p2"], unflat(Z["init"], jnp.float64)["p2"]
        run = jax.jit(lambda p0, grads: scan_updates(opt, p0, grads))
        p, st = run(p0, g)
        pt, stt = run(p0.T, jnp.swapaxes(g, 1, 2))
        np.testing.assert_allclose(pt.T, p, rtol=0, atol=1e-14)
        np.testing.assert_allclose(stt.nu, st.nu, rtol=1e-14)


def test_in_optax_chain_with_clipping():
    max_norm = 1.0
    chained = optax.chain(optax.clip_by_global_norm(max_norm), adaterm(adabias_corr=True))
    plain = adaterm(adabias_corr=True)
    p = unflat(Z["init"], jnp.float32)
    sc, sp = chained.init(p), plain.init(p)
    assert isinstance(sc[1], AdaTermState)
    upd_c, upd_p = jax.jit(chained.update), jax.jit(plain.update)
    for t in range(5):
        g = unflat(Z["grads"][t], jnp.float32)
        norm = jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(g)))
        assert norm > max_norm  # clipping is active
        uc, sc = upd_c(g, sc, p)
        up, sp = upd_p(jax.tree.map(lambda x: x * (max_norm / norm), g), sp, p)
        np.testing.assert_allclose(flat(uc), flat(up), rtol=1e-5, atol=1e-12)
        p = optax.apply_updates(p, uc)


def test_jit_vmap_over_independent_members():
    """A batch of independent parameter sets, one vmapped program; each member equals its own run."""
    opt = adaterm(**META["configs"]["all_options"]["kwargs"])
    members = 3
    rng = np.random.default_rng(0)
    p_b = {k: jnp.asarray(np.asarray(v)[None] * rng.uniform(0.5, 2, (members,) + v.shape), jnp.float32)
           for k, v in unflat(Z["init"], jnp.float32).items()}
    g_b = {k: jnp.asarray(np.asarray(v)[:, None] * rng.uniform(0.1, 10, (STEPS, members) + v.shape[1:]),
                          jnp.float32)
           for k, v in unflat(Z["grads"], jnp.float32).items()}

    @jax.jit
    def batched_run(p_b, g_b):
        # The optimizer itself is vmapped (init and update), as the project runs its agents.
        def body(carry, g):
            p, st = carry
            u, st = jax.vmap(opt.update)(g, st, p)
            return (optax.apply_updates(p, u), st), None

        return jax.lax.scan(body, (p_b, jax.vmap(opt.init)(p_b)), g_b)[0]

    pb, st_b = batched_run(p_b, g_b)
    assert st_b.nu["p2"].shape == (members,) and st_b.count.shape == (members,)
    single = jax.jit(lambda p0, grads: scan_updates(opt, p0, grads))
    for i in range(members):
        p, st = single(jax.tree.map(lambda x: x[i], p_b), jax.tree.map(lambda x: x[:, i], g_b))
        np.testing.assert_allclose(flat(jax.tree.map(lambda x: x[i], pb)), flat(p), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose([st_b.nu[k][i] for k in NAMES], [st.nu[k] for k in NAMES], rtol=1e-5)
    # The members really differ (so the comparison above could fail).
    assert np.ptp(np.asarray(st_b.nu["p2"])) > 1e-3


def test_traced_hyperparameters_match_concrete():
    """Numeric hyperparameters may be vmapped (one value per agent): traced amsgrad=0, weight_decay=0 and
    beta_dof=1 give the numbers of the concrete off values."""
    hp = {"learning_rate": [1e-3, 1e-2], "beta_dof": [1.0, 0.5], "amsgrad": [0.0, 0.5],
          "weight_decay": [0.0, 1e-2], "k_dof": [2.0, 0.5]}
    p0, grads = unflat(Z["init"], jnp.float32), unflat(Z["grads"], jnp.float32)

    def member(lr, beta_dof, amsgrad, weight_decay, k_dof):
        opt = adaterm(lr, beta_dof=beta_dof, amsgrad=amsgrad, weight_decay=weight_decay, k_dof=k_dof)
        return scan_updates(opt, p0, grads)[0]

    batched = jax.jit(jax.vmap(member))(*[jnp.asarray(hp[k], jnp.float32) for k in hp])
    for i in range(2):
        kw = {k: v[i] for k, v in hp.items()}
        opt = adaterm(**kw)
        traj, _, _ = run_problem(opt, "defaults", jnp.float32)
        np.testing.assert_allclose(flat(jax.tree.map(lambda x: x[i], batched)), traj[-1], rtol=1e-6, atol=1e-7)


def test_learning_rate_schedule():
    schedule = optax.exponential_decay(1e-2, transition_steps=1, decay_rate=0.7)
    opt = adaterm(schedule, adabias_corr=True)
    p = q = unflat(Z["init"], jnp.float32)
    st = sq = opt.init(p)
    update = jax.jit(opt.update)
    # The same step with a constant (traced) learning rate.
    const = jax.jit(lambda lr, g, s, p: adaterm(lr, adabias_corr=True).update(g, s, p))
    for t in range(6):
        g = unflat(Z["grads"][t], jnp.float32)
        u, st = update(g, st, p)
        p = optax.apply_updates(p, u)
        # optax convention: step t (0-based) uses schedule(t).
        v, sq = const(schedule(t), g, sq, q)
        q = optax.apply_updates(q, v)
        np.testing.assert_allclose(flat(p), flat(q), rtol=1e-6, atol=1e-9)
    assert float(schedule(5)) < 0.2 * float(schedule(0))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("options", [{}, {"amsgrad": 0.5, "adabias_corr": True, "weight_decay": 1e-3},
                                     {"k_dof": math.inf, "uncentered": True}, {"beta_dof": 1.0}])
def test_state_structure_and_dtypes_are_stable(dtype, options):
    """Scan carries need update's state to have init's exact structure, shapes and dtypes."""
    opt = adaterm(**options)
    p = unflat(Z["init"], dtype)
    st = opt.init(p)
    u, st2 = jax.eval_shape(opt.update, unflat(Z["grads"][0], dtype), st, p)
    assert jax.tree.structure(st2) == jax.tree.structure(st)
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(st2)):
        assert (a.shape, a.dtype) == (b.shape, b.dtype)
    assert all(x.dtype == dtype for x in jax.tree.leaves(u))
    if st.nu is not None:
        assert st.nu["p1"].shape == () and st.nu["p1"].dtype == jnp.float32


def test_beta_dof_one_freezes_nu_and_nu_stays_above_k_dof():
    for name in META["configs"]:
        kw = META["configs"][name]["kwargs"]
        nu = Z[f"f64/{name}/nu"]
        if kw.get("k_dof", 1.0) == math.inf:
            continue
        assert np.all(nu >= kw.get("k_dof", 1.0))
    with x64():
        _, nu, _ = run_problem(adaterm(beta_dof=1.0, ini_dof=3.0), "defaults", jnp.float64)
    assert np.all(nu == 3.0)


@pytest.mark.parametrize("kwargs, field", [
    ({"learning_rate": -1e-3}, "learning_rate"), ({"learning_rate": math.nan}, "learning_rate"),
    ({"b1": 1.0}, "b1"), ({"b1": "0.9"}, "b1"), ({"b2": -0.1}, "b2"),
    ({"eps": 0.0}, "eps"), ({"eps": -1e-5}, "eps"),
    ({"weight_decay": -1e-2}, "weight_decay"), ({"weight_decay": math.inf}, "weight_decay"),
    ({"amsgrad": 1.5}, "amsgrad"), ({"amsgrad": -0.1}, "amsgrad"),
    ({"ini_dof": -1.0}, "ini_dof"), ({"ini_dof": math.inf}, "ini_dof"),
    ({"uncentered": 1}, "uncentered"), ({"adabias_corr": "yes"}, "adabias_corr"),
    ({"k_dof": 0.0}, "k_dof"), ({"k_dof": -math.inf}, "k_dof"), ({"k_dof": math.nan}, "k_dof"),
    ({"beta_dof": 1.5}, "beta_dof"), ({"beta_dof": -0.1}, "beta_dof"),
    ({"learning_rate": jnp.ones(3)}, "learning_rate"), ({"b2": True}, "b2"), ({"eps": None}, "eps"),
])
def test_invalid_hyperparameters_raise(kwargs, field):
    with pytest.raises(ValueError, match=field):
        adaterm(**kwargs)


def test_weight_decay_needs_params():
    opt = adaterm(weight_decay=1e-2)
    p = {"w": jnp.ones(3)}
    with pytest.raises(ValueError, match="params"):
        opt.update(p, opt.init(p))


def test_minimises_noisy_quadratic_with_outliers():
    """5% of the gradients carry N(0, 1e3^2) outliers: AdaTerm still converges, Adam does not."""
    dim, steps = 8, 600
    a, c = jnp.linspace(0.5, 3.0, dim), jnp.linspace(-1.0, 1.0, dim)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    noise = 0.3 * jax.random.normal(k1, (steps, dim))
    noise += jax.random.bernoulli(k2, 0.05, (steps, 1)) * 1e3 * jax.random.normal(k3, (steps, dim))
    loss = lambda w: 0.5 * jnp.sum(a * (w - c) ** 2)  # noqa: E731

    @jax.jit
    def final_losses(n):
        def run(opt):
            def body(carry, x):
                w, st = carry
                u, st = opt.update(jax.grad(loss)(w) + x, st, w)
                w = optax.apply_updates(w, u)
                return (w, st), loss(w)

            w0 = jnp.zeros(dim)
            return jax.lax.scan(body, (w0, opt.init(w0)), n)[1]

        return run(adaterm(1e-2)), run(optax.adam(1e-2))

    ls_adaterm, ls_adam = final_losses(noise)
    assert float(loss(jnp.zeros(dim))) > 3.0
    assert float(jnp.mean(ls_adaterm[-100:])) < 0.05
    assert float(jnp.mean(ls_adam[-100:])) > 0.5  # the outliers do hurt a non-robust optimizer
