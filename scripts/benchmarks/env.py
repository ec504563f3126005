"""Benchmark of the worm environment backends (issue 4): control steps per second and per-step latency.

One *control step* = 5 physics steps (0.05 s of simulated time) of every worm in the batch.

* MJX (on whatever device JAX has): a jitted ``lax.scan`` of ``--mjx-steps`` control steps of
  ``vmap(env.step)``, timed after compile; reported as ms per control step (the sequential latency:
  each scan iteration depends on the previous one) and worm control steps per second (batch / latency).
  ``mjx_python_loop``: the jitted ``step_batch`` called once per control step from Python (what a host
  loop pays per step, dispatch included).
* native MuJoCo on the host CPU: ``env.step_batch`` (numpy in, numpy out) with ``--nthreads`` worker
  threads; ms per control step and worm control steps per second.
* ``--mjx-sweep``: MJX latency at ``--sweep-batch`` for other solver settings / root placements
  (iterations, ls_iterations, root_segment), to check the defaults on the device at hand.

Writes ``--out`` (default ``results/bench/env_<platform>.json``) and prints a Markdown table (also to
``--md`` if given).

    python scripts/bench.py env                                  # all defaults (GPU machine)
    python scripts/bench.py env --mjx-batches 1,36 --mjx-steps 5 --nthreads 1,2   # this CPU
"""

from __future__ import annotations

import argparse
import json
import os
import platform as _platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


def _ints(s: str) -> list[int]:
    return [int(x) for x in s.split(",") if x]


def bench_mjx(task: str, batch: int, steps: int, repeats: int, options: dict) -> dict:
    import jax

    from envs import worm

    env = worm.make(task, "mjx", **options)
    a = jax.numpy.zeros((steps, batch, env.action_size))
    d = jax.numpy.zeros((steps, batch, env.disturbance_size))

    def run(key, a, d):
        s = env.reset_batch(key, batch)
        s, r = jax.lax.scan(lambda s, ad: (lambda s2: (s2, s2.reward))(jax.vmap(env.step)(s, ad[0], ad[1])),
                            s, (a, d))
        return s.obs, r

    f = jax.jit(run)
    t0 = time.perf_counter()
    jax.block_until_ready(f(jax.random.PRNGKey(0), a, d))
    compile_s = time.perf_counter() - t0
    walls = []
    for i in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(jax.random.PRNGKey(i + 1), a, d))
        walls.append(time.perf_counter() - t0)
    assert np.isfinite(np.asarray(out[0])).all()
    wall = min(walls)
    return {"backend": "mjx", "mode": "scan", "batch": batch, "steps": steps, "compile_s": compile_s,
            "ms_per_control_step": 1e3 * wall / steps, "control_steps_per_s": batch * steps / wall,
            "options": options}


def bench_mjx_python_loop(task: str, batch: int, steps: int, options: dict) -> dict:
    import jax

    from envs import worm

    env = worm.make(task, "mjx", **options)
    s = env.reset_batch(jax.random.PRNGKey(0), batch)
    a = jax.numpy.zeros((batch, env.action_size))
    d = jax.numpy.zeros((batch, env.disturbance_size))
    t0 = time.perf_counter()
    s = jax.block_until_ready(env.step_batch(s, a, d))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        s = env.step_batch(s, a, d)
        jax.block_until_ready(s.obs)  # a host loop needs the observation every step
    wall = time.perf_counter() - t0
    return {"backend": "mjx", "mode": "python_loop", "batch": batch, "steps": steps, "compile_s": compile_s,
            "ms_per_control_step": 1e3 * wall / steps, "control_steps_per_s": batch * steps / wall,
            "options": options}


def bench_native(task: str, batch: int, nthread: int, steps: int | None) -> dict:
    import jax

    from envs import worm

    env = worm.make(task, "mujoco", nthread=nthread)
    steps = steps or max(3, min(200, 20000 // batch))
    s = env.reset_batch(jax.random.PRNGKey(0), batch)
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (batch, env.action_size))  # crawling worms have contacts; zero is too easy
    d = np.zeros((batch, env.disturbance_size))
    s = env.step_batch(s, a, d)  # warm-up (thread pool start)
    t0 = time.perf_counter()
    for _ in range(steps):
        s = env.step_batch(s, a, d)
    wall = time.perf_counter() - t0
    return {"backend": "mujoco", "mode": "step_batch", "batch": batch, "nthread": nthread, "steps": steps,
            "ms_per_control_step": 1e3 * wall / steps, "control_steps_per_s": batch * steps / wall}


def markdown(res: dict) -> str:
    head = (f"{res['device_kind']} ({res['platform']}), jax {res['jax_version']}, mujoco {res['mujoco_version']}, "
            f"{res['cpu_count']} CPU cores ({res['host_cpu']}), task {res['task']}, matmul precision {res['matmul_precision']}")
    lines = [f"Device: {head}", "",
             "| backend | mode | batch | threads | ms / control step | worm control steps / s |",
             "|---|---|---|---|---|---|"]
    for r in res["runs"]:
        lines.append(f"| {r['backend']} | {r['mode']} | {r['batch']} | {r.get('nthread', '-')} | "
                     f"{r['ms_per_control_step']:.3f} | {r['control_steps_per_s']:,.0f} |")
    if res.get("mjx_sweep"):
        lines += ["", "| MJX sweep (batch %d) | ms / control step | compile s |" % res["sweep_batch"], "|---|---|---|"]
        for r in res["mjx_sweep"]:
            opt = ", ".join(f"{k}={v}" for k, v in r["options"].items()) or "defaults"
            lines.append(f"| {opt} | {r['ms_per_control_step']:.3f} | {r['compile_s']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="tail3")
    p.add_argument("--backends", default="mjx,mujoco")
    p.add_argument("--mjx-batches", default="1,36,1024,4096")
    p.add_argument("--mjx-steps", type=int, default=100, help="control steps per timed MJX scan")
    p.add_argument("--mjx-repeats", type=int, default=3)
    p.add_argument("--python-loop-batch", type=int, default=36, help="0 = skip the MJX python-loop run")
    p.add_argument("--native-batches", default="1,36,1024,4096")
    p.add_argument("--nthreads", default=None, help="comma list of native thread counts (default: 1 and all cores)")
    p.add_argument("--native-steps", type=int, default=None, help="default: about 20000 worm steps per run")
    p.add_argument("--mjx-sweep", action="store_true")
    p.add_argument("--sweep-batch", type=int, default=36)
    p.add_argument("--matmul-precision", default="highest", choices=["default", "high", "highest"])
    p.add_argument("--out", default=None)
    p.add_argument("--md", default=None, help="also write the Markdown table to this file")
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    import mujoco

    from lira_jax.runio import cpu_model

    dev = jax.devices()[0]
    cpu_count = os.cpu_count() or 1
    nthreads = _ints(args.nthreads) if args.nthreads else sorted({1, min(cpu_count, 16)})
    res = {"platform": dev.platform, "device_kind": dev.device_kind, "jax_version": jax.__version__,
           "mujoco_version": mujoco.__version__, "python": _platform.python_version(), "cpu_count": cpu_count,
           "host_cpu": cpu_model(),
           "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None, "matmul_precision": args.matmul_precision,
           "task": args.task, "physics_steps_per_control_step": 5, "runs": [], "mjx_sweep": [],
           "sweep_batch": args.sweep_batch}
    backends = args.backends.split(",")
    if "mujoco" in backends:
        for b in _ints(args.native_batches):
            for nt in nthreads:
                r = bench_native(args.task, b, nt, args.native_steps)
                res["runs"].append(r)
                print(f"native batch {b} threads {nt}: {r['ms_per_control_step']:.3f} ms/step", flush=True)
    if "mjx" in backends:
        for b in _ints(args.mjx_batches):
            r = bench_mjx(args.task, b, args.mjx_steps, args.mjx_repeats, {})
            res["runs"].append(r)
            print(f"mjx scan batch {b}: {r['ms_per_control_step']:.3f} ms/step (compile {r['compile_s']:.0f} s)",
                  flush=True)
        if args.python_loop_batch:
            r = bench_mjx_python_loop(args.task, args.python_loop_batch, args.mjx_steps, {})
            res["runs"].append(r)
            print(f"mjx python loop batch {args.python_loop_batch}: {r['ms_per_control_step']:.3f} ms/step", flush=True)
        if args.mjx_sweep:
            for opt in ({}, {"iterations": 4}, {"iterations": 2}, {"ls_iterations": 8},
                        {"iterations": 4, "ls_iterations": 2}, {"root_segment": 0}):
                r = bench_mjx(args.task, args.sweep_batch, args.mjx_steps, args.mjx_repeats, opt)
                res["mjx_sweep"].append(r)
                print(f"mjx sweep {opt}: {r['ms_per_control_step']:.3f} ms/step", flush=True)
    out = args.out or os.path.join("results", f"bench_env_{dev.platform}.json")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w") as f:
        json.dump(res, f, indent=1)
    table = markdown(res)
    if args.md:
        with open(args.md, "w") as f:
            f.write(table + "\n")
    print("\n" + table)
    return res


if __name__ == "__main__":
    main()
