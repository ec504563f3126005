"""Where the GPU time of one control step of the training policy goes: a device trace, by kernel.

Builds the host driver's policy step exactly as ``scripts/benchmarks/policy.py`` does (the sweep's Tail3 paper
configuration, 36 agents, 1024 candidates, K = 4, H = 12, unrolled planner), records ``--calls`` calls
with ``jax.profiler.trace`` and reads the trace back (``*.trace.json.gz``, no TensorBoard needed):

* per call: the number of device kernels, their summed duration, the span from the first kernel's start
  to the last kernel's end, and the idle time between kernels inside that span;
* the kernels grouped by name (top ``--top`` by total time);
* the compiled program's op counts (fusions, custom calls such as cuBLAS GEMMs, sorts, while loops).

XLA flags are read when the backend starts, so compare flag settings in separate processes, e.g.
``XLA_FLAGS=--xla_gpu_enable_command_buffer= python experiments/collect_diagnosis/profile_policy.py --label
no-graphs``. The fused Pallas rollout: ``python experiments/pallas_rollout/with_kernel.py --rollout pallas
experiments/collect_diagnosis/profile_policy.py --label pallas``.
Every run appends one record to ``--out`` (JSON lines) and rewrites the Markdown table next to it.

    python experiments/collect_diagnosis/profile_policy.py [--agents 36] [--calls 20] [--label default]
        [--out experiments/collect_diagnosis/results/profile_policy_<platform>.jsonl]
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import itertools
import json
import os
import re
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)


def device_kernels(trace: dict):
    """(name, start µs, duration µs) of every complete event on a device (GPU/TPU) process of a trace."""
    names = {}
    for ev in trace.get("traceEvents", []):
        if ev.get("ph") == "M" and ev.get("name") == "process_name":
            names[ev["pid"]] = str(ev.get("args", {}).get("name", ""))
    device = {pid for pid, n in names.items() if re.search(r"/device:(GPU|TPU)", n)}
    out = []
    for ev in trace.get("traceEvents", []):
        if ev.get("ph") == "X" and ev.get("pid") in device and "dur" in ev:
            out.append((ev["name"], float(ev["ts"]), float(ev["dur"])))
    out.sort(key=lambda e: e[1])
    return out


def split_calls(kernels, calls: int):
    """Group the kernels into ``calls`` bursts at the ``calls - 1`` largest gaps between them."""
    if not kernels or calls <= 1:
        return [kernels]
    gaps = sorted(range(1, len(kernels)),
                  key=lambda i: kernels[i][1] - (kernels[i - 1][1] + kernels[i - 1][2]), reverse=True)
    cuts = sorted(gaps[:calls - 1])
    bounds = [0] + cuts + [len(kernels)]
    return [kernels[a:b] for a, b in itertools.pairwise(bounds)]


def hlo_counts(text: str) -> dict:
    """Op counts of the entry computation and all computations it calls, from optimized HLO text."""
    ops = collections.Counter()
    for line in text.splitlines():
        m = re.match(r"\s*(ROOT\s+)?%?[\w.\-]+\s*=\s*[^=]*?\s(fusion|custom-call|sort|while|conditional|"
                     r"all-reduce|copy|dynamic-slice|dynamic-update-slice|dot|convolution|command-buffer)\(",
                     line)
        if m:
            ops[m.group(2)] += 1
    for target in re.findall(r'custom_call_target="([^"]+)"', text):
        ops[f"custom-call:{target}"] += 1
    return dict(ops)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=36)
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--candidates", type=int, default=1024)
    ap.add_argument("--looped", action="store_true", help="the planner's loops as XLA loops (default unrolled)")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--label", default="default")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.agents < 1 or args.calls < 1 or args.candidates < 4:
        ap.error("--agents and --calls must be >= 1, --candidates >= 4")

    import jax
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, os.path.join(ROOT, "scripts", "benchmarks"))  # policy.py: the policy step it profiles
    import policy as bench_policy

    from lira_jax import rollout

    jax.config.update("jax_default_matmul_precision", "highest")
    dev = jax.devices()[0]
    env, ag, state, _ = bench_policy.build(args.agents, not args.looped, args.candidates)
    params, hyper, planner = state.lira.params, state.lira.hyper, state.planner
    obs = jnp.asarray(np.asarray(env.reset_batch(jax.random.key(1), args.agents).obs, np.float32))
    policy = rollout.train_policy(ag, True)
    key = jax.random.split(jax.random.key(2), args.agents)
    act = jax.jit(lambda p, h, pl, o, t: policy(p, h, pl, o, key, t)[1:])
    compiled = act.lower(params, hyper, planner, obs, 0).compile()
    counts = hlo_counts(compiled.as_text())
    for t in range(5):
        jax.device_get(act(params, hyper, planner, obs, t))
    wall = []
    with tempfile.TemporaryDirectory() as logdir:
        jax.profiler.start_trace(logdir)
        for t in range(args.calls):
            t0 = time.perf_counter()
            jax.device_get(act(params, hyper, planner, obs, t))
            wall.append(time.perf_counter() - t0)
            time.sleep(0.002)     # a clear gap between calls, so the trace splits into calls
        jax.profiler.stop_trace()
        files = glob.glob(os.path.join(logdir, "plugins", "profile", "*", "*.trace.json.gz"))
        if not files:
            raise SystemExit(f"no *.trace.json.gz written under {logdir}")
        with gzip.open(files[0], "rb") as f:
            trace = json.load(f)
    kernels = device_kernels(trace)
    per_call = split_calls(kernels, args.calls)
    rows = []
    for ks in per_call:
        if not ks:
            continue
        busy = sum(k[2] for k in ks)
        span = ks[-1][1] + ks[-1][2] - ks[0][1]
        rows.append({"kernels": len(ks), "busy_us": busy, "span_us": span})
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for name, _, dur in kernels:
        by_name[name][0] += 1
        by_name[name][1] += dur
    ncalls = max(len(rows), 1)
    top = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:args.top]
    med = (lambda xs: float(np.median(xs)) if xs else float("nan"))
    rec = {"label": args.label, "xla_flags": os.environ.get("XLA_FLAGS", ""), "platform": dev.platform,
               "device_kind": dev.device_kind, "jax": jax.__version__, "agents": args.agents,
               "candidates": args.candidates, "unrolled": not args.looped, "calls": args.calls,
               "wall_ms_median": float(np.median(wall) * 1e3),
               "kernels_per_call": med([r["kernels"] for r in rows]),
               "busy_ms_per_call": med([r["busy_us"] for r in rows]) / 1e3,
               "span_ms_per_call": med([r["span_us"] for r in rows]) / 1e3,
               "hlo_ops": counts,
               "top_kernels": [{"name": n[:120], "per_call": c / ncalls, "us_per_call": d / ncalls,
                                 "us_each": d / max(c, 1)} for n, (c, d) in top]}
    out = args.out or f"experiments/collect_diagnosis/results/profile_policy_{dev.platform}.jsonl"
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "a") as f:
        f.write(json.dumps(rec) + "\n")
    print(json.dumps({k: v for k, v in rec.items() if k != "top_kernels"}), flush=True)
    write_markdown(out)


def write_markdown(path: str):
    with open(path) as f:
        recs = [json.loads(line) for line in f if line.strip()]
    md = ["# One control step of the training policy on the device, by kernel", "",
          ("`experiments/collect_diagnosis/profile_policy.py`: the host driver's jitted policy step (Tail3 paper "
           "configuration), a `jax.profiler` device trace over the calls; per call medians. *busy* is the summed "
           "kernel time, "
          "*span* first kernel start to last kernel end, *wall* the host-timed call (observation in, action "
          "and disturbance out)."), "",
          "| label | XLA_FLAGS | device | agents | planner | kernels | busy ms | span ms | wall ms | HLO ops |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in recs:
        ops = ", ".join(f"{k} {v}" for k, v in sorted(r["hlo_ops"].items()) if ":" not in k)
        md.append(f"| {r['label']} | `{r['xla_flags'] or '-'}` | {r['device_kind']} | {r['agents']} | "
                  f"{'unrolled' if r['unrolled'] else 'loops'} | {r['kernels_per_call']:.0f} | "
                  f"{r['busy_ms_per_call']:.2f} | {r['span_ms_per_call']:.2f} | {r['wall_ms_median']:.2f} | {ops} |")
    for r in recs:
        md += ["", f"## Top kernels: {r['label']} ({r['device_kind']}, {r['agents']} agents)", "",
               "| kernel | per call | µs per call | µs each |", "|---|---|---|---|"]
        for k in r["top_kernels"]:
            name = k["name"].replace("|", "\\|")
            md.append(f"| `{name}` | {k['per_call']:.1f} | {k['us_per_call']:.1f} | {k['us_each']:.2f} |")
    with open(path.replace(".jsonl", ".md"), "w") as f:
        f.write("\n".join(md) + "\n")


if __name__ == "__main__":
    main()
