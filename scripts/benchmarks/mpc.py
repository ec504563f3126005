"""Latency of one AccelMPPI control step (lira_jax.mpc) with a 2x100 MLP model as the rollout.

The MLP stands in for the world model's mean rollout (obs + action -> obs increment and reward, summed
over H = 12 predicted rewards). Cases (paper settings: K = 4, keep 1/4, H = 12, action 4):

* ``single_1024``   1 agent, 1024 candidates, obs 26 (worm simulations)
* ``single_1024_mppi`` the plain-MPPI baseline at the same rollout budget, for comparison
* ``single_256``    1 agent, 256 candidates, obs 26
* ``vmap36_1024``   36 agents (12 seeds x 3 conditions), each its own model, vmapped, 1024 candidates
* ``robot_256``     the robot setting (256 candidates, obs 28) with the real-time step-wise API
                    (``mpc.realtime_planner``: host loop over jitted begin/iterate/finish), per-iteration
                    timings, and the headroom of the p99 step to the 50 ms control period

Every call is timed after compile with ``jax.block_until_ready``; median and p99 over ``--calls`` calls.

    python scripts/bench.py mpc --out results/bench/mpc_cpu.json          # also writes the .md table
    python scripts/bench.py mpc --out results/bench/mpc_gpu.json --cases single_1024,vmap36_1024
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax import mpc  # noqa: E402

ACTION_DIM = 4
HIDDEN = (100, 100)
PERIOD_MS = 50.0     # robot control period (20 fps, paper app:quad)


def init_mlp(key, obs_dim, action_dim=ACTION_DIM, hidden=HIDDEN):
    """Plain-jax 2x100 MLP: [obs, action] -> [obs increment, reward]; LeCun-normal weights."""
    sizes = (obs_dim + action_dim,) + hidden + (obs_dim + 1,)
    params = []
    for k, (n_in, n_out) in zip(jax.random.split(key, len(sizes) - 1), zip(sizes[:-1], sizes[1:])):
        params.append((jax.random.normal(k, (n_in, n_out)) / np.sqrt(n_in), jnp.zeros(n_out)))
    return params


def mlp(params, x):
    for w, b in params[:-1]:
        x = jax.nn.squareplus(x @ w + b)       # squareplus family, as the paper's networks
    w, b = params[-1]
    return x @ w + b


def rollout_returns(model, actions):
    """Mean rollout of the model from obs0 for each candidate: sum of the H predicted rewards.

    ``model = (params, obs0)``; actions [N, H, m] -> returns [N]."""
    params, obs0 = model
    obs = jnp.broadcast_to(obs0, (actions.shape[0], obs0.shape[-1]))

    def step(obs, a):
        out = mlp(params, jnp.concatenate([obs, a], axis=-1))
        return obs + out[:, :-1], out[:, -1]

    _, rewards = jax.lax.scan(step, obs, jnp.swapaxes(actions, 0, 1))
    return jnp.sum(rewards, axis=0)


def summarize(times_s):
    ms = np.asarray(times_s) * 1e3
    return dict(median_ms=float(np.median(ms)), p99_ms=float(np.percentile(ms, 99)),
                mean_ms=float(np.mean(ms)), min_ms=float(np.min(ms)), max_ms=float(np.max(ms)),
                calls=int(len(ms)))


def bench_fused(config, obs_dim, agents, calls, warmup, seed=0):
    """jit(solve) (agents = 1) or jit(vmap(solve)) with one model per agent; one control step per call."""
    planner = mpc.accel_mppi(config, ACTION_DIM)
    key = jax.random.PRNGKey(seed)
    k_model, k_obs, key = jax.random.split(key, 3)

    def step(state, params, obs, key):
        return planner.solve(state, jax.tree_util.Partial(rollout_returns, (params, obs)), key)

    if agents == 1:
        params = init_mlp(k_model, obs_dim)
        obs = jax.random.normal(k_obs, (obs_dim,))
        state = planner.init()
        fn = jax.jit(step)
        keys = lambda i: jax.random.fold_in(key, i)
    else:
        params = jax.vmap(lambda k: init_mlp(k, obs_dim))(jax.random.split(k_model, agents))
        obs = jax.random.normal(k_obs, (agents, obs_dim))
        state = jax.vmap(lambda _: planner.init())(jnp.arange(agents))
        fn = jax.jit(jax.vmap(step))
        keys = lambda i: jax.random.split(jax.random.fold_in(key, i), agents)

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(state, params, obs, keys(0)))
    compile_s = time.perf_counter() - t0
    state = out[1]
    for i in range(warmup):
        state = jax.block_until_ready(fn(state, params, obs, keys(1 + i)))[1]
    times = []
    for i in range(calls):
        k = keys(1000 + i)
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(state, params, obs, k))
        times.append(time.perf_counter() - t0)
        state = out[1]
    if hasattr(fn, "_cache_size"):
        assert fn._cache_size() == 1, "the control step recompiled"
    res = summarize(times)
    res.update(agents=agents, obs_dim=obs_dim, num_candidates=config.num_candidates,
               rollouts_per_step=config.iterations * config.num_kept * agents,
               compile_s=compile_s, iterations=int(np.max(np.asarray(out[2].iterations))),
               weighting=config.weighting, rejection=config.rejection, accelerate=config.accelerate)
    return res


def bench_realtime(config, obs_dim, calls, warmup, seed=0):
    """Robot setting through mpc.realtime_planner: the host loop calls jitted begin/iterate/finish."""
    planner = mpc.accel_mppi(config, ACTION_DIM)
    rt = mpc.realtime_planner(planner, rollout_returns)
    key = jax.random.PRNGKey(seed)
    k_model, k_obs, key = jax.random.split(key, 3)
    model = (init_mlp(k_model, obs_dim), jax.random.normal(k_obs, (obs_dim,)))
    state = planner.init()

    t0 = time.perf_counter()
    state = jax.block_until_ready(rt.solve_until(state, model, key, time.perf_counter() + 600.0)[1])
    compile_s = time.perf_counter() - t0
    for i in range(warmup):
        state = jax.block_until_ready(rt.solve_until(state, model, jax.random.fold_in(key, i),
                                                     time.perf_counter() + 600.0)[1])
    totals, per_iter, iters_done = [], [], []
    for i in range(calls):
        k = jax.random.fold_in(key, 1000 + i)
        t0 = time.perf_counter()
        # The deadline is the 50 ms period; margin_s reserves time for finish + sending the action.
        mean, state, info, it_times = rt.solve_until(state, model, k, t0 + PERIOD_MS / 1e3, margin_s=2e-3)
        jax.block_until_ready((mean, state, info))
        totals.append(time.perf_counter() - t0)
        per_iter.extend(it_times)
        iters_done.append(len(it_times))
    res = summarize(totals)
    res["per_iteration"] = summarize(per_iter)
    res.update(agents=1, obs_dim=obs_dim, num_candidates=config.num_candidates, compile_s=compile_s,
               period_ms=PERIOD_MS, headroom_p99_ms=PERIOD_MS - res["p99_ms"],
               fraction_all_iterations=float(np.mean(np.asarray(iters_done) == config.iterations)),
               min_iterations_done=int(np.min(iters_done)))
    return res


def _load(report, key):
    v = report.get(key)
    return "n/a" if not v else f"{v[0]:.1f}"


def write_markdown(path, report):
    lines = [f"# AccelMPPI control-step latency ({report['platform']}, {report['device_kind']})", "",
             f"jax {report['jax_version']}, matmul precision `{report['matmul_precision']}`, "
             f"{report['cpu_count']} CPU cores visible, {report['calls']} timed calls per case after "
             f"compile; H = 12, K = 4, keep 1/4, action 4, 2x100 MLP rollout. Load average (1 min) "
             f"{_load(report, 'load_average_start')} at start, {_load(report, 'load_average_end')} at end"
             f" (a shared machine inflates p99).", "",
             "| case | agents | candidates | obs | median ms | p99 ms | compile s |",
             "|---|---|---|---|---|---|---|"]
    for name, r in report["cases"].items():
        lines.append(f"| {name} | {r['agents']} | {r['num_candidates']} | {r['obs_dim']} | "
                     f"{r['median_ms']:.2f} | {r['p99_ms']:.2f} | {r['compile_s']:.1f} |")
    if "robot_256" in report["cases"]:
        r = report["cases"]["robot_256"]
        it = r["per_iteration"]
        lines += ["", f"Robot setting (real-time step-wise API, 50 ms period): one iteration median "
                  f"{it['median_ms']:.2f} ms, p99 {it['p99_ms']:.2f} ms; whole step (begin + 4 iterations + "
                  f"finish + host loop) p99 {r['p99_ms']:.2f} ms, headroom to 50 ms {r['headroom_p99_ms']:.1f} ms;"
                  f" all 4 iterations ran in {100 * r['fraction_all_iterations']:.1f} % of the steps."]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


CASES = ("single_1024", "single_1024_mppi", "single_256", "vmap36_1024", "robot_256")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="JSON path (default results/bench/mpc_<platform>.json); "
                                                "a Markdown table is written next to it")
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {CASES}")
    ap.add_argument("--matmul-precision", default="highest",
                    choices=("default", "high", "highest", "bfloat16", "tensorfloat32", "float32"))
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    for c in cases:
        if c not in CASES:
            ap.error(f"unknown case {c!r}; choose from {CASES}")
    if args.calls < 1:
        ap.error("--calls must be >= 1")
    jax.config.update("jax_default_matmul_precision", args.matmul_precision)

    dev = jax.devices()[0]
    report = dict(platform=dev.platform, device_kind=dev.device_kind, jax_version=jax.__version__,
                  matmul_precision=args.matmul_precision, cpu_count=os.cpu_count(),
                  host=platform.node(), python=platform.python_version(), calls=args.calls,
                  time=time.strftime("%Y-%m-%dT%H:%M:%S%z"), cases={},
                  load_average_start=list(os.getloadavg()) if hasattr(os, "getloadavg") else None)
    out = args.out or f"results/bench/mpc_{dev.platform}.json"
    paper = mpc.AccelMPPIConfig()
    runners = {
        "single_1024": lambda: bench_fused(paper, 26, 1, args.calls, args.warmup),
        "single_1024_mppi": lambda: bench_fused(mpc.mppi_config(), 26, 1, args.calls, args.warmup),
        "single_256": lambda: bench_fused(mpc.AccelMPPIConfig(num_candidates=256), 26, 1, args.calls,
                                          args.warmup),
        "vmap36_1024": lambda: bench_fused(paper, 26, 36, args.calls, args.warmup),
        "robot_256": lambda: bench_realtime(mpc.AccelMPPIConfig(num_candidates=256), 28, args.calls,
                                            args.warmup),
    }
    print(f"platform={dev.platform} device_kind={dev.device_kind} jax={jax.__version__} "
          f"precision={args.matmul_precision}", flush=True)
    for c in cases:
        r = runners[c]()
        report["cases"][c] = r
        extra = (f" | per-iteration median {r['per_iteration']['median_ms']:.2f} p99 "
                 f"{r['per_iteration']['p99_ms']:.2f} ms, headroom {r['headroom_p99_ms']:.1f} ms"
                 if "per_iteration" in r else "")
        print(f"{c:18s} median {r['median_ms']:8.2f} ms  p99 {r['p99_ms']:8.2f} ms  "
              f"(compile {r['compile_s']:.1f} s){extra}", flush=True)
    report["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w") as f:
        json.dump(report, f, indent=1)
    md = os.path.splitext(out)[0] + ".md"
    write_markdown(md, report)
    print(f"wrote {out} and {md}")


if __name__ == "__main__":
    main()
