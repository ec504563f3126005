"""Tests of lira_jax.quadruped.learner: config, the latent's stop-gradient, the one-epoch replay on synthetic
robot data, the host-loop functions (observe, planner returns), checkpoint round trip, and the
state-dependent λ(s) separating disturbance-sensitive from insensitive states."""
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import buffer as buffer_lib
from lira_jax import lira, mpc
from lira_jax.model import mean_step
from lira_jax.quadruped import learner as QL
from lira_jax.quadruped import rewards as R


def test_config_defaults_and_validation():
    cfg = QL.QuadrupedConfig()
    assert (cfg.qvae.obs_dim, cfg.qvae.latent_dim, cfg.qvae.q) == (84, 28, 0.95)
    lc = cfg.lira
    assert (lc.obs_dim, lc.action_dim, lc.disturbance_dim, lc.reward_dim) == (28, 4, 2, 4)
    assert lc.state_dependent_lambda and lc.lam is None and lc.beta == 5e-3 and lc.rho == 1.5
    assert lc.d_max == pytest.approx(1.0) and lc.sigma0 == pytest.approx(0.2 / 3)
    assert cfg.batch_size == 32
    assert QL.mpc_config().num_candidates == 256 and QL.mpc_config().horizon == 12
    assert QL.mpc_config().iterations == 4
    with pytest.raises(ValueError, match="obs_dim"):
        QL.QuadrupedConfig(lira=lira.preset("proposal_state", 10, 4, 2, 4))
    with pytest.raises(ValueError, match="batch_size"):
        QL.QuadrupedConfig(batch_size=0)
    with pytest.raises(ValueError, match="qvae_learning_rate"):
        QL.QuadrupedConfig(qvae_learning_rate=-1.0)
    c = QL.make_config("nominal", qvae_overrides=dict(latent_dim=8), replay_chunk=4)
    assert c.lira.obs_dim == 8 and c.lira.lam == 1.0 and c.replay_chunk == 4
    with pytest.raises(TypeError):
        QL.make(cfg.lira)


# ------------------------------------------------------------------------------------------------
# Synthetic robot data: a 3-dim hidden state behind the 84-dim observation
# ------------------------------------------------------------------------------------------------
EMB = np.random.default_rng(0).normal(size=(3, 84)) * 0.5
STEPS = 320


def _episode(seed, steps=100):
    rng = np.random.default_rng(seed)
    h = np.zeros((steps + 1, 3))
    a = rng.uniform(-1, 1, (steps, 4))
    d = np.clip(rng.normal(0, 0.2, (steps, 2)), -1, 1)
    for t in range(steps):
        h[t + 1] = 0.9 * h[t] + 0.2 * a[t, :3] + 0.3 * np.r_[d[t], 0.0] + 0.02 * rng.normal(size=3)
    obs = np.tanh(h) @ EMB + 0.01 * rng.normal(size=(steps + 1, 84))
    return obs.astype(np.float32), a.astype(np.float32), d.astype(np.float32)


@pytest.fixture(scope="module")
def trained():
    """30 replay epochs over one synthetic 320-step episode: 10 minibatches per epoch, run as two scan chunks
    of 8 (the second one has 6 all-padding minibatches), 300 train steps in all."""
    L = QL.make(QL.QuadrupedConfig(replay_chunk=8))
    state = L.init(jax.random.key(0))
    buf = L.buffer_init(512)
    obs, a, d = _episode(1, STEPS)
    buf = L.store(buf, obs[:-1], a, obs[1:], d)
    history = []
    for ep in range(30):
        state, m = L.replay_epoch(state, buf, jax.random.key(10 + ep))
        history.append(m)
    return L, state, buf, history


def test_store_computes_rewards_from_next_observation(trained):
    L, _, buf, _ = trained
    obs, a, d = _episode(1, STEPS)
    assert int(buf.size) == STEPS
    np.testing.assert_allclose(np.asarray(buf.data.r[:STEPS]), np.asarray(R.rewards(obs[1:])), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(buf.data.s[:STEPS]), obs[:-1])
    np.testing.assert_array_equal(np.asarray(buf.data.s_next[:STEPS]), obs[1:])
    np.testing.assert_array_equal(np.asarray(buf.data.d[:STEPS]), d)


def test_replay_epoch_counts_and_learns(trained):
    L, state, _, history = trained
    assert all(m["train_steps"] == 10 for m in history)  # ceil(320 / 32); padded minibatches change nothing
    assert int(state.step) == 300 and int(state.lira.step) == 300
    assert int(state.qvae_opt.count) == 300  # the q-VAE optimizer skipped the all-padding minibatches too
    for m in history:
        assert set(QL.METRIC_KEYS) <= set(m) and all(math.isfinite(v) for v in m.values())
        assert m["loss"] == pytest.approx(m["qvae_loss"] + m["lira_loss"], rel=1e-5, abs=1e-4)
    first, last = history[0], history[-1]
    # measured (CPU): q-VAE loss 73 -> -21, reconstruction RMSE 0.65 -> 0.07, ln p(x|z) -100 -> 107, ℓ^m 40 -> -4
    assert last["qvae_loss"] < first["qvae_loss"] - 50.0, (first["qvae_loss"], last["qvae_loss"])
    assert last["qvae_rmse"] < 0.5 * first["qvae_rmse"]
    assert last["qvae_rec"] > 0.0 > first["qvae_rec"]
    assert last["l_m"] < first["l_m"] - 20.0
    assert 0.0 < last["lambda"] < 1.0 and 0.0 < last["gamma"] < 1.0


def test_latent_stop_gradient_and_unit_coefficients(trained):
    """∇_qVAE (L_qVAE + L_LiRA) = ∇_qVAE L_qVAE exactly: LiRA never reaches the encoder (app:learn)."""
    L, state, buf, _ = trained
    rows, mask = buffer_lib.minibatch(buf, jnp.arange(buf.capacity), 0)
    batch = QL.ObsBatch(rows.s, rows.a, rows.s_next, rows.r, rows.d, mask)

    @jax.jit
    def grads(state, batch):
        g_total = jax.grad(lambda qp: L.loss(state.replace(qvae=qp), batch)[0])(state.qvae)
        key = jax.random.fold_in(jax.random.wrap_key_data(state.noise_key), state.step)
        obs2, mask2 = jnp.concatenate([batch.obs, batch.obs_next]), jnp.concatenate([batch.mask, batch.mask])
        g_qvae = jax.grad(lambda qp: L.qvae.loss(qp, obs2, key, mask2)[0])(state.qvae)

        def lira_loss(qp, encode):
            lb = lira.Batch(encode(qp, batch.obs), batch.a, encode(qp, batch.obs_next), batch.r, batch.d,
                            batch.mask)
            return L.lira.loss(state.lira.params, state.lira.hyper, lb)[0]

        g_no_sg = jax.grad(lira_loss)(state.qvae, lambda p, o: L.qvae.encode(p, o)[0])
        return g_total, g_qvae, g_no_sg

    g_total, g_qvae, g_no_sg = grads(state, batch)
    for a, b in zip(jax.tree.leaves(g_total), jax.tree.leaves(g_qvae)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # without the stop-gradient LiRA's losses would reach the encoder: the equality above is not vacuous
    assert sum(float(jnp.sum(jnp.abs(x))) for x in jax.tree.leaves(g_no_sg)) > 1e-3  # the path exists


def test_observe_and_planner_returns(trained):
    L, state, _, _ = trained
    obs = jnp.asarray(_episode(2, steps=3)[0])
    o = L.observe(state, obs[0], jax.random.key(3))
    assert o.z.shape == (28,) and o.disturbance.shape == (2,) and o.force_n.shape == (2,) and o.lam.shape == ()
    np.testing.assert_allclose(np.asarray(o.z), np.asarray(L.encode(state, obs[0])), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(o.force_n), 150.0 * np.asarray(o.disturbance), rtol=1e-6)
    assert float(jnp.max(jnp.abs(o.disturbance))) <= 1.0 and 0.0 < float(o.lam) < 1.0
    # returns_fn = Σ_h Σ_k r̂_k of the mean rollout (the 4 reward components summed)
    actions = jax.random.uniform(jax.random.key(4), (5, 3, 4), minval=-1, maxval=1)
    ret = jax.jit(L.returns_fn)(o.plan_params, actions)
    model_params, z = o.plan_params
    step = jax.jit(lambda s, a: mean_step(L.lira.model, model_params, s, a))
    manual = np.zeros(5)
    for i in range(5):
        s = z
        for h in range(3):
            s, r = step(s, actions[i, h])
            manual[i] += float(jnp.sum(r))
    np.testing.assert_allclose(np.asarray(ret), manual, rtol=1e-4, atol=1e-5)
    # the real-time planner of lira_jax.mpc accepts it as is (tiny sizes here)
    planner = mpc.accel_mppi(QL.mpc_config(num_candidates=16, horizon=3, iterations=2), 4)
    rt = mpc.realtime_planner(planner, L.returns_fn)
    mean, _, info, times = rt.solve_until(planner.init(), o.plan_params, jax.random.key(5), time.perf_counter() + 60)
    assert mean.shape == (3, 4) and int(info.iterations) == 2 == len(times)
    assert float(jnp.max(jnp.abs(mean))) <= 1.0


def test_checkpoint_round_trip(trained, tmp_path):
    from lira_jax.checkpoint import RunCheckpointer

    L, state, buf, history = trained
    ck = RunCheckpointer(str(tmp_path / "ck"), {"task": "quadruped-test"})
    ck.save(5, state, QL.as_group(buf), jax.random.key(7), history)
    fresh = L.init(jax.random.key(99))
    got, got_buf, key, meta = ck.restore(5, fresh, QL.as_group(L.buffer_init(512)))
    ck.close()
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(got)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    got_buf = QL.from_group(got_buf)
    assert int(got_buf.size) == STEPS and int(got_buf.pos) == STEPS
    np.testing.assert_array_equal(np.asarray(got_buf.data.s), np.asarray(buf.data.s))
    assert meta["history"][-1]["train_steps"] == 10
    z = jnp.asarray(_episode(3, steps=1)[0][0])
    np.testing.assert_array_equal(np.asarray(L.encode(got, z)), np.asarray(L.encode(state, z)))


def test_checkpoint_relative_directory(trained, tmp_path, monkeypatch):
    """A relative directory (e.g. the CLI's default --out runs/quadruped) works: orbax itself refuses one."""
    import os

    from lira_jax.checkpoint import RunCheckpointer

    L, state, buf, history = trained
    monkeypatch.chdir(tmp_path)
    ck = RunCheckpointer(os.path.join("runs", "ck"), {"task": "quadruped-test"})
    assert ck.directory == os.path.join(str(tmp_path), "runs", "ck")
    ck.save(1, state, QL.as_group(buf), jax.random.key(7), history, wait=True)  # saves are asynchronous
    assert ck.latest_episode() == 1 and os.path.isdir(tmp_path / "runs" / "ck" / "1")
    got, _, _, _ = ck.restore(1, L.init(jax.random.key(99)), QL.as_group(L.buffer_init(512)))
    ck.close()
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(got)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ------------------------------------------------------------------------------------------------
# State-dependent λ(s; ζ) on a latent-space toy
# ------------------------------------------------------------------------------------------------
def _lambda_toy(seeds, steps=1000):
    """LiRA's "proposal_state" rule (λ(s; ζ), β = 5e-3, ρ = 1.5) with the quadruped's action, disturbance and
    reward sizes on a 2-dim latent toy with two clusters of states, s_0 ≈ +2 ("off balance") and s_0 ≈ −2:

        s' = 0.8 s + 0.075 Σa + σ ε,  σ = 0.05, except σ = 1.0 when s_0 > 0 and the push has d_0 > 0,

    with the disturbance d ~ U([−1, 1]²) recorded by the toy's data collection. Knowing d makes s' far more
    predictable in the off-balance cluster (the gap ln p_w(·|d) − ln p_w(·) is large there) and not at all
    in the other one. Returns per seed (mean λ on fresh sensitive states, mean λ on insensitive ones, the
    fraction of sensitive states above the 95 % quantile of the insensitive λ), λ at the start, losses."""
    learner = lira.learner(lira.preset("proposal_state", 2, 4, 2, 4))

    def states(key, n, sign=None):
        s = 0.5 * jax.random.normal(key, (n, 2))
        side = jnp.sign(jax.random.normal(jax.random.fold_in(key, 1), (n, 1))) if sign is None else jnp.full((n, 1), sign)
        return s + jnp.concatenate([2.0 * side, jnp.zeros((n, 1))], -1)

    def batch(key, s):
        k = jax.random.split(key, 4)
        n = s.shape[0]
        a = jax.random.uniform(k[0], (n, 4), minval=-1, maxval=1)
        d = jax.random.uniform(k[1], (n, 2), minval=-1, maxval=1)
        hurts = ((s[:, :1] > 0) & (d[:, :1] > 0)).astype(s.dtype)
        s_next = (0.8 * s + 0.075 * jnp.sum(a, -1, keepdims=True)
                  + 0.05 * (1.0 + 19.0 * hurts) * jax.random.normal(k[2], s.shape))
        r = jnp.concatenate([0.1 * s, 0.2 * a[:, :2]], -1) + 0.05 * jax.random.normal(k[3], (n, 4))
        return lira.Batch(s, a, s_next, r, d, jnp.ones(n, bool))

    @jax.jit
    @jax.vmap
    def run(key):
        k_init, k_data = jax.random.split(key)
        st = learner.init(k_init)

        def body(st, k):
            k1, k2 = jax.random.split(k)
            st, m = learner.train_step(st, batch(k2, states(k1, 32)))
            return st, m["loss"]

        lam0 = learner.lambda_value(st.params, st.hyper, states(jax.random.key(5), 64))
        st, losses = jax.lax.scan(body, st, jax.random.split(k_data, steps))
        lam_s = learner.lambda_value(st.params, st.hyper, states(jax.random.key(7), 1024, 1.0))
        lam_n = learner.lambda_value(st.params, st.hyper, states(jax.random.key(7), 1024, -1.0))
        return lam0, lam_s, lam_n, losses

    lam0, lam_s, lam_n, losses = (np.asarray(x) for x in run(jax.random.split(jax.random.key(0), 8)[np.asarray(seeds)]))
    frac = [np.mean(ls > np.quantile(ln, 0.95)) for ls, ln in zip(lam_s, lam_n)]
    return lam_s.mean(1), lam_n.mean(1), np.asarray(frac), lam0, losses


@pytest.mark.slow
def test_lambda_separates_disturbance_sensitive_states():
    """λ starts at 1/2 everywhere; after 1000 minibatches of 32 it is high where the disturbance hurts the
    prediction (λ → 1 where the gap exceeds ρ: the adversary is held back there) and ≈ 0 where it cannot
    (λ → 0: the adversary may push). Measured for seeds 0–7: sensitive 0.64–0.79, insensitive 0.015–0.023,
    fraction of sensitive states above the insensitive 95 % quantile 1.00."""
    lam_s, lam_n, frac, lam0, losses = _lambda_toy((0,))
    np.testing.assert_allclose(lam0, 0.5, atol=1e-6)
    assert np.all(np.isfinite(losses))
    assert np.all(lam_s > 0.4) and np.all(lam_n < 0.1), (lam_s, lam_n)
    assert np.all(frac > 0.9), frac
