"""Forward-locomotion demonstration for the worm tasks (native MuJoCo backend).

Shows that forward locomotion is possible and learnable with the chosen torques and contact model:

1. full 500-step episodes (25 s) of zero action, uniform random actions and the hand-written
   traveling-wave gait (``envs.worm.traveling_wave_gait``) under the paper's test disturbances
   (none, nominal N(0, σ0) clipped to 3σ0, Brownian mixtures with k = 3 and k = 6);
2. optionally (``--mpc``) a short sampling MPC that plans with copies of the true simulator
   (cross-entropy style: ``--mpc-candidates`` action sequences of ``--mpc-horizon`` control steps
   around a warm-started mean, the mean of the best 1/8 is kept), starting from a zero mean, i.e.
   without the gait as a prior.

Prints Markdown tables (forward displacement of the head tip, mean speed, return = 100 × displacement
in cm) and writes them to ``--out`` as JSON if given.

    python scripts/gait_demo.py                    # episodes, all tasks (≈ 30 s on one core)
    python scripts/gait_demo.py --mpc --mpc-steps 100 --tasks tail3
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import mujoco  # noqa: E402

from envs import worm  # noqa: E402
from lira_jax import evaluate  # noqa: E402

DISTURBANCES = ("zero", "nominal", "brownian3", "brownian6")
#: a stand-in for an unregularized adversary: every tail torque uniform in [-1, 1] at every control step
STRONG = ("uniform",)
CONTROLLERS = ("zero", "random", "gait")


def disturbance_sequence(kind: str, key, steps: int, dim: int) -> np.ndarray:
    if kind == "zero":
        return np.zeros((steps, dim))
    if kind == "nominal":
        return np.asarray(evaluate.nominal_disturbance(key, steps, dim, d_max=3 * evaluate.SIGMA0))
    if kind == "uniform":
        return np.asarray(jax.random.uniform(key, (steps, dim), minval=-1.0, maxval=1.0))
    return np.asarray(evaluate.brownian_disturbance(key, steps, dim, float(kind[len("brownian"):])))


def episode(env: worm.Env, controller: str, disturbance: np.ndarray, seed: int) -> float:
    """Forward displacement (m) of the head tip over one episode of ``disturbance.shape[0]`` steps."""
    rng = np.random.default_rng(seed)
    s = env.reset(jax.random.PRNGKey(seed))
    for t in range(disturbance.shape[0]):
        if controller == "zero":
            a = np.zeros(env.action_size)
        elif controller == "random":
            a = rng.uniform(-1.0, 1.0, env.action_size)
        else:
            a = worm.traveling_wave_gait(t, env.control_dt)
        s = env.step(s, a, disturbance[t])
    return float(s.metrics["tip_x"] - s.metrics["tip_x0"])


def sampling_mpc(env: worm.Env, steps: int, candidates: int, horizon: int, noise: float, seed: int,
                 disturbance: np.ndarray) -> dict:
    """Cross-entropy-style MPC on copies of the true simulator (zero disturbance assumed in planning)."""
    m = env.mj_model
    rng = np.random.default_rng(seed)
    s = env.reset(jax.random.PRNGKey(seed))
    scratch = [mujoco.MjData(m) for _ in range(candidates)]
    mean = np.zeros((horizon, env.action_size))
    elite = max(1, candidates // 8)
    zeros = np.zeros(env.disturbance_size)
    t0 = time.perf_counter()
    for t in range(steps):
        seqs = np.clip(mean + noise * rng.standard_normal((candidates, horizon, env.action_size)), -1, 1)
        seqs[0] = mean  # keep the incumbent
        returns = np.empty(candidates)
        for j, d in enumerate(scratch):
            mujoco.mj_copyData(d, m, s.datas[0])
            x0 = float(env.tip_x(d.qpos))
            for h in range(horizon):
                d.ctrl[:] = np.concatenate([seqs[j, h], zeros])
                mujoco.mj_step(m, d, env.config.frame_skip)
            returns[j] = float(env.tip_x(d.qpos)) - x0
        best = seqs[np.argsort(returns)[-elite:]].mean(axis=0)
        s = env.step(s, best[0], disturbance[t])
        mean = np.concatenate([best[1:], best[-1:]], axis=0)  # shift the plan (warm start)
    wall = time.perf_counter() - t0
    disp = float(s.metrics["tip_x"] - s.metrics["tip_x0"])
    return {"steps": steps, "seconds": steps * env.control_dt, "displacement_m": disp,
            "speed_m_s": disp / (steps * env.control_dt), "wall_s": wall}


def accelmppi_true_model(env: worm.Env, steps: int, candidates: int, seed: int, disturbance: np.ndarray) -> dict:
    """The paper's planner (lira_jax.mpc.AccelMPPI, paper settings) with the TRUE simulator as its model.

    Candidate returns come from ``mujoco.rollout`` on copies of the current state (zero disturbance
    assumed in planning) through ``jax.pure_callback``; this is the best a learned model could do.
    """
    from mujoco import rollout

    from lira_jax import mpc

    m = env.mj_model
    fs = env.config.frame_skip
    planner = mpc.accel_mppi(mpc.AccelMPPIConfig(num_candidates=candidates), env.action_size)
    horizon = planner.config.horizon
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    scratch = [mujoco.MjData(m) for _ in range(8)]
    current = [None]

    def returns_np(actions):
        n = actions.shape[0]
        ctrl = np.zeros((n, horizon * fs, m.nu))
        ctrl[:, :, :env.action_size] = np.repeat(np.asarray(actions, np.float64), fs, axis=1)
        states, _ = rollout.rollout(m, scratch, np.repeat(current[0][None], n, 0), ctrl)
        q_end, q0 = states[:, -1, 1:1 + m.nq], current[0][None, 1:1 + m.nq]
        return (env.config.reward_scale * (env.tip_x(q_end) - env.tip_x(q0))).astype(np.float32)

    def returns_fn(actions):
        return jax.pure_callback(returns_np, jax.ShapeDtypeStruct(actions.shape[:1], jax.numpy.float32), actions)

    solve = jax.jit(lambda state, key: planner.solve(state, returns_fn, key))
    s = env.reset(jax.random.PRNGKey(seed))
    ps = planner.init()
    state = np.empty(mujoco.mj_stateSize(m, spec))
    t0 = time.perf_counter()
    for t in range(steps):
        mujoco.mj_getState(m, s.datas[0], state, spec)
        current[0] = state.copy()
        plan, ps, _ = solve(ps, jax.random.PRNGKey(10_000 * seed + t))
        s = env.step(s, np.asarray(plan[0]), disturbance[t])
    disp = float(s.metrics["tip_x"] - s.metrics["tip_x0"])
    return {"steps": steps, "seconds": steps * env.control_dt, "displacement_m": disp,
            "speed_m_s": disp / (steps * env.control_dt), "wall_s": time.perf_counter() - t0,
            "head_max_torque": env.head_max_torque}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="tail2,tail3,tail4")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--steps", type=int, default=500, help="control steps per episode (paper: 500 = 25 s)")
    p.add_argument("--disturbances", default=",".join(DISTURBANCES))
    p.add_argument("--mpc", action="store_true", help="also run the sampling MPC on the true simulator")
    p.add_argument("--mpc-steps", type=int, default=100)
    p.add_argument("--mpc-candidates", type=int, default=128)
    p.add_argument("--mpc-horizon", type=int, default=12)
    p.add_argument("--mpc-noise", type=float, default=0.4)
    p.add_argument("--accelmppi", action="store_true",
                   help="also run the paper's AccelMPPI with the true simulator as its model")
    p.add_argument("--accelmppi-steps", type=int, default=100)
    p.add_argument("--accelmppi-candidates", type=int, default=1024)
    p.add_argument("--head-torques", default=None,
                   help="comma-separated head maximum torques for the AccelMPPI run (default: the env's)")
    p.add_argument("--tail-torque-ratios", default=None,
                   help="comma-separated tail/head torque ratios (the disturbance's strength; paper 0.5): the gait's "
                        "displacement under each disturbance for each ratio (with 'uniform': every tail torque "
                        "uniform in [-1, 1], a stand-in for an unregularized adversary)")
    p.add_argument("--out", default=None, help="write the numbers as JSON here")
    args = p.parse_args(argv)
    tasks = args.tasks.split(",")
    kinds = args.disturbances.split(",")
    results: dict = {"episodes": {}, "mpc": {}, "steps": args.steps, "seeds": args.seeds}
    print(f"## Episodes of {args.steps} control steps ({args.steps * 0.05:.0f} s), mean ± sd over "
          f"{args.seeds} seeds: head-tip displacement (m)\n")
    print("| task | controller | " + " | ".join(kinds) + " |")
    print("|---|---|" + "---|" * len(kinds))
    for task in tasks:
        env = worm.make(task, "mujoco")
        for ctl in CONTROLLERS:
            row = {}
            for kind in kinds:
                vals = []
                for seed in range(args.seeds):
                    d = disturbance_sequence(kind, jax.random.PRNGKey(1000 + seed), args.steps,
                                             env.disturbance_size)
                    vals.append(episode(env, ctl, d, seed))
                row[kind] = {"mean": float(np.mean(vals)), "sd": float(np.std(vals)), "values": vals}
            results["episodes"].setdefault(task, {})[ctl] = row
            print(f"| {task} | {ctl} | " + " | ".join(f"{row[k]['mean']:.2f} ± {row[k]['sd']:.2f}" for k in kinds)
                  + " |", flush=True)
    if args.tail_torque_ratios:
        ratios = [float(x) for x in args.tail_torque_ratios.split(",")]
        strong = kinds + [k for k in STRONG if k not in kinds]
        print(f"\n## The gait under the disturbance's strength (tail torque = ratio × head torque), mean ± sd over "
              f"{args.seeds} seeds: head-tip displacement (m)\n")
        print("| task | tail / head | " + " | ".join(strong) + " |")
        print("|---|---|" + "---|" * len(strong))
        results["tail_torque_ratio"] = {}
        for task in tasks:
            for ratio in ratios:
                env = worm.make(task, "mujoco", tail_torque_ratio=ratio)
                row = {}
                for kind in strong:
                    vals = [episode(env, "gait", disturbance_sequence(kind, jax.random.PRNGKey(1000 + seed), args.steps,
                                                                    env.disturbance_size), seed)
                            for seed in range(args.seeds)]
                    row[kind] = {"mean": float(np.mean(vals)), "sd": float(np.std(vals)), "values": vals}
                results["tail_torque_ratio"].setdefault(task, {})[ratio] = row
                print(f"| {task} | {ratio:g} | " + " | ".join(f"{row[k]['mean']:.2f} ± {row[k]['sd']:.2f}"
                                                           for k in strong) + " |", flush=True)
    if args.mpc:
        print(f"\n## Sampling MPC on the true simulator ({args.mpc_candidates} candidates, horizon "
              f"{args.mpc_horizon}, zero initial mean), nominal disturbance, {args.mpc_steps} steps\n")
        print("| task | displacement (m) | speed (m/s) | wall (s) |")
        print("|---|---|---|---|")
        for task in tasks:
            env = worm.make(task, "mujoco")
            d = disturbance_sequence("nominal", jax.random.PRNGKey(7), args.mpc_steps, env.disturbance_size)
            r = sampling_mpc(env, args.mpc_steps, args.mpc_candidates, args.mpc_horizon, args.mpc_noise, 0, d)
            results["mpc"][task] = r
            print(f"| {task} | {r['displacement_m']:.2f} | {r['speed_m_s']:.3f} | {r['wall_s']:.0f} |", flush=True)
    if args.accelmppi:
        torques = [None] if args.head_torques is None else [float(x) for x in args.head_torques.split(",")]
        print(f"\n## AccelMPPI (paper settings, {args.accelmppi_candidates} candidates) with the true simulator "
              f"as model, nominal disturbance, {args.accelmppi_steps} steps\n")
        print("| task | head max torque (N·m) | displacement (m) | speed (m/s) | wall (s) |")
        print("|---|---|---|---|---|")
        results["accelmppi"] = {}
        for task in tasks:
            for tq in torques:
                env = worm.make(task, "mujoco", **({} if tq is None else {"head_max_torque": tq}))
                d = disturbance_sequence("nominal", jax.random.PRNGKey(7), args.accelmppi_steps, env.disturbance_size)
                r = accelmppi_true_model(env, args.accelmppi_steps, args.accelmppi_candidates, 0, d)
                results["accelmppi"].setdefault(task, []).append(r)
                print(f"| {task} | {env.head_max_torque:g} | {r['displacement_m']:.2f} | {r['speed_m_s']:.3f} | "
                      f"{r['wall_s']:.0f} |", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
    return results


if __name__ == "__main__":
    main()
