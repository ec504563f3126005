"""Tests of lira_jax.lira: config validation, presets, gradient routing, vmapped conditions, masks,
and the behavioural test of λ on synthetic data with a known disturbance strength."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import adversary as A
from lira_jax import constraints, lira, synthetic
from lira_jax.model import WorldModel, gap_per_dim, log_prob_aware

OBS, ACT, DIST = 3, 2, 2


def _batch(key, n=32, valid=None, d_scale=0.5):
    k = jax.random.split(key, 5)
    mask = jnp.ones(n, bool) if valid is None else jnp.arange(n) < valid
    return lira.Batch(
        s=jax.random.normal(k[0], (n, OBS)),
        a=jax.random.uniform(k[1], (n, ACT), minval=-1, maxval=1),
        s_next=jax.random.normal(k[2], (n, OBS)),
        r=jax.random.normal(k[3], (n, 1)),
        d=d_scale * jax.random.uniform(k[4], (n, DIST), minval=-1, maxval=1),
        mask=mask)


def _norm(tree):
    return float(jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree))))


# ------------------------------------------------------------------------------------------------
def test_config_validation_and_presets():
    for bad in (dict(rho=-1.0), dict(beta=-1e-3), dict(beta=float("nan")), dict(d_max=0.0),
                dict(epsilon=0.0), dict(lam=1.5), dict(gamma=-0.1), dict(num_bins=1),
                dict(flow="spline"), dict(adversary_gradient="reinforce"), dict(obs_dim=0),
                dict(transformability=1.0), dict(lam=0.3, state_dependent_lambda=True),
                dict(kl_samples="stored"), dict(kl_samples="fresh", adversary_gradient="score")):
        with pytest.raises(ValueError, match="LiRAConfig"):
            lira.LiRAConfig(**{**dict(obs_dim=OBS, action_dim=ACT, disturbance_dim=DIST), **bad})
    with pytest.raises(ValueError, match="condition"):
        lira.preset("adversarial", OBS, ACT, DIST)
    with pytest.raises(ValueError, match="unknown fields"):
        lira.preset("proposal", OBS, ACT, DIST, rhoo=1.0)

    sigma0 = 0.2 / 3
    nom = lira.preset("nominal", OBS, ACT, DIST)
    assert nom.lam == 1.0 and math.isinf(nom.beta) and nom.d_max == pytest.approx(3 * sigma0)
    assert not nom.learns_adversary
    full = lira.preset("full", OBS, ACT, DIST)
    assert full.lam == 0.0 and full.beta == 0.0 and full.d_max == pytest.approx(15 * sigma0)
    prop = lira.preset("proposal", OBS, ACT, DIST)
    assert prop.lam is None and prop.beta == 1e-3 and prop.rho == 1.5 and prop.epsilon == 0.1
    assert lira.preset("proposal_state", OBS, ACT, DIST).beta == 5e-3
    assert lira.preset("no_mmb", OBS, ACT, DIST).gamma == 0.0
    # conditions that differ only in numbers share one program
    same = {lira.preset(c, OBS, ACT, DIST).structure()
            for c in ("nominal", "full", "proposal", "no_lira", "no_mmb")}
    assert len(same) == 1
    assert lira.preset("no_rnf", OBS, ACT, DIST).structure() != prop.structure()
    assert lira.preset("proposal", OBS, ACT, DIST, kl_samples="fresh").structure() != prop.structure()
    assert lira.preset("no_hrg", OBS, ACT, DIST).structure() != prop.structure()


@pytest.fixture(scope="module")
def shared():
    """One learner for all numeric conditions (one compile), with init and grad functions."""
    L = lira.learner(lira.preset("proposal", OBS, ACT, DIST))
    grad = jax.jit(jax.grad(lambda p, h, b: L.loss(p, h, b)[0]))
    return L, grad


def _hyper(cond):
    return lira.preset(cond, OBS, ACT, DIST).hyper()


def test_gradient_routing_by_condition(shared):
    L, grad = shared
    b = _batch(jax.random.key(0))
    st = L.init(jax.random.key(1), _hyper("proposal"))

    def norms(cond):
        g = grad(st.params, _hyper(cond), b)
        cond_params = g["model"]["params"]["conditioner"]
        return dict(model_base=_norm(g["model"]["params"]["base"]), rnf=_norm(cond_params),
                    adversary=_norm(g["adversary"]), slack=_norm(g["slack"]),
                    lam=_norm(g["lambda"]), gamma=_norm(g["gamma"]))

    p = norms("proposal")
    assert all(v > 0 for v in p.values()), p
    n = norms("nominal")  # λ = 1, adversary = prior: no RNF, adversary, λ or slack gradient
    assert n["model_base"] > 0 and n["gamma"] > 0
    assert n["rnf"] == 0 and n["adversary"] == 0 and n["lam"] == 0 and n["slack"] == 0
    f = norms("full")  # λ = 0 fixed: the adversary learns, λ and the slack do not
    assert f["adversary"] > 0 and f["rnf"] > 0 and f["lam"] == 0 and f["slack"] == 0
    m = norms("no_mmb")
    assert m["gamma"] == 0 and m["lam"] > 0


def test_adversary_gradient_is_reversed_model_gradient(shared):
    """With β = 0 and λ = 0 (Full), φ's gradient is minus the gradient of L^{θ,φ} through d̂ (GRL)."""
    L, grad = shared
    b = _batch(jax.random.key(2))
    h = _hyper("full")
    st = L.init(jax.random.key(3), h)
    g_adv = grad(st.params, h, b)["adversary"]

    def model_loss_through_dhat(adv_params):
        raw = L.adversary.apply(adv_params, b.s)
        d_hat = A.hrg(L.adversary, raw, b.d, h.d_max).d_hat
        y = jnp.concatenate([b.s_next, b.r], -1)
        loc, scale, raw_rnf = L.model.apply(st.params["model"], b.s, b.a, d_hat)
        l_a = -log_prob_aware(L.model, y, loc, scale, raw_rnf)
        gamma = L.gamma_value(st.params, h)
        return constraints.mmb(l_a, gamma, b.mask).loss

    g_ref = jax.grad(model_loss_through_dhat)(st.params["adversary"])
    for x, y in zip(jax.tree.leaves(g_adv), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(x, -y, rtol=2e-4, atol=1e-6)
    assert _norm(g_ref) > 0


def test_lambda_and_gamma_losses_move_the_right_way(shared):
    L, grad = shared
    st = L.init(jax.random.key(4), _hyper("proposal"))
    b = _batch(jax.random.key(5))
    h = _hyper("proposal")
    _, m = L.loss(st.params, h, b)
    g = grad(st.params, h, b)
    # L^λ = −λ mean(δ): dλ_raw ∝ −mean(δ) (λ' > 0)
    assert np.sign(float(g["lambda"])) == -np.sign(float(m["residual"]))
    # L^γ = γ (mean − mid): dγ_raw ∝ mean − mid
    assert np.sign(float(g["gamma"])) == np.sign(float(m["mmb_mean"] - m["mmb_mid"]))


def test_vmapped_conditions_equal_individual_runs(shared):
    L, _ = shared
    conds = ("nominal", "full", "proposal", "no_lira", "no_mmb")
    hyper = lira.stack_hypers([_hyper(c) for c in conds])
    keys = jax.random.split(jax.random.key(6), len(conds))
    batches = [_batch(k) for k in jax.random.split(jax.random.key(7), 2)]

    stacked = jax.tree.map(lambda *x: jnp.stack(x), *batches)

    def run(key, h):
        return jax.lax.scan(L.train_step, L.init(key, h), stacked)

    st_v, m_v = jax.jit(jax.vmap(run))(keys, hyper)
    run_j = jax.jit(run)
    for i, c in enumerate(conds):
        st_i, m_i = run_j(keys[i], _hyper(c))
        for k in ("l_m", "l_a", "gap", "lambda", "gamma", "kl"):
            np.testing.assert_allclose(m_v[k][i], m_i[k], rtol=2e-4, atol=2e-5, err_msg=f"{c}/{k}")
    assert float(m_v["lambda"][0, -1]) == 1.0 and float(m_v["lambda"][1, -1]) == 0.0
    assert bool(jnp.all(jnp.isfinite(m_v["loss"])))


def test_mask_semantics(shared):
    L, _ = shared
    h = _hyper("proposal")
    st = L.init(jax.random.key(8), h)
    full = _batch(jax.random.key(9), n=20)
    padded = lira.Batch(*[jnp.concatenate([x, jnp.ones((12,) + x.shape[1:], x.dtype) * 7])
                          for x in full[:-1]], mask=jnp.arange(32) < 20)
    step = jax.jit(L.train_step)
    s1, m1 = step(st, full)
    s2, m2 = step(st, padded)
    for k in m1:
        np.testing.assert_allclose(m1[k], m2[k], rtol=1e-5, atol=1e-6, err_msg=k)
    for x, y in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s2.params)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    # NaN and inf in the masked rows reach neither the update nor the guard: the same state as with the padding
    poisoned = padded._replace(s=padded.s.at[25, 3].set(jnp.nan), r=padded.r.at[30].set(jnp.inf),
                               d=padded.d.at[21].set(jnp.nan))
    s4, m4 = step(st, poisoned)
    assert float(m4["nonfinite"]) == 0 and float(m4["skipped"]) == 0 and int(s4.step) == 1
    for x, y in zip(jax.tree.leaves((s2.params, s2.opt_state)), jax.tree.leaves((s4.params, s4.opt_state))):
        np.testing.assert_array_equal(x, y)
    for k in m2:
        np.testing.assert_array_equal(m2[k], m4[k], err_msg=k)
    empty = padded._replace(mask=jnp.zeros(32, bool))
    s3, _ = step(st, empty)
    for x, y in zip(jax.tree.leaves((s3.params, s3.opt_state)), jax.tree.leaves((st.params, st.opt_state))):
        np.testing.assert_array_equal(x, y)
    assert int(s3.step) == 0 and int(s1.step) == 1


@pytest.mark.parametrize("cond", ["no_hrg", "no_rnf", "proposal_state"])
def test_structural_variants_train(cond):
    L = lira.learner(lira.preset(cond, OBS, ACT, DIST))
    st0 = L.init(jax.random.key(10))
    if cond == "proposal_state":
        lam = L.lambda_value(st0.params, st0.hyper, jax.random.normal(jax.random.key(12), (5, OBS)))
        assert lam.shape == (5,)
        np.testing.assert_allclose(lam, 0.5, atol=1e-6)  # λ(s; ζ) starts at 1/2 everywhere
    step = jax.jit(L.train_step)
    st = st0
    for i in range(3):
        st, m = step(st, _batch(jax.random.key(20 + i)))
    assert all(np.isfinite(float(v)) for v in m.values())
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), st.params, st0.params)
    assert max(jax.tree.leaves(moved["adversary"])) > 0 and max(jax.tree.leaves(moved["lambda"])) > 0
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(st.params))


def test_disturb_respects_condition(shared):
    L, _ = shared
    s = jax.random.normal(jax.random.key(13), (4000, OBS))
    for cond in ("nominal", "proposal"):
        h = _hyper(cond)
        st = L.init(jax.random.key(14), h)
        d = L.disturb(st.params, h, s, jax.random.key(15))
        assert float(jnp.max(jnp.abs(d))) <= float(h.d_max) + 1e-6
        if cond == "nominal":
            assert float(jnp.std(d)) == pytest.approx(0.2 / 3, rel=0.05)  # the prior N(0, σ0)
        else:
            assert float(jnp.std(d)) > 0.2  # the initial flow adversary covers the whole box


@pytest.mark.slow
def test_lambda_tracks_disturbance_strength():
    """Proposal on synthetic data: λ falls toward 0 when d cannot affect s', rises toward 1 when the
    disturbance's effect makes the gap exceed ρ, and the gap then settles near ρ (issue 2)."""
    L = synthetic.make_learner(obs_dim=4)
    steps = 5000
    m = synthetic.run(L, [0.0, 5.0], steps, seed=0)
    lam, gap = np.asarray(m["lambda"]), np.asarray(m["gap"])
    half = steps // 2
    assert lam[0, -500:].mean() < 0.15, lam[0, -500:].mean()  # weak: λ → 0
    assert lam[1, half:].mean() > 0.55, lam[1, half:].mean()  # strong: λ rises
    # the gap settles at or somewhat below ρ = 1.5 (an inequality constraint; 3 seeds: 0.5, 1.1, 1.2)
    assert 0.3 < gap[1, half:].mean() < 1.5 + 0.5, gap[1, half:].mean()
    assert gap[0, -500:].mean() < 1.5  # weak: the constraint is never active


def test_base_points_cover_the_box_and_move_between_steps():
    z = A.base_points((256, 3), 7, 0.5)
    assert z.shape == (256, 3) and float(jnp.min(z)) >= -0.5 and float(jnp.max(z)) < 0.5
    # evenly spread: per-dimension mean ≈ 0 and std ≈ d_max/√3, far tighter than 256 random draws would give
    np.testing.assert_allclose(np.asarray(jnp.mean(z, 0)), 0.0, atol=0.01)
    np.testing.assert_allclose(np.asarray(jnp.std(z, 0)), 0.5 / np.sqrt(3), rtol=0.02)
    assert float(jnp.max(jnp.abs(A.base_points((256, 3), 8, 0.5) - z))) > 0.1
    assert A.base_points((4, 32, 3), 0, 1.0).shape == (4, 32, 3)


def _moved_params(L, h, scale=0.3):
    """Initial parameters with the world model moved away from its initialization (every dimension of y then
    carries some gap)."""
    st = L.init(jax.random.key(0), h)
    leaves, tdef = jax.tree.flatten(st.params["model"])
    keys = jax.random.split(jax.random.key(5), len(leaves))
    model = tdef.unflatten([x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
    return {**st.params, "model": model}


def test_gap_exclude_leaves_exactly_those_dimensions_out_of_the_gap():
    """gap_exclude (an experiment): the logged gap, and so the residual that λ and the slack see, is the sum of
    the per-dimension gaps of the other dimensions of y = [s', r]; the models' losses keep every dimension."""
    kw = dict(obs_dim=OBS, action_dim=ACT, disturbance_dim=DIST)
    for bad in ((4,), (0, 0), (0, 1, 2, 3), ("0",), (True,), [0]):  # y has OBS + 1 = 4 dimensions
        with pytest.raises(ValueError, match="gap_exclude"):
            lira.preset("proposal", **kw, gap_exclude=bad)
    full_cfg, ex_cfg = lira.preset("proposal", **kw), lira.preset("proposal", **kw, gap_exclude=(0, 3))
    assert ex_cfg.structure() != full_cfg.structure()
    L_full, L_ex = lira.learner(full_cfg), lira.learner(ex_cfg)
    h = full_cfg.hyper()
    params = _moved_params(L_full, h)
    model = params["model"]
    b = _batch(jax.random.key(1), n=64)
    _, m_full = L_full.loss(params, h, b)
    _, m_ex = L_ex.loss(params, h, b)
    y = jnp.concatenate([b.s_next, b.r], axis=-1)
    loc, scale = L_full.model.apply(model, b.s, b.a, method=WorldModel.marginal)
    per = gap_per_dim(L_full.model, y, loc, scale, L_full.model.apply(model, b.d, method=WorldModel.rnf_params))
    left_out = float(jnp.mean(per[:, 0] + per[:, 3]))
    assert abs(left_out) > 1e-2
    np.testing.assert_allclose(float(m_full["gap"]), float(jnp.mean(per.sum(-1))), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(m_ex["gap"]), float(jnp.mean(per[:, 1] + per[:, 2])), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(m_full["residual"] - m_ex["residual"]), left_out, rtol=1e-4, atol=1e-5)
    for k in ("l_m", "l_a", "kl"):
        np.testing.assert_allclose(float(m_ex[k]), float(m_full[k]), rtol=1e-6)


@pytest.mark.parametrize("gap_exclude", [(), (0, 3)])
def test_constraint_terms_are_the_per_sample_values_the_loss_uses(gap_exclude):
    """Learner.constraint_terms (for diagnostics) gives per sample the gap, slack and residual whose means the
    loss logs, and |δ| ≤ ε marks the rows where eq:slack's loss is λΔ (elsewhere |δ|)."""
    cfg = lira.preset("proposal", obs_dim=OBS, action_dim=ACT, disturbance_dim=DIST, gap_exclude=gap_exclude,
                      epsilon=0.5)
    L = lira.learner(cfg)
    h = cfg.hyper()
    params = _moved_params(L, h)
    b = _batch(jax.random.key(2), n=64)
    _, m = L.loss(params, h, b)
    t = L.constraint_terms(params, h, b)
    for k in ("gap", "slack", "residual"):
        assert t[k].shape == (64,)
        np.testing.assert_allclose(float(jnp.mean(t[k])), float(m[k]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(t["residual"]), np.asarray(t["gap"] - h.rho + t["slack"]), atol=1e-5)
    band = np.asarray(t["in_band"])
    assert 0 < band.sum() < band.size  # both branches occur with this ε, so the check below means something
    lam = float(L.lambda_value(params, h, b.s))
    expected = np.where(band, lam * np.asarray(t["slack"]), np.abs(np.asarray(t["residual"]))).mean()
    got = constraints.slack_loss(t["gap"], h.rho, t["slack"], lam, h.epsilon, b.mask)
    np.testing.assert_allclose(float(got), expected, rtol=1e-5)


def test_fresh_kl_samples_estimate_the_current_adversarys_kl():
    """kl_samples="fresh" evaluates the Monte-Carlo KL at samples of the current adversary, so it estimates
    KL(ϖ || prior) ≥ 0; the paper's buffer estimate, at stored d, is negative when the stored d are narrower than
    the adversary (here: prior-scale d, and the adversary at its near-uniform start). The adversarial term is the
    same in both (it always uses the stored d)."""
    kw = dict(obs_dim=OBS, action_dim=ACT, disturbance_dim=DIST)
    buf_cfg, fresh_cfg = lira.preset("proposal", **kw), lira.preset("proposal", **kw, kl_samples="fresh")
    L_buf, L_fresh = lira.learner(buf_cfg), lira.learner(fresh_cfg)
    h = buf_cfg.hyper()
    st = L_buf.init(jax.random.key(0), h)
    b = _batch(jax.random.key(1), n=256, d_scale=0.0)
    b = b._replace(d=buf_cfg.sigma0 * jax.random.truncated_normal(jax.random.key(2), -3, 3, b.d.shape))
    _, m_buf = L_buf.loss(st.params, h, b)
    _, m_fresh = L_fresh.loss(st.params, h, b, 3)
    assert float(m_buf["kl"]) < 0 < float(m_fresh["kl"])
    for k in ("l_m", "l_a", "gap"):
        np.testing.assert_allclose(float(m_fresh[k]), float(m_buf[k]), rtol=1e-6)
    # the fresh KL's gradient reaches the adversary and pulls it toward the prior: a small step along it lowers the KL
    g = jax.grad(lambda p: L_fresh.loss(p, h, b, 3)[1]["kl"])(st.params)
    assert _norm(g["adversary"]) > 0
    step = jax.tree.map(lambda p, d: p - 1e-3 * d / _norm(g["adversary"]), st.params["adversary"], g["adversary"])
    _, m2 = L_fresh.loss({**st.params, "adversary": step}, h, b, 3)
    assert float(m2["kl"]) < float(m_fresh["kl"])


def test_a_nonfinite_step_is_skipped_and_counted_and_finite_steps_are_unchanged(shared):
    """LiRAConfig.skip_nonfinite: one NaN row makes the gradient NaN; the step then leaves the state as it was
    (skip_nonfinite=True, the default) or makes the parameters NaN (False, the paper's code). A finite step is
    the same either way (to float rounding: the two are different compiled programs)."""
    L, _ = shared
    L_apply = lira.learner(lira.preset("proposal", OBS, ACT, DIST, skip_nonfinite=False))
    h = _hyper("proposal")
    st = L.init(jax.random.key(30), h)
    good = _batch(jax.random.key(31))
    bad = good._replace(s_next=good.s_next.at[3, 0].set(jnp.nan))
    step, step_apply = jax.jit(L.train_step), jax.jit(L_apply.train_step)
    s1, m1 = step(st, good)
    s1a, m1a = step_apply(st, good)
    for x, y in zip(jax.tree.leaves((s1.params, s1.opt_state)), jax.tree.leaves((s1a.params, s1a.opt_state))):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-12)
    assert float(m1["nonfinite"]) == 0 and float(m1["skipped"]) == 0 and int(s1.step) == 1
    s2, m2 = step(s1, bad)
    assert float(m2["nonfinite"]) == 1 and float(m2["skipped"]) == 1 and int(s2.step) == 1
    for x, y in zip(jax.tree.leaves((s2.params, s2.opt_state)), jax.tree.leaves((s1.params, s1.opt_state))):
        np.testing.assert_array_equal(x, y)
    s2a, m2a = step_apply(s1a, bad)
    assert float(m2a["nonfinite"]) == 1 and float(m2a["skipped"]) == 0 and int(s2a.step) == 2
    assert not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(s2a.params))
    # vmapped: only the agent with the bad batch skips
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), good, bad)
    sv, mv = jax.jit(jax.vmap(L.train_step))(jax.tree.map(lambda x: jnp.stack([x, x]), s1), both)
    np.testing.assert_array_equal(mv["skipped"], [0.0, 1.0])
    np.testing.assert_array_equal(sv.step, [2, 1])
    with pytest.raises(ValueError, match="skip_nonfinite"):
        lira.preset("proposal", OBS, ACT, DIST, skip_nonfinite=1)


def test_the_guards_predicate_is_computed_once_not_per_leaf(shared):
    """guarded_update's finiteness predicate reaches every leaf's select as one computed value: the optimized
    program checks each gradient and new value about once. Before 20a66ad XLA inlined the predicate's chain into
    each leaf's fusion (10,457 is-finite operations for this learner's 190 leaves, 219k operations in all
    at the Tail3 sizes, and a compile 5x slower)."""
    L, _ = shared
    st = L.init(jax.random.key(0), _hyper("proposal"))
    hlo = jax.jit(L.train_step).lower(st, _batch(jax.random.key(1))).compile().as_text()
    checks = hlo.count(" is-finite(")
    leaves = sum(1 for x in jax.tree.leaves((st.params, st.opt_state)) if jnp.issubdtype(x.dtype, jnp.inexact))
    assert 0 < checks <= 3 * leaves, (checks, leaves)


def test_clip_reaches_the_bounds_and_comes_back_where_squmoid_cannot(shared):
    """bounded_repr="clip": λ starts at λ_init, reaches exactly 1 under a residual that stays positive (ρ set below
    any gap), and falls again when it turns negative (ρ large); Squmoid's λ never reaches 1. One program (a number)."""
    L, _ = shared
    hypers = lira.stack_hypers([lira.preset("proposal", OBS, ACT, DIST, bounded_repr=r).hyper()
                                for r in ("clip", "squmoid")])
    hypers = hypers.replace(rho=jnp.full(2, -5.0))  # δ = gap + 5 + Δ > 0: λ must rise
    states = jax.vmap(L.init)(jax.random.split(jax.random.key(30), 2), hypers)
    np.testing.assert_allclose(np.asarray(states.params["lambda"]), [0.5, 0.0], atol=1e-6)  # raw values
    batches = jax.tree.map(lambda *x: jnp.stack(x), *[_batch(k) for k in jax.random.split(jax.random.key(31), 700)])

    def run(st, bs):
        return jax.lax.scan(L.train_step, st, bs)

    run = jax.jit(jax.vmap(run, in_axes=(0, None)))
    states, m = run(states, batches)
    lam = np.asarray(m["lambda"])
    assert lam[0, -1] == 1.0 and np.all(lam[0] <= 1.0) and lam[1, -1] < 1.0
    assert np.all(np.asarray(m["upd_rnf"]) >= 0) and float(m["upd_adv"][0, 0]) > 0
    high = states.replace(hyper=states.hyper.replace(rho=jnp.full(2, 100.0)))  # δ < 0: λ must fall
    _, m2 = run(high, jax.tree.map(lambda x: x[:300], batches))
    lam2 = np.asarray(m2["lambda"])
    assert lam2[0, -1] < 0.9  # the way back is open: the raw value is λ itself
    assert lam2[1, -1] > lam2[0, -1]  # Squmoid's saturated λ moves back far more slowly


def test_the_mean_gap_is_the_sum_over_the_gaps_dimensions_and_leaves_the_likelihoods(shared):
    """gap_reduction="mean": the constraint's gap is the summed gap over the dimensions of y (with gap_exclude:
    the ones left) divided by their number; ℓ^m and ℓ^a are unchanged."""
    L, _ = shared
    st = L.init(jax.random.key(32))
    b = _batch(jax.random.key(33))
    for ex in ((), (1,)):
        cfg_sum = lira.preset("proposal", OBS, ACT, DIST, gap_exclude=ex)
        cfg_mean = lira.preset("proposal", OBS, ACT, DIST, gap_exclude=ex, gap_reduction="mean")
        dims = OBS + 1 - len(ex)
        assert float(cfg_mean.hyper().gap_scale) == pytest.approx(1.0 / dims)
        Lx = lira.learner(cfg_sum)
        _, m_sum = Lx.loss(st.params, cfg_sum.hyper(), b)
        _, m_mean = Lx.loss(st.params, cfg_mean.hyper(), b)
        assert float(m_mean["gap"]) == pytest.approx(float(m_sum["gap"]) / dims, rel=1e-5)
        for k in ("l_m", "l_a", "kl"):
            assert float(m_mean[k]) == float(m_sum[k])
        t_sum = Lx.constraint_terms(st.params, cfg_sum.hyper(), b)
        t_mean = Lx.constraint_terms(st.params, cfg_mean.hyper(), b)
        np.testing.assert_allclose(np.asarray(t_mean["gap"]), np.asarray(t_sum["gap"]) / dims, rtol=1e-5)
    with pytest.raises(ValueError, match="LiRAConfig.gap_reduction"):
        lira.preset("proposal", OBS, ACT, DIST, gap_reduction="max")
    with pytest.raises(ValueError, match="LiRAConfig.bounded_repr"):
        lira.preset("proposal", OBS, ACT, DIST, bounded_repr="tanh")
