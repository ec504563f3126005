"""Tests of lira_jax.model: marginal Gaussian, RNF-aware model (mean kept), mean rollout for MPC."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import model as M


@pytest.fixture(scope="module")
def setup():
    wm = M.WorldModel(obs_dim=3, reward_dim=1, num_bins=6)
    s = jax.random.normal(jax.random.key(0), (8, 3))
    a = jax.random.uniform(jax.random.key(1), (8, 2), minval=-1, maxval=1)
    d = jax.random.uniform(jax.random.key(2), (8, 2), minval=-1, maxval=1)
    params = wm.init(jax.random.key(3), s, a, d)
    return wm, params, s, a, d


def test_shapes_and_residual(setup):
    wm, params, s, a, d = setup
    loc, scale, raw = wm.apply(params, s, a, d)
    assert loc.shape == (8, 4) and scale.shape == (8, 4) and raw.shape == (8, 4, 4 * 6)
    assert bool(jnp.all(scale > 0))
    # residual: zeroing the base network's output leaves loc = [s, 0]
    zero = jax.tree_util.tree_map_with_path(
        lambda p, x: jnp.zeros_like(x) if "base" in jax.tree_util.keystr(p) and "output" in
        jax.tree_util.keystr(p) else x, params)
    loc0, _ = wm.apply(zero, s, a, method=M.WorldModel.marginal)
    np.testing.assert_allclose(loc0, jnp.concatenate([s, jnp.zeros((8, 1))], -1), atol=1e-6)


def test_aware_equals_marginal_at_identity_flow(setup):
    wm, params, s, a, d = setup
    y = jax.random.normal(jax.random.key(4), (8, 4))
    loc, scale, _ = wm.apply(params, s, a, d)
    raw0 = jnp.zeros((8, 4, 24))
    np.testing.assert_allclose(M.log_prob_aware(wm, y, loc, scale, raw0),
                               M.log_prob_marginal(y, loc, scale), rtol=1e-5, atol=1e-5)
    _, _, raw = wm.apply(params, s, a, d)
    assert float(jnp.max(jnp.abs(M.log_prob_aware(wm, y, loc, scale, raw)
                                 - M.log_prob_marginal(y, loc, scale)))) > 1e-3  # random init: not identity


def test_gap_per_dim_sums_to_the_light_robust_gap(setup):
    wm, params, s, a, d = setup
    y = jax.random.normal(jax.random.key(5), (8, 4))
    loc, scale, raw = wm.apply(params, s, a, d)
    raw = raw + 0.5 * jax.random.normal(jax.random.key(6), raw.shape)  # a clearly non-identity flow
    per_dim = M.gap_per_dim(wm, y, loc, scale, raw)
    assert per_dim.shape == (8, 4)
    gap = M.log_prob_aware(wm, y, loc, scale, raw) - M.log_prob_marginal(y, loc, scale)
    assert float(jnp.min(jnp.abs(gap))) > 1e-3
    np.testing.assert_allclose(per_dim.sum(-1), gap, rtol=1e-5, atol=1e-5)
    # and each dimension is that dimension's own gap: zero where the flow is the identity
    raw_one = raw.at[:, 1:].set(0.0)
    np.testing.assert_allclose(M.gap_per_dim(wm, y, loc, scale, raw_one)[:, 1:], 0.0, atol=1e-5)


@pytest.mark.parametrize("flow,keeps_mean", [("odd", True), ("transformable", False)])
def test_rnf_keeps_mean_transformable_does_not(flow, keeps_mean):
    wm = M.WorldModel(obs_dim=1, reward_dim=1, num_bins=6, flow=flow)
    s, a, d = jnp.zeros((1, 1)), jnp.zeros((1, 1)), jnp.array([[0.7]])
    params = wm.init(jax.random.key(5), s, a, d)
    params = jax.tree_util.tree_map_with_path(
        lambda p, x: 4.0 * x if "conditioner" in jax.tree_util.keystr(p) else x, params)
    loc, scale, raw = wm.apply(params, s, a, d)
    n = 200_000
    y = M.sample_aware(wm, jax.random.key(6), jnp.broadcast_to(loc, (n, 2)), jnp.broadcast_to(scale, (n, 2)),
                       jnp.broadcast_to(raw, (n,) + raw.shape[1:]))
    mean, std = jnp.mean(y, 0), jnp.std(y, 0)
    err = jnp.abs(mean - loc[0]) / (std / np.sqrt(n))
    if keeps_mean:
        assert float(jnp.max(err)) < 5.0  # within 5 standard errors
        assert float(jnp.max(jnp.abs(std / scale[0] - 1))) > 0.05  # but the spread changed
    else:
        assert float(jnp.max(err)) > 10.0


def test_mean_rollout_return_matches_loop(setup):
    wm, params, s, a, d = setup
    actions = jax.random.uniform(jax.random.key(7), (5, 4, 2), minval=-1, maxval=1)
    ret = M.mean_rollout_return(wm, params, s[0], actions)
    manual = []
    for n in range(5):
        x, total = s[0], 0.0
        for t in range(4):
            x, r = M.mean_step(wm, params, x, actions[n, t])
            total += float(jnp.sum(r))
        manual.append(total)
    np.testing.assert_allclose(ret, manual, rtol=1e-5, atol=1e-5)


def test_dot_algorithm_setting_reaches_every_dot_of_the_rollout(setup):
    """--matmul-precision BF16_BF16_F32_X6 (sweep.MATMUL_PRECISIONS) is set through jax_default_matmul_precision:
    every dot of the planner's mean rollout carries the ×6 bfloat16 algorithm (float32 accuracy on tensor cores),
    and the returns equal the float32 ones here (the CPU computes it in float32; the GPU's accuracy is measured by
    scripts/bench.py policy --precision BF16_BF16_F32_X6 --save-actions)."""
    wm, params, s, a, d = setup
    actions = jax.random.uniform(jax.random.key(7), (64, 12, 2), minval=-1, maxval=1)
    fn = jax.jit(lambda p, x, u: M.mean_rollout_return(wm, p, x, u))
    with jax.default_matmul_precision("BF16_BF16_F32_X6"):
        text = fn.lower(params, s[0], actions).as_text()
        x6 = np.asarray(fn(params, s[0], actions))
    dots = [line for line in text.splitlines() if "dot_general" in line]
    assert len(dots) >= 3 and all("num_primitive_operations = 6" in line for line in dots), dots
    with jax.default_matmul_precision("highest"):
        hi = np.asarray(fn(params, s[0], actions))
    np.testing.assert_allclose(x6, hi, rtol=1e-5, atol=1e-5)


def test_fixed_normalization_of_inputs_and_outputs():
    shift, scale, out = (1.0, -2.0, 0.5), (2.0, 4.0, 0.5), (3.0, 1.0, 2.0, 10.0)
    wm_n = M.WorldModel(obs_dim=3, reward_dim=1, num_bins=4, input_shift=shift, input_scale=scale,
                        output_scale=out)
    wm = M.WorldModel(obs_dim=3, reward_dim=1, num_bins=4, residual=False)
    s = jax.random.normal(jax.random.key(8), (5, 3))
    a = jax.random.normal(jax.random.key(9), (5, 2))
    params = wm.init(jax.random.key(10), s, a, jnp.zeros((5, 2)))
    loc_n, scale_n = wm_n.apply(params, s, a, method=M.WorldModel.marginal)
    s_in = (s - jnp.asarray(shift)) / jnp.asarray(scale)
    loc, sc = wm.apply(params, s_in, a, method=M.WorldModel.marginal)
    o = jnp.asarray(out)
    np.testing.assert_allclose(loc_n, loc * o + jnp.concatenate([s, jnp.zeros((5, 1))], -1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(scale_n, (sc - 1e-3) * o + 1e-3, rtol=1e-5, atol=1e-6)
