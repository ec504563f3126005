"""Compile time, optimized-HLO size and speed of LiRA's train step with guarded_update's predicates computed
once (``lira._unfused``, the library's program) and as before 20a66ad (the predicate's chain inlined into every
leaf's ``where``, which XLA duplicated per leaf), side by side in one run.

Tail3 sizes (obs 26, action 4, disturbance 3), batch 32, the proposal learner; ``--agents`` vmapped agents with
the nominal / full / proposal hypers, ``--steps`` train steps inside ``lax.scan`` (the replay's form). Each variant is
compiled and timed ``--rounds`` times in alternation (A B A B ...); the table gives medians, and the largest
difference between the variants' states after the same steps from the same state (float rounding only).

    python experiments/guard_fusion/bench_guard_fusion.py [--agents 1 36] [--steps 200] [--rounds 2]
        [--out experiments/guard_fusion/results/bench_guard_fusion_cpu.json]
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "scripts", "benchmarks"))  # train_step.py: the train step's benchmark batches
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from train_step import ACT, DIST, OBS, make_batches  # noqa: E402

from lira_jax import lira  # noqa: E402
from lira_jax.runio import write_results  # noqa: E402

VARIANTS = {"once": lira._unfused, "per-leaf (before 20a66ad)": lambda pred: pred}


def one(agents: int, steps: int, variant: str) -> dict:
    lira._unfused = VARIANTS[variant]  # read when guarded_update is traced
    try:
        L = lira.learner(lira.preset("proposal", OBS, ACT, DIST))
        conds = ["nominal", "full", "proposal"]
        hyper = lira.stack_hypers([lira.preset(conds[i % 3], OBS, ACT, DIST).hyper() for i in range(agents)])
        states = jax.jit(jax.vmap(L.init))(jax.random.split(jax.random.key(0), agents), hyper)
        batches = make_batches(jax.random.key(1), steps, agents)

        def run(states, batches):
            def body(st, b):
                st, m = jax.vmap(L.train_step)(st, b)
                return st, m["loss"]
            return jax.lax.scan(body, states, batches)

        t0 = time.perf_counter()
        lowered = jax.jit(run).lower(states, batches)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        ops = sum(1 for line in compiled.as_text().splitlines() if re.match(r"\s+(ROOT )?%\S+ = ", line))
        out = jax.block_until_ready(compiled(states, batches))  # warm-up; its state is compared between variants
        final = [np.asarray(x) for x in jax.tree.leaves(out[0]) if jnp.issubdtype(x.dtype, jnp.inexact)]
        t3 = time.perf_counter()
        out = jax.block_until_ready(compiled(out[0], batches))
        t4 = time.perf_counter()
    finally:
        lira._unfused = VARIANTS["once"]
    return dict(agents=agents, variant=variant, lower_s=t1 - t0, compile_s=t2 - t1, hlo_ops=ops,
                ms_per_step=1e3 * (t4 - t3) / steps, finite=bool(jnp.all(jnp.isfinite(out[1])))), final


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[1, 36])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    jax.config.update("jax_default_matmul_precision", "highest")
    jax.config.update("jax_enable_compilation_cache", False)  # every round compiles (JAX_COMPILATION_CACHE_DIR ignored)
    dev = jax.devices()[0]
    info = dict(platform=dev.platform, device_kind=dev.device_kind, jax=jax.__version__, host=platform.node(),
                cpu_count=os.cpu_count(), steps=args.steps, rounds=args.rounds)
    runs = []
    for a in args.agents:
        for _ in range(args.rounds):
            finals = []
            for v in VARIANTS:
                r, final = one(a, args.steps, v)
                finals.append(final)
                runs.append(r)
            # the same steps from the same state: the same values up to float rounding
            runs[-1]["max_abs_state_diff_vs_once"] = max(float(np.max(np.abs(x.astype(np.float64) - y)))
                                                         for x, y in zip(*finals))
            print(runs[-2], runs[-1], sep="\n", flush=True)
    rows = []
    for a in args.agents:
        for v in VARIANTS:
            rs = [r for r in runs if r["agents"] == a and r["variant"] == v]
            rows.append(dict(agents=a, variant=v, hlo_ops=rs[0]["hlo_ops"],
                             compile_s=float(np.median([r["compile_s"] for r in rs])),
                             ms_per_step=float(np.median([r["ms_per_step"] for r in rs])),
                             finite=all(r["finite"] for r in rs),
                             max_abs_state_diff=max(r.get("max_abs_state_diff_vs_once", 0.0) for r in rs)))
    md = [f"# guarded_update's predicates computed once vs per leaf ({info['device_kind']}, {info['platform']}, "
          f"jax {info['jax']}, {info['cpu_count']} CPU cores)", "",
          f"Tail3 sizes, batch 32, the proposal learner, {args.steps} train steps in lax.scan; medians of "
          f"{args.rounds} alternating rounds (experiments/guard_fusion/bench_guard_fusion.py).", "",
          "| agents | predicates | optimized HLO ops | compile s | ms / train step | compile ratio | speed ratio | "
          "max abs state difference |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        base = next(b for b in rows if b["agents"] == r["agents"] and b["variant"] != "once")
        md.append(f"| {r['agents']} | {r['variant']} | {r['hlo_ops']:,} | {r['compile_s']:.1f} | "
                  f"{r['ms_per_step']:.2f} | {base['compile_s'] / r['compile_s']:.2f} | "
                  f"{base['ms_per_step'] / r['ms_per_step']:.2f} | {r['max_abs_state_diff']:.1e} |")
    write_results(args.out or f"experiments/guard_fusion/results/bench_guard_fusion_{dev.platform}.json",
                  dict(info=info, rows=rows, runs=runs), md)


if __name__ == "__main__":
    main()
