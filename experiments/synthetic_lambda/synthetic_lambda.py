"""λ dynamics of the proposal condition on synthetic data with a known disturbance strength.

Runs ``lira_jax.synthetic`` for couplings c = 0 (d cannot affect s') and c = 5 (strong) over several seeds
and reports how many steps λ took to fall below 0.1 / rise above 0.6 (running mean over 200 steps), and
the mean gap over the second half (ρ = 1.5).

    python experiments/synthetic_lambda/synthetic_lambda.py [--steps 5000] [--seeds 0 1 2]
        [--out experiments/synthetic_lambda/results/synthetic_lambda.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", default="experiments/synthetic_lambda/results/synthetic_lambda.json")
    args = ap.parse_args()
    from lira_jax import synthetic

    learner = synthetic.make_learner(obs_dim=4)
    rows = []
    for seed in args.seeds:
        m = synthetic.run(learner, [0.0, 5.0], args.steps, seed=seed)
        lam, gap, ds = (np.asarray(m[k]) for k in ("lambda", "gap", "dscale"))
        half = args.steps // 2
        row = dict(seed=seed,
                   weak_steps_to_lambda_below_0_1=synthetic.first_step(lam[0], lambda v: v < 0.1),
                   weak_final_lambda=float(lam[0, -500:].mean()), weak_gap_second_half=float(gap[0, half:].mean()),
                   strong_steps_to_gap_above_rho=synthetic.first_step(gap[1], lambda v: v > 1.5),
                   strong_steps_to_lambda_above_0_6=synthetic.first_step(lam[1], lambda v: v > 0.6),
                   strong_lambda_second_half=float(lam[1, half:].mean()),
                   strong_gap_second_half=float(gap[1, half:].mean()),
                   strong_dscale_first_500=float(ds[1, :500].mean()), strong_dscale_last_500=float(ds[1, -500:].mean()))
        print(json.dumps(row), flush=True)
        rows.append(row)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"steps": args.steps, "rho": 1.5, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
