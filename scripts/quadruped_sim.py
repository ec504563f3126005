"""Demonstrations and measurements of the simulated quadruped (envs.quadruped_sim), CPU only.

    python scripts/quadruped_sim.py [--seconds 30] [--seed 0] [--link] [--out results/quadruped/quadruped_sim.json]

Scenarios (fixed controllers, no learning):

* ``stand``: zero action for ``--seconds`` (stand still upright);
* ``walk_x0.5``: a^stp_x = 0.5 (stride 0.12 m per 0.2 s step: ideally 0.6 m/s);
* the paper's periodic virtual forces (~30 N and ~150 N, ``PeriodicForce`` pulses, 4 s per push, +x, +y,
  −x, −y) against fixed controllers: stand (mid / stiff / soft impedance), step in place (a^stp_x = 0.06,
  stiff), and follow the force (stride = 0.25 · d / 150 N + stiff).

Printed per scenario: body displacement (final and max), max tilt, fall (and when), the app:quad
quantities ‖Σ_l p_l,xy‖ (r1 clips at 0.2) and Σ_l ‖f_l,xy‖ (r2 clips at 100 N): max and the first step at
which each clip would end a training episode; and the real-time factor of ``QuadrupedSim.step``
(simulated seconds per wall second; real time needs >= 1). ``--link`` also measures the lock-step
server's round trip through the UDP link on loopback (steps per second).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from envs.quadruped_sim import PeriodicForce, QuadrupedConfig, QuadrupedSim  # noqa: E402
from lira_jax.quadruped import OBS_LAYOUT  # noqa: E402

L = OBS_LAYOUT
R1_CLIP, R2_CLIP = 0.2, 100.0   # app:quad: r1 = 1 - min(1, ‖Σ p‖ / 0.2), r2 = 1 - min(1, Σ‖f‖ / 100)


def controllers():
    return {
        "stand_mid": lambda f: (0.0, 0.0, 0.0, 0.0),
        "stand_stiff": lambda f: (0.0, 0.0, 1.0, 1.0),
        "stand_soft": lambda f: (0.0, 0.0, -1.0, -1.0),
        "step_in_place_stiff": lambda f: (0.06, 0.0, 1.0, 1.0),
        "follow_stiff": lambda f: (0.25 * f[0] / 150.0, 0.25 * f[1] / 150.0, 1.0, 1.0),
    }


def run_scenario(seed: int, steps: int, policy, force_fn, config: QuadrupedConfig) -> dict:
    sim = QuadrupedSim(seed=seed, config=config)
    obs = sim.reset(seed=seed)
    max_disp = max_tilt = max_p = max_f = 0.0
    clip1 = clip2 = fell = None
    sum_f = []
    wall = 0.0
    for k in range(steps):
        f = force_fn(k * config.command_period)
        t0 = time.perf_counter()
        obs, info = sim.step(policy(f), f)
        wall += time.perf_counter() - t0
        p = float(np.linalg.norm(obs[L["leg_pos"]].reshape(4, 3)[:, :2].sum(0)))
        fs = float(np.linalg.norm(obs[L["leg_force"]].reshape(4, 3)[:, :2], axis=1).sum())
        sum_f.append(fs)
        max_p, max_f = max(max_p, p), max(max_f, fs)
        if clip1 is None and p >= R1_CLIP:
            clip1 = k + 1
        if clip2 is None and fs >= R2_CLIP:
            clip2 = k + 1
        max_disp = max(max_disp, float(np.linalg.norm(info["displacement_xy"])))
        max_tilt = max(max_tilt, info["tilt_deg"])
        if info["fallen"] and fell is None:
            fell = k + 1
    return {
        "steps": steps, "fell_at_step": fell, "final_displacement_xy_m": [round(float(v), 4) for v in
                                                                          info["displacement_xy"]],
        "max_displacement_m": round(max_disp, 4), "max_tilt_deg": round(max_tilt, 2),
        "max_sum_p_xy_m": round(max_p, 4), "r1_clip_step": clip1, "max_sum_f_xy_N": round(max_f, 1),
        "mean_sum_f_xy_N": round(float(np.mean(sum_f)), 1), "r2_clip_step": clip2,
        "real_time_factor": round(steps * config.command_period / wall, 1),
    }


def link_roundtrip(seed: int, steps: int) -> dict | None:
    try:
        from lira_jax.quadruped.link import HostLink, Reason
    except ImportError as err:
        print(f"--link skipped: {err}")
        return None
    from envs.quadruped_sim import serve
    ready, stop = [], threading.Event()
    th = threading.Thread(target=serve, kwargs=dict(port=0, mode="lockstep", seed=seed, stop=stop,
                                                    on_ready=ready.append), daemon=True)
    th.start()
    while not ready:
        time.sleep(0.005)
    with HostLink(ready[0]) as host:
        host.connect(timeout=5)
        obs = host.reset(timeout=5)
        t0 = time.perf_counter()
        n = 0
        while n < steps and obs is not None:
            host.send_cmd((0.06, 0.0, 0.0, 0.0), (0.0, 0.0), answers_seq=obs.seq)   # stays in the field
            obs = host.recv_obs(timeout=5)
            n += 1
        wall = time.perf_counter() - t0
        host.estop(Reason.EPISODE_END)
    stop.set()
    th.join(10)
    return {"steps": n, "steps_per_s": round(n / wall, 1), "ms_per_step": round(1e3 * wall / n, 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="length of each scenario (paper episode: 30 s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--link", action="store_true", help="also time the lock-step server over loopback UDP")
    ap.add_argument("--out", default=None, help="write the results as JSON (and a Markdown table next to it)")
    a = ap.parse_args(argv)
    config = QuadrupedConfig()
    steps = int(round(a.seconds / config.command_period))
    zero = lambda t: np.zeros(2)  # noqa: E731
    results = {"config": {"seconds": a.seconds, "seed": a.seed, "total_mass_kg": None},
               "machine": {"platform": platform.platform(), "processor": platform.processor(),
                           "cpu_count": os.cpu_count(), "python": platform.python_version(),
                           "note": "native MuJoCo + numpy on the CPU; JAX is not used"},
               "scenarios": {}}
    import mujoco
    results["machine"]["mujoco"] = mujoco.__version__
    results["config"]["total_mass_kg"] = QuadrupedSim(seed=a.seed).total_mass
    runs = [("stand", controllers()["stand_mid"], zero),
            ("walk_x0.5", lambda f: (0.5, 0.0, 0.0, 0.0), zero)]
    for amp in (30.0, 150.0):
        pf = PeriodicForce(amp)
        for name, pol in controllers().items():
            runs.append((f"periodic_{int(amp)}N/{name}", pol, pf))
    header = (f"{'scenario':36s} {'fell':>5s} {'disp(m)':>8s} {'maxdisp':>8s} {'tilt':>6s} {'max|Σp|':>8s} "
              f"{'r1clip':>6s} {'maxΣ|f|':>8s} {'meanΣ|f|':>8s} {'r2clip':>6s} {'RTF':>6s}")
    print(f"simulated quadruped: {results['config']['total_mass_kg']:.2f} kg, {a.seconds:g} s per scenario")
    print(header)
    for name, pol, ffn in runs:
        r = run_scenario(a.seed, steps, pol, ffn, config)
        results["scenarios"][name] = r
        disp = float(np.linalg.norm(r["final_displacement_xy_m"]))
        print(f"{name:36s} {str(r['fell_at_step'] or '-'):>5s} {disp:8.3f} {r['max_displacement_m']:8.3f} "
              f"{r['max_tilt_deg']:6.1f} {r['max_sum_p_xy_m']:8.3f} {str(r['r1_clip_step'] or '-'):>6s} "
              f"{r['max_sum_f_xy_N']:8.1f} {r['mean_sum_f_xy_N']:8.1f} {str(r['r2_clip_step'] or '-'):>6s} "
              f"{r['real_time_factor']:6.1f}")
    walk = results["scenarios"]["walk_x0.5"]
    print(f"walk a^stp_x = 0.5: {walk['final_displacement_xy_m'][0] / a.seconds:.3f} m/s forward "
          f"(ideal 0.6 m/s), lateral drift {walk['final_displacement_xy_m'][1]:+.3f} m")
    if a.link:
        results["link_lockstep"] = link_roundtrip(a.seed, steps)
        if results["link_lockstep"]:
            print(f"lock-step over loopback UDP: {results['link_lockstep']}")
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as fh:
            json.dump(results, fh, indent=1)
        md = os.path.splitext(a.out)[0] + ".md"
        with open(md, "w") as fh:
            fh.write(f"# Simulated quadruped, fixed controllers ({a.seconds:g} s each, seed {a.seed})\n\n")
            fh.write(f"Machine: {results['machine']['platform']}, {results['machine']['cpu_count']} CPUs, "
                     f"MuJoCo {results['machine']['mujoco']}. `python scripts/quadruped_sim.py"
                     f"{' --link' if a.link else ''} --out {a.out}`\n\n")
            fh.write("| scenario | fell at step | final disp. (m) | max tilt (°) | max ‖Σp_xy‖ (m) | r1 clip step "
                     "| max Σ‖f_xy‖ (N) | mean Σ‖f_xy‖ (N) | r2 clip step | RTF |\n|---|---|---|---|---|---|---|---|---|---|\n")
            for name, r in results["scenarios"].items():
                fh.write(f"| {name} | {r['fell_at_step'] or '–'} | "
                         f"{float(np.linalg.norm(r['final_displacement_xy_m'])):.3f} | {r['max_tilt_deg']:.1f} | "
                         f"{r['max_sum_p_xy_m']:.3f} | {r['r1_clip_step'] or '–'} | {r['max_sum_f_xy_N']:.1f} | "
                         f"{r['mean_sum_f_xy_N']:.1f} | {r['r2_clip_step'] or '–'} | {r['real_time_factor']:.1f} |\n")
            if results.get("link_lockstep"):
                fh.write(f"\nLock-step over loopback UDP: {results['link_lockstep']}\n")
        print(f"wrote {a.out} and {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
