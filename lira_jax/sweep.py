"""``python -m lira_jax.sweep``: train, evaluate and report LiRA on the worm tasks, all seeds at once.

Conditions that differ only in numbers (nominal, full, proposal, no_lira, no_mmb) and all their seeds
form one *group* trained as a single vmapped, jit-compiled program; the structural ablations (no_rnf,
no_hrg, proposal_state) form groups of their own. Layout of ``--out``::

    OUT/sweep.json                     the settings of the run (SweepConfig)
    OUT/<task>/<group>/metrics.jsonl   one line per agent and episode (written as it goes)
    OUT/<task>/<group>/checkpoints/    orbax checkpoints (resume with --resume)
    OUT/<task>/<group>/invocations.jsonl  one line per command that trained the group (wall time, host)
    OUT/<task>/<group>/eval.json       test returns of every model (3 disturbances x trials)
    OUT/<task>/<group>/eval_planner-FIELD-VALUE.json
                                       the same test with planner fields changed (--eval-planner)
    OUT/<task>/summary.md, *.png       tables and figures (python -m lira_jax.report OUT/<task>)
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Optional

from lira_jax import checks, runio
from lira_jax import distributed as dist

TASKS = ("tail2", "tail3", "tail4")
BACKENDS = ("auto", "mujoco", "mjx")

#: jax_default_matmul_precision values of --matmul-precision: the coarse levels and two dot algorithms that split
#: each float32 operand into bfloat16 (×6 products) or TF32 (×3) parts and so keep float32 accuracy on tensor cores.
MATMUL_PRECISIONS = ("default", "high", "highest", "BF16_BF16_F32_X6", "TF32_TF32_F32_X3")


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

    def describe(self) -> str:
        return (f"{self.seeds} seeds, {self.episodes} episodes of {self.episode_length} steps, "
                f"{self.num_candidates} candidates × {self.iterations} iterations, {self.eval_trials} test trials")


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
    """A bad argument (exit code 2, before anything is written or compiled)."""


class DeviceError(ValueError):
    """More devices requested than visible."""


def _valid_condition(spec: str) -> bool:
    from lira_jax.lira import parse_condition

    try:
        parse_condition(spec)
        return True
    except ValueError:
        return False


# --------------------------------------------------------------------------------------------------
# The settings of a sweep, built once from the arguments
# --------------------------------------------------------------------------------------------------
#: keys an older sweep.json may hold for options the sweep no longer has, with the values it behaves as now
#: (None: any value; those changed only the speed)
RETIRED_KEYS = {"eval_backend": None, "threads": None, "host_wait": None, "rollout": "xla", "replay_unroll": 1,
                "host_slices": 1}


@dataclass(frozen=True)
class SweepConfig:
    """Everything a sweep's programs depend on (written to ``OUT/sweep.json``), checked when built."""

    preset: str = "quick"
    settings: Preset = PRESETS["quick"]
    tasks: tuple = ("tail3",)
    conditions: tuple = ("nominal", "full", "proposal")
    seed: int = 0
    seed_offset: int = 0
    backend: str = "auto"  # training collection: mujoco (host driver) or mjx (one program per episode)
    out: str = "runs/sweep"
    matmul_precision: str = "highest"
    normalize: bool = True
    devices: Optional[int] = None  # None: every local device
    tensorboard: bool = False
    eval_reserve: float = 0.0
    lira_overrides: dict = field(default_factory=dict)  # --set, checked against LiRAConfig
    env_overrides: dict = field(default_factory=dict)  # --env, checked against envs.worm.WormConfig
    eval_planner: dict = field(default_factory=dict)  # --eval-planner: a test variant, not part of the run

    def __post_init__(self):
        from lira_jax.lira import CONDITIONS, READINGS

        need = checks.fields(self)
        need(self.preset in PRESETS, "preset", ", ".join(PRESETS))
        need(isinstance(self.settings, Preset), "settings", "a Preset")
        need(bool(self.tasks) and all(t in TASKS for t in self.tasks), "tasks", f"some of {', '.join(TASKS)}")
        need(bool(self.conditions) and all(_valid_condition(c) for c in self.conditions), "conditions",
             f"some of {', '.join(CONDITIONS)}, each optionally with readings @{'+'.join(READINGS)}")
        need(len(set(self.conditions)) == len(self.conditions), "conditions", "distinct names")
        need(checks.is_int(self.seed, 0), "seed", "an integer >= 0")
        need(checks.is_int(self.seed_offset, 0), "seed_offset", "an integer >= 0")
        need(self.backend in BACKENDS, "backend", BACKENDS)
        need(self.matmul_precision in MATMUL_PRECISIONS, "matmul_precision", MATMUL_PRECISIONS)
        need(self.devices is None or checks.is_int(self.devices, 1), "devices", "None (all) or an integer >= 1")
        need(checks.is_real(self.eval_reserve, 0.0), "eval_reserve", "a finite number of seconds >= 0")
        for f in ("episodes", "episode_length", "buffer_capacity", "num_candidates", "iterations", "eval_trials",
                  "seeds", "replay_chunk", "horizon", "checkpoint_every"):
            checks.require(checks.is_int(getattr(self.settings, f), 1), "SweepConfig.settings", f,
                           getattr(self.settings, f), "an integer >= 1")

    @property
    def s(self) -> Preset:
        return self.settings

    def record(self) -> dict:
        """``sweep.json``: the run's settings (the test variant of this command is recorded in its own eval file)."""
        d = dataclasses.asdict(self)
        d.pop("eval_planner")
        d["tasks"], d["conditions"] = list(self.tasks), list(self.conditions)
        d["devices"] = "all" if self.devices is None else self.devices
        return d

    @classmethod
    def from_record(cls, rec: dict, **changes) -> "SweepConfig":
        """The config of a ``sweep.json`` (also one written before an option was retired: ``RETIRED_KEYS``)."""
        rec = dict(rec)
        for k, neutral in RETIRED_KEYS.items():
            v = rec.pop(k, neutral)
            if neutral is not None and v != neutral:
                raise ValueError(f"sweep.json: {k}={v!r} was an option of an earlier lira_jax that this version no "
                                 f"longer has (it behaves as {k}={neutral!r})")
        rec["settings"] = Preset(**rec["settings"])
        rec["tasks"], rec["conditions"] = tuple(rec["tasks"]), tuple(rec["conditions"])
        dev = rec.get("devices", "all")
        rec["devices"] = None if dev in (None, "all") else int(dev)
        rec["lira_overrides"] = dict(rec.get("lira_overrides") or {})
        rec["env_overrides"] = dict(rec.get("env_overrides") or {})
        rec["eval_planner"] = dict(rec.get("eval_planner") or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(rec) - names)
        if unknown:
            raise ValueError(f"sweep.json: unknown keys {unknown}")
        return dataclasses.replace(cls(**rec), **changes)

    def describe(self, agents_per_task: dict) -> str:
        """The block printed at start: what will run, and where it goes."""
        import jax

        train_b, eval_b = backends(self.backend)
        names = {"mujoco": "native MuJoCo on the host", "mjx": "MJX on the device"}
        per_task = ", ".join(f"{t}: {n} agents in {g} program{'s' if g > 1 else ''}"
                             for t, (n, g) in agents_per_task.items())
        return "\n".join([
            f"lira_jax sweep — preset {self.preset}: {', '.join(self.tasks)} × {', '.join(self.conditions)}",
            f"  {self.s.describe()} ({per_task})",
            f"  training physics: {names[train_b]}; test physics: {names[eval_b]}; JAX on "
            f"{jax.default_backend()} ({jax.local_device_count()} device{'s' if jax.local_device_count() > 1 else ''}"
            + (f" in each of {dist.count()} processes; {', '.join(f'{t}: {n // dist.count()} agents per process' for t, (n, g) in agents_per_task.items())}"
               if dist.count() > 1 else "") + ")",
            f"  output: {os.path.abspath(self.out)}",
        ] + ([f"  --set {', '.join(f'{k}={v}' for k, v in self.lira_overrides.items())}"] if self.lira_overrides else [])
          + ([f"  --env {', '.join(f'{k}={v}' for k, v in self.env_overrides.items())}"] if self.env_overrides else []))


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


#: WormConfig fields that --env may not change (the task is --task; the episode length is the preset's)
_ENV_FIXED = ("task", "episode_length")


def parse_env_overrides(items) -> dict:
    """``["tail_torque_ratio=0.25", ...]`` → WormConfig field values, checked by WormConfig itself (UsageError)."""
    import envs.worm as worm

    out: dict = {}
    fields = {f.name for f in dataclasses.fields(worm.WormConfig)} - set(_ENV_FIXED)
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in fields:
            raise UsageError(f"--env {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(fields))}")
        out[name] = _parse_value(value)
    try:
        worm.WormConfig(**out)
    except (ValueError, TypeError) as e:
        raise UsageError(f"--env {' '.join(items)}: {e}") from None
    return out


def planner_config(s: Preset, **overrides):
    """The sweep's AccelMPPIConfig for preset settings ``s`` (``overrides``: fields replaced, e.g. --eval-planner's);
    unrolled planner loops (the same plans, less time per control step on a GPU)."""
    from lira_jax import mpc

    return dataclasses.replace(mpc.AccelMPPIConfig(horizon=s.horizon, num_candidates=s.num_candidates,
                                                   iterations=s.iterations, unroll=True), **overrides)


def parse_eval_planner(items, s: Preset) -> dict:
    """``--eval-planner`` items → ``{field: value}`` (checked against the preset's planner); fields given the value
    they already have are dropped, so the paper's test is never relabelled as a variant (UsageError)."""
    from lira_jax import mpc

    base = planner_config(s)
    try:
        out = mpc.parse_overrides(items, base, option="--eval-planner")
    except ValueError as e:
        raise UsageError(str(e))
    return {k: v for k, v in out.items() if v != getattr(base, k)}


def with_planner(agent, overrides: Optional[dict] = None):
    """``agent`` with its AccelMPPI fields ``overrides`` replaced (the same learner); ``agent`` itself when there are
    none. For tests of trained models with another planner (--eval-planner)."""
    if not overrides:
        return agent
    from lira_jax import agent as agent_lib

    return agent_lib.make(agent.learner.config, dataclasses.replace(agent.planner.config, **overrides))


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


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------
def _preset_help() -> str:
    return "; ".join(f"{name}: {p.describe()}" for name, p in PRESETS.items())


def build_parser() -> argparse.ArgumentParser:
    from lira_jax.lira import CONDITIONS, READINGS

    p = argparse.ArgumentParser(
        prog="python -m lira_jax.sweep",
        description="Train, evaluate and report LiRA on the worm tasks (all seeds of a condition in one program).",
        epilog=f"Presets — {_preset_help()}. Outputs: OUT/<task>/summary.md with the tables and figures; "
               "docs/training.md explains every file.")
    p.add_argument("--preset", default="quick", choices=tuple(PRESETS),
                   help="smoke (seconds), quick (the default: minutes on a CPU), paper (the paper's protocol, a GPU job)")
    p.add_argument("--task", default="tail3", choices=TASKS + ("all",), help="worm task (default tail3)")
    p.add_argument("--conditions", default="nominal,full,proposal",
                   help=f"comma-separated, from: {', '.join(CONDITIONS)} (default nominal,full,proposal); a condition "
                        f"with readings of the paper, e.g. proposal@clip+mean, trains in the same program with the "
                        f"base condition's random numbers (readings: {', '.join(READINGS)}; docs/deviations.md)")
    p.add_argument("--seeds", type=checks.int_arg("--seeds"), default=None,
                   help="seeds per condition (default: the preset's)")
    p.add_argument("--seed-offset", type=checks.int_arg("--seed-offset", 0), default=0,
                   help="first seed index (default 0): seeds offset … offset+seeds-1, e.g. one range per host")
    p.add_argument("--seed", type=checks.int_arg("--seed", 0), default=0, help="base random seed (default 0)")
    p.add_argument("--episodes", type=checks.int_arg("--episodes"), default=None,
                   help="training episodes (default: the preset's; larger on --resume extends a run)")
    p.add_argument("--eval-trials", type=checks.int_arg("--eval-trials"), default=None,
                   help="test trials per disturbance (default: the preset's)")
    p.add_argument("--checkpoint-every", type=checks.int_arg("--checkpoint-every"), default=None,
                   help="episodes between checkpoints (default: the preset's)")
    p.add_argument("--out", default="runs/sweep", help="output directory (default runs/sweep)")
    p.add_argument("--resume", action="store_true", help="continue (or extend, or evaluate) the run in --out")
    p.add_argument("--time-limit", type=checks.seconds_arg("--time-limit"), default=None,
                   help="stop cleanly after a checkpoint once this many seconds have passed (exit code 3)")
    p.add_argument("--eval-reserve", type=checks.seconds_arg("--eval-reserve", strict=False), default=0.0,
                   help="with --time-limit: evaluate only if this many seconds are left, else stop (exit 3) and "
                        "evaluate on --resume (default 0)")
    p.add_argument("--backend", default="auto", choices=BACKENDS,
                   help="training physics: mujoco (native, from the host; what auto picks) or mjx (one program "
                        "per episode); the test uses MJX on a GPU and native MuJoCo on a CPU")
    p.add_argument("--devices", default="all",
                   help="'all' (default) or N: shard each group's agents over that many local devices")
    p.add_argument("--distributed", default=None, metavar="auto|HOST:PORT,N,ID",
                   help="one sweep over several processes (hosts): start it once per process with the coordinator's "
                        "address, the process count and this process's id, or 'auto' under SLURM / Open MPI "
                        "(docs/training.md)")
    p.add_argument("--matmul-precision", default="highest", choices=MATMUL_PRECISIONS,
                   help="jax_default_matmul_precision (default highest: float32, as the PyTorch original)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="override a LiRAConfig field of every condition, e.g. --set rho=1.0 (repeatable; recorded "
                        "in sweep.json and the checkpoints)")
    p.add_argument("--env", action="append", default=[], metavar="FIELD=VALUE", dest="env_overrides",
                   help="override an envs.worm.WormConfig field of the task, e.g. --env tail_torque_ratio=0.25 (the "
                        "disturbance's strength; repeatable; recorded in sweep.json and the checkpoints)")
    p.add_argument("--eval-planner", action="append", default=[], metavar="FIELD=VALUE",
                   help="test the trained models with an AccelMPPIConfig field changed, e.g. warm_start_ratio=1.0 "
                        "(repeatable; written beside eval.json, reported in its own table)")
    p.add_argument("--no-normalize", action="store_true",
                   help="feed raw states to the networks, as the paper (docs/deviations.md)")
    p.add_argument("--no-eval", action="store_true", help="train only")
    p.add_argument("--tensorboard", action="store_true",
                   help="also write TensorBoard scalars (pip install 'lira_jax[tensorboard]')")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def config_from_args(args) -> SweepConfig:
    """The SweepConfig of parsed arguments, every value checked (UsageError)."""
    from lira_jax.lira import parse_condition

    conds = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    if not conds:
        raise UsageError("--conditions: give at least one condition")
    for c in conds:
        try:
            parse_condition(c)
        except ValueError as e:
            raise UsageError(f"--conditions: {e}") from None
    if len(set(conds)) != len(conds):
        raise UsageError(f"--conditions: duplicates in {args.conditions!r}")
    if args.devices != "all" and not (args.devices.isdigit() and int(args.devices) >= 1):
        raise UsageError(f"--devices {args.devices!r}: 'all' or an integer >= 1")
    pre = PRESETS[args.preset]
    pre = dataclasses.replace(pre, episodes=args.episodes or pre.episodes, seeds=args.seeds or pre.seeds,
                              eval_trials=args.eval_trials or pre.eval_trials,
                              checkpoint_every=args.checkpoint_every or pre.checkpoint_every)
    if pre.buffer_capacity == 0:
        pre = dataclasses.replace(pre, buffer_capacity=pre.episodes * pre.episode_length)
    overrides = parse_overrides(args.overrides, conds)
    env_overrides = parse_env_overrides(args.env_overrides)
    eval_planner = parse_eval_planner(args.eval_planner, pre)
    if eval_planner and args.no_eval:
        raise UsageError("--eval-planner with --no-eval: --eval-planner changes the test, which --no-eval skips")
    try:
        return SweepConfig(preset=args.preset, settings=pre, tasks=TASKS if args.task == "all" else (args.task,),
                           conditions=conds, seed=args.seed, seed_offset=args.seed_offset, backend=args.backend,
                           out=args.out, matmul_precision=args.matmul_precision, normalize=not args.no_normalize,
                           devices=None if args.devices == "all" else int(args.devices),
                           tensorboard=args.tensorboard, eval_reserve=args.eval_reserve, lira_overrides=overrides,
                           env_overrides=env_overrides, eval_planner=eval_planner)
    except ValueError as e:
        raise UsageError(str(e)) from None


def check_environment(cfg: SweepConfig) -> None:
    """What the arguments ask of this machine: paths, packages, the JAX backend (UsageError)."""
    if cfg.tensorboard:
        import importlib.util

        if importlib.util.find_spec("tensorboardX") is None:
            raise UsageError("--tensorboard needs the tensorboardX package: pip install 'lira_jax[tensorboard]'")
    if cfg.matmul_precision.startswith("TF32"):
        import jax

        if jax.default_backend() != "gpu":
            raise UsageError(f"--matmul-precision {cfg.matmul_precision} needs a GPU (TF32 tensor cores); this JAX "
                             f"runs on {jax.default_backend()}: use highest or BF16_BF16_F32_X6")
    out = cfg.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"--out {out!r} exists and is not a directory")
    probe = os.path.abspath(out)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise UsageError(f"--out {out!r}: {probe!r} is a file, not a directory")
    if not os.access(probe, os.W_OK):
        raise UsageError(f"--out {out!r}: {probe!r} is not writable")


def parse_args(argv=None) -> argparse.Namespace:
    """Parsed arguments with ``.config`` (the SweepConfig); a bad argument exits with code 2 and a message."""
    p = build_parser()
    args = p.parse_args(argv)
    try:
        if args.distributed is not None:
            if args.devices != "all":
                raise UsageError("--distributed uses every device of every process: leave --devices at all")
            try:
                dist.initialize(args.distributed)  # before anything else touches JAX's backends
            except dist.DistributedError as e:
                raise UsageError(str(e)) from None
        args.config = config_from_args(args)
        check_environment(args.config)
    except UsageError as e:
        p.print_usage(sys.stderr)
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2)
    return args


# --------------------------------------------------------------------------------------------------
# Groups: what one compiled program trains
# --------------------------------------------------------------------------------------------------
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
        base = lab["condition"].partition("@")[0]  # a reading keeps its base condition's random numbers
        k = jax.random.fold_in(jax.random.fold_in(k, CONDITIONS.index(base)), lab["seed"])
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
        base = c.partition("@")[0]
        if key not in names:
            names[key] = base if base in ("no_rnf", "no_hrg", "proposal_state") else "main"
        groups.setdefault(names[key], []).append((c, cfg))
    return groups


#: the LiRAConfig fields of the data normalization (envs.worm.normalization), and how far (relative) a
#: checkpoint's values may be from this machine's for the run to keep the checkpoint's
NORMALIZATION_FIELDS = ("input_shift", "input_scale", "output_scale")
NORMALIZATION_RTOL = 1e-6


def _saved_normalization(members, ckpt_dir):
    """``members`` with the normalization recorded in ``ckpt_dir``'s latest checkpoint, where it agrees with this
    machine's to ``NORMALIZATION_RTOL``. The statistics come from a native MuJoCo simulation whose last digits
    differ between CPUs, so without this a run could not be resumed, nor evaluated, on another machine (the
    fingerprint compares the values exactly). Values further apart (another simulator or task definition) are left
    alone, and the fingerprint check refuses the checkpoint with the differences."""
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


def backends(backend: str) -> tuple[str, str]:
    """(training physics, test physics): "mujoco" (native) or "mjx"."""
    import jax

    train_b = "mujoco" if backend == "auto" else backend
    return train_b, ("mjx" if jax.default_backend() != "cpu" else "mujoco")


class GroupSetup(NamedTuple):
    """Everything one group of a sweep needs (also for tools that reopen a run)."""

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


#: fingerprint entries of options the sweep no longer has, at the values it behaves as now (a checkpoint that
#: recorded them resumes)
_RETIRED_FINGERPRINT = {"rollout": "xla", "train": {"replay_unroll": 1, "host_slices": 1}}


def _merge_defaults(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge_defaults(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def group_setups(cfg: SweepConfig, tasks=None):
    """Yield a :class:`GroupSetup` per (task, group) of ``cfg``, in run order; ``tasks``: only these."""
    import jax

    import envs.worm as worm
    from lira_jax import agent as agent_lib
    from lira_jax import lira, rollout, train
    from lira_jax.checkpoint import config_record

    s = cfg.s
    train_b, eval_b = backends(cfg.backend)
    mpc_cfg = planner_config(s)
    tcfg = train.TrainConfig(episodes=s.episodes, episode_length=s.episode_length,
                             buffer_capacity=s.buffer_capacity, replay_chunk=s.replay_chunk,
                             collect="host" if train_b == "mujoco" else "jit", checkpoint_every=s.checkpoint_every)
    local = jax.local_devices()
    want = len(local) if cfg.devices is None else cfg.devices
    if want > len(local):
        raise DeviceError(f"--devices {want}: only {len(local)} local devices are visible "
                          f"({', '.join(d.device_kind for d in local)})")
    for task in (cfg.tasks if tasks is None else tasks):
        env = worm.make(task, train_b, **cfg.env_overrides)
        env_eval = env if eval_b == train_b else worm.make(task, eval_b, **cfg.env_overrides)
        overrides = worm.normalization(task) if cfg.normalize else {}
        overrides.update(task_overrides(task, cfg.lira_overrides))
        groups = groups_of(cfg.conditions, env.obs_size, env.action_size, env.disturbance_size, **overrides)
        for gname, members in groups.items():
            members = _saved_normalization(members, os.path.join(cfg.out, task, gname, "checkpoints"))
            labels, hypers = [], []
            for c, lcfg in members:
                for seed in range(cfg.seed_offset, cfg.seed_offset + s.seeds):
                    labels.append({"task": task, "condition": c, "seed": seed})
                    hypers.append(lcfg.hyper())
            init_keys, run_keys, eval_keys = agent_keys(cfg.seed, labels)
            agent = agent_lib.make(members[0][1], mpc_cfg)
            if dist.count() > 1:  # one global mesh over every process's devices, a block of agents each
                if len(labels) % jax.device_count():
                    raise DeviceError(f"{task}/{gname}: {len(labels)} agents over {jax.device_count()} devices of "
                                      f"{dist.count()} processes: each group's agent count must be a multiple of the "
                                      "device count (change --seeds)")
                mesh = rollout.agent_mesh(len(labels), jax.devices())
            else:
                mesh = rollout.agent_mesh(len(labels), local[:want]) if want > 1 else None
            trainer = train.make_trainer(agent, env, tcfg, mesh=mesh)
            # the episode count (and with it the buffer size of the smaller presets) and the checkpoint
            # interval may change on --resume: a run can be extended
            fp, fp_defaults = config_record(
                {"task": task, "group": gname, "labels": labels, "lira": dict(members), "mpc": mpc_cfg,
                 "train": tcfg, "env": env.config, "seed": cfg.seed},
                exclude={"train": ("episodes", "checkpoint_every", "buffer_capacity")})
            yield GroupSetup(task=task, name=gname, dir=os.path.join(cfg.out, task, gname), agent=agent,
                             trainer=trainer, env=env, env_eval=env_eval,
                             eval_collect="host" if eval_b == "mujoco" else "jit", labels=labels,
                             hypers=lira.stack_hypers(hypers), init_keys=init_keys, run_keys=run_keys,
                             eval_keys=eval_keys, fingerprint=fp,
                             fingerprint_defaults=_merge_defaults(fp_defaults, _RETIRED_FINGERPRINT), mesh=mesh)


def test_disturbances_of(cfg: SweepConfig, dim: int, steps: Optional[int] = None) -> dict:
    """The run's test disturbances (``evaluate.test_disturbances`` from the run's seed, its eval_trials and, unless
    ``steps`` is given, its episode length): the same sequences for every model of every group."""
    import jax

    from lira_jax import evaluate

    return evaluate.test_disturbances(jax.random.key(cfg.seed + 2), cfg.s.eval_trials,
                                      steps or cfg.s.episode_length, dim)


def restore_group(g: GroupSetup, episode: Optional[int] = None):
    """``(episode, agents, buffers, meta)`` of group ``g``'s checkpoint after ``episode`` (default: the latest),
    restored into the group's own structure (for tools that reopen a run); ``None`` when it has no checkpoint."""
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


# --------------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------------
def run(cfg: SweepConfig, resume: bool = False, progress: bool = True, do_eval: bool = True,
        do_report: bool = True, time_limit: Optional[float] = None, log=print,
        stop: Optional[threading.Event] = None) -> dict:
    """Train, test and report every group of ``cfg``; returns each group's timing. Everything that can refuse the
    run (a checkpoint of other settings, a run ahead of ``--episodes``, a folder in use) is checked before anything
    is written; ``stop`` set (e.g. by a signal) ends the run cleanly after the running episode's checkpoint."""
    import jax

    from lira_jax import train

    deadline = None if time_limit is None else time.perf_counter() + time_limit
    jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)
    setups = list(group_setups(cfg))
    os.makedirs(cfg.out, exist_ok=True)
    with _one_writer(cfg.out) as lock:
        # refuse before anything is written: a run's sweep.json keeps describing its checkpoints
        found = [train.check_run_dir(g.dir, g.fingerprint, g.fingerprint_defaults, resume=resume,
                                     episodes=cfg.s.episodes) for g in setups]
        per_task = {}
        for g in setups:
            n, k = per_task.get(g.task, (0, 0))
            per_task[g.task] = (n + len(g.labels), k + 1)
        say = log if log is not None and dist.is_primary() else (lambda line: None)
        say(cfg.describe(per_task))
        if resume and all(f is None for f in found):
            say(f"  --resume: {cfg.out} holds no checkpoint yet, so this starts a new run")
        if lock is not None:  # the primary process writes the run's shared files
            lock.claim()
            runio.write_json_atomic(os.path.join(cfg.out, "sweep.json"), cfg.record())
        device = jax.devices()[0]
        summary = {}
        for task in cfg.tasks:
            # one task at a time: its report is written before the next task's groups run
            for g in (g for g in setups if g.task == task):
                summary[f"{task}/{g.name}"] = _run_one(g, cfg, resume, progress, do_eval, deadline, device, stop)
            if do_report and dist.is_primary():
                from lira_jax import report
                report.write_summary(os.path.join(cfg.out, task), title=f"{task}, preset {cfg.preset}")
    return summary


@contextlib.contextmanager
def _one_writer(out: str):
    """The run folder's lock, held by the primary process (``None`` elsewhere); every process learns whether the
    primary got it, so all refuse together."""
    lock, error = None, None
    if dist.is_primary():
        try:
            lock = runio.RunLock(out).__enter__()
        except runio.RunLockedError as e:
            error = e
    if dist.any_process(error is not None):
        raise error or runio.RunLockedError(f"{out} is in use (the primary process could not lock it)")
    try:
        yield lock
    finally:
        if lock is not None:
            lock.__exit__(None, None, None)


def _eval_done(path: str, log) -> bool:
    """Whether ``path`` holds a complete test record (a damaged one is named and run again)."""
    if not os.path.exists(path):
        return False
    try:
        with open(path) as f:
            rec = json.load(f)
        if isinstance(rec, dict) and "returns" in rec and "labels" in rec:
            return True
        why = "it lacks its returns"
    except (OSError, ValueError) as e:
        why = f"{type(e).__name__}: {e}"
    log(f"{path} is damaged ({why}): testing the models again")
    return False


def _run_one(g: GroupSetup, cfg: SweepConfig, resume: bool, progress: bool, do_eval: bool, deadline, device,
             stop=None) -> dict:
    """Train (or resume) one group, then test it; returns its timing."""
    import numpy as np

    from lira_jax import evaluate, train

    s = cfg.s
    gdir = g.dir
    os.makedirs(gdir, exist_ok=True)
    record = (runio.InvocationRecord(os.path.join(gdir, "invocations.jsonl"), device=device.device_kind,
                                     platform=device.platform, processes=dist.count())
              if dist.is_primary() else runio.NoRecord())
    status = "failed"
    try:
        state, history = train.run_group(
            g.trainer, labels=g.labels, hypers=g.hypers,
            init_keys=g.init_keys, run_keys=g.run_keys, run_dir=gdir, config=g.fingerprint,
            config_defaults=g.fingerprint_defaults,
            resume=resume, progress=progress, desc=f"{g.task}/{g.name} ({len(g.labels)} agents)",
            deadline=deadline, tensorboard=cfg.tensorboard, stop=stop,
            on_checkpoint=lambda ep: record.update(episode=ep))
        status = "trained"
    except train.Stopped:
        status = "stopped"
        raise
    finally:  # the wall time of a run resumed across commands adds up over its records
        record.update(status=status)
    wall_train = sum(r["wall_s"] for r in runio.read_jsonl(os.path.join(gdir, "invocations.jsonl")))
    timing = {"train_wall_s": wall_train, "device": device.device_kind, "platform": device.platform,
              "agents": len(g.labels), "collect": g.trainer.config.collect,
              "devices_used": 1 if g.mesh is None else int(g.mesh.devices.size)}
    eval_path = os.path.join(gdir, runio.eval_file_name(cfg.eval_planner))
    done = bool(dist.from_primary(resume and dist.is_primary() and _eval_done(eval_path, print)))
    if do_eval and not done:
        if dist.any_process(deadline is not None and deadline - time.perf_counter() < cfg.eval_reserve):
            # training is complete and checkpointed; the evaluation runs on --resume
            raise train.TimeLimitReached(s.episodes)
        t1 = time.perf_counter()
        # the trained models, tested with another planner where asked (same disturbances, trials and keys)
        agent = with_planner(g.agent, cfg.eval_planner)
        evaluator = train.make_evaluator(agent, g.env_eval, s.episode_length, g.eval_collect, mesh=g.mesh)
        dists = test_disturbances_of(cfg, g.env.disturbance_size)

        def check_stop(t):  # the host driver calls it every control step (one process: nothing to keep in step)
            if stop is not None and stop.is_set() and dist.count() == 1:
                raise train.Stopped(s.episodes, "stop requested by a signal during the test (it runs again on --resume)")

        returns = evaluate.evaluate_models(evaluator, state.agents.lira.params, state.agents.lira.hyper, dists,
                                           g.eval_keys, progress=check_stop)
        timing["eval_wall_s"] = time.perf_counter() - t1
        rec = {"labels": g.labels, "returns": {k: np.asarray(v).tolist() for k, v in returns.items()},
               "trials": s.eval_trials, "episode_length": s.episode_length, "timing": timing}
        if cfg.eval_planner:
            rec["planner_overrides"] = dict(cfg.eval_planner)
            rec["planner"] = dataclasses.asdict(agent.planner.config)
        if dist.is_primary():
            runio.write_json_atomic(eval_path, rec)
        record.update(status="tested")
    return timing


#: exit codes of ``python -m lira_jax.sweep``
EXIT_OK, EXIT_REFUSED, EXIT_STOPPED, EXIT_PEER_LOST = 0, 2, 3, 4


def jax_process_index() -> int:
    import jax

    return jax.process_index()


def _install_stop_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT: the first sets ``stop`` (the run ends after its running episode's checkpoint, exit 3);
    a second ends the process at once (exit 128 + the signal's number; the last sealed checkpoint stands)."""
    def handler(signum, frame):
        name = signal.Signals(signum).name
        if stop.is_set():
            print(f"python -m lira_jax.sweep: {name} again: stopping now (resume from the last checkpoint)",
                  file=sys.stderr, flush=True)
            os._exit(128 + signum)
        stop.set()
        print(f"python -m lira_jax.sweep: {name}: stopping after this episode's checkpoint (a second signal stops "
              "at once)", file=sys.stderr, flush=True)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)


def main(argv=None):
    """The command line; exit codes: 0 done, 2 refused before training (a bad argument, a checkpoint of other
    settings, a run ahead of --episodes, a folder in use, no checkpoint that verifies), 3 stopped cleanly after a
    checkpoint (--time-limit, SIGTERM, SIGINT): resume with --resume; 4 a run across processes lost a process."""
    args = parse_args(argv)
    cfg = args.config
    from lira_jax.checkpoint import ConfigMismatchError, NoVerifiedCheckpoint
    from lira_jax.train import RunAheadError, Stopped

    stop = threading.Event()
    _install_stop_signals(stop)
    try:
        summary = run(cfg, resume=args.resume, progress=not args.no_progress, do_eval=not args.no_eval,
                      time_limit=args.time_limit, stop=stop)
    except (runio.RunExistsError, ConfigMismatchError, DeviceError, runio.EvalOnlyCheckpointError, RunAheadError,
            runio.RunLockedError, NoVerifiedCheckpoint) as e:
        print(f"python -m lira_jax.sweep: error: {e}", file=sys.stderr)
        raise SystemExit(EXIT_REFUSED)
    except Stopped as e:
        print(f"python -m lira_jax.sweep: {e}", file=sys.stderr)
        raise SystemExit(EXIT_STOPPED)
    except Exception as e:  # noqa: BLE001  (across processes: a peer that died breaks every collective)
        if dist.count() == 1:
            raise
        print(f"python -m lira_jax.sweep: error: process {jax_process_index()} of {dist.count()}: the run across "
              f"processes broke ({type(e).__name__}: {' '.join(str(e).split())[:200]}); another process has probably "
              "stopped. The last sealed checkpoint is intact: start every process again with --resume",
              file=sys.stderr, flush=True)
        os._exit(EXIT_PEER_LOST)  # at once: the runtime's own shutdown would wait for the dead process
    print(json.dumps(summary, indent=1))
    for task in cfg.tasks:
        path = os.path.join(cfg.out, task, "summary.md")
        if os.path.exists(path):
            print(f"summary: {path} (figures beside it: learn_*.png, test_performance.png)")


if __name__ == "__main__":
    main()
