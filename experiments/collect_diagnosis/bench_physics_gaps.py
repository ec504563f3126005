"""Native worm physics back to back vs after a pause (what the host driver sees: every control step's
physics follows a wait for the planner, during which the worker threads go to sleep).

For each thread count: ms per control step of ``env.step_batch`` for 36 worms, (a) back to back, (b) after
``--gap-ms`` of sleep, (c) after the same time of busy-waiting on the calling thread.

``--impl rollout`` adds the same control step through ``mujoco.rollout`` (its C++ thread pool, kept alive
across calls; the full physics state and the solver warm start in, the state out). An experiment, not a
driver: ``mujoco.rollout`` returns no warm start, and with the env's 6 solver iterations the warm start matters
(restarting each control step cold, the joint angles of 36 random-torque worms differ from ``step_batch``'s by
0.02 rad after 10 control steps and 0.2 rad after 50), so it times the pool, not a usable replacement.

    python experiments/collect_diagnosis/bench_physics_gaps.py [--threads 1 2 4 8] [--gap-ms 5]
        [--impl step_batch rollout] [--out experiments/collect_diagnosis/results/physics_gaps_<host>.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax.runio import write_results  # noqa: E402


def _rollout_step(env, es, nthread):
    """A control step of all worms through one ``mujoco.rollout`` call (persistent pool of ``nthread``)."""
    import mujoco
    import numpy as np
    from mujoco import rollout

    m, fs = env.mj_model, env.config.frame_skip
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.stack([_get_state(mujoco, m, d, spec) for d in es.datas])
    warm = np.stack([d.qacc_warmstart.copy() for d in es.datas])
    scratch = [mujoco.MjData(m) for _ in range(nthread)]
    pool = rollout.Rollout(nthread=nthread) if nthread > 1 else None

    def step(_es, a, d):
        ctrl = np.repeat(np.concatenate([np.clip(a, -1, 1), np.clip(d, -1, 1)], 1)[:, None], fs, axis=1)
        run = pool.rollout if pool is not None else rollout.rollout
        out, _ = run(m, scratch, state, ctrl, initial_warmstart=warm)
        state[:] = out[:, -1]
        return _es

    return step


def _get_state(mujoco, m, d, spec):
    import numpy as np

    s = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, s, spec)
    return s


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--batch", type=int, default=36)
    ap.add_argument("--gap-ms", type=float, default=5.0)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--impl", nargs="+", default=["step_batch"], choices=["step_batch", "rollout"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import jax
    import numpy as np

    import envs.worm as worm

    rng = np.random.default_rng(0)
    rows = []

    def pause(mode):
        if mode == "after_sleep":
            time.sleep(args.gap_ms / 1e3)
        elif mode == "after_spin":
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < args.gap_ms / 1e3:
                pass

    for impl in args.impl:
        for nth in args.threads:
            if nth > (os.cpu_count() or 1):
                continue
            env = worm.make("tail3", "mujoco", nthread=nth)
            for mode in ("back_to_back", "after_sleep", "after_spin"):
                es = env.reset_batch(jax.random.key(0), args.batch)
                step = env.step_batch if impl == "step_batch" else _rollout_step(env, es, nth)
                ts = []
                for _ in range(args.steps):
                    pause(mode)
                    a = rng.uniform(-1, 1, (args.batch, env.action_size))
                    d = rng.normal(0, 0.3, (args.batch, env.disturbance_size))
                    t1 = time.perf_counter()
                    es = step(es, a, d)
                    ts.append(time.perf_counter() - t1)
                rows.append(dict(impl=impl, threads=nth, mode=mode, median_ms=float(np.median(ts[20:]) * 1e3)))
                print(json.dumps(rows[-1]), flush=True)
    host = "gpu_host" if any(d.platform == "gpu" for d in jax.devices()) else "cpu"
    out = args.out or f"experiments/collect_diagnosis/results/physics_gaps_{host}.json"
    info = dict(cpu_count=os.cpu_count(), batch=args.batch, gap_ms=args.gap_ms, steps=args.steps)
    md = [f"# Native physics after a pause ({os.cpu_count()} CPU cores, {args.batch} worms, gap "
          f"{args.gap_ms:g} ms)", "", "ms per control step (median)", "",
          "| physics | threads | back to back | after sleep | after busy-wait |", "|---|---|---|---|---|"]
    for impl, nth in sorted({(r["impl"], r["threads"]) for r in rows}):
        v = {r["mode"]: r["median_ms"] for r in rows if (r["impl"], r["threads"]) == (impl, nth)}
        md.append(f"| {impl} | {nth} | {v['back_to_back']:.2f} | {v['after_sleep']:.2f} | {v['after_spin']:.2f} |")
    write_results(out, dict(info=info, rows=rows), md)


if __name__ == "__main__":
    main()
