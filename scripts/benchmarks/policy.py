"""Cost of one control step of the training policy (what the host driver pays per step), by part.

The sweep's paper configuration (Tail3, normalised networks, nominal/full/proposal × 12 = 36 agents, 1024
candidates, K = 4, H = 12); each case is timed as the host driver calls it: observation to the device, the
jitted step, action and disturbance back (``jax.device_get``), median over ``--calls`` after compile.

Cases: ``act`` (plan + exploration + adversary sample, the driver's step), ``plan`` (AccelMPPI alone),
``disturb`` (the adversary's d ~ ϖ(d|s) alone), each with the planner's loops as XLA loops and unrolled
(``AccelMPPIConfig.unroll``); the largest difference of the unrolled and looped actions is printed.

    python scripts/bench.py policy [--agents 1 36] [--calls 200] [--out results/bench/policy_<platform>.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax.runio import write_results  # noqa: E402


def build(agents: int, unroll: bool, candidates: int):
    import jax

    import envs.worm as worm
    from lira_jax import agent as agent_lib
    from lira_jax import lira, mpc, rollout

    env = worm.make("tail3", "mujoco")
    ov = worm.normalization("tail3")
    conds = ["nominal", "full", "proposal"]
    cfgs = [lira.preset(conds[i % 3], env.obs_size, env.action_size, env.disturbance_size, **ov)
            for i in range(agents)]
    ag = agent_lib.make(cfgs[0], mpc.AccelMPPIConfig(num_candidates=candidates, unroll=unroll))
    keys = jax.random.split(jax.random.key(0), agents)
    hyper = lira.stack_hypers([c.hyper() for c in cfgs])
    state = jax.jit(jax.vmap(ag.init))(keys, hyper)
    return env, ag, state, rollout


def time_case(fn, args_fn, calls):
    import jax
    import numpy as np

    out = jax.device_get(fn(*args_fn(0)))
    for t in range(3):
        jax.device_get(fn(*args_fn(t)))
    ts = []
    for t in range(calls):
        t0 = time.perf_counter()
        out = jax.device_get(fn(*args_fn(t)))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3), float(np.percentile(ts, 99) * 1e3), out


def bench(agents: int, calls: int, candidates: int, loops=(False, True), cases=("act", "plan", "disturb")):
    import functools

    import jax
    import jax.numpy as jnp
    import numpy as np

    rows, actions = [], {}
    for unroll in loops:
        env, ag, state, rollout = build(agents, unroll, candidates)
        params, hyper, planner = state.lira.params, state.lira.hyper, state.planner
        obs = np.asarray(env.reset_batch(jax.random.key(1), agents).obs, np.float32)
        policy = rollout.train_policy(ag, True)
        key = jax.random.split(jax.random.key(2), agents)

        act = jax.jit(lambda p, h, pl, o, t: policy(p, h, pl, o, key, t)[1:])

        def plan_one(p, h, pl, o, k):
            from lira_jax.model import mean_rollout_return
            fn = functools.partial(mean_rollout_return, ag.learner.model, p["model"], o, unroll=unroll)
            return ag.planner.solve(pl, fn, k)[0][0]

        plan = jax.jit(lambda p, h, pl, o, t: jax.vmap(plan_one)(
            p, h, pl, o, jax.random.split(jax.random.fold_in(key[0], t), agents)))
        disturb = jax.jit(lambda p, h, pl, o, t: jax.vmap(ag.learner.disturb)(
            p, h, o, jax.random.split(jax.random.fold_in(key[0], t), agents)))
        fns = {"act": act, "plan": plan}
        if not unroll or len(loops) == 1:
            fns["disturb"] = disturb
        for name, fn in fns.items():
            if name not in cases:
                continue
            med, p99, out = time_case(fn, lambda t: (params, hyper, planner, jnp.asarray(obs), t), calls)
            rows.append(dict(agents=agents, case=name, unroll=unroll, median_ms=med, p99_ms=p99))
            print(json.dumps(rows[-1]), flush=True)
            if name == "act":
                actions[unroll] = np.asarray(out[0])
    diff = float(np.max(np.abs(actions[True] - actions[False]))) if len(actions) == 2 else float("nan")
    print(f"agents {agents}: max |action(unrolled) - action(looped)| = {diff:.3g}", flush=True)
    return rows, diff, actions


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[1, 36])
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--candidates", type=int, default=1024)
    ap.add_argument("--precision", default="highest",
                    help="jax_default_matmul_precision: default, high, highest, or a dot algorithm preset such as "
                         "TF32_TF32_F32_X3 (GPU)")
    ap.add_argument("--loops", default="both", choices=["both", "looped", "unrolled"])
    ap.add_argument("--cases", default="act,plan,disturb")
    ap.add_argument("--save-actions", default=None, help="write the executed actions (npz) to compare precisions")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    loops = {"both": (False, True), "looped": (False,), "unrolled": (True,)}[args.loops]
    cases = tuple(args.cases.split(","))
    if not set(cases) <= {"act", "plan", "disturb"}:
        ap.error(f"--cases {args.cases}: allowed act, plan, disturb")
    import jax

    jax.config.update("jax_default_matmul_precision", args.precision)
    dev = jax.devices()[0]
    rows, diffs, saved = [], {}, {}
    for a in args.agents:
        r, d, acts = bench(a, args.calls, args.candidates, loops, cases)
        rows += r
        diffs[a] = d
        saved.update({f"agents{a}_{'unrolled' if u else 'looped'}": x for u, x in acts.items()})
    if args.save_actions:
        import numpy as np
        os.makedirs(os.path.dirname(args.save_actions) or ".", exist_ok=True)
        np.savez(args.save_actions, **saved)
    out = args.out or f"results/bench/policy_{dev.platform}.json"
    info = dict(platform=dev.platform, device_kind=dev.device_kind, jax=jax.__version__,
                matmul_precision=args.precision, candidates=args.candidates, calls=args.calls)
    md = [f"# One control step of the training policy ({info['device_kind']}, jax {info['jax']}, precision "
          f"{args.precision})", "",
          f"Tail3, {args.candidates} candidates, K = 4, H = 12; host-driver timing (observation in, action and "
          f"disturbance out), median / p99 over {args.calls} calls.", "",
          "| agents | case | loops | median ms | p99 ms |", "|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['agents']} | {r['case']} | {'unrolled' if r['unroll'] else 'XLA loops'} | "
                  f"{r['median_ms']:.2f} | {r['p99_ms']:.2f} |")
    md += ["", "Largest difference of the executed actions, unrolled vs looped: "
           + ", ".join(f"{a} agents {d:.2g}" for a, d in diffs.items())]
    write_results(out, dict(info=info, rows=rows, max_action_diff=diffs), md)


if __name__ == "__main__":
    main()
