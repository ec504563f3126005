"""The thin host loop of the real-robot demonstration (section "Real-robot demonstration", app:quad,
app:learn, app:mpc): LiRA on the q-VAE latent drives a quadruped over the UDP link
(``lira_jax.quadruped.link``, docs/link_protocol.md).

Per episode (Alg. 1, "Data collection"), at most ``episode_length`` = 600 control steps at 20 Hz:

1. wait for the robot's OBS (``HostLink.recv_obs``);
2. encode it, z = sg(μ_enc(o)) (q-VAE, ``QuadrupedLearner.observe``), sample the adversary's
   normalized disturbance d ~ ϖ(d | z; φ) (the prior N(0, σ0) clipped to 3σ0 for ``nominal``) and read
   λ(z);
3. AccelMPPI (256 candidates, H = 12, at most K = 4 iterations, warm start) on the mean rollout of the
   disturbance-marginalized model, with a real-time budget: iterations stop when the next one is
   predicted to end after the control period (``mpc.realtime_planner``'s deadline loop; app:mpc "iterations
   were sometimes terminated before four iterations to ensure real-time control"). With ``lockstep=True``
   there is no wall-clock deadline and all K iterations run;
4. the action is the plan's first mean plus, while learning, Gaussian exploration noise with the plan's
   optimized scale (app:mpc); the CMD carries it and the force 150 N × d;
5. the transition (o, a, d, o', r) is stored only if ``HostLink.transition_valid(o, o')`` (the next OBS
   really followed this CMD); r = (r1, r2, r3, r4) of app:quad from o';
6. the episode ends at ``episode_length`` steps, when the clip of r1 or r2 activates (app:quad), when the
   robot ends it (it fell: OBS terminated flag, ESTOP, BYE) or on the link's safe stops: no OBS within
   ``obs_timeout_s`` (``"obs_timeout"``), or ``cmd_stall_steps`` OBS in a row that report no newer command
   as applied (``"commands_ignored"``: ESTOP, and the next episode opens a new session). The host then sends
   ESTOP(EPISODE_END): the robot stands while the host learns.

Between episodes (Alg. 1, "Learning"), as in the worm loop: every stored transition is replayed once,
uniformly shuffled without replacement, in minibatches of 32 (``QuadrupedLearner.replay_epoch``). After
every episode: one metrics row (``metrics.jsonl``) and an orbax checkpoint (``lira_jax.checkpoint.
RunCheckpointer``: learner state, replay buffer, history, PRNG key); ``resume=True`` continues from it
and refuses a checkpoint of another configuration. Ctrl-C (SIGINT/SIGTERM) stops cleanly: ESTOP at once,
the unfinished episode is dropped (its data never reaches the buffer, a resumed run redoes it), and the
run ends with the checkpoint of the last complete episode. A Ctrl-C during learning lets the learning
phase and its checkpoint finish first; a second Ctrl-C aborts at once (the last checkpoint stands).

Nothing here imports torch (a test checks it). Usage: ``python -m lira_jax.quadruped --robot HOST:PORT``
(``lira_jax/quadruped/__main__.py``); user guide: docs/quadruped.md, section "Host loop".
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from lira_jax import buffer as buffer_lib
from lira_jax import checks, mpc, runio
from lira_jax.quadruped import (ACTION_DIM, CONTROL_PERIOD_S, DISTURBANCE_DIM, EPISODE_STEPS, MAX_FORCE_N,
                                OBS_DIM)
from lira_jax.quadruped import learner as learner_lib
from lira_jax.quadruped import link as link_lib
from lira_jax.quadruped import rewards as rewards_lib
from lira_jax.runio import RunExistsError

__all__ = ["CONDITIONS", "HostConfig", "StepRecord", "EpisodeResult", "Controller", "Programs", "build_programs",
           "HostLoop", "RunExistsError", "Interrupted", "observation_statistics", "load_obs_statistics",
           "save_snapshot", "load_snapshot", "checkpoint_config", "checkpoint_record", "light_state"]

#: Conditions the host runs: the paper's real-robot condition and the nominal baseline (adversary = prior).
CONDITIONS = ("proposal_state", "nominal")

#: When the planner's prior goes back to N(0, I): once per run (the default) or at every episode.
PLANNER_RESETS = ("run", "episode")

#: Episode end reasons recorded in the metrics (besides the link's own ``end_reason`` strings).
END_LENGTH, END_CLIP_R1, END_CLIP_R2, END_INTERRUPTED, END_RESET_TIMEOUT = (
    "length", "clip_r1", "clip_r2", "interrupted", "reset_timeout")


class Interrupted(Exception):
    """The run was stopped by Ctrl-C / SIGTERM / the ``stop`` event after its last checkpoint."""

    def __init__(self, episodes_done: int):
        super().__init__(f"interrupted; {episodes_done} complete episode(s) checkpointed (rerun with --resume)")
        self.episodes_done = episodes_done


@dataclass(frozen=True)
class HostConfig:
    """The host loop's numbers; the defaults are the paper's real-robot settings (app:quad, app:mpc).

    episodes: episodes to run in total (paper: 160); a resumed run may raise it (not in the fingerprint).
    episode_length: control steps per episode at most (paper: 600 = 30 s at 20 Hz).
    condition: ``"proposal_state"`` (LiRA, state-dependent λ(s; ζ), β = 5e-3) or ``"nominal"`` (the
      adversary is the prior N(0, σ0), |d| ≤ 3σ0 = 30 N).
    rho: the light-robust tolerance ρ of eq:light_robust (paper: 1.5). The gap ln p(·|d) − ln p(·) it bounds
      is in nats of the model's (z', r); its scale depends on the robot, so a robot other than the paper's
      may need another ρ (docs/quadruped.md, "Learning demonstration").
    seed: seeds the learner's initialization and every random number of the run.
    lockstep: no wall-clock deadline (simulated robot in lock-step mode): all K iterations every step.
    num_candidates, horizon, iterations: AccelMPPI's N_c = 256, H = 12, K = 4 (app:mpc, robot values).
    control_period_s: the robot's control period (20 Hz); the MPC budget of a step ends at the OBS's
      arrival + control_period_s − send_margin_s.
    send_margin_s: time reserved after the last MPC iteration for finishing the plan, the noise and the send.
    min_iterations: iterations that always run, deadline or not (1: a plan is always optimized once).
    explore: add the plan's Gaussian exploration noise while learning (app:mpc).
    learn: run the learning phase between episodes (False: collect / evaluate only).
    terminate_on_clip: end the episode when the clip of r1 or r2 activates (app:quad).
    buffer_capacity, batch_size, replay_chunk: replay buffer (paper: 102,400) and minibatches (paper: 32);
      replay_chunk minibatches per compiled scan call.
    planner_reset: ``"run"``: the planner starts from N(0, I) once and is warm-started from step to step
      across episodes too (app:mpc: "a warm start is employed to initialize the policy (given as a standard
      normal distribution at first)"; checkpointed); ``"episode"``: from N(0, I) at every episode start
      (the worm loop's choice).
    obs_shift, obs_scale: fixed per-dimension statistics of the 84-dim observation for the q-VAE's input
      (``qvae.QVAEConfig.input_shift/scale``; empty = none, as in the paper). See :func:`observation_statistics`.
    checkpoint_every: write the checkpoint after every this many episodes (1: every episode), and always
      after the last one and when the run is stopped (a hard abort loses at most checkpoint_every − 1).
    snapshot_every: also save the learner's parameters after every this many episodes (and after 0, i.e.
      before learning) under ``snapshots/`` for later evaluation (0: off).
    reset_timeout_s, max_failed_resets: a RESET that the robot does not answer within reset_timeout_s is
      retried; after max_failed_resets consecutive failures the run stops with an error.
    """

    episodes: int = 160
    episode_length: int = EPISODE_STEPS
    condition: str = "proposal_state"
    rho: float = 1.5
    seed: int = 0
    lockstep: bool = False
    num_candidates: int = learner_lib.REAL_ROBOT_CANDIDATES
    horizon: int = 12
    iterations: int = 4
    control_period_s: float = CONTROL_PERIOD_S
    send_margin_s: float = 0.004
    min_iterations: int = 1
    explore: bool = True
    learn: bool = True
    terminate_on_clip: bool = True
    buffer_capacity: int = buffer_lib.PAPER_CAPACITY
    batch_size: int = buffer_lib.PAPER_BATCH_SIZE
    replay_chunk: int = 32
    obs_shift: tuple = ()
    obs_scale: tuple = ()
    planner_reset: str = "run"
    checkpoint_every: int = 1
    snapshot_every: int = 0
    reset_timeout_s: float = 10.0
    max_failed_resets: int = 3

    def __post_init__(self):
        need = checks.fields(self)
        for f in ("episodes", "episode_length", "num_candidates", "horizon", "iterations", "buffer_capacity",
                  "batch_size", "replay_chunk", "max_failed_resets", "checkpoint_every"):
            need(checks.is_int(getattr(self, f), 1), f, "an integer >= 1")
        for f in ("seed", "snapshot_every"):
            need(checks.is_int(getattr(self, f), 0), f, "an integer >= 0")
        need(checks.is_int(self.min_iterations, 0) and self.min_iterations <= self.iterations, "min_iterations",
             f"an integer in [0, iterations = {self.iterations}]")
        need(self.condition in CONDITIONS, "condition", CONDITIONS)
        need(checks.is_real(self.rho) and self.rho > 0, "rho", "a finite number > 0")
        need(self.planner_reset in PLANNER_RESETS, "planner_reset", PLANNER_RESETS)
        for f in ("lockstep", "explore", "learn", "terminate_on_clip"):
            need(isinstance(getattr(self, f), bool), f, "True or False")
        need(checks.is_real(self.control_period_s) and self.control_period_s > 0, "control_period_s",
             "a finite number > 0 (s)")
        need(checks.is_real(self.send_margin_s) and 0 <= self.send_margin_s < self.control_period_s, "send_margin_s",
             f"a number in [0, control_period_s = {self.control_period_s}) (s)")
        need(checks.is_real(self.reset_timeout_s) and self.reset_timeout_s > 0, "reset_timeout_s",
             "a finite number > 0 (s)")
        need(self.episode_length <= self.buffer_capacity, "episode_length",
             f"<= buffer_capacity = {self.buffer_capacity}")
        kept = self.num_candidates * 0.25
        need(kept == int(kept), "num_candidates", "a multiple of 4 (1/4 of the candidates are kept, app:mpc)")
        for f in ("obs_shift", "obs_scale"):
            v = getattr(self, f)
            need(isinstance(v, tuple) and len(v) in (0, OBS_DIM) and all(checks.is_real(x) for x in v), f,
                 f"an empty tuple or a tuple of {OBS_DIM} finite numbers")
        need(all(x > 0 for x in self.obs_scale), "obs_scale", "positive numbers")
        need(not self.obs_shift or self.obs_scale, "obs_shift", "empty unless obs_scale is given")

    # -- the library configurations this host config implies --
    def learner_config(self) -> learner_lib.QuadrupedConfig:
        q = {}
        if self.obs_scale:
            q = dict(input_scale=tuple(float(x) for x in self.obs_scale),
                     input_shift=tuple(float(x) for x in self.obs_shift))
        return learner_lib.make_config(self.condition, lira_overrides=dict(rho=float(self.rho)), qvae_overrides=q,
                                       batch_size=self.batch_size,
                                       replay_chunk=self.replay_chunk)

    def mpc_config(self) -> mpc.AccelMPPIConfig:
        return learner_lib.mpc_config(num_candidates=self.num_candidates, horizon=self.horizon,
                                      iterations=self.iterations)


#: HostConfig fields that do not define the run (a resumed run may change them).
# (rho is fingerprinted as the learner configuration's LiRAConfig.rho)
_NOT_FINGERPRINTED = ("episodes", "checkpoint_every", "snapshot_every", "reset_timeout_s", "max_failed_resets",
                      "rho")


def checkpoint_record(config: HostConfig) -> tuple[dict, dict]:
    """The JSON-able dict whose fingerprint a checkpoint carries (the host settings that define the run, the
    learner's and the planner's configurations) and its dataclass defaults: a checkpoint written before a field
    existed resumes while that field is at its default (``checkpoint.config_record``)."""
    from lira_jax.checkpoint import config_record

    return config_record({"host": config, "learner": config.learner_config(), "mpc": config.mpc_config(),
                          "obs_dim": OBS_DIM, "action_dim": ACTION_DIM, "disturbance_dim": DISTURBANCE_DIM,
                          "max_force_N": MAX_FORCE_N}, exclude={"host": _NOT_FINGERPRINTED})


def checkpoint_config(config: HostConfig) -> dict:
    """The configuration part of :func:`checkpoint_record`."""
    return checkpoint_record(config)[0]


# --------------------------------------------------------------------------------------------------
# Observation statistics for the q-VAE input (a choice the paper leaves open; docs/deviations.md)
# --------------------------------------------------------------------------------------------------
def observation_statistics(obs, min_std: float = 1e-3) -> dict:
    """Per-dimension mean and standard deviation (floored at ``min_std``) of observations [N, 84], as
    ``{"obs_mean": [84], "obs_std": [84], "count": N}`` (the format of ``--obs-stats``)."""
    x = np.asarray(obs, np.float64).reshape(-1, OBS_DIM)
    if x.shape[0] < 2 or not np.all(np.isfinite(x)):
        raise ValueError(f"observation_statistics: need >= 2 finite observations, got {x.shape[0]}")
    return {"obs_mean": x.mean(0).tolist(), "obs_std": np.maximum(x.std(0), min_std).tolist(),
            "count": int(x.shape[0])}


def load_obs_statistics(path: str) -> tuple[tuple, tuple]:
    """(shift, scale) from a JSON file ``{"obs_mean": [84], "obs_std": [84]}``; ValueError if malformed."""
    try:
        with open(path) as f:
            st = json.load(f)
        mean = tuple(float(x) for x in st["obs_mean"])
        std = tuple(float(x) for x in st["obs_std"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"observation statistics {path!r}: {err}") from None
    if len(mean) != OBS_DIM or len(std) != OBS_DIM:
        raise ValueError(f"observation statistics {path!r}: need {OBS_DIM} means and stds, got "
                         f"{len(mean)} and {len(std)}")
    if not (all(math.isfinite(x) for x in mean + std) and all(x > 0 for x in std)):
        raise ValueError(f"observation statistics {path!r}: means must be finite and stds finite and > 0")
    return mean, std


# --------------------------------------------------------------------------------------------------
# One control step: encode, adversary, real-time AccelMPPI, exploration noise
# --------------------------------------------------------------------------------------------------
def light_state(state: learner_lib.QuadrupedState) -> learner_lib.QuadrupedState:
    """The state without optimizer statistics: what a control step needs (fewer leaves to pass to jit)."""
    return state.replace(qvae_opt=None, lira=state.lira.replace(opt_state=None))


class StepRecord(NamedTuple):
    """What one control step decided and how long it took (seconds)."""

    action: np.ndarray  # [4] sent
    plan_action: np.ndarray  # [4] the plan's first mean (before the exploration noise)
    plan_scale: np.ndarray  # [4] its optimized σ
    disturbance: np.ndarray  # [2] normalized d (sent as 150 N × d)
    force_n: np.ndarray  # [2] N
    lam: float  # λ(z) of this state
    iterations: int
    iteration_times: list
    observe_s: float  # encode + adversary + λ
    mpc_s: float  # begin + iterations + finish (solve_until)


class Controller:
    """The per-step computation of the host loop, compiled once per (learner, planner) and reused.

    ``act(state, planner_state, obs, key, deadline, explore, rng) -> (StepRecord, planner_state)``;
    ``deadline`` is a ``time.perf_counter()`` value (``math.inf``: all K iterations). Also used directly
    (without a link) to evaluate a model on the simulator.
    """

    def __init__(self, learner: learner_lib.QuadrupedLearner, mpc_config: mpc.AccelMPPIConfig,
                 min_iterations: int = 1):
        self.learner = learner
        self.planner = mpc.accel_mppi(mpc_config, ACTION_DIM)
        self.realtime = mpc.realtime_planner(self.planner, learner.returns_fn)
        self.min_iterations = int(min_iterations)
        self._observe = learner.observe  # jitted; called with a light state (one compile for that structure)
        self._init_planner = jax.jit(self.planner.init)
        self._split = jax.jit(lambda key, t: jax.random.split(jax.random.fold_in(key, t)))
        self.iteration_time_s = 0.0  # predicted duration of one iteration (slowest of the recent steps)

    def planner_init(self) -> mpc.PlannerState:
        """A fresh N(0, I) prior: every episode starts from it (then warm-started step to step)."""
        return self._init_planner()

    def step_keys(self, key, t: int):
        ks = self._split(key, t)
        return ks[0], ks[1]

    def act(self, state, planner_state, obs, key, deadline: float = math.inf, explore: bool = False,
            rng: Optional[np.random.Generator] = None, t: int = 0):
        k_obs, k_plan = self.step_keys(key, t)
        t0 = time.perf_counter()
        out = self._observe(state, jnp.asarray(obs, jnp.float32), k_obs)
        jax.block_until_ready(out.lam)
        t1 = time.perf_counter()
        mean, planner_state, info, times = self.realtime.solve_until(
            planner_state, out.plan_params, k_plan, deadline, min_iterations=self.min_iterations,
            margin_s=0.0, iteration_time_s=self.iteration_time_s)
        plan, scale, d, force, lam = jax.device_get((mean[0], info.scale[0], out.disturbance, out.force_n,
                                                     out.lam))
        t2 = time.perf_counter()
        if times:  # the slowest recent iteration, decaying slowly (a burst of load is remembered)
            self.iteration_time_s = max(max(times), 0.98 * self.iteration_time_s)
        plan = np.asarray(plan, np.float64)
        scale = np.asarray(scale, np.float64)
        action = plan
        if explore:
            rng = rng if rng is not None else np.random.default_rng()
            action = plan + scale * rng.standard_normal(plan.shape)
        action = np.clip(action, -1.0, 1.0)
        rec = StepRecord(action=action, plan_action=plan, plan_scale=scale,
                         disturbance=np.asarray(d, np.float64), force_n=np.asarray(force, np.float64),
                         lam=float(lam), iterations=len(times), iteration_times=list(times), observe_s=t1 - t0,
                         mpc_s=t2 - t1)
        return rec, planner_state

    def warmup(self, state) -> float:
        """Compile the control path (observe, the planner's begin/iterate/finish) before touching a robot;
        returns the seconds it took."""
        t0 = time.perf_counter()
        ps = self.planner_init()
        saved = self.iteration_time_s
        self.act(light_state(state), ps, np.zeros(OBS_DIM, np.float32), jax.random.key(0))
        self.iteration_time_s = saved
        return time.perf_counter() - t0


# --------------------------------------------------------------------------------------------------
# Snapshots (learner parameters only) for evaluating a run at chosen times
# --------------------------------------------------------------------------------------------------
def save_snapshot(path: str, state: learner_lib.QuadrupedState) -> None:
    """The q-VAE and LiRA parameters and hyper-parameters (no optimizer statistics), flax msgpack."""
    tree = {"qvae": state.qvae, "lira_params": state.lira.params, "lira_hyper": state.lira.hyper,
            "step": state.step}
    runio.write_text_atomic(path, serialization.to_bytes(jax.device_get(tree)))


def load_snapshot(path: str, like: learner_lib.QuadrupedState) -> learner_lib.QuadrupedState:
    """A light state (see :func:`light_state`) with the parameters of snapshot ``path``, shaped like ``like``."""
    tmpl = {"qvae": like.qvae, "lira_params": like.lira.params, "lira_hyper": like.lira.hyper, "step": like.step}
    with open(path, "rb") as f:
        tree = serialization.from_bytes(jax.device_get(tmpl), f.read())
    tree = jax.tree.map(lambda t, x: jnp.asarray(x, jnp.asarray(t).dtype), tmpl, tree)
    st = light_state(like)
    return st.replace(qvae=tree["qvae"], step=tree["step"],
                      lira=st.lira.replace(params=tree["lira_params"], hyper=tree["lira_hyper"]))


# --------------------------------------------------------------------------------------------------
# Episodes over the link
# --------------------------------------------------------------------------------------------------
class EpisodeResult(NamedTuple):
    metrics: dict  # the episode's part of the metrics row
    rows: Optional[tuple]  # stored transitions (s [T,84], a [T,4], s' [T,84], r [T,4], d [T,2]) or None
    steps: list  # StepRecord per control step (when ``keep_steps``)
    cycle_s: np.ndarray  # per step: OBS received -> CMD sent
    interrupted: bool
    planner: Any  # the planner state after the last step (the warm start of the next episode)
    obs_times: np.ndarray  # perf_counter() when each OBS was received (the first: when reset returned)


def _stats(x, prefix: str, scale: float = 1.0) -> dict:
    x = np.asarray(x, np.float64) * scale
    if x.size == 0:
        return {f"{prefix}_p50": None, f"{prefix}_p99": None, f"{prefix}_max": None, f"{prefix}_mean": None}
    return {f"{prefix}_p50": float(np.percentile(x, 50)), f"{prefix}_p99": float(np.percentile(x, 99)),
            f"{prefix}_max": float(x.max()), f"{prefix}_mean": float(x.mean())}


def _counter_delta(before: dict, after: dict) -> dict:
    return {k: after[k] - before.get(k, 0) for k in after if after[k] - before.get(k, 0)}


class Programs(NamedTuple):
    """The compiled parts of a :class:`HostLoop`, which every loop of the same learner and planner may share."""

    learner: learner_lib.QuadrupedLearner
    controller: Controller
    built_for: tuple  # (learner config, planner config, min_iterations): what a loop sharing them must have


def _programs_key(config: HostConfig) -> tuple:
    return config.learner_config(), config.mpc_config(), config.min_iterations


def build_programs(config: HostConfig) -> Programs:
    """The learner and the controller of ``config`` (compiled on first use)."""
    learner = learner_lib.make(config.learner_config())
    return Programs(learner, Controller(learner, config.mpc_config(), config.min_iterations), _programs_key(config))


class HostLoop:
    """The host loop of one configuration: the learner, the controller and the compiled programs.

    Build it once and call :meth:`run` (a whole run with checkpoints) or :meth:`episode` (one episode on an
    open link); several runs of one ``HostLoop`` share its compiled programs. ``programs`` (from
    :func:`build_programs` or another loop's ``programs``) reuses compiled parts; they must be built for the
    same learner and planner configuration.
    """

    def __init__(self, config: HostConfig = HostConfig(), log: Optional[Callable[[str], None]] = print, *,
                 programs: Optional[Programs] = None):
        if not isinstance(config, HostConfig):
            raise TypeError(f"HostLoop: expected a HostConfig, got {type(config).__name__}")
        if programs is None:
            programs = build_programs(config)
        elif programs.built_for != _programs_key(config):
            raise ValueError("HostLoop: the programs were built for another learner or planner configuration; "
                             "pass build_programs(config)")
        self.config = config
        self.log = log if log is not None else (lambda line: None)
        self.programs = programs
        self.learner, self.controller = programs.learner, programs.controller

    def replace(self, **changes) -> "HostLoop":
        """A HostLoop with other run settings (episodes, checkpoint_every, lockstep, explore, ...) that shares
        this one's learner, controller and compiled programs. Fields that change the learner or the planner
        (condition, sizes, observation statistics) need a new HostLoop."""
        new = dataclasses.replace(self.config, **changes)
        if _programs_key(new) != self.programs.built_for:
            raise ValueError(f"HostLoop.replace: {sorted(changes)} change the learner or the planner; build a new "
                             "HostLoop for them")
        return HostLoop(new, log=self.log, programs=self.programs)

    # ---- state ------------------------------------------------------------------------------------
    def init(self):
        """(learner state, empty replay buffer, run key) of a fresh run of ``config.seed``."""
        key = jax.random.key(self.config.seed)
        k_init, k_run = jax.random.split(key)
        state = self.learner.init(k_init)
        return state, self.learner.buffer_init(self.config.buffer_capacity), k_run

    def warmup(self, state) -> float:
        return self.controller.warmup(state)

    # ---- one episode --------------------------------------------------------------------------------
    def episode(self, link: link_lib.HostLink, state, key, *, index: int = 0, planner=None,
                explore: Optional[bool] = None,
                force_fn: Optional[Callable[[float], np.ndarray]] = None, store: bool = True,
                keep_steps: bool = False, stop: Optional[threading.Event] = None,
                on_step: Optional[Callable[[int], None]] = None) -> EpisodeResult:
        """Run one episode on ``link`` (connected or not: ``reset`` handshakes when needed).

        planner: the planner state to start from (None: a fresh N(0, I) prior);
        explore: exploration noise (default ``config.explore``); force_fn: a test force ``f(robot_time) ->
        [2] N`` sent instead of the adversary's (e.g. ``envs.quadruped_sim.LARGE_TEST_FORCE``; d = f / 150 N);
        store: collect the valid transitions; keep_steps: return every :class:`StepRecord`;
        stop: an event checked every step (set: ESTOP and return ``interrupted``); on_step(t): a hook.
        """
        cfg = self.config
        explore = cfg.explore if explore is None else bool(explore)
        light = light_state(state)
        ctrl = self.controller
        c0 = link.counters
        t_start = time.perf_counter()
        obs = link.reset(timeout=cfg.reset_timeout_s)
        t_obs = time.perf_counter()
        rng = np.random.default_rng([cfg.seed, index, 17])
        pstate = ctrl.planner_init() if planner is None else planner
        rows = {k: [] for k in ("s", "a", "s_next", "r", "d")}
        steps, cycle, mpc_s, obs_s, iters, lams, ds = [], [], [], [], [], [], []
        obs_times = [t_obs]
        score = np.zeros(4)
        n_steps = invalid = misses = over_budget = 0
        end = None
        interrupted = False
        first_clip = None
        if obs is None:
            end = END_RESET_TIMEOUT
        t = 0
        while end is None:
            if stop is not None and stop.is_set():
                link.estop(link_lib.Reason.OPERATOR)
                end, interrupted = END_INTERRUPTED, True
                break
            if on_step is not None:
                on_step(t)
            deadline = math.inf if cfg.lockstep else t_obs + cfg.control_period_s - cfg.send_margin_s
            rec, pstate = ctrl.act(light, pstate, obs.obs, key, deadline, explore, rng, t)
            force = rec.force_n
            d = rec.disturbance
            if force_fn is not None:
                force = np.clip(np.asarray(force_fn(obs.robot_time), np.float64), -MAX_FORCE_N, MAX_FORCE_N)
                d = force / MAX_FORCE_N
            seq = link.send_cmd(rec.action, force, answers_seq=obs.seq)
            t_sent = time.perf_counter()
            cycle.append(t_sent - t_obs)
            mpc_s.append(rec.mpc_s)
            obs_s.append(rec.observe_s)
            iters.append(rec.iterations)
            lams.append(rec.lam)
            ds.append(d)
            if t_sent > t_obs + cfg.control_period_s:
                misses += 1
            if t_sent > t_obs + cfg.control_period_s - cfg.send_margin_s:
                over_budget += 1
            if keep_steps:
                steps.append(rec._replace(force_n=force, disturbance=d))
            if seq is None:  # the robot ended the episode while we planned (ESTOP/BYE arrived)
                end = link.end_reason or "inactive"
                break
            nxt = link.recv_obs()
            t_obs = time.perf_counter()
            if nxt is None:
                end = link.end_reason or "no_obs"
                break
            n_steps += 1
            obs_times.append(t_obs)
            r, clip = rewards_lib.reward_and_done(nxt.obs, np)
            score += r
            if link.transition_valid(obs, nxt):
                if store:
                    rows["s"].append(obs.obs), rows["a"].append(rec.action), rows["s_next"].append(nxt.obs)
                    rows["r"].append(r), rows["d"].append(d)
            else:
                invalid += 1
            if clip and first_clip is None:
                first_clip = nxt.step
            obs = nxt
            t += 1
            if clip and cfg.terminate_on_clip:
                pos, frc = rewards_lib.clip_ratios(nxt.obs, np)
                end = END_CLIP_R1 if pos >= 1.0 else END_CLIP_R2
            elif nxt.terminated:
                end = link.end_reason or "robot_terminated"
            elif t >= cfg.episode_length:
                end = END_LENGTH
        if link.episode_active:
            link.estop(link_lib.Reason.EPISODE_END)  # the robot stands while the host learns
        n_stored = len(rows["s"])
        out_rows = None
        if store and n_stored:
            out_rows = tuple(np.asarray(rows[k], np.float32) for k in ("s", "a", "s_next", "r", "d"))
        ds = np.asarray(ds, np.float64).reshape(-1, DISTURBANCE_DIM)
        iters_a = np.asarray(iters, np.int64)
        m = {"steps": n_steps, "transitions": n_stored, "invalid_transitions": invalid, "end_reason": end,
             "first_clip_step": first_clip, "score": float(score.sum()),
             **{f"score_r{i + 1}": float(score[i]) for i in range(4)},
             "lambda_mean": float(np.mean(lams)) if lams else None,
             "dscale": float(ds.std()) if ds.size else None,
             "dscale_N": float(ds.std() * MAX_FORCE_N) if ds.size else None,
             "d_abs_mean_N": float(np.abs(ds).mean() * MAX_FORCE_N) if ds.size else None,
             "iterations_mean": float(iters_a.mean()) if iters_a.size else None,
             "iterations_min": int(iters_a.min()) if iters_a.size else None,
             "iterations_hist": [int(np.sum(iters_a == k)) for k in range(cfg.iterations + 1)],
             "deadline_misses": misses, "over_budget": over_budget,
             **_stats(cycle, "cycle_ms", 1e3), **_stats(mpc_s, "mpc_ms", 1e3), **_stats(obs_s, "observe_ms", 1e3),
             "collect_s": time.perf_counter() - t_start, "link": _counter_delta(c0, link.counters)}
        return EpisodeResult(metrics=m, rows=out_rows, steps=steps, cycle_s=np.asarray(cycle), interrupted=interrupted,
                             planner=pstate, obs_times=np.asarray(obs_times))

    # ---- learning -----------------------------------------------------------------------------------
    def store(self, buf, rows):
        s, a, s_next, r, d = rows
        return self.learner.store(buf, jnp.asarray(s), jnp.asarray(a), jnp.asarray(s_next), jnp.asarray(d),
                                  jnp.asarray(r))

    def learn(self, state, buf, key):
        """One epoch over the whole buffer (``state`` is donated)."""
        if int(jax.device_get(buf.size)) == 0:
            return state, {"train_steps": 0.0}
        return self.learner.replay_epoch(state, buf, key)

    # ---- a whole run --------------------------------------------------------------------------------
    def run(self, robot_addr, out_dir: str, *, resume: bool = False, link_config: Optional[dict] = None,
            stop: Optional[threading.Event] = None, handle_signals: bool = True,
            on_episode: Optional[Callable[[int, Any, dict], None]] = None,
            on_step: Optional[Callable[[int, int], None]] = None, bind=("0.0.0.0", 0)) -> dict:
        """Run ``config.episodes`` episodes against the robot at ``robot_addr`` (``(host, port)``), writing
        ``out_dir/metrics.jsonl``, ``out_dir/checkpoints`` (orbax), ``out_dir/summary.json`` and (with
        ``snapshot_every``) ``out_dir/snapshots/episode_XXXX.msgpack``.

        resume: continue from the latest checkpoint (ConfigMismatchError for another configuration);
        without it an existing checkpoint raises :class:`RunExistsError`. link_config: ``HostLinkConfig``
        overrides (e.g. ``obs_timeout_s``, ``cmd_resend_s``), checked before anything is compiled or sent.
        stop: an event that acts like Ctrl-C. handle_signals: install the SIGINT/SIGTERM handlers (main
        thread only). on_episode(episode, state, row): after each checkpoint.
        on_step(episode, t): before every control step.
        Returns the summary; raises :class:`Interrupted` after a clean stop.
        """
        from lira_jax.checkpoint import RunCheckpointer

        cfg = self.config
        link_cfg = link_lib.HostLinkConfig(**(link_config or {}))  # a bad link setting fails before any compile
        os.makedirs(out_dir, exist_ok=True)
        metrics_path = os.path.join(out_dir, "metrics.jsonl")
        ckpt_config, ckpt_defaults = checkpoint_record(cfg)
        ckpt = RunCheckpointer(os.path.join(out_dir, "checkpoints"), ckpt_config, defaults=ckpt_defaults)
        stop = stop if stop is not None else threading.Event()
        restore_signals = self._install_signals(stop) if handle_signals else None
        link = None
        try:
            latest = ckpt.latest_episode()
            if latest is not None:  # refuse before anything is compiled or sent
                if not resume:
                    raise RunExistsError(f"{out_dir} already holds a checkpoint (episode {latest}); pass "
                                         "--resume to continue it, or choose another --out directory")
                ckpt.check_config(latest)
            state, buf, run_key = self.init()
            pstate = self.controller.planner_init()
            history: list = []
            start = 0
            if latest is not None:
                saved, group, saved_key, meta = ckpt.restore(latest, {"learner": state, "planner": pstate},
                                                             learner_lib.as_group(buf))
                state, pstate = saved["learner"], mpc.PlannerState(*saved["planner"])
                buf = learner_lib.from_group(group)
                if not np.array_equal(np.asarray(jax.random.key_data(saved_key)),
                                      np.asarray(jax.random.key_data(run_key))):
                    raise RuntimeError("checkpoint PRNG key differs from this run's key (same fingerprint)")
                history = list(meta["history"])
                start = latest
                self.controller.iteration_time_s = float(meta.get("extra", {}).get("iteration_time_s", 0.0))
                runio.write_jsonl_atomic(metrics_path, history)
                self.log(f"resuming after episode {latest} ({int(buf.size)} transitions stored)")
            elif os.path.exists(metrics_path):
                os.remove(metrics_path)
            runio.write_json_atomic(os.path.join(out_dir, "config.json"),
                              {**ckpt_config, "episodes": cfg.episodes, "robot": list(robot_addr)})
            warm = self.warmup(state)
            self.log(f"control path compiled in {warm:.1f} s ({jax.devices()[0].platform})")
            if cfg.snapshot_every and start == 0:
                self._snapshot(out_dir, 0, state)
            link = link_lib.HostLink(tuple(robot_addr), bind=bind, config=link_cfg)
            link.connect()
            self.log(f"connected to {robot_addr[0]}:{robot_addr[1]} (control period "
                     f"{link.control_period_s:.3f} s, force limit {link.robot_max_force_N:.0f} N)")
            robot_time = sum(h["steps"] for h in history) * cfg.control_period_s
            failed_resets = 0
            ep = saved_ep = start

            def save(done):
                ckpt.save(done, {"learner": state, "planner": pstate}, learner_lib.as_group(buf), run_key,
                          history, extra={"iteration_time_s": self.controller.iteration_time_s})

            def interrupted(done):
                if done > saved_ep:  # ESTOP is out; now the checkpoint of the last complete episode
                    save(done)
                return Interrupted(done)

            while ep < cfg.episodes:
                if stop.is_set():
                    raise interrupted(ep)
                k_collect, k_learn = jax.random.split(jax.random.fold_in(run_key, ep))
                hook = None if on_step is None else (lambda t, _ep=ep: on_step(_ep, t))
                start_planner = None if cfg.planner_reset == "episode" else pstate
                res = self.episode(link, state, k_collect, index=ep, planner=start_planner, stop=stop, on_step=hook)
                if res.interrupted:
                    self.log(f"episode {ep + 1} interrupted: ESTOP sent, its data dropped")
                    raise interrupted(ep)
                if res.metrics["end_reason"] == END_RESET_TIMEOUT:
                    failed_resets += 1
                    self.log(f"episode {ep + 1}: the robot did not answer RESET ({failed_resets}/"
                             f"{cfg.max_failed_resets})")
                    if failed_resets >= cfg.max_failed_resets:
                        if ep > saved_ep:
                            save(ep)
                        raise link_lib.LinkError(f"robot {robot_addr} did not answer {failed_resets} RESETs in a "
                                                 f"row; counters {link.counters}")
                    continue
                failed_resets = 0
                pstate = res.planner
                if res.rows is not None:
                    buf = self.store(buf, res.rows)
                t1 = time.perf_counter()
                lm = {}
                if cfg.learn:
                    state, lm = self.learn(state, buf, k_learn)
                learn_s = time.perf_counter() - t1
                robot_time += res.metrics["steps"] * cfg.control_period_s
                row = {"episode": ep + 1, "condition": cfg.condition, "seed": cfg.seed, **res.metrics,
                       "buffer_size": int(jax.device_get(buf.size)), "robot_time_s": robot_time,
                       "learn_s": learn_s, **{f"learn_{k}": float(v) for k, v in lm.items()},
                       "link_total": {k: v for k, v in link.counters.items() if v}}
                t2 = time.perf_counter()
                history.append(row)
                if (ep + 1) % cfg.checkpoint_every == 0 or ep + 1 == cfg.episodes:
                    save(ep + 1)
                    saved_ep = ep + 1
                row["checkpoint_s"] = time.perf_counter() - t2
                runio.append_jsonl(metrics_path, [row])
                if cfg.snapshot_every and (ep + 1) % cfg.snapshot_every == 0:
                    self._snapshot(out_dir, ep + 1, state)
                self.log(self._line(row))
                if on_episode is not None:
                    on_episode(ep + 1, state, row)
                ep += 1
            summary = self._summary(history, link)
            runio.write_json_atomic(os.path.join(out_dir, "summary.json"), summary)
            return summary
        finally:
            if link is not None:
                link.close()  # ESTOP if an episode is still active, then BYE
            ckpt.close()
            if restore_signals is not None:
                restore_signals()

    # ---- helpers --------------------------------------------------------------------------------------
    def _snapshot(self, out_dir, episode, state):
        d = os.path.join(out_dir, "snapshots")
        os.makedirs(d, exist_ok=True)
        save_snapshot(os.path.join(d, f"episode_{episode:04d}.msgpack"), state)

    def _install_signals(self, stop: threading.Event):
        if threading.current_thread() is not threading.main_thread():
            return None

        def handler(signum, frame):
            if stop.is_set():
                raise KeyboardInterrupt  # second Ctrl-C: abort now (the last checkpoint stands)
            stop.set()
            self.log("stop requested: ESTOP now / after this learning phase; Ctrl-C again to abort")

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}

        def restore():
            for s, h in old.items():
                signal.signal(s, h)

        return restore

    @staticmethod
    def _line(row) -> str:
        return (f"episode {row['episode']}: {row['steps']} steps ({row['end_reason']}), score {row['score']:.1f}, "
                f"lambda {row['lambda_mean'] if row['lambda_mean'] is not None else float('nan'):.3f}, "
                f"d scale {row['dscale_N'] if row['dscale_N'] is not None else float('nan'):.1f} N, "
                f"iterations {row['iterations_mean'] if row['iterations_mean'] is not None else float('nan'):.2f}, "
                f"misses {row['deadline_misses']}, learn {row['learn_s']:.1f} s, buffer {row['buffer_size']}")

    def _summary(self, history: Sequence[dict], link) -> dict:
        dev = jax.devices()[0]
        steps = [h["steps"] for h in history]
        return {"episodes": len(history), "steps": int(sum(steps)), "transitions": int(sum(h["transitions"] for h in history)),
                "robot_time_s": float(sum(steps) * self.config.control_period_s),
                "deadline_misses": int(sum(h["deadline_misses"] for h in history)),
                "end_reasons": {r: sum(h["end_reason"] == r for h in history) for r in {h["end_reason"] for h in history}},
                "link_counters": {k: v for k, v in link.counters.items() if v} if link is not None else {},
                "platform": dev.platform, "device_kind": dev.device_kind,
                "matmul_precision": str(jax.config.jax_default_matmul_precision)}
