"""Training episodes of several programs at once on one card, each its own process, against one program alone.

The question in one run: a group of 12 agents keeps the card busy a third of a control step or less (the
policy step is launch-latency bound, experiments/collect_diagnosis/results/profile_policy_gpu.md; the native physics
runs on the host), so do separate programs, e.g. the three conditions of Tail3 as three processes
(`experiments/concurrency/gpu_concurrent_session.sh`), overlap, and how does that compare with the 36 agents as one
vmapped program?

Every configuration is ``procs`` processes × ``agents`` agents of the sweep's paper trainer (``setup`` of
``scripts/benchmarks/episode.py``: Tail3, host collection with native MuJoCo, AccelMPPI 1024 candidates, K = 4,
H = 12). Each process compiles, runs a warm-up episode and a warm-up replay epoch over ``--fill`` rows per agent
(50,000: the mean buffer size over a 200-episode run), waits at a barrier with the others, then times ``--repeats`` episodes (collection + learning).
Per configuration: the medians per episode, the span (barrier to the last process's end) and the agent-episodes
per second of all processes together; the 200-episode estimate is 200 × span / repeats. The configurations run one
after the other in the same invocation, so their ratios are measured side by side on one card.

With ``--mps`` every configuration of more than one process runs a second time under NVIDIA's Multi-Process
Service (``nvidia-cuda-mps-control -d``, one daemon started after the plain configurations and stopped after the
last MPS one, its pipe and log directories under /tmp; a daemon left by a killed run is stopped first): without it the card time-slices between the processes' contexts, so their kernels never
run at the same time and only the idle gaps (host physics, launch latency) are filled; with it the kernels of
different processes may share the multiprocessors. A machine without the control program, or whose daemon does not
start, gets no MPS rows (said on stderr and in the JSON's ``info.mps``). MPS changes none of the card's settings and ends with the benchmark.

    python experiments/concurrency/bench_concurrent.py [--procs 1 3] [--agents 12] [--single 36] [--repeats 3]
        [--fill 50000] [--mps] [--out experiments/concurrency/results/bench_concurrent_<platform>.json]
    python experiments/concurrency/bench_concurrent.py --configs 1x36 2x18 3x12 ...
        (exactly these; ratios against the first 1xA)
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)


def _worker(idx, procs, agents, a, barrier, queue):
    """One process of a configuration: build, warm up, wait for the others, time ``a['repeats']`` episodes."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.85 / procs:.3f}")  # before the backend starts
    try:
        import jax
        import numpy as np

        sys.path.insert(0, os.path.join(ROOT, "scripts", "benchmarks"))  # episode.py: the sweep's trainer, benchmarked
        from episode import fill_buffers, setup

        jax.config.update("jax_default_matmul_precision", a["precision"])
        threads = max(1, min(4, (os.cpu_count() or 4) // procs))
        cap = a["fill"] + a["steps"] * (a["repeats"] + 2)
        tr, st = setup(agents, "host", a["steps"], cap, a["candidates"], a["task"], threads)
        keys = lambda i: jax.random.split(jax.random.fold_in(jax.random.key(idx), i), agents)  # noqa: E731
        t0 = time.perf_counter()
        st, ro = tr.collect(st, keys(0))
        st = fill_buffers(st, ro, a["fill"])
        st, _ = tr.learn(st, keys(1))
        warm_s = time.perf_counter() - t0
        barrier.wait(timeout=a["barrier_timeout"])
        start = time.time()
        eps = []
        for r in range(a["repeats"]):
            t0 = time.perf_counter()
            st, ro = tr.collect(st, keys(10 + 2 * r))
            t1 = time.perf_counter()
            st, m = tr.learn(st, keys(11 + 2 * r))
            jax.block_until_ready(st)
            t2 = time.perf_counter()
            eps.append(dict(collect_s=t1 - t0, learn_s=t2 - t1, policy_s=float(ro.policy_s), env_s=float(ro.env_s),
                            train_steps=float(np.mean(m["train_steps"]))))
        queue.put(dict(idx=idx, ok=True, warm_s=warm_s, start=start, end=time.time(), episodes=eps,
                       device=jax.devices()[0].device_kind, platform=jax.devices()[0].platform, threads=threads))
    except BaseException as e:  # the parent reports it; a broken barrier releases the others
        barrier.abort()
        queue.put(dict(idx=idx, ok=False, error=f"{type(e).__name__}: {e}"))


MPS_DIRS = dict(CUDA_MPS_PIPE_DIRECTORY="/tmp/lira_mps_pipe", CUDA_MPS_LOG_DIRECTORY="/tmp/lira_mps_log")


def mps_available() -> bool:
    return shutil.which("nvidia-cuda-mps-control") is not None


def mps_start() -> str | None:
    """Start the MPS control daemon (after stopping one a killed earlier run may have left); the spawned workers
    inherit its pipe directory through the environment, set here before they start. None, or why it failed (the
    environment is then restored, so the workers run without MPS)."""
    for d in MPS_DIRS.values():
        os.makedirs(d, exist_ok=True)
    os.environ.update(MPS_DIRS)
    subprocess.run(["nvidia-cuda-mps-control"], input="quit\n", text=True, capture_output=True, check=False)
    r = subprocess.run(["nvidia-cuda-mps-control", "-d"], capture_output=True, text=True, check=False)
    if r.returncode == 0:
        return None
    mps_stop()
    return f"nvidia-cuda-mps-control -d exited with {r.returncode}: {(r.stderr or r.stdout).strip()}"


def mps_stop() -> None:
    subprocess.run(["nvidia-cuda-mps-control"], input="quit\n", text=True, capture_output=True, check=False)
    for k in MPS_DIRS:
        os.environ.pop(k, None)


def run_config(procs: int, agents: int, a: dict) -> dict:
    ctx = mp.get_context("spawn")  # a fresh process per program: its own CUDA context, as the session script has
    barrier, queue = ctx.Barrier(procs), ctx.Queue()
    ps = [ctx.Process(target=_worker, args=(i, procs, agents, a, barrier, queue)) for i in range(procs)]
    for p in ps:
        p.start()
    res = [queue.get() for _ in ps]
    for p in ps:
        p.join()
    bad = [r for r in res if not r["ok"]]
    if bad:
        raise SystemExit(f"{procs} × {agents} agents: " + "; ".join(f"process {r['idx']}: {r['error']}" for r in bad))
    span = max(r["end"] for r in res) - min(r["start"] for r in res)
    eps = [e for r in res for e in r["episodes"]]
    med = lambda k: float(sorted(e[k] for e in eps)[len(eps) // 2])  # noqa: E731
    n = a["repeats"]
    return dict(procs=procs, agents_per_proc=agents, mps=False, agents=procs * agents, repeats=n, fill=a["fill"],
                device=res[0]["device"], platform=res[0]["platform"], threads_per_proc=res[0]["threads"],
                collect_s=med("collect_s"), learn_s=med("learn_s"), policy_s=med("policy_s"), env_s=med("env_s"),
                train_steps=med("train_steps"), warm_s=max(r["warm_s"] for r in res), span_s=span,
                agent_episodes_per_s=procs * agents * n / span, run_200_estimate_s=200 * span / n)


def parse_config(text: str, ap) -> tuple[int, int]:
    """``"PxA"`` (or ``P×A``) as ``(processes, agents per process)``, both at least 1; else a usage error."""
    parts = text.lower().replace("×", "x").split("x")
    if len(parts) != 2 or not all(p.strip().isdecimal() and p.strip().isascii() and int(p) >= 1 for p in parts):
        ap.error(f"--configs {text!r}: expected PROCESSESxAGENTS with both at least 1, e.g. 2x18")
    return int(parts[0]), int(parts[1])


def markdown(rows: list, info: dict, base) -> list:
    """The results table (``base``: the one-process row the ratios are against, or None)."""
    md = [f"# Programs at once on one card ({info['device']}, {info['task']}, precision {info['precision']})", "",
          f"Each process: the sweep's trainer, host collection, {info['candidates']} candidates, {info['steps']} control "
          f"steps, learning one epoch over {info['fill']}+ rows per agent; {info['repeats']} timed episodes after a "
          "barrier. Medians per episode over processes and repeats; throughput = all agent-episodes / span.", "",
          "| processes × agents | MPS | collect s | policy s | physics s | learn s | span s | agent-episodes/s | "
          + (f"vs 1 × {base['agents_per_proc']} | " if base else "vs one process | ") + "200-episode estimate |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['procs']} × {r['agents_per_proc']} | {'yes' if r['mps'] else 'no'} | {r['collect_s']:.2f} | {r['policy_s']:.2f} | "
                  f"{r['env_s']:.2f} | {r['learn_s']:.2f} | {r['span_s']:.1f} | {r['agent_episodes_per_s']:.2f} | "
                  + (f"{r['throughput_vs_1_proc']:.2f}× | " if "throughput_vs_1_proc" in r else "– | ")
                  + f"{r['run_200_estimate_s'] / 60:.1f} min |")
    return md


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--procs", type=int, nargs="+", default=[1, 3], help="process counts, each × --agents")
    ap.add_argument("--agents", type=int, default=12, help="agents per process (a condition's 12 seeds)")
    ap.add_argument("--single", type=int, nargs="*", default=[36],
                    help="also these agent counts as one program in one process (none: leave out)")
    ap.add_argument("--configs", nargs="+", default=None, metavar="PxA",
                    help="exactly these configurations, PROCESSES x AGENTS each (e.g. 1x36 2x18 3x12: the 36 agents "
                         "of Tail3 as one, two or three programs), instead of --procs/--agents/--single")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--fill", type=int, default=50_000, help="buffer rows per agent for the learning timing")
    ap.add_argument("--candidates", type=int, default=1024)
    ap.add_argument("--task", default="tail3")
    ap.add_argument("--precision", default="highest")
    ap.add_argument("--barrier-timeout", type=float, default=900.0)
    ap.add_argument("--mps", action="store_true",
                    help="also run each configuration of several processes under NVIDIA MPS (module docstring)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    for name in ("repeats", "steps", "fill", "candidates", "agents"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be at least 1 (got {getattr(args, name)})")
    if any(p < 1 for p in args.procs) or any(s < 1 for s in args.single):
        ap.error("--procs and --single take counts of at least 1")
    if args.configs is not None:
        configs = [parse_config(c, ap) for c in args.configs]
    else:
        configs = [(p, args.agents) for p in args.procs] + [(1, s) for s in args.single]
    a = dict(repeats=args.repeats, steps=args.steps, fill=args.fill, candidates=args.candidates, task=args.task,
             precision=args.precision, barrier_timeout=args.barrier_timeout)
    mps_note = "not asked"
    if args.mps:
        mps_note = "yes" if mps_available() else "asked, but no nvidia-cuda-mps-control on this machine"
    rows = []

    def record(r):
        print(json.dumps(r), flush=True)
        rows.append(r)

    for procs, agents in configs:
        record(run_config(procs, agents, a))
    mps_configs = [(p, n) for p, n in configs if p > 1] if mps_note == "yes" else []
    if mps_configs:  # one daemon for all of them, after the plain configurations
        err = mps_start()
        if err:
            mps_note = f"asked, but the daemon did not start ({err})"
        else:
            try:
                for procs, agents in mps_configs:  # the daemon is up: the workers spawned here are its clients
                    record(dict(run_config(procs, agents, a), mps=True))
            finally:
                mps_stop()
    if args.mps and mps_note != "yes":
        print(f"--mps: {mps_note}; no MPS configurations", file=sys.stderr)
    # the ratios' baseline: one process of --agents agents, or with --configs the first one-process configuration
    base_agents = args.agents if args.configs is None else next((n for p, n in configs if p == 1), None)
    base = next((r for r in rows if r["procs"] == 1 and r["agents_per_proc"] == base_agents), None)
    for r in rows:
        if base:
            r["throughput_vs_1_proc"] = r["agent_episodes_per_s"] / base["agent_episodes_per_s"]
    out = args.out or f"experiments/concurrency/results/bench_concurrent_{rows[0]['platform']}.json"
    info = dict(device=rows[0]["device"], platform=rows[0]["platform"], cpu_count=os.cpu_count(),
                precision=args.precision, task=args.task, candidates=args.candidates, steps=args.steps,
                fill=args.fill, repeats=args.repeats, mps=mps_note,
                time=time.strftime("%Y-%m-%dT%H:%M:%S"))
    from lira_jax.runio import write_results

    md = markdown(rows, info, base)
    write_results(out, dict(info=info, rows=rows), md)


if __name__ == "__main__":
    main()
