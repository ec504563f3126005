"""Does the KL term pull LiRA's adversary back to the prior when λ = 1, and does replaying old disturbances
slow that pull? (experiments/NOTES.md: the paper-scale Proposal run's adversary stalls at ≈ 3× the prior's
scale while λ = 1.000.)

With λ = 1 the adversary gets no adversarial gradient (ℓ^a has weight 0 in eq:mmb's per-sample loss); its only
gradient is β × the Monte-Carlo KL ln ϖ(d̂|s;φ) − ln ϖ(d̂) of Alg. 1 through HRG (eq:hrg), evaluated on the
minibatch's stored d. This script trains the real learner (``lira.learner``, Proposal with ``lam=1.0``, AdaTerm,
Tail3 sizes) from its initial adversary (uniform on the box, standard deviation ≈ 0.58, as in episode 1 of the
sweep) in "episodes": each appends 500 disturbances drawn from the current adversary to a buffer, then

* ``replay``: replays the whole buffer once in minibatches of 32 (what the training loop does: old, wider
  disturbances stay in the buffer);
* ``fresh``: takes the same number of steps, every minibatch's d drawn from the current adversary.

States, next states and rewards are random (they only feed the world model, which λ = 1 keeps apart from the
adversary). After every episode it samples 4000 d from the current adversary and reports the standard deviation,
the robust scale 1.4826 × median |d| and the fraction of |d| > 0.5 (the prior's σ0 = 0.067; d_max = 1).

    python experiments/adversary_pull/adversary_pull_check.py [--episodes 30] [--seeds 2]
        [--out experiments/adversary_pull/results/adversary_pull_cpu.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax.runio import write_results  # noqa: E402

OBS, ACT, DIST = 26, 4, 3
ROWS_PER_EPISODE = 500
BATCH = 32


def run(mode: str, seed: int, episodes: int):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from lira_jax import lira

    cfg = lira.preset("proposal", OBS, ACT, DIST, lam=1.0)
    L = lira.learner(cfg)
    key = jax.random.key(seed)
    key, k0 = jax.random.split(key)
    state = L.init(k0)

    def batch_of(key, d):
        k = jax.random.split(key, 4)
        n = d.shape[0]
        return lira.Batch(s=jax.random.normal(k[0], (n, OBS)), a=jax.random.uniform(k[1], (n, ACT), minval=-1),
                          s_next=jax.random.normal(k[2], (n, OBS)), r=jax.random.normal(k[3], (n, 1)), d=d,
                          mask=jnp.ones(n, bool))

    def sample(params, key, n):
        ks, kd = jax.random.split(key)
        s = jax.random.normal(ks, (n, OBS))
        return jax.vmap(lambda si, ki: L.disturb(params, state.hyper, si, ki))(s, jax.random.split(kd, n))

    sample = jax.jit(sample, static_argnums=2)

    @jax.jit
    def step_replay(state, key, d):
        return L.train_step(state, batch_of(key, d))

    @jax.jit
    def step_fresh(state, key):
        kd, kb = jax.random.split(key)
        d = sample(state.params, kd, BATCH)
        return L.train_step(state, batch_of(kb, d))

    buffer = np.zeros((0, DIST), np.float32)
    rows = []
    for ep in range(1, episodes + 1):
        key, k_collect, k_perm, k_eval = jax.random.split(key, 4)
        buffer = np.concatenate([buffer, np.asarray(sample(state.params, k_collect, ROWS_PER_EPISODE))])
        perm = np.asarray(jax.random.permutation(k_perm, buffer.shape[0]))
        n_steps = -(-buffer.shape[0] // BATCH)
        kl = []
        for i in range(n_steps):
            key, k = jax.random.split(key)
            if mode == "replay":
                idx = perm[i * BATCH:(i + 1) * BATCH]
                state, m = step_replay(state, k, jnp.asarray(buffer[idx]))
            else:
                state, m = step_fresh(state, k)
            kl.append(float(m["kl"]))
        d = np.asarray(sample(state.params, k_eval, 4000))
        rows.append(dict(mode=mode, seed=seed, episode=ep, train_steps=n_steps, std=float(d.std()),
                         robust=float(1.4826 * np.median(np.abs(d))), frac_over_half=float(np.mean(np.abs(d) > 0.5)),
                         kl_mean=float(np.mean(kl))))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--out", default="experiments/adversary_pull/results/adversary_pull_cpu.json")
    args = ap.parse_args()
    import jax
    import numpy as np

    jax.config.update("jax_default_matmul_precision", "highest")
    t0 = time.perf_counter()
    rows = []
    for mode in ("replay", "fresh"):
        for seed in range(args.seeds):
            rows += run(mode, seed, args.episodes)
            print(json.dumps(rows[-1]), flush=True)
    info = dict(platform=jax.devices()[0].platform, jax=jax.__version__, episodes=args.episodes, seeds=args.seeds,
                rows_per_episode=ROWS_PER_EPISODE, batch=BATCH, wall_s=time.perf_counter() - t0)
    show = sorted({1, 2, 5, 10, 20, args.episodes} & set(range(1, args.episodes + 1)))
    md = ["# The adversary's pull back to the prior at λ = 1 (`experiments/adversary_pull/adversary_pull_check.py`)", "",
          f"Proposal with λ fixed at 1, AdaTerm, {args.seeds} seeds, {ROWS_PER_EPISODE} disturbances per episode "
          f"from the current adversary; `replay` replays the whole buffer once per episode (the training loop), "
          f"`fresh` takes as many steps on disturbances drawn from the current adversary. Scale of 4000 fresh "
          f"samples after each episode, mean over seeds: standard deviation / 1.4826 × median |d| / fraction "
          f"|d| > 0.5. Prior σ0 = 0.067, d_max = 1. {info['platform']}, {info['wall_s']:.0f} s.", "",
          "| mode | " + " | ".join(f"episode {e}" for e in show) + " | KL (last episode) |",
          "|---|" + "---|" * (len(show) + 1)]
    for mode in ("replay", "fresh"):
        cells = []
        for e in show:
            rr = [r for r in rows if r["mode"] == mode and r["episode"] == e]
            cells.append(f"{np.mean([r['std'] for r in rr]):.3f} / {np.mean([r['robust'] for r in rr]):.3f} / "
                         f"{np.mean([r['frac_over_half'] for r in rr]):.3f}")
        last = [r["kl_mean"] for r in rows if r["mode"] == mode and r["episode"] == args.episodes]
        md.append(f"| {mode} | " + " | ".join(cells) + f" | {np.mean(last):.2f} |")
    write_results(args.out, dict(info=info, rows=rows), md)


if __name__ == "__main__":
    main()
