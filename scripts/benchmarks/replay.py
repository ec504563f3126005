"""The training loop's learning phase (one replay epoch, ``Trainer.learn``) at several chunk sizes.

The epoch runs as compiled calls of ``--chunk`` minibatch steps each (``TrainConfig.replay_chunk``; the same
steps in the same order whatever the chunk). This times the real path: the sweep's trainer (Tail3, paper
planner), buffers of ``--fill`` rows per agent (random transitions of the worm's sizes: the cost depends on the
row count only), ``--agents`` vmapped agents of nominal / full / proposal. Per chunk size: the first epoch (compile
included), the median of ``--repeats`` epochs after it, train steps/s, the speed-up against the first size given,
and the largest parameter difference from it after one epoch from the same state.

    python scripts/bench.py replay [--agents 36] [--fill 50000] [--chunk 32 64]
                                   [--out results/bench/replay_<platform>.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax.runio import write_results  # noqa: E402
from lira_jax.sweep import MATMUL_PRECISIONS  # noqa: E402


def random_buffers(trainer, state, fill: int, seed: int = 0):
    """``state`` with every agent's buffer holding ``fill`` random transitions of the env's sizes."""
    import jax

    from lira_jax import buffer as buffer_lib
    from lira_jax.train import Transition

    env = trainer.env
    a = state.buffers.size.shape[0]
    k = jax.random.split(jax.random.key(seed), 5)
    o, u, d = env.obs_size, env.action_size, env.disturbance_size
    rows = Transition(s=jax.random.normal(k[0], (a, fill, o)), a=jax.random.uniform(k[1], (a, fill, u), minval=-1),
                      s_next=jax.random.normal(k[2], (a, fill, o)), r=jax.random.normal(k[3], (a, fill, 1)),
                      d=0.3 * jax.random.uniform(k[4], (a, fill, d), minval=-1))
    return state.replace(buffers=jax.jit(jax.vmap(buffer_lib.add))(state.buffers, rows))


def bench(agents: int, fill: int, chunks, repeats: int, task: str):
    import jax
    import numpy as np

    import envs.worm as worm
    from lira_jax import agent as agent_lib
    from lira_jax import lira, mpc, train

    env = worm.make(task, "mujoco", nthread=1)
    conds = ["nominal", "full", "proposal"]
    cfgs = [lira.preset(conds[i % 3], env.obs_size, env.action_size, env.disturbance_size) for i in range(agents)]
    ag = agent_lib.make(cfgs[0], mpc.AccelMPPIConfig(unroll=True))
    hypers = lira.stack_hypers([c.hyper() for c in cfgs])
    keys = jax.random.split(jax.random.key(1), agents)
    rows, ref = [], None
    for chunk in chunks:
        tr = train.make_trainer(ag, env, train.TrainConfig(episodes=1, episode_length=1, buffer_capacity=fill,
                                                            replay_chunk=chunk))
        st0 = random_buffers(tr, tr.init(jax.random.split(jax.random.key(0), agents), hypers), fill)
        t0 = time.perf_counter()
        st1, m = tr.learn(st0, keys)  # compile + one epoch
        first = time.perf_counter() - t0
        params = [np.asarray(x) for x in jax.tree.leaves(st1.agents.lira.params)]  # host copies, before donation
        times, st = [], st1
        for _ in range(repeats):
            t0 = time.perf_counter()
            st, m = tr.learn(st, keys)
            jax.block_until_ready(st.agents.lira.params)
            times.append(time.perf_counter() - t0)
        med = float(np.median(times))
        n = float(np.mean(m["train_steps"]))
        if ref is None:
            ref = params
        diff = max(float(np.max(np.abs(x - y))) for x, y in zip(params, ref))
        r = dict(agents=agents, fill=fill, chunk=chunk, first_epoch_s=first, learn_s=med,
                 train_steps=n, train_steps_per_s=n / med, max_param_diff_vs_first=diff,
                 finite=bool(all(np.all(np.isfinite(x)) for x in params)))
        rows.append(r)
        print(json.dumps(r), flush=True)
    for r in rows:
        r["speedup_vs_first"] = rows[0]["learn_s"] / r["learn_s"]
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=36)
    ap.add_argument("--fill", type=int, default=50_000, help="buffer rows per agent (paper: up to 100,000)")
    ap.add_argument("--chunk", type=int, nargs="+", default=[32, 64],
                    help="minibatches per compiled call (paper preset: 64); several compare")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--task", default="tail3")
    ap.add_argument("--precision", default="highest", choices=MATMUL_PRECISIONS)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    for name in ("agents", "fill", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} {getattr(args, name)}: must be an integer >= 1")
    if min(args.chunk) < 1:
        ap.error(f"--chunk {args.chunk}: every size must be an integer >= 1")
    import jax

    jax.config.update("jax_default_matmul_precision", args.precision)
    dev = jax.devices()[0]
    rows = bench(args.agents, args.fill, args.chunk, args.repeats, args.task)
    info = dict(platform=dev.platform, device_kind=dev.device_kind, jax=jax.__version__,
                matmul_precision=args.precision, cpu_count=os.cpu_count(), task=args.task)
    out = args.out or f"results/bench/replay_{dev.platform}.json"
    md = [f"# One replay epoch by chunk size ({info['device_kind']}, jax {info['jax']}, precision "
          f"{args.precision})", "",
          f"{args.task}, {args.agents} agents, {args.fill} rows per agent, minibatches of 32; median of "
          f"{args.repeats} epochs after the first (compile).", "",
          "| chunk | first epoch s | epoch s | train steps/s | speed-up vs chunk "
          f"{rows[0]['chunk']} | max param diff vs it |", "|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['chunk']} | {r['first_epoch_s']:.1f} | {r['learn_s']:.3f} | {r['train_steps_per_s']:.0f} | "
                  f"{r['speedup_vs_first']:.2f} | {r['max_param_diff_vs_first']:.2g} |")
    write_results(out, dict(info=info, rows=rows), md)


if __name__ == "__main__":
    main()
