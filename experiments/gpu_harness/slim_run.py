"""An evaluation-only copy of a sweep's run directory, small enough to move to another machine.

    python experiments/gpu_harness/slim_run.py RUN_DIR OUT_DIR [--episode N] [--tar OUT.tgz|OUT.txz]

Copies every file of RUN_DIR except its checkpoints (sweep.json, rollout, metrics.jsonl, invocations.jsonl,
eval.json, summaries, figures) and, for every group directory with checkpoints, writes the last (or episode N's)
checkpoint as an evaluation-only checkpoint (``lira_jax.checkpoint.slim``: no replay buffers, no optimizer
states; a 36-agent Tail2 paper checkpoint goes from 0.73 GB to ≈ 17 MB). ``python -m lira_jax.sweep <the run's
arguments> --out OUT_DIR --resume`` then evaluates and reports it without training: this is how a run trained on one
GPU machine is evaluated on the next one when the first was taken back before its evaluation. ``--tar`` also packs
OUT_DIR into one tarball, gzipped (.tgz, .tar.gz: fast) or xz-compressed (.txz, .tar.xz: ≈ 10 % smaller, a 36-agent
copy 12.0 instead of 13.3 MB, and slower). ``tar xf`` unpacks either.
"""
from __future__ import annotations

import argparse
import os
import sys
import tarfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

TAR_MODES = ((".tgz", "w:gz"), (".tar.gz", "w:gz"), (".txz", "w:xz"), (".tar.xz", "w:xz"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir")
    ap.add_argument("out_dir")
    ap.add_argument("--episode", type=int, default=None, help="which checkpoint (default: each group's latest)")
    ap.add_argument("--tar", default=None, help="also write OUT_DIR as this .tgz / .tar.gz / .txz / .tar.xz")
    args = ap.parse_args(argv)
    mode = None
    if args.tar:
        mode = next((m for ends, m in TAR_MODES if args.tar.endswith(ends)), None)
        if mode is None:
            ap.error(f"--tar {args.tar}: the name must end in one of {', '.join(e for e, _ in TAR_MODES)}")
    from lira_jax import checkpoint

    try:
        groups = checkpoint.slim_run(args.run_dir, args.out_dir, args.episode)
    except (FileNotFoundError, FileExistsError) as e:
        ap.error(str(e))
    for rel, ep in groups:
        print(f"{rel}: checkpoint of episode {ep}, evaluation-only")
    if args.tar:
        with tarfile.open(args.tar, mode) as t:
            t.add(args.out_dir, arcname=".")
        print(f"{args.tar}: {os.path.getsize(args.tar) / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
