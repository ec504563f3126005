"""What a training-loop checkpoint costs the loop: ``RunCheckpointer.save`` with orbax's synchronous and
asynchronous (the default) writes, side by side.

The saved tree has the size of a Tail3 paper checkpoint halfway through the run: 36 agents × ``--rows`` buffer
rows (s, s', a, d, r: 54 float32 per row) plus a metric history of 36 × 100 rows. "returns" is the time the
episode loop waits; "written" the time until the checkpoint is committed on disk.

    python experiments/checkpoint_cost/bench_checkpoint.py [--rows 50000] [--repeats 3]
        [--out experiments/checkpoint_cost/results/bench_checkpoint_<platform>.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax.runio import write_results  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=36)
    ap.add_argument("--rows", type=int, default=50000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dir", default=None, help="where to write (default: a temporary folder under /tmp)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from lira_jax import buffer as buffer_lib
    from lira_jax.checkpoint import RunCheckpointer
    from lira_jax.train import Transition

    a, n = args.agents, args.rows
    cap = n + 500
    example = Transition(s=jnp.zeros(26), a=jnp.zeros(4), s_next=jnp.zeros(26), r=jnp.zeros(1), d=jnp.zeros(3))
    buffers = jax.vmap(lambda _: buffer_lib.init(cap, example))(jnp.arange(a))
    rng = np.random.default_rng(0)
    rows = jax.tree.map(lambda x: jnp.asarray(rng.random((a, n) + x.shape[2:], np.float32)), buffers.data)
    buffers = jax.vmap(buffer_lib.add)(buffers, rows)
    state = {"w": jnp.ones((a, 100, 100))}
    history = [{"agent": i, "episode": e, "score": 1.0, "gap": 2.0} for e in range(100) for i in range(a)]
    nbytes = sum(int(np.prod(x.shape)) * 4 for x in jax.tree.leaves(rows))
    root = tempfile.mkdtemp(dir=args.dir or "/tmp", prefix="bench_ckpt_")
    out_rows = []
    for async_save in (False, True):
        ck = RunCheckpointer(os.path.join(root, f"async_{async_save}"), {"bench": 1}, async_save=async_save)
        for ep in range(1, args.repeats + 1):
            t0 = time.perf_counter()
            ck.save(ep, state, buffers, jax.random.key(0), history)
            t1 = time.perf_counter()
            ck.wait()
            t2 = time.perf_counter()
            out_rows.append(dict(async_save=async_save, episode=ep, returns_s=t1 - t0, written_s=t2 - t0))
            print(json.dumps(out_rows[-1]), flush=True)
        ck.close()
    dev = jax.devices()[0]
    info = dict(platform=dev.platform, device_kind=dev.device_kind, cpu_count=os.cpu_count(), agents=a, rows=n,
                buffer_bytes=nbytes, repeats=args.repeats, dir=root)
    out = args.out or f"experiments/checkpoint_cost/results/bench_checkpoint_{dev.platform}.json"
    md = [f"# One training-loop checkpoint ({dev.platform}, {os.cpu_count()} CPU cores; "
          f"`experiments/checkpoint_cost/bench_checkpoint.py`)", "",
          f"{a} agents × {n} buffer rows ({nbytes / 1e9:.2f} GB) plus parameters and a {len(history)}-row history; "
          f"median of {args.repeats} saves.", "",
          "| orbax write | save returns after (s) | committed after (s) |", "|---|---|---|"]
    for mode in (False, True):
        rr = [r for r in out_rows if r["async_save"] == mode]
        md.append(f"| {'asynchronous (default)' if mode else 'synchronous'} | "
                  f"{np.median([r['returns_s'] for r in rr]):.2f} | {np.median([r['written_s'] for r in rr]):.2f} |")
    write_results(out, dict(info=info, rows=out_rows), md)


if __name__ == "__main__":
    main()
