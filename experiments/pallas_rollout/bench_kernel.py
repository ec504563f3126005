"""The planner's returns function alone: the XLA mean rollout vs the fused Pallas kernel (``kernels.py``).

Tail3 model sizes with the sweep's normalization, ``--agents`` agents (vmapped) × ``--candidates`` kept
candidates × H = 12 steps (one planner iteration's rollout); median / p99 µs per call after compile, and the
largest relative difference of the returns from the XLA rollout, for every ``--blocks`` × ``--warps``.

    python experiments/pallas_rollout/bench_kernel.py [--agents 36] [--candidates 256] [--blocks 16 32 64 128]
        [--warps 4 8] [--interpret] [--out experiments/pallas_rollout/results/bench_kernel_<platform>.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))
sys.path.insert(0, HERE)  # kernels.py
from lira_jax.runio import write_results  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=36)
    ap.add_argument("--candidates", type=int, default=256)
    ap.add_argument("--blocks", type=int, nargs="+", default=[16, 32, 64, 128])
    ap.add_argument("--warps", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--precisions", nargs="+", default=["highest"],
                    help="the kernel's dot precisions (kernels.PRECISIONS); the XLA reference is always highest")
    ap.add_argument("--forms", nargs="+", default=["fori"], choices=["fori", "unrolled"],
                    help="the kernel's H steps as one fori_loop body (the default) or straight-line")
    ap.add_argument("--interpret", action="store_true", help="the Pallas interpreter (CPU check of the script)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np

    import envs.worm as worm
    import kernels
    from lira_jax import lira
    from lira_jax.model import mean_rollout_return

    jax.config.update("jax_default_matmul_precision", "highest")
    dev = jax.devices()[0]
    env = worm.make("tail3", "mujoco")
    cfg = lira.preset("proposal", env.obs_size, env.action_size, env.disturbance_size, **worm.normalization("tail3"))
    learner = lira.learner(cfg)
    keys = jax.random.split(jax.random.key(0), args.agents)
    params = jax.vmap(learner.init)(keys).params["model"]
    leaves, tdef = jax.tree.flatten(params)
    ks = jax.random.split(jax.random.key(1), len(leaves))
    params = jax.tree.unflatten(tdef, [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, ks)])
    model = learner.model
    s0 = jnp.asarray(np.asarray(env.reset_batch(jax.random.key(2), args.agents).obs), jnp.float32)
    acts = jax.random.uniform(jax.random.key(3), (args.agents, args.candidates, 12, env.action_size), minval=-1,
                              maxval=1)

    def timed(fn):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(params, s0, acts))
        timed.compile_s = time.perf_counter() - t0
        ts = []
        for _ in range(args.calls):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(params, s0, acts))
            ts.append(time.perf_counter() - t0)
        return out, float(np.median(ts) * 1e6), float(np.percentile(ts, 99) * 1e6)

    ref, med, p99 = timed(jax.jit(jax.vmap(lambda p, s, a: mean_rollout_return(model, p, s, a, unroll=True))))
    rows = [{"rollout": "xla", "precision": "highest", "form": "unrolled", "block": None, "warps": None,
             "first_call_s": timed.compile_s, "median_us": med, "p99_us": p99, "max_rel_diff": 0.0}]
    print(json.dumps(rows[-1]), flush=True)
    scale = float(jnp.max(jnp.abs(ref)))
    for prec in args.precisions:
        for form in args.forms:
            for b in args.blocks:
                for w in ([None] if args.interpret else args.warps):
                    fn = jax.jit(jax.vmap(lambda p, s, a, b=b, w=w, prec=prec, form=form: kernels.mean_rollout_return(
                        model, p, s, a, block=b, num_warps=w, interpret=args.interpret, precision=prec,
                        loop=form == "fori")))
                    try:
                        out, med, p99 = timed(fn)
                        diff = float(jnp.max(jnp.abs(out - ref))) / scale
                    except Exception as e:  # a block/warps combination Triton cannot compile
                        print(f"{prec} {form} block {b} warps {w}: {type(e).__name__}: {str(e)[:300]}", flush=True)
                        continue
                    rows.append({"rollout": "pallas", "precision": prec, "form": form, "block": b, "warps": w,
                                 "first_call_s": timed.compile_s, "median_us": med, "p99_us": p99,
                                 "max_rel_diff": diff})
                    print(json.dumps(rows[-1]), flush=True)
    out = args.out or f"experiments/pallas_rollout/results/bench_kernel_{dev.platform}.json"
    info = {"platform": dev.platform, "device_kind": dev.device_kind, "jax": jax.__version__, "agents": args.agents,
            "candidates": args.candidates, "interpret": args.interpret}
    md = [f"# The planner's returns function ({info['device_kind']}, jax {info['jax']})", "",
          f"{args.agents} agents × {args.candidates} candidates × H = 12 (one planner iteration's rollout), full "
          "float32 XLA reference; max rel diff = largest |returns − XLA returns| / max |XLA returns|; first call = "
          "compile + one call.", "",
          "| rollout | precision | form | block | warps | first call s | median µs | p99 µs | max rel diff |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['rollout']} | {r['precision']} | {r['form']} | {r['block'] or '-'} | {r['warps'] or '-'} | "
                  f"{r['first_call_s']:.1f} | {r['median_us']:.0f} | {r['p99_us']:.0f} | {r['max_rel_diff']:.2g} |")
    write_results(out, {"info": info, "rows": rows}, md)


if __name__ == "__main__":
    main()
