"""A synthetic problem with a known disturbance strength, for checking the learning rule's λ dynamics.

Linear dynamics s' = 0.8 s + 0.3 a·1 + c W d + σ_n ε, r = 0.1 Σ s + 0.2 a + σ_n ε', with s ~ N(0, I),
a ~ U(−1, 1), and d drawn from the learner's own adversary at every step (Alg. 1's data collection
collapsed to one transition per step). The coupling c sets how much the disturbance can change s':

- c large: knowing d makes s' much more predictable, so the light-robust gap
  ln p_w(·|d) − ln p_w(·) exceeds ρ → λ should rise toward 1 and the gap settle near ρ;
- c = 0: d cannot matter, the gap stays below ρ → λ should fall toward 0.

``run`` trains one or several learners (vmapped over couplings and seeds) and returns the per-step
metrics (the tests of the learning rule use it).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from lira_jax import lira


def make_learner(obs_dim: int = 4, condition: str = "proposal", **overrides) -> lira.Learner:
    return lira.learner(lira.preset(condition, obs_dim, 1, 2, **overrides))


def run(learner: lira.Learner, couplings, steps: int, seed: int = 0, noise: float = 0.02,
        batch_size: int = 32):
    """Train one learner per coupling for ``steps`` steps; metrics [len(couplings), steps] (+ "dscale")."""
    cfg = learner.config
    w = jax.random.normal(jax.random.key(42), (cfg.obs_dim, cfg.disturbance_dim))

    def generate(key, state, c):
        k = jax.random.split(key, 5)
        s = jax.random.normal(k[0], (batch_size, cfg.obs_dim))
        a = jax.random.uniform(k[1], (batch_size, cfg.action_dim), minval=-1, maxval=1)
        d = learner.disturb(state.params, state.hyper, s, k[2])
        s_next = (0.8 * s + 0.3 * jnp.sum(a, -1, keepdims=True) + c * d @ w.T
                  + noise * jax.random.normal(k[3], s.shape))
        r = (0.1 * jnp.sum(s, -1, keepdims=True) + 0.2 * a[:, :1]
             + noise * jax.random.normal(k[4], (batch_size, cfg.reward_dim)))
        return lira.Batch(s, a, s_next, r, d, jnp.ones(batch_size, bool))

    def one(key, c):
        k_init, k_data = jax.random.split(key)
        state = learner.init(k_init)

        def body(st, k):
            batch = generate(k, st, c)
            st, m = learner.train_step(st, batch)
            m["dscale"] = jnp.std(batch.d)
            return st, m

        return jax.lax.scan(body, state, jax.random.split(k_data, steps))[1]

    couplings = jnp.asarray(couplings, jnp.float32)
    keys = jax.random.split(jax.random.key(seed), couplings.shape[0])
    return jax.jit(jax.vmap(one))(keys, couplings)


def first_step(values, predicate, window: int = 200):
    """First step at which the running mean (over ``window`` steps) satisfies ``predicate``; −1 if never."""
    import numpy as np

    v = np.asarray(values, np.float64)
    if v.size < window:
        return -1
    run_mean = np.convolve(v, np.ones(window) / window, mode="valid")
    hits = np.nonzero(predicate(run_mean))[0]
    return int(hits[0] + window - 1) if hits.size else -1
