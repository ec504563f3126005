"""Real-time measurement of the quadruped host loop: LiRA's host (paper settings: 256 candidates, H = 12,
at most K = 4 AccelMPPI iterations, warm start, exploration noise) against the simulated robot running on
the wall clock (20 Hz commands, 100 Hz internal loop) in a separate process, over the UDP link on loopback.

    python scripts/quadruped_realtime.py [--episodes 4] [--episode-length 600]
                                         [--out results/quadruped/quadruped_realtime.json]
                                         [--snapshot runs/quadruped_demo/snapshots/episode_XXXXX.msgpack]

Per control step: the control cycle (OBS received -> CMD sent: encode, adversary, MPC, noise, send), the
MPC alone (``realtime_planner.solve_until``: begin + iterations + finish), the iterations that fitted the
budget (the step's deadline is the OBS arrival + 50 ms − send margin), deadline misses (CMD sent more than
50 ms after its OBS arrived, i.e. after the next OBS was due), transitions without a matching observation,
and the interval between OBS arrivals. Learning runs between episodes as in a real run (the robot stands).
By default an episode does not end at r1/r2's clip (``--clip`` restores the training rule) so that every
episode gives up to 600 timed steps even with an untrained model; the simulated robot still ends it if it
falls or leaves its field. ``--snapshot`` starts from learned parameters (e.g. the demo's).

Writes ``--out`` (JSON) and the same name with ``.md`` (a table). CPU or GPU alike; records the device,
the jax version, the matmul precision and the machine's load.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


sys.path.insert(0, os.path.join(ROOT, "scripts"))
from quadruped_demo import free_udp_port  # noqa: E402  (one helper for both scripts)


def start_server(port: int, seed: int, ema_alpha: float) -> subprocess.Popen:
    # SIGINT sets serve()'s stop event, so that serve returns its statistics (printed as one JSON line)
    code = ("import json, signal, threading; from envs.quadruped_sim import serve, QuadrupedConfig; "
            "ev = threading.Event(); signal.signal(signal.SIGINT, lambda *a: ev.set()); "
            f"print('STATS ' + json.dumps(serve(port={port}, mode='realtime', seed={seed}, stop=ev, "
            f"config=QuadrupedConfig(ema_alpha={ema_alpha!r})), default=str), flush=True)")
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop_server(proc: subprocess.Popen) -> dict:
    proc.send_signal(2)
    try:
        out = proc.communicate(timeout=20)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        out = proc.communicate()[0]
    for line in out.splitlines()[::-1]:
        if line.startswith("STATS "):
            return json.loads(line[6:])
    return {"output_tail": out[-2000:]}


def pct(x, q):
    x = np.asarray(x, np.float64)
    return float(np.percentile(x, q)) if x.size else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--episode-length", type=int, default=600)
    p.add_argument("--candidates", type=int, default=256)
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--send-margin-ms", type=float, default=4.0)
    p.add_argument("--clip", action="store_true", help="end episodes at r1/r2's clip (the training rule)")
    p.add_argument("--no-learn", action="store_true", help="no learning phase between episodes")
    p.add_argument("--snapshot", default=None, help="learned parameters to start from (host.save_snapshot file)")
    p.add_argument("--obs-stats", default=os.path.join(ROOT, "results", "quadruped", "quadruped_obs_stats.json"),
                   help="q-VAE input statistics (as the demo; 'none' for none)")
    p.add_argument("--ema-alpha", type=float, default=0.02, help="the simulated robot's smoothing (as the demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--matmul-precision", default="highest")
    p.add_argument("--out", default=os.path.join(ROOT, "results", "quadruped", "quadruped_realtime.json"))
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    from lira_jax.quadruped import host as H
    from lira_jax.quadruped import link as L
    from lira_jax.runio import write_json_atomic

    shift = scale = ()
    if args.obs_stats and args.obs_stats != "none" and os.path.exists(args.obs_stats):
        shift, scale = H.load_obs_statistics(args.obs_stats)
    cfg = H.HostConfig(episodes=args.episodes, episode_length=args.episode_length, lockstep=False, seed=args.seed,
                       num_candidates=args.candidates, iterations=args.iterations,
                       send_margin_s=args.send_margin_ms / 1e3, terminate_on_clip=args.clip,
                       obs_shift=shift, obs_scale=scale)
    loop = H.HostLoop(cfg, log=None)
    state, buf, run_key = loop.init()
    light_init = None
    if args.snapshot:
        light_init = H.load_snapshot(args.snapshot, state)
        state = state.replace(qvae=light_init.qvae, lira=state.lira.replace(params=light_init.lira.params,
                                                                              hyper=light_init.lira.hyper))
    warm = loop.warmup(state)
    port = free_udp_port()
    load0 = os.getloadavg()
    server = start_server(port, args.seed, args.ema_alpha)
    link = L.HostLink(("127.0.0.1", port), bind=("127.0.0.1", 0), handshake_timeout_s=60.0)
    episodes, all_steps = [], {"cycle": [], "mpc": [], "observe": [], "iterations": [], "iter_time": [],
                               "interval": []}
    pstate = loop.controller.planner_init()
    t_run = time.perf_counter()
    try:
        link.connect()
        for ep in range(args.episodes):
            k_collect, k_learn = jax.random.split(jax.random.fold_in(run_key, ep))
            res = loop.episode(link, state, k_collect, index=ep, planner=pstate, keep_steps=True)
            pstate = res.planner
            m = res.metrics
            steps = res.steps
            cyc = np.asarray(res.cycle_s) * 1e3
            mpc_ms = np.asarray([s.mpc_s for s in steps]) * 1e3
            obs_ms = np.asarray([s.observe_s for s in steps]) * 1e3
            its = np.asarray([s.iterations for s in steps])
            it_t = np.asarray([t for s in steps for t in s.iteration_times]) * 1e3
            interval = np.diff(res.obs_times) * 1e3
            for k, v in (("cycle", cyc), ("mpc", mpc_ms), ("observe", obs_ms), ("iterations", its),
                         ("iter_time", it_t), ("interval", interval)):
                all_steps[k].extend(v.tolist())
            t1 = time.perf_counter()
            lm = {}
            if res.rows is not None:
                buf = loop.store(buf, res.rows)
            if not args.no_learn:
                state, lm = loop.learn(state, buf, k_learn)
            episodes.append({
                "episode": ep + 1, "steps": m["steps"], "end_reason": m["end_reason"],
                "transitions": m["transitions"], "invalid_transitions": m["invalid_transitions"],
                "deadline_misses": m["deadline_misses"], "over_budget": m["over_budget"],
                "cycle_ms_p50": pct(cyc, 50), "cycle_ms_p99": pct(cyc, 99), "cycle_ms_max": float(cyc.max()) if cyc.size else None,
                "mpc_ms_p50": pct(mpc_ms, 50), "mpc_ms_p99": pct(mpc_ms, 99),
                "iterations_mean": float(its.mean()) if its.size else None,
                "iterations_hist": [int(np.sum(its == k)) for k in range(cfg.iterations + 1)],
                "obs_interval_ms_p50": pct(interval, 50), "obs_interval_ms_p99": pct(interval, 99),
                "learn_s": time.perf_counter() - t1, "learn_train_steps": lm.get("train_steps", 0.0),
                "link": m["link"]})
            e = episodes[-1]
            print(f"episode {ep + 1}: {e['steps']} steps ({e['end_reason']}), cycle p50/p99 {e['cycle_ms_p50']:.1f}/"
                  f"{e['cycle_ms_p99']:.1f} ms, MPC p50/p99 {e['mpc_ms_p50']:.1f}/{e['mpc_ms_p99']:.1f} ms, "
                  f"iterations {e['iterations_mean']:.2f} {e['iterations_hist']}, misses {e['deadline_misses']}, "
                  f"invalid {e['invalid_transitions']}, learn {e['learn_s']:.1f} s", flush=True)
    finally:
        link.close()
        server_stats = stop_server(server)
    load1 = os.getloadavg()
    a = {k: np.asarray(v, np.float64) for k, v in all_steps.items()}
    n = int(a["cycle"].size)
    dev = jax.devices()[0]
    result = {
        "what": "host loop vs simulated robot in real time (20 Hz wall clock, separate process, UDP loopback)",
        "settings": {"candidates": args.candidates, "horizon": cfg.horizon, "iterations_max": args.iterations,
                     "control_period_ms": cfg.control_period_s * 1e3, "send_margin_ms": args.send_margin_ms,
                     "episode_length": args.episode_length, "terminate_on_clip": args.clip,
                     "learning_between_episodes": not args.no_learn, "snapshot": args.snapshot,
                     "obs_stats": bool(scale), "sim_ema_alpha": args.ema_alpha},
        "machine": {"platform": dev.platform, "device_kind": dev.device_kind, "jax": jax.__version__,
                    "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "matmul_precision": args.matmul_precision, "loadavg_start": load0, "loadavg_end": load1},
        "compile_s": warm, "wall_s": time.perf_counter() - t_run,
        "steps": n,
        "cycle_ms": {"p50": pct(a["cycle"], 50), "p90": pct(a["cycle"], 90), "p99": pct(a["cycle"], 99),
                     "max": float(a["cycle"].max()) if n else None},
        "mpc_ms": {"p50": pct(a["mpc"], 50), "p90": pct(a["mpc"], 90), "p99": pct(a["mpc"], 99),
                   "max": float(a["mpc"].max()) if n else None},
        "observe_ms": {"p50": pct(a["observe"], 50), "p99": pct(a["observe"], 99)},
        "iteration_ms": {"p50": pct(a["iter_time"], 50), "p99": pct(a["iter_time"], 99)},
        "iterations": {"mean": float(a["iterations"].mean()) if n else None,
                       "hist": [int(np.sum(a["iterations"] == k)) for k in range(args.iterations + 1)],
                       "all_K_fraction": float(np.mean(a["iterations"] == args.iterations)) if n else None},
        "obs_interval_ms": {"p50": pct(a["interval"], 50), "p99": pct(a["interval"], 99),
                            "max": float(a["interval"].max()) if a["interval"].size else None},
        "deadline_misses": int(sum(e["deadline_misses"] for e in episodes)),
        "deadline_misses_per_episode": [e["deadline_misses"] for e in episodes],
        "invalid_transitions": int(sum(e["invalid_transitions"] for e in episodes)),
        "episodes": episodes,
        "host_link_counters": {k: v for k, v in link.counters.items() if v},
        "robot": {k: server_stats.get(k) for k in ("ticks", "tick_overruns", "max_tick_late_s", "watchdog_stops",
                                                   "episodes", "steps", "falls", "out_of_field", "estops")},
    }
    write_json_atomic(args.out, result)
    md = os.path.splitext(args.out)[0] + ".md"
    r = result
    lines = [
        "# Quadruped host loop in real time", "",
        f"`python scripts/quadruped_realtime.py {' '.join(argv if argv is not None else sys.argv[1:])}` — "
        f"{r['machine']['platform']} ({r['machine']['device_kind']}, {r['machine']['cpu']}, {r['machine']['cores']} "
        f"cores, load average {load0[0]:.1f} → {load1[0]:.1f}), jax {jax.__version__}, matmul precision "
        f"{args.matmul_precision}. The simulated robot runs in real time in its own process "
        f"(`envs.quadruped_sim.serve(mode='realtime')`, ema_alpha {args.ema_alpha}); host and robot share the machine.",
        "",
        f"Settings: {args.candidates} candidates, H = {cfg.horizon}, K ≤ {args.iterations}, 50 ms period, send margin "
        f"{args.send_margin_ms} ms, {len(episodes)} episodes of ≤ {args.episode_length} steps "
        f"({'r1/r2 clip ends an episode' if args.clip else 'no r1/r2 clip termination'}), learning between episodes: "
        f"{not args.no_learn}, parameters: {'snapshot ' + os.path.basename(args.snapshot) if args.snapshot else 'untrained'}.",
        "", "| quantity | p50 | p90 | p99 | max |", "|---|---|---|---|---|",
        f"| control cycle (OBS in → CMD out), ms | {r['cycle_ms']['p50']:.2f} | {r['cycle_ms']['p90']:.2f} | "
        f"{r['cycle_ms']['p99']:.2f} | {r['cycle_ms']['max']:.2f} |",
        f"| MPC alone (solve_until), ms | {r['mpc_ms']['p50']:.2f} | {r['mpc_ms']['p90']:.2f} | {r['mpc_ms']['p99']:.2f} "
        f"| {r['mpc_ms']['max']:.2f} |",
        f"| one AccelMPPI iteration, ms | {r['iteration_ms']['p50']:.2f} | | {r['iteration_ms']['p99']:.2f} | |",
        f"| encode + adversary + λ, ms | {r['observe_ms']['p50']:.2f} | | {r['observe_ms']['p99']:.2f} | |",
        f"| interval between OBS arrivals, ms | {r['obs_interval_ms']['p50']:.2f} | | {r['obs_interval_ms']['p99']:.2f} "
        f"| {r['obs_interval_ms']['max']:.2f} |", "",
        f"{n} timed steps; iterations per step: mean {r['iterations']['mean']:.3f}, histogram over 0..K "
        f"{r['iterations']['hist']} (all K in {100 * r['iterations']['all_K_fraction']:.1f} % of the steps); deadline "
        f"misses (CMD later than 50 ms after its OBS): {r['deadline_misses']} in all, per episode "
        f"{r['deadline_misses_per_episode']}; transitions without a matching observation: {r['invalid_transitions']}.",
        f"Robot side: {r['robot']}.", "",
        "| episode | steps | end | cycle p50/p99 ms | MPC p50/p99 ms | iterations mean | misses | invalid | learn s |",
        "|---|---|---|---|---|---|---|---|---|"]
    for e in episodes:
        lines.append(f"| {e['episode']} | {e['steps']} | {e['end_reason']} | {e['cycle_ms_p50']:.2f}/{e['cycle_ms_p99']:.2f} | "
                     f"{e['mpc_ms_p50']:.2f}/{e['mpc_ms_p99']:.2f} | {e['iterations_mean']:.3f} | {e['deadline_misses']} | "
                     f"{e['invalid_transitions']} | {e['learn_s']:.1f} |")
    with open(md, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {args.out} and {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
