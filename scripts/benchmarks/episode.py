"""Cost of one training episode of the sweep (collection vs learning), 1 agent vs many vmapped agents.

Paper settings by default (Tail3, 500 control steps, AccelMPPI with 1024 candidates and K = 4, batch 32).
For each agent count and collection driver:
- collection: one episode after a warm-up episode (compile excluded), seconds and control steps/s;
- learning: one replay epoch over a buffer holding ``--fill`` transitions per agent, seconds and
  train steps/s (after a warm-up epoch);
- agent-episodes per second at that buffer size = agents / (collect + learn).

    python scripts/bench.py episode [--agents 1 36] [--collect host jit] [--steps 500] [--fill 10000]
                                    [--out results/bench/episode_<platform>.json]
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


def setup(agents: int, collect: str, steps: int, capacity: int, candidates: int, task: str, threads=None):
    """``(trainer, state)``: the sweep's trainer for ``agents`` agents of the paper configuration (conditions
    nominal, full, proposal in turn) with buffers of ``capacity`` rows, initialised."""
    import jax

    import envs.worm as worm
    from lira_jax import agent as agent_lib
    from lira_jax import lira, mpc, train

    env = worm.make(task, "mujoco", nthread=threads) if collect == "host" else worm.make(task, "mjx")
    conds = ["nominal", "full", "proposal"]
    cfgs = [lira.preset(conds[i % 3], env.obs_size, env.action_size, env.disturbance_size) for i in range(agents)]
    ag = agent_lib.make(cfgs[0], mpc.AccelMPPIConfig(num_candidates=candidates, unroll=True))  # the sweep's planner
    tr = train.make_trainer(ag, env, train.TrainConfig(episodes=1, episode_length=steps, buffer_capacity=capacity,
                                                        collect=collect, replay_chunk=64))
    return tr, tr.init(jax.random.split(jax.random.key(0), agents), lira.stack_hypers([c.hyper() for c in cfgs]))


def fill_buffers(st, ro, rows: int):
    """``st`` with its buffers topped up to ``rows`` rows per agent with copies of the collected episode ``ro``
    (the learning cost depends on the size alone)."""
    while int(st.buffers.size[0]) < rows:
        st = st.replace(buffers=_store_again(st.buffers, ro))
    return st


def bench(agents: int, collect: str, steps: int, fill: int, candidates: int, task: str, threads=None):
    import jax
    import numpy as np

    tr, st = setup(agents, collect, steps, max(fill, steps) + steps, candidates, task, threads)
    t0 = time.perf_counter()
    # block: the jit driver's episode is dispatched asynchronously (the host driver synchronises every step)
    st, _ = jax.block_until_ready(tr.collect(st, jax.random.split(jax.random.key(1), agents)))
    warm_collect = time.perf_counter() - t0
    t0 = time.perf_counter()
    st, ro = jax.block_until_ready(tr.collect(st, jax.random.split(jax.random.key(2), agents)))
    collect_s = time.perf_counter() - t0
    st = fill_buffers(st, ro, fill)
    t0 = time.perf_counter()
    st, m = tr.learn(st, jax.random.split(jax.random.key(3), agents))
    warm_learn = time.perf_counter() - t0
    t0 = time.perf_counter()
    st, m = tr.learn(st, jax.random.split(jax.random.key(4), agents))
    learn_s = time.perf_counter() - t0
    n_steps = float(np.mean(m["train_steps"]))
    return dict(agents=agents, collect=collect, steps=steps, buffer_rows=int(st.buffers.size[0]),
                candidates=candidates, first_collect_s=warm_collect, collect_s=collect_s,
                control_steps_per_s=steps / collect_s, policy_s=float(ro.policy_s), env_s=float(ro.env_s),
                first_learn_s=warm_learn, learn_s=learn_s,
                train_steps=n_steps, train_steps_per_s=n_steps / learn_s,
                agent_episodes_per_s=agents / (collect_s + learn_s))


def _store_again(buffers, ro):
    import jax
    import jax.numpy as jnp

    from lira_jax import buffer as buffer_lib
    from lira_jax.train import Transition

    rows = Transition(s=ro.obs[:-1], a=ro.action, s_next=ro.obs[1:], r=ro.reward[..., None], d=ro.disturbance)
    rows = jax.tree.map(lambda x: jnp.swapaxes(jnp.asarray(x, jnp.float32), 0, 1), rows)
    return jax.jit(jax.vmap(buffer_lib.add))(buffers, rows)


def _write(args, rows, dev):
    """The results so far (after every row: a timed-out process keeps its finished rows)."""
    import jax

    for r in rows:
        base = next((b for b in rows if b["collect"] == r["collect"] and b["agents"] == 1), None)
        if base:
            r["speedup_vs_1_agent"] = r["agent_episodes_per_s"] / base["agent_episodes_per_s"]
    out = args.out or f"results/bench/episode_{dev.platform}.json"
    info = dict(platform=dev.platform, device_kind=dev.device_kind, jax=jax.__version__,
                matmul_precision=args.precision, cpu_count=os.cpu_count(), planner="unrolled")
    md = [f"# One training episode ({info['device_kind']}, jax {info['jax']}, precision {args.precision})", "",
          f"{args.task}, {args.steps} control steps, {args.candidates} candidates, K = 4; learning = one epoch "
          f"over {args.fill} rows per agent in minibatches of 32.", "",
          "| driver | agents | collect s | policy s | physics s | control steps/s | learn s | train steps/s | "
          "agent-episodes/s | speed-up vs 1 |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['collect']} | {r['agents']} | {r['collect_s']:.2f} | {r['policy_s']:.2f} | {r['env_s']:.2f} | "
                  f"{r['control_steps_per_s']:.0f} | "
                  f"{r['learn_s']:.2f} | {r['train_steps_per_s']:.0f} | {r['agent_episodes_per_s']:.3f} | "
                  + (f"{r['speedup_vs_1_agent']:.1f} |" if "speedup_vs_1_agent" in r else "– (no 1-agent row) |"))
    write_results(out, dict(info=info, rows=rows), md)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[1, 36])
    ap.add_argument("--collect", nargs="+", default=["host", "jit"], choices=["host", "jit"])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--fill", type=int, default=10_000, help="buffer rows per agent for the learning timing")
    ap.add_argument("--candidates", type=int, default=1024)
    ap.add_argument("--task", default="tail3")
    ap.add_argument("--threads", type=int, default=None, help="native physics worker threads (host driver)")
    ap.add_argument("--precision", default="highest", choices=MATMUL_PRECISIONS)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import jax

    jax.config.update("jax_default_matmul_precision", args.precision)
    dev = jax.devices()[0]
    rows = []
    for collect in args.collect:
        for a in args.agents:
            r = bench(a, collect, args.steps, args.fill, args.candidates, args.task, args.threads)
            print(json.dumps(r), flush=True)
            rows.append(r)
            _write(args, rows, dev)


if __name__ == "__main__":
    main()
