"""Which planner rollout wins on this card, from two policy-step benchmarks side by side on one card.

    python experiments/pallas_rollout/choose_rollout.py DIR DEST [ACT_TOL]

DIR holds ``bp_{xla,pallas}.json`` and ``act_{xla,pallas}.npz`` from ``experiments/pallas_rollout/with_kernel.py
--rollout R scripts/benchmarks/policy.py --agents 36 --loops unrolled --cases act --save-actions ...``. Pallas wins
if it ran, its executed actions are within ACT_TOL (default 0.05) of xla's and its median step is at least 5 %
faster; else xla. Writes the verdict to DEST and ``DIR/rollout_choice.json`` (verdict and why), and prints it.
"""
import json
import sys

import numpy as np


def main():
    o, dest = sys.argv[1], sys.argv[2]
    tol = float(sys.argv[3]) if len(sys.argv) > 3 else 0.05
    choice, why = "xla", ""
    try:
        x, p = (json.load(open(f"{o}/bp_{r}.json"))["rows"][0]["median_ms"] for r in ("xla", "pallas"))
        k = "agents36_unrolled"
        d = float(np.max(np.abs(np.load(f"{o}/act_xla.npz")[k] - np.load(f"{o}/act_pallas.npz")[k])))
        why = f"policy step xla {x:.2f} ms, pallas {p:.2f} ms, executed actions max |diff| {d:.3g}"
        if d <= tol and p <= 0.95 * x:
            choice = "pallas"
    except Exception as e:  # a benchmark did not compile or run here (see its log)
        why = f"a policy-step benchmark failed: {e!r}"
    print(f"rollout: {choice} ({why})")
    with open(dest, "w") as f:
        f.write(choice + "\n")
    with open(f"{o}/rollout_choice.json", "w") as f:
        json.dump(dict(choice=choice, why=why), f)


if __name__ == "__main__":
    main()
