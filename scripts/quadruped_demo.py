"""The learning demonstration on the simulated quadruped (paper, "Real-robot demonstration", re-done in
simulation): LiRA with the state-dependent λ learns stride and stiffness through the real host loop and
UDP link against ``envs.quadruped_sim`` in lock-step, then the models before / in the middle / after
learning (the paper's 0 min / 40 min / 80 min) are tested under the ~30 N and ~150 N periodic forces.

    python scripts/quadruped_demo.py [--minutes 60] [--run-dir runs/quadruped_demo] [--out results/quadruped]
                                     [--resume] [--eval-only] [--seed 0]

1. Calibration: fixed q-VAE input statistics (mean, std per dimension) from scripted simulator episodes
   (standing, stepping, random smooth actions, pushes up to 150 N) -> ``results/quadruped/quadruped_obs_stats.json``.
2. Training: ``lira_jax.quadruped.host.HostLoop`` (paper settings: 256 candidates, H = 12, K = 4, warm start,
   exploration noise, replay of the whole buffer once per episode in minibatches of 32, checkpoint every
   episode) against ``python -m envs.quadruped_sim --mode lockstep`` started as a separate process, for
   ``--minutes`` of wall clock (the episode in progress when time is up is finished first). Parameter
   snapshots every ``--snapshot-robot-s`` seconds of robot time (the paper's "minutes" are robot time).
3. Tests: every snapshot on the simulator's Python API (the same ``Controller``: plan mean, no noise, all K
   iterations) for 600 steps under ``NOMINAL_TEST_FORCE`` (30 N) and ``LARGE_TEST_FORCE`` (150 N) pulses;
   a test ends early only if the robot falls or leaves the field (as in the paper's tests); the step at
   which r1's or r2's clip would have ended a training episode is recorded.
4. Outputs (small, committed): ``results/quadruped/quadruped_demo.json``, ``results/quadruped/quadruped_demo.md`` and the
   figures ``results/quadruped/quadruped_demo_learning.png`` (disturbance scale, λ and episode length over learning),
   ``results/quadruped/quadruped_demo_tests.png`` (responses of the three models) and
   ``results/quadruped/quadruped_demo_progress.png`` (test returns of every snapshot). Large files (checkpoints,
   snapshots, traces) stay in ``--run-dir``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import socket
import subprocess
import sys
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


# --------------------------------------------------------------------------------------------------
# 1. calibration
# --------------------------------------------------------------------------------------------------
def sim_config(args):
    from envs.quadruped_sim import QuadrupedConfig

    return QuadrupedConfig(ema_alpha=args.ema_alpha)


def calibrate(seed: int, sim_cfg, steps: int = 300) -> dict:
    """Observation statistics from scripted episodes of the simulator (no learning involved)."""
    from envs.quadruped_sim import PeriodicForce, QuadrupedSim
    from lira_jax.quadruped.host import observation_statistics

    rng = np.random.default_rng(seed)
    sim = QuadrupedSim(seed=seed, config=sim_cfg)
    big = PeriodicForce(150.0, period_s=2.0)
    small = PeriodicForce(30.0, period_s=2.0)
    scenarios = {
        "stand_150N": (lambda t, a: np.array([0, 0, a[2], a[3]]), big),
        "step_stiff_150N": (lambda t, a: np.array([0.06, 0.0, 1.0, 1.0]), big),
        "random_30N": (None, small),
        "random_noise": (None, None),
    }
    obs_all = []
    for i, (name, (policy, force)) in enumerate(scenarios.items()):
        for rep in range(2):
            obs = sim.reset(seed=seed + 10 * i + rep)
            a = rng.uniform(-1, 1, 4) * 0.3
            obs_all.append(obs)
            for k in range(steps):
                a = np.clip(0.9 * a + 0.15 * rng.normal(size=4), -1, 1)
                act = policy(k, a) if policy is not None else a
                f = force(sim.time) if force is not None else rng.normal(0, 30, 2)
                obs, info = sim.step(act, f)
                obs_all.append(obs)
                if info["terminated"]:
                    break
    return observation_statistics(np.asarray(obs_all))


# --------------------------------------------------------------------------------------------------
# 2. training
# --------------------------------------------------------------------------------------------------
def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def start_server(port: int, seed: int, ema_alpha: float, log_path: str) -> subprocess.Popen:
    """The simulated robot as its own process (``envs.quadruped_sim.serve`` in lock-step mode)."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    log = open(log_path, "a")
    # SIGINT sets serve()'s stop event (explicitly: a background process may have inherited SIGINT ignored)
    code = ("import json, signal, threading; from envs.quadruped_sim import serve, QuadrupedConfig; "
            "ev = threading.Event(); signal.signal(signal.SIGINT, lambda *a: ev.set()); "
            f"print(json.dumps(serve(port={port}, mode='lockstep', seed={seed}, stop=ev, "
            f"config=QuadrupedConfig(ema_alpha={ema_alpha!r}), log=print), default=str), flush=True)")
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)


def stop_server(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(2)  # SIGINT: the server prints its statistics and exits
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def train(args, cfg, run_dir: str) -> dict:
    from lira_jax.quadruped import host as H

    state_path = os.path.join(run_dir, "demo_state.json")
    demo = {"train_wall_s": 0.0, "snapshots": []}
    if args.resume and os.path.exists(state_path):
        with open(state_path) as f:
            demo = json.load(f)
    snap_dir = os.path.join(run_dir, "snapshots")
    os.makedirs(snap_dir, exist_ok=True)
    budget = args.minutes * 60.0 - demo["train_wall_s"]
    if budget <= 0:
        print(f"training budget already used ({demo['train_wall_s'] / 60:.1f} min)")
        return demo
    port = free_udp_port()
    server = start_server(port, args.seed, args.ema_alpha, os.path.join(run_dir, "server.log"))
    loop = H.HostLoop(cfg, log=lambda line: print(line, flush=True))
    stop = threading.Event()
    t0 = time.perf_counter()
    base_wall = demo["train_wall_s"]

    def save_state():
        demo["train_wall_s"] = base_wall + time.perf_counter() - t0
        from lira_jax.runio import write_json_atomic
        write_json_atomic(state_path, demo)

    def snapshot(episode, state, robot_time):
        path = os.path.join(snap_dir, f"episode_{episode:05d}.msgpack")
        H.save_snapshot(path, state)
        demo["snapshots"].append({"episode": episode, "robot_time_s": robot_time, "path": path})

    def on_episode(episode, state, row):
        last = demo["snapshots"][-1]["robot_time_s"] if demo["snapshots"] else 0.0
        if row["robot_time_s"] - last >= args.snapshot_robot_s:
            snapshot(episode, state, row["robot_time_s"])
        if time.perf_counter() - t0 >= budget:
            stop.set()  # checked before the next episode: the run ends with this episode's checkpoint
            if demo["snapshots"][-1]["episode"] != episode:
                snapshot(episode, state, row["robot_time_s"])
        save_state()

    if not demo["snapshots"]:
        st, _, _ = loop.init()
        snapshot(0, st, 0.0)
    try:
        loop.run(("127.0.0.1", port), run_dir, resume=args.resume, stop=stop, on_episode=on_episode,
                 link_config={"handshake_timeout_s": 60.0})
    except H.Interrupted:
        pass
    finally:
        save_state()
        stop_server(server)
    return demo


# --------------------------------------------------------------------------------------------------
# 3. tests
# --------------------------------------------------------------------------------------------------
def test_model(loop, light, force, seed: int, sim_cfg, steps: int = 600) -> dict:
    """One test episode on the simulator's Python API: plan mean (no noise), all K iterations."""
    import jax

    from envs.quadruped_sim import QuadrupedSim
    from lira_jax.quadruped import OBS_LAYOUT
    from lira_jax.quadruped import rewards as R

    sim = QuadrupedSim(seed=seed, config=sim_cfg)
    obs = sim.reset(seed=seed)
    ctrl = loop.controller
    ps = ctrl.planner_init()
    key = jax.random.key(10_000 + seed)
    tr = {k: [] for k in ("t", "force", "disp", "a_bar", "stride", "stiffness", "r", "lam", "sum_p", "sum_f", "tilt")}
    first_clip = None
    info = {"fallen": False, "out_of_field": False}
    for t in range(steps):
        rec, ps = ctrl.act(light, ps, obs, key, math.inf, False, None, t)
        f = np.asarray(force(sim.time))
        obs, info = sim.step(rec.action, f)
        r, clip = R.reward_and_done(obs, np)
        pos, frc = R.clip_ratios(obs, np)
        if clip and first_clip is None:
            first_clip = t + 1
        tr["t"].append(sim.time), tr["force"].append(f), tr["disp"].append(info["displacement_xy"])
        tr["a_bar"].append(obs[OBS_LAYOUT["prev_action"]]), tr["stride"].append(info["stride"])
        tr["stiffness"].append(info["stiffness"]), tr["r"].append(r), tr["lam"].append(rec.lam)
        tr["sum_p"].append(pos * R.POSITION_SCALE), tr["sum_f"].append(frc * R.FORCE_SCALE)
        tr["tilt"].append(info["tilt_deg"])
        if info["terminated"]:
            break
    tr = {k: np.asarray(v, np.float64) for k, v in tr.items()}
    disp = np.linalg.norm(tr["disp"], axis=1)
    summary = {"steps": int(len(tr["t"])), "return": float(tr["r"].sum()),
               "return_until_clip": float(tr["r"][:first_clip].sum()) if first_clip else float(tr["r"].sum()),
               "fell": bool(info["fallen"]), "out_of_field": bool(info["out_of_field"]),
               "first_clip_step": first_clip, "max_displacement_m": float(disp.max()),
               "final_displacement_m": float(disp[-1]), "mean_abs_stride_m": np.abs(tr["stride"]).mean(0).tolist(),
               "walking_fraction": float(np.mean(np.any(np.abs(tr["stride"]) > 0, axis=1))),
               "mean_stiffness_N_per_m": tr["stiffness"].mean(0).tolist(),
               "max_sum_p_m": float(tr["sum_p"].max()), "max_sum_f_N": float(tr["sum_f"].max()),
               "mean_lambda": float(tr["lam"].mean()), "max_tilt_deg": float(tr["tilt"].max())}
    return {"summary": summary, "trace": tr}


def evaluate(args, cfg, demo: dict, run_dir: str) -> dict:
    from envs.quadruped_sim import LARGE_TEST_FORCE, NOMINAL_TEST_FORCE
    from lira_jax.quadruped import host as H

    loop = H.HostLoop(cfg, log=None)
    fresh, _, _ = loop.init()
    loop.warmup(fresh)
    forces = {"30N": NOMINAL_TEST_FORCE, "150N": LARGE_TEST_FORCE}
    snaps = demo["snapshots"]
    final_t = snaps[-1]["robot_time_s"]
    mid = min(snaps, key=lambda s: abs(s["robot_time_s"] - final_t / 2))
    chosen = {"before": snaps[0], "middle": mid, "after": snaps[-1]}
    results, traces = [], {}
    for s in snaps:
        light = H.load_snapshot(s["path"], fresh)
        entry = {"episode": s["episode"], "robot_time_s": s["robot_time_s"], "tests": {}}
        for fname, force in forces.items():
            out = test_model(loop, light, force, seed=args.seed + 500, sim_cfg=sim_config(args))
            entry["tests"][fname] = out["summary"]
            for label, c in chosen.items():
                if c["episode"] == s["episode"]:
                    traces[(label, fname)] = out["trace"]
        results.append(entry)
        print(f"snapshot episode {s['episode']} ({s['robot_time_s'] / 60:.1f} min robot time): " + ", ".join(
            f"{k}: return {v['return']:.0f}, steps {v['steps']}, fell {v['fell']}, clip {v['first_clip_step']}"
            for k, v in entry["tests"].items()), flush=True)
    np.savez_compressed(os.path.join(run_dir, "test_traces.npz"),
                        **{f"{l}_{f}_{k}": v for (l, f), tr in traces.items() for k, v in tr.items()})
    return {"snapshots": results, "chosen": {k: v["episode"] for k, v in chosen.items()}, "traces": traces}


# --------------------------------------------------------------------------------------------------
# 4. figures and write-up
# --------------------------------------------------------------------------------------------------
def figures(history, ev, out_dir, sigma0_n: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = np.array([h["episode"] for h in history])
    rt = np.array([h["robot_time_s"] for h in history]) / 60.0
    ds = np.array([np.nan if h["dscale_N"] is None else h["dscale_N"] for h in history])
    lam = np.array([np.nan if h["lambda_mean"] is None else h["lambda_mean"] for h in history])
    steps = np.array([h["steps"] for h in history])

    def smooth(x, n):
        if len(x) < n:
            return x
        k = np.ones(n) / n
        xv = np.where(np.isnan(x), 0.0, x)
        w = np.convolve(~np.isnan(x), k, "same")
        return np.convolve(xv, k, "same") / np.maximum(w, 1e-9)

    n = max(1, len(ep) // 40)
    paths = {}
    fig, ax = plt.subplots(3, 1, figsize=(7.5, 7.5), sharex=True)
    ax[0].plot(rt, ds, ".", ms=2, alpha=0.4, color="C0")
    ax[0].plot(rt, smooth(ds, n), color="C0", label=f"std of d per episode (moving mean of {n})")
    ax[0].axhline(sigma0_n, color="k", ls="--", lw=0.8, label=f"nominal σ0 = {sigma0_n:.0f} N")
    ax[0].axhline(150 / math.sqrt(3), color="r", ls=":", lw=0.8, label="uniform on ±150 N (86.6 N)")
    ax[0].set_ylabel("disturbance scale (N)")
    ax[0].legend(fontsize=7)
    ax[1].plot(rt, lam, ".", ms=2, alpha=0.4, color="C1")
    ax[1].plot(rt, smooth(lam, n), color="C1")
    ax[1].set_ylabel("mean λ(s) over the episode")
    ax[1].set_ylim(-0.02, 1.02)
    ax[2].plot(rt, steps, ".", ms=2, alpha=0.4, color="C2")
    ax[2].plot(rt, smooth(steps.astype(float), n), color="C2")
    ax[2].set_ylabel("episode length (steps)")
    ax[2].set_xlabel("robot time collected (min; 600 steps = 0.5 min)")
    fig.suptitle("LiRA (state-dependent λ) on the simulated quadruped: learning phase")
    fig.tight_layout()
    paths["learning"] = os.path.join(out_dir, "quadruped_demo_learning.png")
    fig.savefig(paths["learning"], dpi=90)
    plt.close(fig)

    labels = ("before", "middle", "after")
    colors = {"before": "C7", "middle": "C0", "after": "C3"}
    rows = [("force", "virtual force (N)"), ("disp", "body displacement (m)"), ("a_bar", "stride ā^stp"),
            ("stiffness", "stiffness k (N/m)")]
    fig, ax = plt.subplots(len(rows), 2, figsize=(11, 9), sharex=True)
    for j, fname in enumerate(("30N", "150N")):
        for i, (k, title) in enumerate(rows):
            a = ax[i, j]
            for lab in labels:
                tr = ev["traces"].get((lab, fname))
                if tr is None:
                    continue
                if k == "force" and lab != "after":
                    continue
                y = tr[k][:, :2]
                epi = ev["chosen"][lab]
                name = f"{lab} (episode {epi})" if k != "force" else "test force"
                a.plot(tr["t"], y[:, 0], color=colors[lab] if k != "force" else "k", lw=0.9, label=name + " x")
                a.plot(tr["t"], y[:, 1], color=colors[lab] if k != "force" else "k", lw=0.9, ls="--",
                       label=name + " y")
            a.set_ylabel(title, fontsize=8)
            if i == 0:
                a.set_title(f"periodic test force {fname}")
            if i == 1:
                a.legend(fontsize=6, ncol=3)
        ax[-1, j].set_xlabel("time (s)")
    fig.tight_layout()
    paths["tests"] = os.path.join(out_dir, "quadruped_demo_tests.png")
    fig.savefig(paths["tests"], dpi=80)
    plt.close(fig)

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    for j, fname in enumerate(("30N", "150N")):
        t = [s["robot_time_s"] / 60 for s in ev["snapshots"]]
        ret = [s["tests"][fname]["return"] for s in ev["snapshots"]]
        fell = [s["tests"][fname]["fell"] for s in ev["snapshots"]]
        ax[j].plot(t, ret, "o-", ms=3)
        ax[j].plot([x for x, f in zip(t, fell) if f], [y for y, f in zip(ret, fell) if f], "rx", label="fell")
        ax[j].set_title(f"test return, {fname} pulses (600 steps)")
        ax[j].set_xlabel("robot time collected (min)")
        ax[j].legend(fontsize=7)
    fig.tight_layout()
    paths["progress"] = os.path.join(out_dir, "quadruped_demo_progress.png")
    fig.savefig(paths["progress"], dpi=80)
    plt.close(fig)
    return paths


def _fmt(v, nd=2):
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def write_up(result: dict, path: str) -> None:
    t = result["training"]
    lines = [
        "# LiRA learning demonstration on the simulated quadruped", "",
        f"Generated by `python scripts/quadruped_demo.py {' '.join(result['argv'])}` on {result['machine']['cpu']} "
        f"({result['machine']['cores']} cores, shared with other work), jax {result['machine']['jax']} "
        f"({result['machine']['platform']}), matmul precision {result['machine']['matmul_precision']}.", "",
        "## Training", "",
        f"- {t['episodes']} episodes in {t['wall_min']:.1f} min of wall clock (lock-step, host loop over the UDP link "
        f"to `python -m envs.quadruped_sim --mode lockstep`); {t['steps']} control steps = "
        f"{t['robot_time_min']:.2f} min of robot time (the paper: 160 episodes, ~80 min of robot time).",
        f"- stored transitions {t['transitions']}; end reasons {t['end_reasons']}.",
        f"- wall time split: collect {t['collect_min']:.1f} min, learn {t['learn_min']:.1f} min, "
        f"checkpoints {t['checkpoint_min']:.1f} min.",
        f"- disturbance scale (std of d, N): first 10 % of the episodes {_fmt(t['dscale_first'])}, middle 10 % "
        f"{_fmt(t['dscale_mid'])}, last 10 % {_fmt(t['dscale_last'])}; mean λ: {_fmt(t['lambda_first'])} → "
        f"{_fmt(t['lambda_mid'])} → {_fmt(t['lambda_last'])}; mean episode length {_fmt(t['len_first'], 1)} → "
        f"{_fmt(t['len_mid'], 1)} → {_fmt(t['len_last'], 1)} steps.", "",
        "![learning](quadruped_demo_learning.png)", "",
        "## Tests under the periodic forces (600 steps = 30 s, no exploration noise, K = 4)", "",
        "| model | episode | robot time (min) | force | return | steps | fell | r1/r2 clip at step | max displ. (m) "
        "| walking fraction | mean stiffness x/y (N/m) | max ‖Σp‖ (m) | max Σ‖f‖ (N) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    chosen = result["tests"]["chosen"]
    by_ep = {s["episode"]: s for s in result["tests"]["snapshots"]}
    for lab in ("before", "middle", "after"):
        s = by_ep[chosen[lab]]
        for fname, v in s["tests"].items():
            lines.append(f"| {lab} | {s['episode']} | {s['robot_time_s'] / 60:.2f} | {fname} | {v['return']:.0f} | "
                         f"{v['steps']} | {_fmt(v['fell'])} | {_fmt(v['first_clip_step'])} | "
                         f"{v['max_displacement_m']:.2f} | {v['walking_fraction']:.2f} | "
                         f"{v['mean_stiffness_N_per_m'][0]:.0f}/{v['mean_stiffness_N_per_m'][1]:.0f} | "
                         f"{v['max_sum_p_m']:.3f} | {v['max_sum_f_N']:.0f} |")
    lines += ["", "![tests](quadruped_demo_tests.png)", "", "![progress](quadruped_demo_progress.png)", "",
              result.get("discussion", ""), ""]
    with open(path, "w") as f:
        f.write("\n".join(lines))


def summarize_training(history, wall_s) -> dict:
    n = len(history)
    k = max(1, n // 10)

    def mean(key, part):
        vals = [h[key] for h in part if h[key] is not None]
        return float(np.mean(vals)) if vals else None

    first, mid, last = history[:k], history[n // 2 - k // 2: n // 2 - k // 2 + k], history[-k:]
    reasons = {}
    for h in history:
        reasons[h["end_reason"]] = reasons.get(h["end_reason"], 0) + 1
    return {"episodes": n, "steps": int(sum(h["steps"] for h in history)),
            "transitions": int(sum(h["transitions"] for h in history)),
            "robot_time_min": sum(h["steps"] for h in history) * 0.05 / 60, "wall_min": wall_s / 60,
            "collect_min": sum(h["collect_s"] for h in history) / 60,
            "learn_min": sum(h["learn_s"] for h in history) / 60,
            "checkpoint_min": sum(h.get("checkpoint_s", 0.0) for h in history) / 60,
            "end_reasons": reasons,
            "dscale_first": mean("dscale_N", first), "dscale_mid": mean("dscale_N", mid),
            "dscale_last": mean("dscale_N", last), "lambda_first": mean("lambda_mean", first),
            "lambda_mid": mean("lambda_mean", mid), "lambda_last": mean("lambda_mean", last),
            "len_first": mean("steps", first), "len_mid": mean("steps", mid), "len_last": mean("steps", last),
            "deadline_misses": int(sum(h["deadline_misses"] for h in history))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of the training phase")
    p.add_argument("--run-dir", default=os.path.join(ROOT, "runs", "quadruped_demo"))
    p.add_argument("--out", default=os.path.join(ROOT, "results", "quadruped"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--snapshot-robot-s", type=float, default=60.0,
                   help="save a parameter snapshot every this many seconds of robot time (default 60)")
    p.add_argument("--candidates", type=int, default=256)
    p.add_argument("--rho", type=float, default=1.5, help="light-robust tolerance (paper 1.5)")
    p.add_argument("--ema-alpha", type=float, default=0.02,
                   help="the simulated robot's action smoothing per 100 Hz tick (QuadrupedConfig.ema_alpha; "
                        "default 0.02: time constant 0.5 s; the simulator's own default is 0.2)")
    p.add_argument("--checkpoint-every", type=int, default=10,
                   help="checkpoint every N episodes (default 10: orbax costs ~0.5 s per save, as much as a "
                        "short episode's learning; the stop at the end of the budget always checkpoints)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--eval-only", action="store_true", help="skip training; test the snapshots of --run-dir")
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_default_matmul_precision", "highest")
    from lira_jax.quadruped import host as H
    from lira_jax.runio import read_jsonl, write_json_atomic

    os.makedirs(args.run_dir, exist_ok=True)
    os.makedirs(args.out, exist_ok=True)
    stats_path = os.path.join(args.out, "quadruped_obs_stats.json")
    if os.path.exists(stats_path) and (args.resume or args.eval_only):
        with open(stats_path) as f:
            stats = json.load(f)
    else:
        t = time.perf_counter()
        stats = calibrate(args.seed, sim_config(args))
        stats = {k: ([round(x, 5) for x in v] if isinstance(v, list) else v) for k, v in stats.items()}
        write_json_atomic(stats_path, stats)
        print(f"calibration: {stats['count']} observations in {time.perf_counter() - t:.1f} s", flush=True)
    shift, scale = H.load_obs_statistics(stats_path)
    cfg = H.HostConfig(episodes=1_000_000, lockstep=True, seed=args.seed, num_candidates=args.candidates, rho=args.rho,
                       obs_shift=shift, obs_scale=scale, checkpoint_every=args.checkpoint_every)
    if not args.eval_only:
        demo = train(args, cfg, args.run_dir)
    else:
        with open(os.path.join(args.run_dir, "demo_state.json")) as f:
            demo = json.load(f)
    history = read_jsonl(os.path.join(args.run_dir, "metrics.jsonl"))
    t_eval = time.perf_counter()
    ev = evaluate(args, cfg, demo, args.run_dir)
    eval_s = time.perf_counter() - t_eval
    import envs.quadruped_sim  # noqa: F401  (mujoco version below)
    import mujoco

    from lira_jax.quadruped import learner as QL
    sigma0_n = QL.default_lira_config().sigma0 * 150.0
    paths = figures(history, ev, args.out, sigma0_n)
    dev = jax.devices()[0]
    result = {
        "argv": list(argv if argv is not None else sys.argv[1:]),
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "platform": dev.platform, "device_kind": dev.device_kind, "jax": jax.__version__,
                    "mujoco": mujoco.__version__, "matmul_precision": "highest"},
        "sim_config": {"ema_alpha": args.ema_alpha},
        "host_config": {k: v for k, v in H.checkpoint_config(cfg)["host"].items() if k not in ("obs_shift", "obs_scale")},
        "training": summarize_training(history, demo["train_wall_s"]),
        "episodes": {k: [h[k] if not isinstance(h[k], float) else round(h[k], 4) for h in history]
                     for k in ("episode", "steps", "robot_time_s", "dscale_N", "lambda_mean", "score", "end_reason",
                               "learn_s")},
        "tests": {"snapshots": ev["snapshots"], "chosen": ev["chosen"], "eval_wall_s": eval_s},
        "figures": {k: os.path.basename(v) for k, v in paths.items()},
    }
    notes = os.path.join(args.out, "quadruped_demo_discussion.md")
    write_json_atomic(os.path.join(args.out, "quadruped_demo.json"), result)
    result["discussion"] = open(notes).read() if os.path.exists(notes) else ""
    write_up(result, os.path.join(args.out, "quadruped_demo.md"))
    print("wrote", os.path.join(args.out, "quadruped_demo.json"), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
