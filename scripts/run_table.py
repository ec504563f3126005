"""Seed-mean training metrics of sweep runs at chosen episodes, as one Markdown table (for results/ READMEs).

    python scripts/run_table.py RUN_DIR/tail3 [RUN_DIR/tail3 ...] [--episodes 1 10 20 30] [--conditions proposal]
        [--keys lambda gap dscale dscale_robust kl score] [--out FILE.md]

Each RUN_DIR/<task> is read with ``lira_jax.report.load`` (every group below it; metrics.jsonl or .jsonl.gz).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def table(dirs, episodes, conditions, keys):
    from lira_jax import report

    lines = ["| run | condition | episode | seeds | " + " | ".join(keys) + " |",
             "|---|---|---|---|" + "---|" * len(keys)]
    for d in dirs:
        rows, _ = report.load(d)
        if not rows:
            raise SystemExit(f"{d}: no metrics found")
        conds = conditions or sorted({r["condition"] for r in rows})
        last = max(r["episode"] for r in rows)
        for c in conds:
            for e in (episodes or [last]):
                rr = [r for r in rows if r["condition"] == c and r["episode"] == e]
                if not rr:
                    continue
                vals = [np.mean([r[k] for r in rr if k in r]) if any(k in r for r in rr) else np.nan for k in keys]
                lines.append(f"| {d} | {c} | {e} | {len(rr)} | " + " | ".join(f"{v:.3g}" for v in vals) + " |")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--episodes", type=int, nargs="*", default=None, help="default: the last episode")
    ap.add_argument("--conditions", nargs="*", default=None)
    ap.add_argument("--keys", nargs="+", default=["lambda", "gap", "slack", "dscale", "dscale_robust", "kl", "score"])
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    lines = table(a.dirs, a.episodes, a.conditions, a.keys)
    text = "\n".join(lines) + "\n"
    if a.out:
        from lira_jax.runio import write_text_atomic

        write_text_atomic(a.out, text)
    print(text, end="")


if __name__ == "__main__":
    main()
