"""``python -m lira_jax.sweep``: train, evaluate and report LiRA on the worm tasks, all seeds at once.

Conditions that differ only in numbers (nominal, full, proposal, no_lira, no_mmb) and all their seeds
form one *group* trained as a single vmapped, jit-compiled program; the structural ablations (no_rnf,
no_hrg, proposal_state) form groups of their own. Layout of ``--out``::

    OUT/sweep.json                     the resolved settings of the last invocation
    OUT/<task>/<group>/metrics.jsonl   one line per agent and episode (written as it goes)
    OUT/<task>/<group>/checkpoints/    orbax checkpoints (resume with --resume)
    OUT/<task>/<group>/eval.json       test returns of every model (3 disturbances x trials)
    OUT/<task>/<group>/eval_planner-FIELD-VALUE.json
                                       the same test with planner fields changed (--eval-planner; an
                                       experiment beside the paper's test, never instead of it)
    OUT/<task>/summary.md, *.png       tables and figures (python -m lira_jax.report OUT/<task>)

Presets: ``smoke`` (seconds; CI), ``quick`` (the default; minutes on a 2-core CPU), ``paper`` (the full
protocol: 200 episodes of 500 steps, 1024 candidates, 30 test trials, 12 seeds).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from typing import Any, NamedTuple, Optional

TASKS = ("tail2", "tail3", "tail4")
BACKENDS = ("auto", "mujoco", "mjx")


@dataclass(frozen=True)
class Preset:
    episodes: int
    episode_length: int
    buffer_capacity: int  # 0: enough for every episode (episodes × episode_length)
    num_candidates: int
    iterations: int
    eval_trials: int
    seeds: int
    replay_chunk: int = 32
    horizon: int = 12
    checkpoint_every: int = 1


PRESETS = {
    # CI: exercises every stage (train, checkpoint, resume, evaluate, report) in seconds
    "smoke": Preset(episodes=2, episode_length=16, buffer_capacity=0, num_candidates=32, iterations=2,
                    eval_trials=2, seeds=1, replay_chunk=4),
    # the default: a few minutes on a 2-core CPU, long enough for the scores to rise
    "quick": Preset(episodes=30, episode_length=200, buffer_capacity=0, num_candidates=128, iterations=4,
                    eval_trials=4, seeds=2, replay_chunk=32),
    # the paper's protocol (app:worm, app:learn, app:mpc, section "Numerical verification")
    "paper": Preset(episodes=200, episode_length=500, buffer_capacity=102_400, num_candidates=1024,
                    iterations=4, eval_trials=30, seeds=12, replay_chunk=64, checkpoint_every=5),
}


class UsageError(ValueError):
    pass


#: jax_default_matmul_precision values of --matmul-precision: the coarse levels and two dot algorithms (presets of
#: jax.lax.DotAlgorithmPreset) that split each float32 operand into bfloat16 (×6 products) or TF32 (×3) parts and so
#: keep float32 accuracy while running on tensor cores.
MATMUL_PRECISIONS = ("default", "high", "highest", "BF16_BF16_F32_X6", "TF32_TF32_F32_X3")


class DeviceError(ValueError):
    """More devices requested than visible."""


def parse_args(argv=None):
    from lira_jax.kernels import ROLLOUTS
    from lira_jax.lira import CONDITIONS
    from lira_jax.train import HOST_WAITS

    p = argparse.ArgumentParser(
        prog="python -m lira_jax.sweep",
        description="Train, evaluate and report LiRA on the worm tasks (all seeds of a condition in one program).")
    p.add_argument("--task", default="tail3", help=f"one of {', '.join(TASKS)} or 'all' (default tail3)")
    p.add_argument("--conditions", default="nominal,full,proposal",
                   help=f"comma-separated, from: {', '.join(CONDITIONS)} (default nominal,full,proposal)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per condition (default: the preset's)")
    p.add_argument("--preset", default="quick", help=f"one of {', '.join(PRESETS)} (default quick)")
    p.add_argument("--episodes", type=int, default=None, help="training episodes (default: the preset's)")
    p.add_argument("--out", default="runs/sweep", help="output directory (default runs/sweep)")
    p.add_argument("--resume", action="store_true", help="continue the runs found in --out")
    p.add_argument("--backend", default="auto",
                   help="training collection: 'mujoco' (native MuJoCo from the host), 'mjx' (one jitted "
                        "episode with MJX), or 'auto' (mujoco; see results/bench_env.md)")
    p.add_argument("--eval-backend", default="auto",
                   help="evaluation: 'mujoco', 'mjx', or 'auto' (mjx on GPU, mujoco on CPU)")
    p.add_argument("--threads", type=int, default=None,
                   help="worker threads of the native-MuJoCo physics (default: a quarter of the CPU count, 1 to 4); "
                        "does not change any result")
    p.add_argument("--host-wait", default="block", choices=HOST_WAITS,
                   help="how the native-MuJoCo driver waits for each action: 'block' (sleep in device_get), "
                        "'spin' (poll, so the physics starts sooner), 'auto' (spin on accelerators); does not "
                        "change any result")
    p.add_argument("--replay-unroll", type=int, default=1,
                   help="minibatch steps per iteration of the replay's compiled loop (lax.scan unroll, default 1): "
                        "the same steps in the same order, a larger program, equal up to float32 rounding (not "
                        "bitwise); recorded in the checkpoint fingerprint")
    p.add_argument("--host-slices", type=int, default=1,
                   help="native-MuJoCo driver: cut each group's agents into N equal slices whose control steps "
                        "alternate, so that one slice's physics runs on the host while the device plans the "
                        "next slice's actions (default 1; N must divide --seeds; runs on one device, the first "
                        "with --devices all); the same computations, "
                        "recorded in the checkpoint fingerprint (a GPU may round batches of another size "
                        "differently)")
    p.add_argument("--eval-trials", type=int, default=None, help="test trials per disturbance (default: preset)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="episodes between checkpoints")
    p.add_argument("--seed", type=int, default=0, help="base random seed (default 0)")
    p.add_argument("--seed-offset", type=int, default=0,
                   help="first seed index (default 0): seeds are offset … offset+seeds-1; give each host of a "
                        "multi-host job its own range and merge with python -m lira_jax.report")
    p.add_argument("--devices", default="all",
                   help="'all' (default) or N: shard the agents of a group over that many local devices "
                        "(the largest number that divides the group's agent count is used)")
    p.add_argument("--matmul-precision", default="highest", choices=MATMUL_PRECISIONS,
                   help="jax_default_matmul_precision (default highest: full float32, also on GPUs); "
                        "BF16_BF16_F32_X6 (any platform) and TF32_TF32_F32_X3 (GPU only) are dot algorithms that "
                        "reach float32 accuracy on GPU tensor cores; default/high allow TF32 on GPUs")
    p.add_argument("--rollout", default="xla", choices=ROLLOUTS,
                   help="the planner's model rollout: 'xla' (default), 'pallas' (one fused GPU kernel per planner "
                        "iteration, lira_jax.kernels; experimental, GPU only), 'pallas-interpret' (that kernel "
                        "through the Pallas interpreter: slow, for checks on a CPU)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="override a LiRAConfig field for every condition, e.g. --set rho=1.0 or, for the paper's "
                        "lower bound of rho, --conditions nominal --set lam=0.0 (repeatable; values: numbers, inf, "
                        "none, true/false, or text; recorded in sweep.json and the checkpoint fingerprint)")
    p.add_argument("--no-normalize", action="store_true",
                   help="feed raw states to the networks (the paper; default: fixed per-dimension data "
                        "statistics normalize inputs and outputs, docs/deviations.md)")
    p.add_argument("--time-limit", type=float, default=None,
                   help="stop (after checkpointing) once this many seconds have passed; exit code 3; "
                        "continue with --resume")
    p.add_argument("--eval-reserve", type=float, default=0.0,
                   help="with --time-limit: evaluate only if at least this many seconds are left when training "
                        "ends, else stop with exit code 3 and evaluate on --resume (default 0)")
    p.add_argument("--tensorboard", action="store_true",
                   help="also write TensorBoard scalars to OUT/<task>/<group>/tensorboard (needs tensorboardX: "
                        "pip install 'lira_jax[tensorboard]')")
    p.add_argument("--eval-planner", action="append", default=[], metavar="FIELD=VALUE",
                   help="test with an AccelMPPIConfig field changed (repeatable), e.g. warm_start_ratio=1.0: the "
                        "paper's test protocol (same disturbances, trials, keys) with that planner, written to "
                        "<group>/eval_planner-FIELD-VALUE.json beside eval.json and reported in its own table of "
                        "summary.md; the trained models and their checkpoints are unchanged (use with --resume on a "
                        "trained run, also on an evaluation-only copy)")
    p.add_argument("--no-eval", action="store_true", help="train only")
    p.add_argument("--no-report", action="store_true", help="do not write summary.md / figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    try:
        validate(args)
    except UsageError as e:
        p.print_usage(sys.stderr)
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2)
    return args


def validate(args) -> None:
    """Check every argument before anything is imported or compiled (UsageError → exit code 2)."""
    from lira_jax.lira import CONDITIONS

    if args.task != "all" and args.task not in TASKS:
        raise UsageError(f"--task {args.task!r}: allowed {', '.join(TASKS)} or all")
    conds = [c.strip() for c in args.conditions.split(",") if c.strip()]
    if not conds:
        raise UsageError("--conditions: give at least one condition")
    bad = [c for c in conds if c not in CONDITIONS]
    if bad:
        raise UsageError(f"--conditions: unknown {', '.join(bad)}; allowed: {', '.join(CONDITIONS)}")
    if len(set(conds)) != len(conds):
        raise UsageError(f"--conditions: duplicates in {args.conditions!r}")
    args.conditions = conds
    args.overrides = parse_overrides(args.overrides, conds)
    if args.preset not in PRESETS:
        raise UsageError(f"--preset {args.preset!r}: allowed {', '.join(PRESETS)}")
    args.eval_planner = parse_eval_planner(args.eval_planner, PRESETS[args.preset])
    if args.eval_planner and args.no_eval:
        raise UsageError("--eval-planner with --no-eval: --eval-planner changes the test, which --no-eval skips")
    for name in ("seeds", "episodes", "eval_trials", "checkpoint_every", "threads", "replay_unroll",
                 "host_slices"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise UsageError(f"--{name.replace('_', '-')} {v}: must be an integer >= 1")
    if args.devices != "all" and not (args.devices.isdigit() and int(args.devices) >= 1):
        raise UsageError(f"--devices {args.devices!r}: 'all' or an integer >= 1")
    if args.tensorboard:
        import importlib.util

        if importlib.util.find_spec("tensorboardX") is None:
            raise UsageError("--tensorboard needs the tensorboardX package: pip install 'lira_jax[tensorboard]'")
    if args.time_limit is not None and args.time_limit <= 0:
        raise UsageError(f"--time-limit {args.time_limit}: must be > 0 seconds")
    if not args.eval_reserve >= 0:
        raise UsageError(f"--eval-reserve {args.eval_reserve}: must be >= 0 seconds")
    if args.seed_offset < 0:
        raise UsageError(f"--seed-offset {args.seed_offset}: must be >= 0")
    if args.seed < 0:
        raise UsageError(f"--seed {args.seed}: must be >= 0")
    if args.matmul_precision.startswith("TF32"):
        import jax

        if jax.default_backend() != "gpu":
            raise UsageError(f"--matmul-precision {args.matmul_precision} needs a GPU (TF32 tensor cores); this JAX "
                             f"runs on {jax.default_backend()}: use highest or BF16_BF16_F32_X6")
    if args.rollout == "pallas":
        import jax

        if jax.default_backend() != "gpu":
            raise UsageError(f"--rollout pallas needs a GPU (a Triton kernel); this JAX runs on "
                             f"{jax.default_backend()}: use --rollout xla (or pallas-interpret to check the kernel)")
    if args.backend not in BACKENDS:
        raise UsageError(f"--backend {args.backend!r}: allowed {', '.join(BACKENDS)}")
    if args.eval_backend not in BACKENDS:
        raise UsageError(f"--eval-backend {args.eval_backend!r}: allowed {', '.join(BACKENDS)}")
    if args.host_slices > 1:
        if args.backend == "mjx":
            raise UsageError(f"--host-slices {args.host_slices} needs the native-MuJoCo driver (--backend mujoco or "
                             "auto); --backend mjx collects each episode in one program")
        seeds = args.seeds if args.seeds is not None else PRESETS[args.preset].seeds
        if seeds % args.host_slices:
            raise UsageError(f"--host-slices {args.host_slices} must divide --seeds {seeds} (each group's agents, "
                             "seeds × its conditions, are cut into equal slices)")
        if args.devices != "all" and int(args.devices) > 1:
            raise UsageError(f"--host-slices {args.host_slices} with --devices {args.devices}: slices run on one "
                             "device; use --host-slices 1 to spread agents over several")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise UsageError(f"--out {args.out!r} exists and is not a directory")
    parent = os.path.dirname(os.path.abspath(args.out))
    probe = args.out if os.path.isdir(args.out) else parent
    while probe and not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.access(probe or ".", os.W_OK):
        raise UsageError(f"--out {args.out!r}: {probe!r} is not writable")


# fields fixed by the task and the normalization, never set from the command line
_NOT_SETTABLE = ("obs_dim", "action_dim", "disturbance_dim", "reward_dim", "input_shift", "input_scale",
                 "output_scale")


def _parse_value(text: str):
    low = text.strip().lower()
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    if low in ("inf", "+inf", "-inf"):
        return float(low)
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_overrides(items, conditions) -> dict:
    """``["rho=1.0", ...]`` → ``{"rho": 1.0}``, checked against LiRAConfig for every condition (UsageError)."""
    from lira_jax import lira

    out: dict = {}
    fields = {f.name for f in dataclasses.fields(lira.LiRAConfig)}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise UsageError(f"--set {item!r}: expected FIELD=VALUE, e.g. --set rho=1.0")
        if name in _NOT_SETTABLE or name not in fields:
            allowed = sorted(fields - set(_NOT_SETTABLE))
            raise UsageError(f"--set {name}: not a settable LiRAConfig field; allowed: {', '.join(allowed)}")
        out[name] = _parse_value(value)
    for c in conditions:  # the config validates its fields (ranges, combinations) without compiling anything
        try:
            lira.preset(c, 26, 4, 3, **task_overrides("tail3", out))
        except (ValueError, TypeError) as e:
            raise UsageError(f"--set {', '.join(items)} with condition {c}: {e}")
    return out


def planner_config(s: Preset, **overrides):
    """The sweep's AccelMPPIConfig for preset settings ``s`` (``overrides``: fields replaced, e.g. --eval-planner's).
    Unrolled planner loops: the same plans, ~10 % less time per control step on an H100 (results/bench_policy_gpu.md).
    """
    from lira_jax import mpc

    return dataclasses.replace(mpc.AccelMPPIConfig(horizon=s.horizon, num_candidates=s.num_candidates,
                                                   iterations=s.iterations, unroll=True), **overrides)


def parse_eval_planner(items, s: Preset) -> dict:
    """``--eval-planner`` items → ``{field: value}`` (:func:`lira_jax.mpc.parse_overrides`, checked against the
    preset's planner); fields given the value they already have are dropped, so the paper's test is never relabelled
    as a variant (UsageError)."""
    from lira_jax import mpc

    base = planner_config(s)
    try:
        out = mpc.parse_overrides(items, base, option="--eval-planner")
    except ValueError as e:
        raise UsageError(str(e))
    return {k: v for k, v in out.items() if v != getattr(base, k)}


def with_planner(agent, resolved: dict, overrides: Optional[dict] = None):
    """``agent`` with its AccelMPPI fields ``overrides`` replaced (the same learner, the run's rollout); ``agent``
    itself when there are none. For tests of trained models with another planner (--eval-planner,
    scripts/explore_diagnosis.py --planner)."""
    if not overrides:
        return agent
    from lira_jax import agent as agent_lib

    return agent_lib.make(agent.learner.config, dataclasses.replace(agent.planner.config, **overrides),
                          rollout=resolved.get("rollout", "xla"))


#: Prefix of the files of tests with a changed planner (``eval_planner-FIELD-VALUE[--FIELD-VALUE].json``).
EVAL_VARIANT_PREFIX = "eval_planner-"


def eval_file_name(eval_planner: Optional[dict] = None) -> str:
    """``eval.json`` for the paper's test, ``eval_planner-FIELD-VALUE[--FIELD-VALUE...].json`` (fields sorted) for the
    test with those planner fields changed."""
    if not eval_planner:
        return "eval.json"
    return EVAL_VARIANT_PREFIX + "--".join(f"{k}-{str(v).lower()}" for k, v in sorted(eval_planner.items())) + ".json"


def gap_exclude_indices(task: str, text: str) -> tuple:
    """``--set gap_exclude=PART[,PART...]`` → the indices of y = [s', r] that the light-robust gap leaves out.

    PART: a name of ``envs.worm.output_layout`` (e.g. ``prev_disturbance``, the dimensions that copy the
    previous control step's disturbance, or ``reward``); ``none`` or empty: every dimension (the paper).
    """
    import envs.worm as worm

    layout = worm.output_layout(task)
    y_dim = layout["reward"].stop
    names = [n.strip() for n in text.split(",") if n.strip()]
    if [n.lower() for n in names] in ([], ["none"]):
        return ()
    bad = [n for n in names if n not in layout]
    if bad or len(set(names)) != len(names):
        raise UsageError(f"--set gap_exclude={text!r}: expected distinct names from {', '.join(layout)} "
                         "(comma-separated) or none")
    return tuple(sorted(i for n in names for i in range(y_dim)[layout[n]]))


def task_overrides(task: str, overrides: dict) -> dict:
    """The ``--set`` overrides as LiRAConfig fields for ``task`` (part names of gap_exclude → indices)."""
    out = dict(overrides)
    if "gap_exclude" in out:  # the part names (the same on every task), or None for "none"
        v = out["gap_exclude"]
        out["gap_exclude"] = gap_exclude_indices(task, "" if v is None else str(v))
    return out


def resolve(args) -> dict:
    """The full settings of this invocation (JSON-able)."""
    pre = PRESETS[args.preset]
    pre = dataclasses.replace(
        pre,
        episodes=args.episodes or pre.episodes,
        seeds=args.seeds or pre.seeds,
        eval_trials=args.eval_trials or pre.eval_trials,
        checkpoint_every=args.checkpoint_every or pre.checkpoint_every)
    if pre.buffer_capacity == 0:
        pre = dataclasses.replace(pre, buffer_capacity=pre.episodes * pre.episode_length)
    tasks = list(TASKS) if args.task == "all" else [args.task]
    return {"preset": args.preset, "settings": dataclasses.asdict(pre), "tasks": tasks,
            "conditions": args.conditions, "seed": args.seed, "backend": args.backend,
            "eval_backend": args.eval_backend, "out": args.out,
            "matmul_precision": args.matmul_precision, "normalize": not args.no_normalize,
            "devices": args.devices, "tensorboard": args.tensorboard, "seed_offset": args.seed_offset,
            "threads": args.threads, "host_wait": args.host_wait, "eval_reserve": args.eval_reserve, "rollout": args.rollout,
            "replay_unroll": args.replay_unroll, "host_slices": args.host_slices,
            "lira_overrides": args.overrides,
            "eval_planner": args.eval_planner}


def agent_keys(seed: int, labels):
    """Per-agent keys from each agent's label alone: ``(init [A], train [A], evaluation [A])``.

    ``init`` (initial parameters) is ``fold_in(key(seed), s)`` for seed index s; ``train`` (the episodes'
    randomness) and ``evaluation`` (the test episodes' initial states and planner samples) fold the task,
    the condition and the seed index into ``key(seed + 1)``. So an agent trains and tests the same whether
    it runs alone, in a group with other conditions, or as part of another host's seed range (``--seed-offset``).
    """
    import jax

    from lira_jax.lira import CONDITIONS

    init, train_k, eval_k = [], [], []
    for lab in labels:
        init.append(jax.random.fold_in(jax.random.key(seed), lab["seed"]))
        k = jax.random.fold_in(jax.random.key(seed + 1), TASKS.index(lab["task"]))
        k = jax.random.fold_in(jax.random.fold_in(k, CONDITIONS.index(lab["condition"])), lab["seed"])
        train_k.append(jax.random.fold_in(k, 0))
        eval_k.append(jax.random.fold_in(k, 1))
    stack = jax.numpy.stack
    return stack(init), stack(train_k), stack(eval_k)


def groups_of(conditions, obs_dim, action_dim, disturbance_dim, **overrides):
    """Conditions grouped by program structure: ``{group_name: [(condition, LiRAConfig), ...]}``."""
    from lira_jax import lira

    groups: dict = {}
    names: dict = {}
    for c in conditions:
        cfg = lira.preset(c, obs_dim, action_dim, disturbance_dim, **overrides)
        key = cfg.structure()
        if key not in names:
            names[key] = c if c in ("no_rnf", "no_hrg", "proposal_state") else "main"
        groups.setdefault(names[key], []).append((c, cfg))
    return groups


#: the LiRAConfig fields of the data normalization (envs.worm.normalization), and how far (relative) a
#: checkpoint's values may be from this machine's for the run to keep the checkpoint's
NORMALIZATION_FIELDS = ("input_shift", "input_scale", "output_scale")
NORMALIZATION_RTOL = 1e-6


def _saved_normalization(members, ckpt_dir):
    """``members`` with the normalization recorded in ``ckpt_dir``'s latest checkpoint, where it agrees with this
    machine's to ``NORMALIZATION_RTOL``. The statistics come from a native MuJoCo simulation whose last digits
    differ between CPUs (≈ 1e-9 relative between the GPU host and this project's CPU machine), so without this a
    run could not be resumed, nor evaluated, on another machine: the checkpoint fingerprint compares the values
    exactly. Values further apart (another simulator or task definition) are left alone, and the fingerprint
    check refuses the checkpoint with the differences."""
    import dataclasses

    import numpy as np

    from lira_jax.checkpoint import saved_config

    saved = (saved_config(ckpt_dir) or {}).get("lira") or {}
    out = []
    for c, cfg in members:
        rec = saved.get(c) or {}
        new = {}
        for f in NORMALIZATION_FIELDS:
            mine, theirs = getattr(cfg, f), rec.get(f)
            if (theirs is not None and tuple(theirs) != tuple(mine) and len(theirs) == len(mine)
                    and np.allclose(theirs, mine, rtol=NORMALIZATION_RTOL, atol=0.0)):
                new[f] = tuple(float(x) for x in theirs)
        out.append((c, dataclasses.replace(cfg, **new) if new else cfg))
    return out


def _backends(args_backend, args_eval_backend):
    import jax

    on_gpu = jax.default_backend() != "cpu"
    train_b = "mujoco" if args_backend == "auto" else args_backend
    eval_b = ("mjx" if on_gpu else "mujoco") if args_eval_backend == "auto" else args_eval_backend
    return train_b, eval_b


class GroupSetup(NamedTuple):
    """Everything one group of a sweep needs, as ``run`` builds it (also for tools that reopen a run)."""

    task: str
    name: str
    dir: str
    agent: Any
    trainer: Any
    env: Any
    env_eval: Any
    eval_collect: str  # "host" (native MuJoCo) or "jit" (MJX) for the test episodes
    labels: list
    hypers: Any
    init_keys: Any
    run_keys: Any
    eval_keys: Any
    fingerprint: dict
    fingerprint_defaults: dict
    mesh: Any


def settings_of(resolved: dict) -> Preset:
    return Preset(**resolved["settings"])


def group_setups(resolved: dict, tasks=None):
    """Yield a :class:`GroupSetup` per (task, group) of a resolved sweep config (``sweep.json``), in run order;
    ``tasks``: only these (default: all of the config's)."""
    import jax

    import envs.worm as worm
    from lira_jax import agent as agent_lib
    from lira_jax import lira, train
    from lira_jax.checkpoint import config_record

    s = settings_of(resolved)
    train_b, eval_b = _backends(resolved["backend"], resolved["eval_backend"])
    collect = "host" if train_b == "mujoco" else "jit"
    mpc_cfg = planner_config(s)
    tcfg = train.TrainConfig(episodes=s.episodes, episode_length=s.episode_length,
                             buffer_capacity=s.buffer_capacity, replay_chunk=s.replay_chunk,
                             collect=collect, checkpoint_every=s.checkpoint_every,
                             host_wait=resolved.get("host_wait", "block"),
                             replay_unroll=resolved.get("replay_unroll", 1),
                             host_slices=resolved.get("host_slices", 1))
    for task in (resolved["tasks"] if tasks is None else tasks):
        def make_env(backend):
            threads = resolved.get("threads")
            return worm.make(task, backend, **({"nthread": threads} if threads and backend == "mujoco" else {}))

        env = make_env(train_b)
        env_eval = env if eval_b == train_b else make_env(eval_b)
        overrides = worm.normalization(task) if resolved.get("normalize", True) else {}
        overrides.update(task_overrides(task, resolved.get("lira_overrides") or {}))
        groups = groups_of(resolved["conditions"], env.obs_size, env.action_size, env.disturbance_size,
                           **overrides)
        for gname, members in groups.items():
            members = _saved_normalization(members, os.path.join(resolved["out"], task, gname, "checkpoints"))
            labels, hypers = [], []
            for c, cfg in members:
                offset = resolved.get("seed_offset", 0)
                for seed in range(offset, offset + s.seeds):
                    labels.append({"task": task, "condition": c, "seed": seed})
                    hypers.append(cfg.hyper())
            init_keys, run_keys, eval_keys = agent_keys(resolved["seed"], labels)
            rollout = resolved.get("rollout", "xla")
            agent = agent_lib.make(members[0][1], mpc_cfg, rollout=rollout)
            local = jax.local_devices()
            want = len(local) if resolved.get("devices", "all") == "all" else int(resolved["devices"])
            if tcfg.host_slices > 1 and resolved.get("devices", "all") == "all":
                want = 1  # slices alternate on one device (an explicit --devices N > 1 is refused when parsing)
            if want > len(local):
                raise DeviceError(f"--devices {want}: only {len(local)} local devices are visible "
                                  f"({', '.join(d.device_kind for d in local)})")
            mesh = train.agent_mesh(len(labels), local[:want]) if want > 1 else None
            if mesh is not None and tcfg.host_slices > 1:  # a sweep.json edited by hand
                raise DeviceError(f"--host-slices {tcfg.host_slices}: slices run on one device, not {want}; use "
                                  "--devices 1 (or --host-slices 1 to spread the agents over several)")
            trainer = train.make_trainer(agent, env, tcfg, mesh=mesh)
            # the episode count (and with it the buffer size of the smaller presets) and the checkpoint
            # interval may change on --resume: a run can be extended. A checkpoint from before a field existed
            # resumes while that field is at its default.
            fp, fp_defaults = config_record(
                {"task": task, "group": gname, "labels": labels, "lira": dict(members), "mpc": mpc_cfg,
                 "train": tcfg, "env": env.config, "seed": resolved["seed"], "rollout": rollout},
                exclude={"train": ("episodes", "checkpoint_every", "buffer_capacity", "host_wait")})
            yield GroupSetup(task=task, name=gname, dir=os.path.join(resolved["out"], task, gname), agent=agent,
                             trainer=trainer, env=env, env_eval=env_eval,
                             eval_collect="host" if eval_b == "mujoco" else "jit", labels=labels,
                             hypers=lira.stack_hypers(hypers), init_keys=init_keys, run_keys=run_keys,
                             eval_keys=eval_keys, fingerprint=fp, fingerprint_defaults=fp_defaults, mesh=mesh)


def test_disturbances_of(resolved: dict, dim: int, steps: Optional[int] = None) -> dict:
    """The run's test disturbances (``evaluate.test_disturbances`` from the run's seed, its eval_trials and, unless
    ``steps`` is given, its episode length): the same sequences for every model of every group."""
    import jax

    from lira_jax import evaluate

    s = settings_of(resolved)
    return evaluate.test_disturbances(jax.random.key(resolved["seed"] + 2), s.eval_trials,
                                      steps or s.episode_length, dim)


def restore_group(g: GroupSetup, episode: Optional[int] = None):
    """``(episode, agents, buffers, meta)`` of group ``g``'s checkpoint after ``episode`` (default: the latest),
    restored into the group's own structure (for scripts that reopen a run, e.g. ``scripts/gap_decomposition.py``);
    ``None`` when the group has no checkpoint."""
    from lira_jax.checkpoint import RunCheckpointer

    ckpt = RunCheckpointer(os.path.join(g.dir, "checkpoints"), g.fingerprint, defaults=g.fingerprint_defaults)
    try:
        ep = ckpt.latest_episode() if episode is None else episode
        if ep is None:
            return None
        like = g.trainer.init(g.init_keys, g.hypers)
        agents, buffers, _, meta = ckpt.restore(ep, like.agents, like.buffers)
    finally:
        ckpt.close()
    return ep, agents, buffers, meta


def run(resolved: dict, resume: bool, progress: bool = True, do_eval: bool = True, do_report: bool = True,
        time_limit: Optional[float] = None):
    import jax

    from lira_jax import train

    s = settings_of(resolved)
    deadline = None if time_limit is None else time.perf_counter() + time_limit
    jax.config.update("jax_default_matmul_precision", resolved.get("matmul_precision", "highest"))
    out = resolved["out"]
    # refuse before anything is written: a run's sweep.json keeps describing its checkpoints
    for g in group_setups(resolved):
        train.check_run_dir(g.dir, g.fingerprint, g.fingerprint_defaults, resume=resume)
    os.makedirs(out, exist_ok=True)
    # sweep.json describes the run (its models); a changed test planner is recorded in its own eval file
    train.write_json_atomic(os.path.join(out, "sweep.json"),
                            {k: v for k, v in resolved.items() if k != "eval_planner"})
    device = jax.devices()[0]
    summary = {}
    for task in resolved["tasks"]:
        # one task at a time: its report is written before the next task's groups are built
        for g in group_setups(resolved, tasks=[task]):
            summary[f"{task}/{g.name}"] = _run_one(g, resolved, s, resume, progress, do_eval, deadline, device)
        if do_report:
            from lira_jax import report
            report.write_summary(os.path.join(out, task))
    return summary


def _run_one(g: GroupSetup, resolved: dict, s: Preset, resume: bool, progress: bool, do_eval: bool,
             deadline, device) -> dict:
    """Train (or resume) one group, then test it; returns its timing."""
    import numpy as np

    from lira_jax import evaluate, train

    gdir = g.dir
    t0 = time.perf_counter()
    try:
        state, history = train.run_group(
            g.trainer, labels=g.labels, hypers=g.hypers,
            init_keys=g.init_keys, run_keys=g.run_keys, run_dir=gdir, config=g.fingerprint,
            config_defaults=g.fingerprint_defaults,
            resume=resume, progress=progress, desc=f"{g.task}/{g.name} ({len(g.labels)} agents)",
            deadline=deadline, tensorboard=resolved.get("tensorboard", False))
    finally:  # one line per invocation: the wall time of a run resumed across jobs adds up
        if os.path.isdir(gdir):
            train.append_jsonl(os.path.join(gdir, "invocations.jsonl"), [{
                "wall_s": time.perf_counter() - t0, "device": device.device_kind,
                "platform": device.platform, "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "machine": train.machine_info()}])
    wall_train = sum(r["wall_s"] for r in train.read_jsonl(os.path.join(gdir, "invocations.jsonl")))
    timing = {"train_wall_s": wall_train, "device": device.device_kind, "platform": device.platform,
              "agents": len(g.labels), "collect": g.trainer.config.collect,
              "devices_used": 1 if g.mesh is None else int(g.mesh.devices.size)}
    eval_planner = resolved.get("eval_planner") or {}
    eval_path = os.path.join(gdir, eval_file_name(eval_planner))
    if do_eval and not (resume and os.path.exists(eval_path)):
        if deadline is not None and deadline - time.perf_counter() < resolved.get("eval_reserve", 0.0):
            # training is complete and checkpointed; the evaluation runs on --resume
            raise train.TimeLimitReached(s.episodes)
        t1 = time.perf_counter()
        # the trained models, tested with another planner where asked (same disturbances, trials and keys)
        agent = with_planner(g.agent, resolved, eval_planner)
        evaluator = train.make_evaluator(agent, g.env_eval, s.episode_length, g.eval_collect, mesh=g.mesh)
        dists = test_disturbances_of(resolved, g.env.disturbance_size)
        returns = evaluate.evaluate_models(evaluator, state.agents.lira.params,
                                           state.agents.lira.hyper, dists, g.eval_keys)
        timing["eval_wall_s"] = time.perf_counter() - t1
        record = {"labels": g.labels, "returns": {k: np.asarray(v).tolist() for k, v in returns.items()},
                  "trials": s.eval_trials, "episode_length": s.episode_length, "timing": timing}
        if eval_planner:
            record["planner_overrides"] = dict(eval_planner)
            record["planner"] = dataclasses.asdict(agent.planner.config)
        train.write_json_atomic(eval_path, record)
    return timing


def main(argv=None):
    args = parse_args(argv)
    resolved = resolve(args)
    from lira_jax.train import EvalOnlyCheckpointError, RunExistsError, TimeLimitReached
    from lira_jax.checkpoint import ConfigMismatchError

    try:
        summary = run(resolved, resume=args.resume, progress=not args.no_progress,
                      do_eval=not args.no_eval, do_report=not args.no_report, time_limit=args.time_limit)
    except (RunExistsError, ConfigMismatchError, DeviceError, EvalOnlyCheckpointError) as e:
        print(f"python -m lira_jax.sweep: error: {e}", file=sys.stderr)
        raise SystemExit(2)
    except TimeLimitReached as e:
        print(f"python -m lira_jax.sweep: {e}", file=sys.stderr)
        raise SystemExit(3)
    print(json.dumps(summary, indent=1))
    for task in resolved["tasks"]:
        path = os.path.join(resolved["out"], task, "summary.md")
        if os.path.exists(path):
            print(f"summary: {path}")


if __name__ == "__main__":
    main()
