"""Tests of lira_jax.mpc (AccelMPPI, spec/accelmppi.md).

Unit checks use the spec's numbers (§3.3, §3.4); control tests use the known dynamics of spec §6 and
compare AccelMPPI side by side with the plain MPPI baseline (``mpc.mppi_config``) at the same budget of
model rollouts. All seeds of a variant run inside one jitted program (``_over_seeds``); margins are several standard
errors wide (measured over 64 seeds while writing the tests) and still far below the effect sizes.
"""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import mpc

C = mpc.AccelMPPIConfig


# ------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------


def test_defaults_are_the_papers_values():
    c = C()
    assert (c.horizon, c.num_candidates, c.keep_ratio, c.iterations) == (12, 1024, 0.25, 4)
    assert (c.step_size, c.inverse_temperature, c.negative_ratio, c.slowdown_gain) == (.25, 1., 1., .5)
    assert c.warm_start_ratio == 0.25 and (c.init_mean, c.init_scale) == (0.0, 1.0)
    assert c.accelerate and c.rejection and c.time_shift and c.weighting == "reverse"
    assert c.num_kept == 256 and c.num_drawn == 1024
    m = mpc.mppi_config()
    assert (m.weighting, m.rejection, m.accelerate, m.num_drawn, m.num_kept) == ("softmax", False, False,
                                                                                256, 256)


@pytest.mark.parametrize("kwargs, field", [
    (dict(horizon=0), "horizon"), (dict(num_candidates=2.0), "num_candidates"),
    (dict(iterations=True), "iterations"), (dict(keep_ratio=0.0), "keep_ratio"),
    (dict(num_candidates=1001, keep_ratio=0.3), "num_candidates * keep_ratio"),
    (dict(step_size=1.5), "step_size"), (dict(inverse_temperature=0.0), "inverse_temperature"),
    (dict(negative_ratio=-1.0), "negative_ratio"), (dict(slowdown_gain=2.0), "slowdown_gain"),
    (dict(warm_start_ratio=-0.1), "warm_start_ratio"), (dict(action_low=1.0), "action_low"),
    (dict(sigma_min=0.0), "sigma_min"), (dict(init_scale=0.01), "init_scale"),
    (dict(init_mean=2.0), "init_mean"), (dict(step_size=float("nan")), "step_size"),
    (dict(accelerate=1), "accelerate"), (dict(weighting="forward"), "weighting"),
    (dict(rejection_rule="x"), "rejection_rule"), (dict(selection="x"), "selection"),
    (dict(weighting="softmax"), "rejection=True needs weighting='reverse'"),
])
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace("*", r"\*")):
        C(**kwargs)


def test_planner_factory_validates_action_dim():
    with pytest.raises(ValueError, match="action_dim"):
        mpc.accel_mppi(C(), 0)


# ------------------------------------------------------------------------------------------------
# Update laws: the spec's numbers
# ------------------------------------------------------------------------------------------------


def _weights_reference(R, beta=1.0, kappa=1.0):
    R = np.asarray(R, np.float64)
    p = np.exp(beta * (R - R.max())); p /= p.sum()
    n = np.exp(-beta * (R - R.min())); n /= n.sum()
    r = p - kappa * n
    return np.maximum(r, 0) / np.maximum(r, 0).sum(), np.maximum(-r, 0) / np.maximum(-r, 0).sum()


def test_split_weights_spec_numbers():
    wp, wn, vp, vn = mpc.split_weights(jnp.array([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(wp, [0, 0, 1], atol=1e-7)
    np.testing.assert_allclose(wn, [1, 0, 0], atol=1e-7)
    assert bool(vp) and bool(vn)
    wp, wn, _, _ = mpc.split_weights(jnp.array([0.0, 1.0, 2.0, 3.0]))
    np.testing.assert_allclose(wp, [0, 0, .197, .803], atol=5e-4)     # the spec's 3 digits
    np.testing.assert_allclose(wn, [.803, .197, 0, 0], atol=5e-4)
    ref_p, ref_n = _weights_reference([0, 1, 2, 3])
    np.testing.assert_allclose(wp, ref_p, atol=1e-6)
    np.testing.assert_allclose(wn, ref_n, atol=1e-6)
    # β and κ enter as in the spec; huge returns do not overflow (Honda shifts by the best cost).
    R = jnp.array([-3e4, 10.0, 11.0, 2e4])
    for beta, kappa in [(0.5, 1.0), (2.0, 0.5)]:
        wp, wn, _, _ = mpc.split_weights(R / 1e4, beta, kappa)
        ref_p, ref_n = _weights_reference(np.asarray(R) / 1e4, beta, kappa)
        np.testing.assert_allclose(wp, ref_p, atol=1e-6)
        np.testing.assert_allclose(wn, ref_n, atol=1e-6)
    wp, wn, _, _ = mpc.split_weights(R)
    assert np.all(np.isfinite(wp)) and np.all(np.isfinite(wn))
    np.testing.assert_allclose(wp, [0, 0, 0, 1], atol=1e-7)


def test_split_weights_all_equal_is_flagged_not_nan():
    wp, wn, vp, vn = mpc.split_weights(jnp.full((5,), 3.0))
    assert not bool(vp) and not bool(vn)
    assert np.all(np.asarray(wp) == 0) and np.all(np.asarray(wn) == 0)


@pytest.mark.parametrize("a, sigma_expected", [(0.0, .8828), (1.0, 1.0), (2.0, 1.4430)])
def test_md_step_spec_sigma_values(a, sigma_expected):
    # One sample with weight 1 about μ = 0, σ = 1 gives ρ = a²: ρ = 0, 1, 4 (spec §3.4).
    samples = jnp.full((1, 1, 1), a)
    mean, scale, mean_hat = mpc.md_step(jnp.zeros((1, 1)), jnp.ones((1, 1)), samples, jnp.ones(1), 0.25)
    np.testing.assert_allclose(scale[0, 0], sigma_expected, atol=5e-5)
    np.testing.assert_allclose(mean[0, 0], 0.25 * a, atol=1e-7)
    np.testing.assert_allclose(mean_hat[0, 0], a, atol=1e-7)


def test_md_step_fixed_point_and_stability():
    key = jax.random.PRNGKey(0)
    a = jax.random.normal(key, (64, 3, 2))
    w = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(1), (64,)))
    mu = jnp.sum(w[:, None, None] * a, 0)
    sigma = jnp.sqrt(jnp.sum(w[:, None, None] * (a - mu) ** 2, 0))
    m2, s2, _ = mpc.md_step(mu, sigma, a, w, 0.25)        # fixed point: μ = μ̂, σ² = Σ w (a − μ)²
    np.testing.assert_allclose(m2, mu, atol=1e-6)
    np.testing.assert_allclose(s2, sigma, rtol=1e-5)
    # ρ = 0 with a large σ: τ ≪ 0, the naive ½(τ + sqrt(τ² + 4σ²)) cancels; σ' must stay > 0 and exact.
    s = jnp.full((1, 1), 1e4, jnp.float32)
    _, s3, _ = mpc.md_step(jnp.zeros((1, 1)), s, jnp.zeros((1, 1, 1)), jnp.ones(1), 1.0)
    np.testing.assert_allclose(s3[0, 0], 1e4 * (np.sqrt(5.0) - 1) / 2, rtol=1e-5)


def test_rejection_scores_downweight_the_negative_policy():
    h = jnp.zeros((1, 1))
    cand = jnp.linspace(-1.0, 1.0, 21).reshape(21, 1, 1)
    for rule in ("honda", "responsibility"):
        log_g = mpc.rejection_log_scores(cand, h, h + 1.0, h - 0.8, h + 0.3, rule)
        # π⁻ sits at −0.8: the score increases away from it (over the right half of the box).
        assert np.all(np.diff(np.asarray(log_g)[6:]) > 0), rule
        assert int(jnp.argmin(log_g)) in (1, 2, 3)
    # Responsibility rule rejects nothing when π⁻ = π_x (all scores equal); Honda's does not.
    log_g = mpc.rejection_log_scores(cand, h, h + 1.0, h, h + 1.0, "responsibility")
    np.testing.assert_allclose(log_g, log_g[0], atol=1e-6)


@pytest.mark.parametrize("selection", ["gumbel", "top"])
def test_rejection_keeps_exactly_a_quarter_distinct(selection):
    log_g = jax.random.normal(jax.random.PRNGKey(3), (1024,)) * 3.0
    for seed in range(3):
        idx = np.asarray(mpc.select_candidates(jax.random.PRNGKey(seed), log_g, 256, selection))
        assert idx.shape == (256,) and len(np.unique(idx)) == 256
        assert idx.min() >= 0 and idx.max() < 1024
    # Gumbel-top-k is proportional to g: the kept set favours high scores but is not the top set.
    idx = np.asarray(mpc.select_candidates(jax.random.PRNGKey(0), log_g, 256, "gumbel"))
    top = set(np.asarray(jax.lax.top_k(log_g, 256)[1]).tolist())
    assert np.mean(np.asarray(log_g)[idx]) > np.mean(np.asarray(log_g)) + 1.0
    assert 0.3 < len(top.intersection(idx.tolist())) / 256 < 0.95
    rep = np.asarray(mpc.select_candidates(jax.random.PRNGKey(0), log_g, 256, "replacement"))
    assert rep.shape == (256,) and len(np.unique(rep)) < 256      # Honda's rule duplicates


def test_planner_rolls_out_exactly_the_kept_candidates_and_they_are_distinct():
    """The model sees N = N_c/4 distinct, clipped candidates per iteration (spec §3.1–3.2)."""
    seen = []

    def returns_fn(a):
        seen.append(a.shape)
        flat = a.reshape(a.shape[0], -1)
        # Number of distinct rows, smuggled out through the return of the best candidate.
        same = jnp.all(flat[:, None, :] == flat[None, :, :], axis=-1)
        distinct = jnp.sum(jnp.argmax(same, axis=1) == jnp.arange(a.shape[0]))
        inside = jnp.all((a >= -1.0) & (a <= 1.0))
        return jnp.zeros(a.shape[0]).at[0].set(distinct + 1000.0 * inside)

    pl = mpc.accel_mppi(C(horizon=4, num_candidates=64, init_scale=1.5), 2)
    _, _, info = jax.jit(lambda s, k: pl.solve(s, returns_fn, k))(pl.init(), jax.random.PRNGKey(0))
    assert seen == [(16, 4, 2)]
    assert float(info.best_return) == 1016.0


# ------------------------------------------------------------------------------------------------
# Properties of the planner
# ------------------------------------------------------------------------------------------------


def _linear_returns(a):
    return 50.0 * jnp.sum(a, axis=(1, 2))          # pushes every action to the upper bound


@pytest.mark.parametrize("cfg", [C(num_candidates=128, time_shift=False),
                                 C(num_candidates=128, accelerate=False, selection="replacement"),
                                 mpc.mppi_config(num_candidates=128)],
                         ids=["accel", "reject", "mppi"])
def test_bounds_floor_and_positivity_over_many_steps(cfg):
    pl = mpc.accel_mppi(cfg, 2)

    @jax.jit
    def run(key):
        def body(st, xs):
            k, sign = xs        # 20 steps pushing up, then 10 pushing down
            m, st, info = pl.solve(st, lambda a: sign * _linear_returns(a), k)
            return st, (m, info.scale, info.negative_scale, st)
        signs = jnp.concatenate([jnp.ones(20), -jnp.ones(10)])
        return jax.lax.scan(body, pl.init(), (jax.random.split(key, 30), signs))[1]

    means, scales, neg_scales, states = run(jax.random.PRNGKey(0))
    for x in (means, scales, neg_scales) + tuple(states):
        assert np.all(np.isfinite(x))
    assert np.all(np.abs(np.asarray(means)) <= 1.0) and np.all(np.abs(np.asarray(states.mean)) <= 1.0)
    for s in (scales, neg_scales, states.scale, states.negative_scale):
        assert np.all(np.asarray(s) >= cfg.sigma_min * (1 - 1e-6))
    assert np.max(np.abs(means)) > 0.9            # it does reach the bound under that reward


def test_normalize_returns_makes_the_plan_invariant_to_reward_scale():
    cfg = C(num_candidates=64, horizon=4, normalize_returns=True)
    pl = mpc.accel_mppi(cfg, 1)
    solve = jax.jit(lambda s, k, a, b: pl.solve(s, lambda x: a * _quadratic(x) + b, k))
    key = jax.random.PRNGKey(4)
    m1 = solve(pl.init(), key, 1.0, 0.0)[0]
    m2 = solve(pl.init(), key, 300.0, -7.0)[0]        # one-hot weights without normalisation
    np.testing.assert_allclose(m1, m2, atol=2e-5)
    plain = mpc.accel_mppi(dataclasses.replace(cfg, normalize_returns=False), 1)
    m3 = jax.jit(lambda s, k: plain.solve(s, lambda x: 300.0 * _quadratic(x), k))(pl.init(), key)[0]
    assert np.max(np.abs(m3 - m1)) > 1e-3


def test_sigma_floor_binds_at_many_iterations():
    """At K = 30 on a deterministic optimum σ would collapse to 0 (spec §6.4); the floor holds it."""
    pl = mpc.accel_mppi(C(num_candidates=128, iterations=30, rejection=False, accelerate=False), 1)
    quad = lambda a: -jnp.sum((a - 0.6) ** 2, axis=(1, 2))

    @jax.jit
    def run(key):
        def body(st, k):
            mean, st, info = pl.solve(st, quad, k)
            return st, (mean, info.scale)
        return jax.lax.scan(body, pl.init(), jax.random.split(key, 10))[1]

    means, scales = run(jax.random.PRNGKey(0))
    assert np.all(np.asarray(scales) >= 0.05 * (1 - 1e-6))
    np.testing.assert_allclose(scales[-1], 0.05, rtol=1e-5)      # the floor binds, σ does not collapse
    np.testing.assert_allclose(means[-1], 0.6, atol=0.02)


@pytest.mark.parametrize("case, accelerate", [("equal", True), ("equal", False), ("nan", True),
                                              ("inf", True)])
def test_degenerate_returns_do_not_produce_nan(case, accelerate):
    returns_fn = {"equal": lambda a: jnp.zeros(a.shape[0]),
                  "nan": lambda a: jnp.full(a.shape[0], jnp.nan),
                  "inf": lambda a: jnp.where(a[:, 0, 0] > 0, -jnp.inf, -jnp.sum(a ** 2, axis=(1, 2)))}[case]
    pl = mpc.accel_mppi(C(num_candidates=64, horizon=4, accelerate=accelerate), 1)
    mean, st, info = jax.jit(lambda s, k: pl.solve(s, returns_fn, k))(pl.init(), jax.random.PRNGKey(0))
    for x in (mean, info.scale, info.noise_ratio, info.negative_mean, info.best_return) + tuple(st):
        assert np.all(np.isfinite(x)), case
    if case == "inf":       # −inf counts as the worst: the plan moves to a ≤ 0 at t = 0
        assert float(mean[0, 0]) < -0.05
    else:                   # no information: the plan is the prior
        np.testing.assert_allclose(info.scale, 1.0, rtol=1e-6)
        np.testing.assert_allclose(mean, 0.0, atol=1e-6)


def test_time_shift_and_warm_start():
    st = mpc.PlannerState(jnp.zeros((3, 1)), jnp.ones((3, 1)), jnp.zeros((3, 1)), jnp.ones((3, 1)))
    np.testing.assert_allclose(mpc.time_shift(jnp.arange(3.0)), [1.0, 2.0, 2.0])
    carry = mpc.accel_mppi(C(horizon=3), 1).begin(st, jax.random.PRNGKey(0))
    carry = carry._replace(y_mean=jnp.array([[0.4], [0.8], [1.0]]), y_log_scale=jnp.log(jnp.full((3, 1), .5)))
    for shift, expected in [(True, [0.2, 0.25, 0.25]), (False, [0.1, 0.2, 0.25])]:
        pl = mpc.accel_mppi(C(horizon=3, time_shift=shift), 1)
        mean, new, info = pl.finish(carry, st)
        np.testing.assert_allclose(mean[:, 0], [0.4, 0.8, 1.0])
        np.testing.assert_allclose(new.mean[:, 0], expected, atol=1e-6)     # θ₀ + .25 (SHIFT(θ*) − θ₀)
        np.testing.assert_allclose(new.scale, 0.875, atol=1e-6)
        np.testing.assert_allclose(info.scale, 0.5, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# Composability: step-wise API, run-time budget, jit/vmap, no recompiles
# ------------------------------------------------------------------------------------------------


def _mlp_returns(params, a):
    """A tiny rollout: returns = −Σ_t (tanh(a W) − b)²; params = (W, b)."""
    w, b = params
    return -jnp.sum((jnp.tanh(a @ w) - b) ** 2, axis=(1, 2))


_SMALL = C(horizon=5, num_candidates=64)
_TRACES = {"n": 0}


def _counting_mlp_returns(params, a):
    _TRACES["n"] += 1                   # a Python side effect: runs only when jax (re)traces
    return _mlp_returns(params, a)


def _n_compiles(jitted, traces):
    """Compiles of a jitted function: its cache size where jax exposes it, else the trace count."""
    size = getattr(jitted, "_cache_size", None)
    return size() if size is not None else traces


def _params(seed):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return jax.random.normal(k1, (2, 3)), 0.5 * jax.random.normal(k2, (3,))


@functools.lru_cache(maxsize=None)
def _small_compiled():
    """One planner, its jitted solve with a traced budget, and its real-time (jitted step-wise) form."""
    pl = mpc.accel_mppi(_SMALL, 2)
    solve = jax.jit(lambda s, p, k, n: pl.solve(s, jax.tree_util.Partial(_counting_mlp_returns, p), k, n))
    return pl, solve, mpc.realtime_planner(pl, _mlp_returns)


def test_step_wise_api_equals_solve_with_budget():
    pl, solve, rt = _small_compiled()
    params, key = _params(0), jax.random.PRNGKey(7)
    state = pl.init()
    traces0 = _TRACES["n"]
    # Run a few control steps so that the warm-started priors differ from N(0, 1).
    for _ in range(2):
        state = solve(state, params, key, 4)[1]
    carry = rt.begin(state, key)
    for k in range(5):
        ref = solve(state, params, key, k)
        got = rt.finish(carry, state)
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        assert int(got[2].iterations) == k
        if k < 4:
            carry = rt.iterate(carry, params)
    assert _TRACES["n"] - traces0 <= 1 and _n_compiles(solve, 1) == 1   # the budget is traced: one program
    assert int(solve(state, params, key, 99)[2].iterations) == 4       # clipped to config.iterations
    assert int(solve(state, params, key, -1)[2].iterations) == 0
    # Different budgets give different plans (the budget is not ignored).
    assert not np.allclose(solve(state, params, key, 1)[0], solve(state, params, key, 4)[0])


def test_unrolled_solve_equals_the_looped_one():
    """AccelMPPIConfig.unroll compiles the K iterations as straight-line code: the same plan (to float
    rounding), over several warm-started control steps."""
    looped = mpc.accel_mppi(_SMALL, 2)
    unrolled = mpc.accel_mppi(dataclasses.replace(_SMALL, unroll=True), 2)
    params = _params(3)

    def run(pl):
        step = jax.jit(lambda s, k: pl.solve(s, jax.tree_util.Partial(_mlp_returns, params), k))
        state, out = pl.init(), []
        for t in range(3):
            mean, state, info = step(state, jax.random.PRNGKey(t))
            out.append((mean, info.iterations, info.scale))
        return out

    for (m1, k1, s1), (m2, k2, s2) in zip(run(looped), run(unrolled)):
        assert int(k1) == int(k2) == _SMALL.iterations
        np.testing.assert_allclose(m1, m2, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s1, s2, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="unroll"):
        C(unroll=1)


def test_vmap_over_agents_and_no_recompile_between_steps():
    pl = _small_compiled()[0]
    agents = 6
    states = jax.vmap(lambda _: pl.init())(jnp.arange(agents))
    keys = jax.random.split(jax.random.PRNGKey(0), agents)
    params = jax.vmap(_params)(jnp.arange(agents))

    # (1) The literal jit(vmap(solve)), with the model parameters inside a tree_util.Partial.
    solve_all = jax.jit(jax.vmap(pl.solve))
    traces0 = _TRACES["n"]
    out = solve_all(states, jax.tree_util.Partial(_counting_mlp_returns, params), keys)
    for step in range(3):
        new_params = jax.tree_util.tree_map(lambda x: x + 0.1 * (step + 1), params)   # a learning update
        out2 = solve_all(out[1], jax.tree_util.Partial(_counting_mlp_returns, new_params), keys)
    assert _TRACES["n"] - traces0 == 1 and _n_compiles(solve_all, 1) == 1
    # Each agent's plan equals its own unbatched solve.
    single = _small_compiled()[1]
    for i in (0, agents - 1):
        ref = single(jax.tree_util.tree_map(lambda x: x[i], states),
                     jax.tree_util.tree_map(lambda x: x[i], params), keys[i], 4)
        np.testing.assert_allclose(out[0][i], ref[0], rtol=1e-5, atol=1e-6)
    assert out2[0].shape == (agents, 5, 2) and out2[2].scale.shape == (agents, 5, 2)

    # (2) A closure over parameters passed as jit arguments; a per-agent traced budget. Count traces.
    traces = []

    @jax.jit
    def act(states, params, keys, budgets):
        traces.append(1)
        return jax.vmap(lambda s, p, k, n: pl.solve(s, functools.partial(_mlp_returns, p), k, n))(
            states, params, keys, budgets)

    budgets = jnp.array([0, 1, 2, 3, 4, 4])
    for step in range(3):
        _, states, info = act(states, jax.tree_util.tree_map(lambda x: x * (1 + step), params), keys, budgets)
    assert len(traces) == 1
    np.testing.assert_array_equal(info.iterations, budgets)


def test_realtime_planner_respects_deadline_and_equals_solve():
    import time
    pl, solve, rt = _small_compiled()
    params, key, state = _params(1), jax.random.PRNGKey(2), pl.init()
    mean, new_state, info, times = rt.solve_until(state, params, key, time.perf_counter() + 60.0)
    assert int(info.iterations) == 4 and len(times) == 4
    np.testing.assert_allclose(mean, solve(state, params, key, 4)[0], rtol=1e-5, atol=1e-6)
    # Deadline already passed: only min_iterations run.
    for min_it in (0, 1, 2):
        mean, _, info, times = rt.solve_until(state, params, key, time.perf_counter() - 1.0,
                                              min_iterations=min_it)
        assert int(info.iterations) == min_it == len(times)
        np.testing.assert_allclose(mean, solve(state, params, key, min_it)[0], rtol=1e-5, atol=1e-6)
    # A predicted iteration time longer than the time left stops before the first iteration.
    _, _, info, _ = rt.solve_until(state, params, key, time.perf_counter() + 5.0, min_iterations=0,
                                   iteration_time_s=10.0)
    assert int(info.iterations) == 0


# ------------------------------------------------------------------------------------------------
# Control tests with known dynamics (spec §6), side by side with plain MPPI
# ------------------------------------------------------------------------------------------------

VARIANTS = {
    "mppi": mpc.mppi_config(),
    "md": C(rejection=False, accelerate=False),         # reverse weights, plain MD, no rejection
    "reject": C(accelerate=False),
    "accel": C(),                                        # full AccelMPPI (paper settings)
}


def _quadratic(a):
    return -jnp.sum((a - 0.6) ** 2, axis=(1, 2))


def _bimodal(a):
    return -jnp.minimum(jnp.sum((a - 0.5) ** 2, axis=(1, 2)), jnp.sum((a + 0.5) ** 2, axis=(1, 2)))


def _over_seeds(fn, *xs):
    """All seeds in one jitted program. lax.map rather than vmap: with these tiny per-seed problems the
    runtime is the same on CPU, and the program compiles about twice as fast (measured: 2.5 s vs 5 s)."""
    return jax.jit(lambda *xs: jax.lax.map(lambda x: fn(*x), xs))(*xs)


@functools.lru_cache(maxsize=None)
def _warm_started_runs(variant, solves=10):
    """``solves`` warm-started solves of the static problems of spec §6.2–6.3, in one jitted program per
    variant (problem chosen by a traced flag, so both share one compile).

    Returns ``{"quadratic": plans [24, solves, H], "bimodal": plans [16, solves, H]}``."""
    pl = mpc.accel_mppi(VARIANTS[variant], 1)

    def one(key, is_quadratic):
        returns_fn = lambda a: jnp.where(is_quadratic, _quadratic(a), _bimodal(a))

        def body(st, k):
            mean, st, _ = pl.solve(st, returns_fn, k)
            return st, mean[:, 0]
        return jax.lax.scan(body, pl.init(), jax.random.split(key, solves))[1]

    n_quad, n_bi = 24, 16
    keys = jax.random.split(jax.random.PRNGKey(11), n_quad + n_bi)
    flags = jnp.arange(n_quad + n_bi) < n_quad
    plans = np.asarray(_over_seeds(one, keys, flags))              # [seeds, solves, H]
    return {"quadratic": plans[:n_quad], "bimodal": plans[n_quad:]}


def _stats(x):
    x = np.asarray(x, np.float64)
    return x.mean(), x.std(ddof=1) / np.sqrt(len(x))


def test_quadratic_rejection_and_acceleration_beat_their_ablations_and_mppi():
    """1-D quadratic R(a) = −Σ(a − .6)² (spec §6.2): one solve, and ten warm-started solves."""
    r1, err10 = {}, {}
    for v in VARIANTS:
        plans = _warm_started_runs(v)["quadratic"]
        r1[v] = _stats(-np.sum((plans[:, 0] - 0.6) ** 2, axis=1))       # R(μ) after one solve
        err10[v] = _stats(np.mean(np.abs(plans[:, -1] - 0.6), axis=1))  # mean |μ − .6| after ten
    # One solve: spec §6.2 values ≈ −1.2 (md), −0.94 (reject), −0.36 (accel).
    for v, (lo, hi) in {"md": (-1.45, -0.95), "reject": (-1.15, -0.75), "accel": (-0.55, -0.2)}.items():
        assert lo < r1[v][0] < hi, (v, r1[v])

    def beats(a, b, table, sign=+1.0, margin=0.0):
        (ma, ea), (mb, eb) = table[a], table[b]
        d = sign * (ma - mb)
        assert d > margin and d > 5.0 * np.hypot(ea, eb), (a, b, table[a], table[b])

    beats("reject", "md", r1, margin=0.1)             # rejection beats no rejection
    beats("accel", "reject", r1, margin=0.25)         # acceleration beats none at K = 4
    beats("accel", "mppi", r1, margin=0.5)            # full AccelMPPI beats plain MPPI, same budget
    # Ten warm-started solves: spec ≈ .14 / .07 / .02.
    beats("reject", "md", err10, sign=-1.0, margin=0.03)
    beats("accel", "reject", err10, sign=-1.0, margin=0.03)
    beats("accel", "mppi", err10, sign=-1.0, margin=0.08)
    assert err10["accel"][0] < 0.04


def test_bimodal_commits_to_one_mode():
    """R = −min(Σ(a − .5)², Σ(a + .5)²) from the symmetric prior (spec §6.3): mode-seeking."""
    res = {}
    for v in ("accel", "mppi"):
        final = _warm_started_runs(v)["bimodal"][:, -1]                 # [seeds, H]
        commit = np.mean(np.all(final > 0, 1) | np.all(final < 0, 1))
        dist = np.mean(np.abs(np.abs(final) - 0.5), axis=1)                   # distance to the mode
        res[v] = commit, _stats(dist)
    assert res["accel"][0] == 1.0                       # all 12 means share a sign, in every seed
    assert res["accel"][1][0] < 0.1                     # and sit near ±0.5 (not stuck near 0)
    assert res["accel"][0] >= res["mppi"][0]
    # Plain MPPI (forward-KL softmax) at the same budget stays farther from the mode.
    assert res["mppi"][1][0] - res["accel"][1][0] > max(0.08, 5 * np.hypot(res["mppi"][1][1],
                                                                          res["accel"][1][1]))


def _double_integrator_returns(x0):
    """Known model of spec §6.4: v += .1u, p += .1v; reward −(p² + .1v² + .01u²) per step."""
    def returns_fn(a):
        def step(x, u):
            v = x[..., 1] + 0.1 * u
            p = x[..., 0] + 0.1 * v
            return jnp.stack([p, v], -1), -(p ** 2 + 0.1 * v ** 2 + 0.01 * u ** 2)
        xs = jnp.broadcast_to(x0, (a.shape[0], 2))
        return jnp.sum(jax.lax.scan(step, xs, jnp.moveaxis(a[..., 0], 1, 0))[1], axis=0)
    return returns_fn


@functools.lru_cache(maxsize=None)
def _closed_loop(variant, seeds=8, steps=60, time_shift=True):
    pl = mpc.accel_mppi(dataclasses.replace(VARIANTS[variant], time_shift=time_shift), 1)

    def one(key):
        def body(carry, k):
            x, st = carry
            mean, st, _ = pl.solve(st, _double_integrator_returns(x), k)
            v = x[1] + 0.1 * mean[0, 0]
            x = jnp.array([x[0] + 0.1 * v, v])
            return (x, st), x[0] ** 2 + 0.1 * x[1] ** 2
        (x_final, _), cost = jax.lax.scan(body, (jnp.array([1.0, 0.0]), pl.init()),
                                          jax.random.split(key, steps))
        return jnp.sum(cost), jnp.linalg.norm(x_final)

    return tuple(np.asarray(o) for o in _over_seeds(one, jax.random.split(jax.random.PRNGKey(5), seeds)))


def test_double_integrator_closed_loop_beats_plain_mppi():
    """60 closed-loop steps from (1, 0) (spec §6.4: md 10.8, reject 9.9, accel 8.9 with |x_T| ≈ .015)."""
    cost_a, xt_a = _closed_loop("accel")
    cost_m, xt_m = _closed_loop("mppi")
    (ma, ea), (mm, em) = _stats(cost_a), _stats(cost_m)
    assert 8.3 < ma < 9.6, ma
    assert np.mean(xt_a) < 0.05
    assert mm - ma > max(1.0, 5 * np.hypot(ea, em)), (ma, mm)     # measured: 8.85 vs 15.3
    assert np.mean(xt_m) > np.mean(xt_a)
    assert np.max(cost_a) < np.min(cost_m)                         # every seed, not only on average


def test_double_integrator_time_shift_prevents_oscillation():
    """Spec §3.7/§6.4: without the one-step shift the warm-started plan lags and oscillates."""
    cost_on, _ = _closed_loop("mppi")
    cost_off, xt_off = _closed_loop("mppi", time_shift=False)
    assert np.mean(cost_off) - np.mean(cost_on) > 3.0              # measured: 22.4 vs 15.3
    assert np.mean(xt_off) > 0.5
