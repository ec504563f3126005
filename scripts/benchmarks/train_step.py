"""Throughput of LiRA's train_step (Alg. 1 learning body) for 1 agent and for many vmapped agents.

Tail3 sizes (obs 26, action 4, disturbance 3, reward 1), batch 32, the proposal condition; the
36-agent case mixes nominal / full / proposal hypers (one compiled program, as in the sweep).
Steps run inside ``lax.scan`` (how the training loop replays the buffer), timed after compile.

    python scripts/bench.py train_step [--agents 1 36] [--steps 2000] [--out results/bench/train_step_cpu.json]

Writes JSON and a Markdown table next to it.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from lira_jax import lira  # noqa: E402
from lira_jax.runio import write_results  # noqa: E402
from lira_jax.sweep import MATMUL_PRECISIONS  # noqa: E402

OBS, ACT, DIST = 26, 4, 3


def make_batches(key, steps, agents, n=32):
    k = jax.random.split(key, 5)
    shape = (steps, agents, n)
    return lira.Batch(
        s=jax.random.normal(k[0], shape + (OBS,)),
        a=jax.random.uniform(k[1], shape + (ACT,), minval=-1, maxval=1),
        s_next=jax.random.normal(k[2], shape + (OBS,)),
        r=jax.random.normal(k[3], shape + (1,)),
        d=0.3 * jax.random.uniform(k[4], shape + (DIST,), minval=-1, maxval=1),
        mask=jnp.ones(shape, bool))


def bench(agents: int, steps: int, repeats: int, unroll: int = 1):
    L = lira.learner(lira.preset("proposal", OBS, ACT, DIST))
    conds = ["nominal", "full", "proposal"]
    hyper = lira.stack_hypers([lira.preset(conds[i % 3], OBS, ACT, DIST).hyper() for i in range(agents)])
    states = jax.jit(jax.vmap(L.init))(jax.random.split(jax.random.key(0), agents), hyper)
    batches = make_batches(jax.random.key(1), steps, agents)

    @jax.jit
    def run(states, batches):
        def body(st, b):
            st, m = jax.vmap(L.train_step)(st, b)
            return st, m["loss"]
        return jax.lax.scan(body, states, batches, unroll=unroll)

    t0 = time.perf_counter()
    out = jax.block_until_ready(run(states, batches))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(run(out[0], batches))
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return dict(agents=agents, unroll=unroll, steps=steps, repeats=repeats, compile_plus_first_s=compile_s,
                seconds_median=med, train_steps_per_s=steps / med,
                agent_steps_per_s=steps * agents / med, ms_per_step=1e3 * med / steps,
                finite=bool(jnp.all(jnp.isfinite(out[1]))))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[1, 36])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--unroll", type=int, nargs="+", default=[1],
                    help="lax.scan unroll factors to compare (the training loop's replay uses 1)")
    ap.add_argument("--precision", default="highest", choices=MATMUL_PRECISIONS)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    jax.config.update("jax_default_matmul_precision", args.precision)
    dev = jax.devices()[0]
    info = dict(platform=dev.platform, device_kind=dev.device_kind, jax=jax.__version__,
                matmul_precision=args.precision, host=platform.node(), cpu_count=os.cpu_count())
    rows = []
    for u in args.unroll:
        for a in args.agents:
            r = bench(a, args.steps, args.repeats, u)
            print(json.dumps(r))
            rows.append(r)
    for r in rows:
        base = next((b for b in rows if b["agents"] == 1 and b["unroll"] == r["unroll"]), None)
        if base:
            r["speedup_agent_steps_vs_1"] = r["agent_steps_per_s"] / base["agent_steps_per_s"]
    result = dict(info=info, rows=rows)
    out = args.out or f"results/bench/train_step_{dev.platform}.json"
    md = [f"# train_step throughput ({info['device_kind']}, {info['platform']}, jax {info['jax']}, "
          f"matmul precision {args.precision})", "",
          "Tail3 sizes (obs 26, action 4, disturbance 3), batch 32, steps inside lax.scan, median of "
          f"{args.repeats} runs of {args.steps} steps after compile.", "",
          "| agents | scan unroll | train steps/s | agent-steps/s | ms/step | speed-up (agent-steps) vs 1 |",
          "|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['agents']} | {r['unroll']} | {r['train_steps_per_s']:.0f} | {r['agent_steps_per_s']:.0f} | "
                  f"{r['ms_per_step']:.3f} | {r.get('speedup_agent_steps_vs_1', float('nan')):.1f} |")
    write_results(out, result, md)


if __name__ == "__main__":
    main()
