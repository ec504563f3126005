"""Where the light-robust gap comes from: ln p_w(s', r | s, a; d) − ln p_w(s', r | s, a) per output dimension.

Both models are diagonal (the RNF's spline acts on each standardized dimension separately, conditioned on d),
so the gap of eq:light_robust is exactly a sum over the dimensions of y = [s', r]. This script reopens a sweep's
run directory (its ``sweep.json`` and the groups' latest checkpoints: parameters and replay buffers), takes the
last ``--rows`` transitions of every agent's buffer (its most recent data) and writes, per condition, the mean gap
of each part of the worm's observation (joint angles, velocities, previous action, previous disturbance, root
states) and of the reward, with the total and the total without the previous-disturbance part.

Why: the observation holds the previous control step's tail torques, which for the tail joints are the
disturbance itself (app:worm: "the disturbance before one time step ... is also included in the state"), so
three dimensions of s' equal d. The disturbance-aware model sees d; the marginalized one only its spread.

    python experiments/gap_decomposition/gap_decomposition.py RUN_OUT [--rows 2000]
        [--out experiments/gap_decomposition/results/gap_decomposition_<name>.json]

RUN_OUT is a sweep's ``--out`` directory that still holds its checkpoints (a CPU run, or a GPU run before the
machine goes back).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from lira_jax.runio import write_results  # noqa: E402


def per_dim_gap(model, params, batch):
    """[N, D] per-dimension ln p_aware − ln p_marginal of the rows (s, a, s', r, d) of one agent."""
    import jax.numpy as jnp

    from lira_jax.model import WorldModel, gap_per_dim

    y = jnp.concatenate([batch.s_next, batch.r], axis=-1)
    loc, scale = model.apply(params, batch.s, batch.a, method=WorldModel.marginal)
    raw = model.apply(params, batch.d, method=WorldModel.rnf_params)
    return gap_per_dim(model, y, loc, scale, raw)


def decompose(run_out: str, rows: int):
    import jax
    import numpy as np

    import envs.worm as worm
    from lira_jax import buffer as buffer_lib
    from lira_jax import lira
    from lira_jax import sweep

    with open(os.path.join(run_out, "sweep.json")) as f:
        cfg = sweep.SweepConfig.from_record(json.load(f), out=run_out)  # the directory may have moved since the run
    jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)
    out = []
    for g in sweep.group_setups(cfg):
        restored = sweep.restore_group(g)
        if restored is None:
            print(f"{g.dir}: no checkpoint, skipped", file=sys.stderr)
            continue
        latest, agents, buffers, meta = restored
        if meta.get("extra", {}).get("eval_only"):
            print(f"{g.dir}: an evaluation-only checkpoint (no buffers to decompose the gap on), skipped",
                  file=sys.stderr)
            continue
        layout = worm.output_layout(g.task)
        model = g.agent.learner.model
        fn = jax.jit(lambda p, b: per_dim_gap(model, p, b))
        terms_fn = jax.jit(g.agent.learner.constraint_terms)
        for i, lab in enumerate(g.labels):
            size, pos = int(buffers.size[i]), int(buffers.pos[i])
            cap = buffer_lib.stacked_capacity(buffers)
            n = min(rows, size)
            idx = (pos - n + np.arange(n)) % cap  # the most recent n rows
            batch = jax.tree.map(lambda x: x[i][idx], buffers.data)
            lira_params = jax.tree.map(lambda x: x[i], agents.lira.params)  # agent i's
            per_sample = np.asarray(fn(lira_params["model"], batch))  # [n, D]
            totals = per_sample.sum(axis=1)
            gap = per_sample.mean(axis=0)  # [D]
            parts = {name: float(gap[sl].sum()) for name, sl in layout.items()}  # ... and "reward"
            parts["total"] = float(gap.sum())
            parts["total_without_prev_disturbance"] = parts["total"] - parts["prev_disturbance"]
            # the slack's ε-insensitive loss tracks a median of the per-sample gap, λ's update its mean
            parts["total_median"] = float(np.median(totals))
            d = np.asarray(batch.d)
            # by the disturbance's size: the rows whose largest |d_j| is beyond a quarter of the box bound
            # (box-edge samples of the adversary) and their share of the summed gap
            far = np.max(np.abs(d), axis=1) > 0.25 * float(g.hypers.d_max[i])
            parts["rows_far_share"] = float(far.mean())
            parts["gap_far_share"] = float(totals[far].sum() / totals.sum()) if totals.sum() != 0 else float("nan")
            parts["gap_near_mean"] = float(totals[~far].mean()) if (~far).any() else float("nan")
            parts["gap_far_mean"] = float(totals[far].mean()) if far.any() else float("nan")
            # the constraint as λ and the slack see it (without any gap_exclude dimensions): eq:slack's loss
            # shrinks Δ (weight λ) on the rows with |δ| ≤ ε and pulls δ to 0 on the others, so with few rows in
            # the band Δ settles near the median of ρ − gap and nothing holds the gap at ρ itself
            hyper = jax.tree.map(lambda x: x[i], g.hypers)
            rows_batch = lira.Batch(batch.s, batch.a, batch.s_next, batch.r, batch.d, np.ones(n, bool))
            t = {k: np.asarray(v) for k, v in terms_fn(lira_params, hyper, rows_batch).items()}
            parts["constraint_gap"] = float(t["gap"].mean())
            parts["slack"] = float(t["slack"].mean())
            parts["residual"] = float(t["residual"].mean())
            parts["residual_median"] = float(np.median(t["residual"]))
            parts["residual_iqr"] = float(np.subtract(*np.percentile(t["residual"], [75, 25])))
            parts["in_band_share"] = float(t["in_band"].mean())
            out.append({**lab, "episode": latest, "rows": n, "dscale": float(d.std(axis=0).mean()),
                        "prev_disturbance_per_dim": gap[layout["prev_disturbance"]].tolist(), **parts})
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_out")
    ap.add_argument("--rows", type=int, default=2000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if not os.path.exists(os.path.join(args.run_out, "sweep.json")):
        ap.error(f"{args.run_out}: no sweep.json (pass a sweep's --out directory)")
    if args.rows < 1:
        ap.error(f"--rows {args.rows}: must be >= 1")
    import numpy as np

    rows = decompose(args.run_out, args.rows)
    if not rows:
        ap.error(f"{args.run_out}: no group with a checkpoint")
    name = os.path.basename(os.path.normpath(args.run_out))
    out = args.out or f"experiments/gap_decomposition/results/gap_decomposition_{name}.json"
    parts = ["joint_angle", "joint_velocity", "prev_action", "prev_disturbance", "root_height", "root_pitch",
             "root_vx", "root_vz", "root_pitch_velocity", "reward", "total", "total_without_prev_disturbance",
             "total_median", "rows_far_share", "gap_far_share", "gap_near_mean", "gap_far_mean", "constraint_gap",
             "slack", "residual", "residual_median", "residual_iqr", "in_band_share"]
    md = [f"# Light-robust gap by output dimension ({args.run_out}, episode {rows[0]['episode']})", "",
          f"Mean over each agent's last {rows[0]['rows']} stored transitions of ln p(s', r | s, a; d) − "
          "ln p(s', r | s, a), summed within each part of y = [s', r]; mean over seeds (nats). "
          "`total_median`: the median over the transitions of the per-sample total. `rows_far_share`: the share of "
          "the rows whose largest |d_j| exceeds a quarter of the box bound d_max; `gap_far_share`: their share of "
          "the summed gap; `gap_near_mean` / `gap_far_mean`: the mean per-sample gap of the other rows / of them. "
          "`constraint_gap`, `slack`, `residual`: the gap as λ sees it (without `gap_exclude`), Δ(s) and "
          "δ = gap − ρ + Δ (means); `residual_median`, `residual_iqr`: δ's median and interquartile range; "
          "`in_band_share`: the share of rows with |δ| ≤ ε, where eq:slack's loss shrinks Δ. "
          "`python experiments/gap_decomposition/gap_decomposition.py` regenerates it.", "",
          "| condition | seeds | d scale | " + " | ".join(parts) + " |", "|---" * (len(parts) + 3) + "|"]
    for cond in dict.fromkeys(r["condition"] for r in rows):
        rs = [r for r in rows if r["condition"] == cond]
        md.append(f"| {cond} | {len(rs)} | {np.mean([r['dscale'] for r in rs]):.3f} | "
                  + " | ".join(f"{np.mean([r[p] for r in rs]):.2f}" for p in parts) + " |")
    write_results(out, {"run": args.run_out, "rows": rows}, md)


if __name__ == "__main__":
    main()
