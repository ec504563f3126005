"""Why a model's training score can exceed its test returns: the two things that differ between a training
episode and a test episode, switched one at a time on the same trained models.

    python experiments/explore_diagnosis/explore_diagnosis.py RUN_DIR [--task tail4] [--episode N] [--trials 8]
        [--kick-steps 50] [--planner FIELD=VALUE ...] [--out experiments/explore_diagnosis/results/NAME.json]

A training episode (Alg. 1's collection) adds exploration noise to the planned action (the plan's own scale,
``lira_jax.agent``) and applies the adversary's disturbance d ~ q(d | s); a test episode (``lira_jax.evaluate``,
the paper's protocol) does neither and applies a test disturbance instead. This script runs every model of
RUN_DIR's group (a sweep run directory with a checkpoint; an evaluation-only copy from
``experiments/gpu_harness/slim_run.py`` is enough) in five modes:

    explore ∈ {off (test), on (training)}  ×  d ∈ {the nominal test noise N(0, σ0), the adversary's q(d | s)},
    and "explore first K steps, nominal": exploration during the first K (--kick-steps) control steps only,
    which tells a gait that the noise only has to start from one that needs the noise throughout.

"explore off, nominal" is the paper's first test column; "explore on, adversary" is a training episode. All modes
run the sweep's own test episodes: trial j of every mode has the initial state, planner samples and nominal test
noise of the run's nominal test trial j. So "explore off, nominal" repeats the run's eval.json; its returns agree
to rounding over short episodes (test_explore_diagnosis.py beside this file) and drift apart over 500 steps, where
the other batch size (A × 5 × trials episodes here, A × 3 × eval_trials there) changes XLA's rounding and the worm
amplifies it.
Native MuJoCo; the returns (IQM per model over the trials, as in the paper's test) go to OUT (.json, and .md
beside it).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from lira_jax.runio import write_results  # noqa: E402

MODES = (("off", "nominal"), ("on", "nominal"), ("off", "adversary"), ("on", "adversary"), ("first", "nominal"))
EXPLORE_CODES = {"off": 0, "on": 1, "first": 2}  # "first": during the first kick_steps control steps only


def diagnose(run_dir: str, task: str | None, episode: int | None, trials: int, steps: int | None = None,
             kick_steps: int = 50, planner: dict | None = None):
    """``planner``: AccelMPPIConfig fields that replace the run's for the replay (an experiment on the trained
    models, e.g. ``{"warm_start_ratio": 1.0}``; the sweep's test always uses the run's planner)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from lira_jax import evaluate, rollout, sweep
    from lira_jax.statistics import iqm

    with open(os.path.join(run_dir, "sweep.json")) as f:
        # the host driver with native physics, the run directory where it is now
        cfg = sweep.SweepConfig.from_record(json.load(f), out=run_dir, backend="mujoco")
    tasks = list(cfg.tasks)
    if task is not None and task not in tasks:
        raise SystemExit(f"--task {task}: the run has {tasks}")
    task = task or tasks[0]
    jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)
    s = cfg.s
    if trials > s.eval_trials:
        raise SystemExit(f"--trials {trials}: allowed: 1 to the run's eval_trials ({s.eval_trials})")
    g = next(sweep.group_setups(cfg, tasks=[task]))
    restored = sweep.restore_group(g, episode)
    if restored is None:
        raise SystemExit(f"{g.dir}: no checkpoint")
    ep, agents, _, _ = restored
    params, hyper = agents.lira.params, agents.lira.hyper
    env, agent, T = g.env, sweep.with_planner(g.agent, planner), steps or s.episode_length
    n_agents, n_modes = len(g.labels), len(MODES)
    e = n_modes * trials
    explore_code = jnp.asarray(np.repeat([EXPLORE_CODES[m[0]] for m in MODES], trials))  # [E]
    adversary = jnp.asarray(np.repeat([m[1] == "adversary" for m in MODES], trials))
    # the sweep's own test episodes (lira_jax.sweep._run_one, evaluate.evaluate_models): its nominal test noise
    # and, for trial j, the key of its nominal trial j (initial state, planner samples; here also the exploration
    # noise and the adversary's samples), the same in every mode; so with the run's episode length the first
    # column reproduces the run's eval.json
    d_test = jnp.tile(sweep.test_disturbances_of(cfg, env.disturbance_size, T)["nominal"][:trials],
                      (n_modes, 1, 1))  # [E, T, k]
    nominal_keys = evaluate.test_episode_keys(g.eval_keys, s.eval_trials)["nominal"]  # [A, eval_trials]
    keys = jnp.tile(nominal_keys[:, :trials], (1, n_modes))  # [A, E]

    def per_agent(p, h, planner, obs, k, explore):
        out = jax.vmap(agent.act, in_axes=(None, None, 0, 0, 0, 0))(p, h, planner, obs, k, explore)
        return out.planner, out.action, out.disturbance, jnp.mean(out.plan_scale, axis=-1)

    @jax.jit
    def policy(p, h, planner, obs, k, t):  # params are inputs only (no copies per step)
        explore = (explore_code == 1) | ((explore_code == 2) & (t < kick_steps))  # [E]
        planner, a, d_adv, scale = jax.vmap(per_agent, in_axes=(0, 0, 0, 0, 0, None))(
            p, h, planner, obs, rollout.fold_in(k, t), explore)
        d_t = jax.lax.dynamic_index_in_dim(d_test, t, axis=1, keepdims=False)  # [E, k]
        return planner, a, jnp.where(adversary[None, :, None], d_adv, d_t[None]), scale

    scales = []  # the exploration noise's scale (the plan's first-step scale, mean over the action) per step

    def step(carry, obs, k, t):
        planner, a, d, scale = policy(params, hyper, carry, obs, k, t)
        scales.append(scale)
        return planner, a, d

    t0 = time.perf_counter()
    planner0 = rollout.planner_init(agent, (n_agents, e))
    _, ro = rollout.rollout_host(env, step, planner0, keys, (n_agents, e), T)
    wall = time.perf_counter() - t0
    returns = np.asarray(ro.reward).sum(0).reshape(n_agents, n_modes, trials)
    d = np.abs(np.asarray(ro.disturbance)).reshape(T, n_agents, n_modes, trials, -1)
    a_all = np.asarray(ro.action).reshape(T, n_agents, n_modes, trials, -1)
    act = np.abs(a_all)
    change = np.abs(np.diff(a_all, axis=0))  # how much the executed action moves from one control step to the next
    scale = np.asarray(jax.device_get(scales)).reshape(T, n_agents, n_modes, trials)
    rows = []
    for i, lab in enumerate(g.labels):
        for m, (ex, dist) in enumerate(MODES):
            rows.append({**lab, "explore": ex, "disturbance": dist, "iqm": float(iqm(returns[i, m])),
                         "mean": float(returns[i, m].mean()), "returns": returns[i, m].tolist(),
                         "mean_abs_d": float(d[:, i, m].mean()), "mean_abs_action": float(act[:, i, m].mean()),
                         "mean_abs_action_change": float(change[:, i, m].mean()),
                         "at_bound": float((act[:, i, m] >= 0.99).mean()),
                         "mean_scale": float(scale[:, i, m].mean())})
    return {"run": run_dir, "task": task, "episode": ep, "trials": trials, "episode_length": T,
            "kick_steps": kick_steps, "planner_overrides": dict(planner or {}),
            "device": jax.devices()[0].device_kind, "wall_s": wall, "rows": rows}


def _mode_name(explore: str, dist: str, kick_steps: int) -> str:
    return f"explore {'first ' + str(kick_steps) + ' steps' if explore == 'first' else explore}, {dist}"


def to_markdown(res: dict) -> list[str]:
    from lira_jax import report

    lines = [f"# Training vs test episodes: exploration and the adversary switched one at a time ({res['task']})", "",
             f"`{res['run']}`, checkpoint of episode {res['episode']}; {res['trials']} trials per model and mode "
             f"(the same initial states and planner samples in every mode), {res['episode_length']} steps, native "
             f"MuJoCo on {res['device']} ({res['wall_s']:.0f} s)"
             + ("; **planner changed for this replay** (an experiment, not the paper's test): "
                + report.planner_changes(res["planner_overrides"])
                if res.get("planner_overrides") else "")
             + ". IQM of the returns per model; mean |d| in the "
             "adversary's normalized units; mean |a| of the executed actions (the action box is [-1, 1]) under the nominal "
             "noise; mean |Δa|: how far the executed action moves per control step, and the fraction of action "
             "elements at the box (|a| ≥ 0.99), under the nominal noise; plan scale: the exploration noise's standard "
             "deviation (AccelMPPI's scale of the plan's first step, mean over the action and the steps, without "
             "exploration). "
             "`python experiments/explore_diagnosis/explore_diagnosis.py` regenerates it.", "",
             "| condition | seed | " + " | ".join(_mode_name(ex, dist, res["kick_steps"]) for ex, dist in MODES) +
             " | mean abs d "
             "(nominal / adversary) | mean abs action (explore off / on) | mean abs Δa per step (off / on) | "
             "at the box (off / on) | plan scale |",
             "|---|---|" + "---|" * (len(MODES) + 5)]
    by = {}
    for r in res["rows"]:
        by.setdefault((r["condition"], r["seed"]), {})[(r["explore"], r["disturbance"])] = r
    for (c, sd), modes in by.items():
        cells = [f"{modes[m]['iqm']:.0f}" for m in MODES]
        lines.append(f"| {c} | {sd} | " + " | ".join(cells) +
                     f" | {modes[('off', 'nominal')]['mean_abs_d']:.3f} / {modes[('off', 'adversary')]['mean_abs_d']:.3f}"
                     f" | {modes[('off', 'nominal')]['mean_abs_action']:.3f} / {modes[('on', 'nominal')]['mean_abs_action']:.3f}"
                     + "".join(f" | {modes[('off', 'nominal')].get(k, float('nan')):.{n}f} / "
                               f"{modes[('on', 'nominal')].get(k, float('nan')):.{n}f}"
                               for k, n in (("mean_abs_action_change", 3), ("at_bound", 2)))
                     + f" | {modes[('off', 'nominal')]['mean_scale']:.3f} |")
    return lines


def _planner_overrides(ap, items):
    """``{field: value}`` from ``--planner FIELD=VALUE`` items (:func:`lira_jax.mpc.parse_overrides`: typed, validated
    by AccelMPPIConfig); a bad item ends the program with the allowed fields (exit code 2) before anything runs."""
    from lira_jax import mpc

    try:
        return mpc.parse_overrides(items)
    except ValueError as e:
        ap.error(str(e))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir")
    ap.add_argument("--task", default=None)
    ap.add_argument("--episode", type=int, default=None, help="which checkpoint (default: the latest)")
    ap.add_argument("--trials", type=int, default=8, help="episodes per model and mode (default 8)")
    ap.add_argument("--steps", type=int, default=None, help="episode length (default: the run's)")
    ap.add_argument("--kick-steps", type=int, default=50,
                    help="the fifth mode explores during this many first control steps (default 50)")
    ap.add_argument("--planner", action="append", default=[], metavar="FIELD=VALUE",
                    help="replace an AccelMPPIConfig field for the replay (repeatable), e.g. warm_start_ratio=1.0: "
                         "an experiment on the trained models, not the paper's test")
    ap.add_argument("--out", default="experiments/explore_diagnosis/results/explore_diagnosis.json",
                    help="the JSON (and beside it the .md)")
    args = ap.parse_args()
    planner = _planner_overrides(ap, args.planner)
    if args.trials < 1:
        ap.error(f"--trials {args.trials}: allowed: an int >= 1")
    if not os.path.isfile(os.path.join(args.run_dir, "sweep.json")):
        ap.error(f"{args.run_dir}: no sweep.json (expected a python -m lira_jax.sweep run directory)")
    if args.steps is not None and args.steps < 1:
        ap.error(f"--steps {args.steps}: allowed: an int >= 1")
    if args.kick_steps < 1:
        ap.error(f"--kick-steps {args.kick_steps}: allowed: an int >= 1")
    res = diagnose(args.run_dir, args.task, args.episode, args.trials, args.steps, args.kick_steps, planner)
    write_results(args.out, res, to_markdown(res))


if __name__ == "__main__":
    main()
