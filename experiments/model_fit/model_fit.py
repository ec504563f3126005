"""How well the world model fits the worm's dynamics offline, with and without input/output normalization.

Collects smooth random-action transitions (a_t = clip(0.7 a_{t-1} + 0.5 ε), nominal disturbance) with
native MuJoCo, then trains the disturbance-marginalized model (the Nominal condition's train_step, λ = 1)
with AdaTerm on uniformly sampled minibatches of 32, and reports on held-out transitions the 1-step
relative MSE of s' (per dimension, divided by its variance), the correlation of the predicted and the
true reward, and ℓ^m. This is the measurement behind the normalization deviation (docs/deviations.md).

    python experiments/model_fit/model_fit.py [--task tail3] [--steps 20000]
        [--out experiments/model_fit/results/model_fit.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


def collect(task, worms=40, steps=500, seed=0):
    import jax

    import envs.worm as worm

    env = worm.make(task, "mujoco")
    rng = np.random.default_rng(seed)
    s = env.reset_batch(jax.random.key(seed + 1), worms)
    a = np.zeros((worms, env.action_size))
    out = {k: [] for k in ("s", "a", "r", "s_next")}
    for _ in range(steps):
        a = np.clip(0.7 * a + 0.5 * rng.standard_normal(a.shape), -1, 1)
        d = np.clip(0.2 / 3 * rng.standard_normal((worms, env.disturbance_size)), -0.2, 0.2)
        o = s.obs.copy()
        s = env.step_batch(s, a, d)
        out["s"].append(o), out["a"].append(a.copy()), out["r"].append(s.reward[:, None]), out["s_next"].append(s.obs.copy())
    return env, {k: np.concatenate(v).astype(np.float32) for k, v in out.items()}


def fit(env, data, normalize: bool, steps: int, seed=0, report_every=5000):
    import jax
    import jax.numpy as jnp

    import envs.worm as worm
    from lira_jax import lira
    from lira_jax import model as M

    over = worm.normalization(env.task) if normalize else {}
    L = lira.learner(lira.preset("nominal", env.obs_size, env.action_size, env.disturbance_size, **over))
    rng = np.random.default_rng(seed)
    n = len(data["s"])
    perm = rng.permutation(n)
    tr, te = perm[: int(0.9 * n)], perm[int(0.9 * n):]
    dev = {k: jnp.asarray(v[tr]) for k, v in data.items()}
    zeros_d = jnp.zeros((32, env.disturbance_size))
    state = L.init(jax.random.key(seed))

    @jax.jit
    def run(state, idx):
        def body(st, b):
            batch = lira.Batch(dev["s"][b], dev["a"][b], dev["s_next"][b], dev["r"][b], zeros_d, jnp.ones(32, bool))
            st, m = L.train_step(st, batch)
            return st, m["l_m"]
        return jax.lax.scan(body, state, idx)

    idx = rng.integers(0, len(tr), (steps, 32))
    rows = []
    t0 = time.perf_counter()
    for start in range(0, steps, report_every):
        state, lm = run(state, jnp.asarray(idx[start:start + report_every]))
        s_pred, r_pred = M.mean_step(L.model, state.params["model"], jnp.asarray(data["s"][te]),
                                     jnp.asarray(data["a"][te]))
        rel = np.asarray(jnp.mean((s_pred - data["s_next"][te]) ** 2, 0)) / np.var(data["s_next"][te], 0)
        corr = float(np.corrcoef(np.asarray(r_pred)[:, 0], data["r"][te, 0])[0, 1])
        rows.append(dict(step=start + report_every, l_m=float(np.mean(lm[-500:])), state_rel_mse=float(rel.mean()),
                         reward_corr=corr, seconds=time.perf_counter() - t0))
        print(("normalized" if normalize else "raw"), json.dumps(rows[-1]), flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="tail3")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--out", default="experiments/model_fit/results/model_fit.json")
    args = ap.parse_args()
    import jax

    env, data = collect(args.task)
    res = {"task": args.task, "transitions": int(len(data["s"])), "train_steps": args.steps,
           "device": jax.devices()[0].device_kind,
           "raw": fit(env, data, False, args.steps), "normalized": fit(env, data, True, args.steps)}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
