"""The episode loop of Alg. 1 for many agents at once: collect with MPC + adversary, then replay all.

A *group* is a set of agents (seeds × conditions) that share one compiled program (equal
``LiRAConfig.structure()``); every function here acts on the whole group, vmapped over the agent axis.

Per episode (paper section "Numerical verification", appendices "Learning conditions", "MPC conditions"):

1. **Collect** ``episode_length`` control steps (``lira_jax.rollout``): AccelMPPI on the disturbance-marginalized
   model's mean rollout gives the action (+ exploration noise with the plan's scale), the adversary samples d,
   the env steps with head torques = action and tail torques = d; (s, a, s', r, d) are stored with no graph.
2. **Learn**: one epoch over the whole buffer (``lira_jax.replay``).

Episode loop, metrics file, checkpoints and resume: :func:`run_group`.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from lira_jax import agent as agent_lib
from lira_jax import buffer as buffer_lib
from lira_jax import checks, lira, replay, runio
from lira_jax import distributed as dist
from lira_jax.rollout import (Rollout, check_keys, eval_policy, fold_in, planner_init, rollout_host, rollout_jit,
                              shard_agents, train_policy)

COLLECTORS = ("host", "jit")
#: the episode means of ``lira.Learner.train_step``'s metrics that every metrics row holds
METRIC_KEYS = ("loss", "l_m", "l_a", "gap", "lambda", "gamma", "slack", "residual", "kl", "mmb_mean", "mmb_mid",
               "upd_rnf", "upd_adv")


class Transition(NamedTuple):
    """One stored experience (Alg. 1: B = B ∪ (s, a, s', r, d))."""

    s: Any
    a: Any
    s_next: Any
    r: Any
    d: Any


@dataclass(frozen=True)
class TrainConfig:
    """The loop's numbers. Paper values are the defaults (appendix "Learning conditions", app:worm)."""

    episodes: int = 200
    episode_length: int = 500
    buffer_capacity: int = buffer_lib.PAPER_CAPACITY
    batch_size: int = buffer_lib.PAPER_BATCH_SIZE
    replay_chunk: int = 32  # minibatch steps per compiled call of the replay
    collect: str = "host"  # "host": native MuJoCo from Python; "jit": one MJX program per episode
    explore: bool = True
    checkpoint_every: int = 1

    def __post_init__(self):
        need = checks.fields(self)
        for f in ("episodes", "episode_length", "buffer_capacity", "batch_size", "replay_chunk", "checkpoint_every"):
            need(checks.is_int(getattr(self, f), 1), f, "an integer >= 1")
        need(self.collect in COLLECTORS, "collect", COLLECTORS)
        need(self.episode_length <= self.buffer_capacity, "episode_length",
             f"at most buffer_capacity = {self.buffer_capacity}")


@flax.struct.dataclass
class GroupState:
    agents: agent_lib.AgentState  # leaves [A, ...]
    buffers: buffer_lib.Buffer  # leaves [A, capacity, ...]


class Trainer(NamedTuple):
    agent: agent_lib.Agent
    env: Any
    config: TrainConfig
    init: Callable  # (keys [A], hypers [A]) -> GroupState
    collect: Callable  # (state, keys [A], progress=None) -> (state with the episode stored, Rollout)
    learn: Callable  # (state, keys [A]) -> (state, metrics {name: [A]})


def _as_step(policy, jit: bool):
    """``policy`` as a driver's ``step_fn(carry=(params, hyper, planner), obs, keys, t)``. Jitted for the host driver,
    with params and hyper as inputs only (returning them from the jitted call would make XLA write copies of every
    parameter leaf at every control step); plain inside the MJX driver's scan."""
    fn = jax.jit(policy) if jit else policy

    def step(carry, obs, key, t):
        params, hyper, planner = carry
        planner, a, *d = fn(params, hyper, planner, obs, key, t)
        return (params, hyper, planner), a, (d[0] if d else None)

    return step


def make_trainer(agent: agent_lib.Agent, env, config: TrainConfig, mesh=None) -> Trainer:
    """Build the collect / learn functions of one group for ``env`` (backend "mujoco" for ``collect="host"``,
    "mjx" for ``collect="jit"``). ``mesh`` (``rollout.agent_mesh``): shard the agent axis over several devices;
    every jitted function then runs SPMD (each device holds whole agents, so nothing is communicated)."""
    want = "mujoco" if config.collect == "host" else "mjx"
    if env.backend != want:
        raise ValueError(f"make_trainer: collect={config.collect!r} needs an env with backend={want!r}, "
                         f"got {env.backend!r}")
    cfg_l = agent.learner.config
    if (env.obs_size, env.action_size, env.disturbance_size) != (cfg_l.obs_dim, cfg_l.action_dim,
                                                                cfg_l.disturbance_dim):
        raise ValueError(f"make_trainer: env sizes (obs, action, disturbance) = "
                         f"{(env.obs_size, env.action_size, env.disturbance_size)} differ from the agent's "
                         f"{(cfg_l.obs_dim, cfg_l.action_dim, cfg_l.disturbance_dim)}")
    policy = train_policy(agent, config.explore)
    example = Transition(s=jnp.zeros(env.obs_size), a=jnp.zeros(env.action_size),
                         s_next=jnp.zeros(env.obs_size), r=jnp.zeros(cfg_l.reward_dim),
                         d=jnp.zeros(env.disturbance_size))
    capacity = config.buffer_capacity

    def init(keys, hypers) -> GroupState:
        keys, hypers = shard_agents((keys, hypers), mesh)
        agents = jax.jit(jax.vmap(agent.init))(keys, hypers)
        buffers = jax.jit(jax.vmap(lambda _: buffer_lib.init(capacity, example)))(
            shard_agents(jnp.arange(keys.shape[0]), mesh))
        return shard_agents(GroupState(agents=agents, buffers=buffers), mesh)

    if config.collect == "host":
        step_host = _as_step(policy, jit=True)

        def rollout(params, hyper, keys, progress):
            a = jax.tree.leaves(hyper)[0].shape[0]
            planner = shard_agents(planner_init(agent, (a,)), mesh)
            carry, ro = rollout_host(env, step_host, (params, hyper, planner), keys, (a,), config.episode_length,
                                     progress=progress, mesh=mesh)
            return carry[2], ro
    else:
        step_scan = _as_step(policy, jit=False)

        @jax.jit
        def _rollout_jit(params, hyper, keys):
            a = jax.tree.leaves(hyper)[0].shape[0]
            carry, ro = rollout_jit(env, step_scan, (params, hyper, planner_init(agent, (a,))), keys, (a,),
                                    config.episode_length)
            return carry[2], ro[:4]  # arrays only (the host timings are the host driver's)

        def rollout(params, hyper, keys, progress):
            planner, parts = _rollout_jit(params, hyper, shard_agents(keys, mesh))
            return planner, Rollout(*parts)

    @jax.jit
    def store(buffers, obs, action, disturbance, reward):
        # [T(+1), A, ...] -> per-agent rows [A, T, ...]
        rows = Transition(s=obs[:-1], a=action, s_next=obs[1:], r=reward[..., None], d=disturbance)
        rows = jax.tree.map(lambda x: jnp.swapaxes(jnp.asarray(x, jnp.float32), 0, 1), rows)
        return jax.vmap(buffer_lib.add)(buffers, rows)

    epoch = replay.make_epoch(agent.learner.train_step,
                              lambda rows, mask: lira.Batch(rows.s, rows.a, rows.s_next, rows.r, rows.d, mask),
                              METRIC_KEYS, batch_size=config.batch_size, chunk=config.replay_chunk, agents_axis=True)

    def learn(state: GroupState, keys):
        check_keys(keys, (state.agents.planner.mean.shape[0],))
        lira_state, metrics = epoch(state.agents.lira, state.buffers, shard_agents(keys, mesh))
        return state.replace(agents=state.agents.replace(lira=lira_state)), metrics

    def collect(state: GroupState, keys, progress=None):
        """One episode per agent (agent i's randomness from ``keys[i]`` only); the transitions are appended
        to each agent's buffer. Across processes the Rollout holds this process's agents."""
        planner, ro = rollout(state.agents.lira.params, state.agents.lira.hyper, keys, progress)
        parts = (ro.obs, ro.action, ro.disturbance, ro.reward)
        if dist.count() > 1 and config.collect == "host":  # this process's block of the [T, A, ...] episode
            parts = tuple(dist.to_global(x, mesh, axis=1) for x in parts)
        buffers = store(state.buffers, *parts)
        return state.replace(agents=state.agents.replace(planner=planner), buffers=buffers), ro

    return Trainer(agent=agent, env=env, config=config, init=init, collect=collect, learn=learn)


def episode_stats(ro: Rollout) -> dict:
    """Per-agent episode numbers of a training rollout: score (return), the disturbance scale ``dscale`` (the
    standard deviation of d over the episode's steps and tail joints, as in the paper's figures) and a robust one,
    ``dscale_robust`` = 1.4826 × median |d| (σ for d ~ N(0, σ²), blind to a few samples at the bound d_max)."""
    r = np.asarray(ro.reward)
    d = np.asarray(ro.disturbance)
    return {"score": r.sum(axis=0), "dscale": d.std(axis=(0, 2)),
            "dscale_robust": 1.4826 * np.median(np.abs(d), axis=(0, 2))}


# --------------------------------------------------------------------------------------------------
# Evaluation episodes (used by lira_jax.evaluate)
# --------------------------------------------------------------------------------------------------
def make_evaluator(agent: agent_lib.Agent, env, episode_length: int, collect: str, mesh=None):
    """``evaluate(params, hyper, disturbances [A, E, T, k], keys [A, E]) -> returns [A, E]`` without
    exploration; episode (i, j) draws its initial state and planner samples from ``keys[i, j]`` only.

    host: native MuJoCo with a jitted policy per step; jit: one MJX ``lax.scan`` for all A × E episodes.
    """
    policy = eval_policy(agent)

    if collect == "host":
        step_host = _as_step(policy, jit=True)

        def evaluate(params, hyper, disturbances, keys, progress=None):
            a, e = disturbances.shape[:2]
            carry = (params, hyper, shard_agents(planner_init(agent, (a, e)), mesh))
            flat = np.asarray(disturbances).reshape(a * e, episode_length, -1)
            _, ro = rollout_host(env, step_host, carry, keys, (a, e), episode_length, disturbances=flat,
                                 progress=progress, mesh=mesh)
            return dist.gather(np.asarray(ro.reward).sum(0).reshape(-1, e))  # every model's, on every process
    else:
        step_scan = _as_step(policy, jit=False)

        @jax.jit
        def _eval_jit(params, hyper, disturbances, keys):
            a, e = disturbances.shape[:2]
            carry = (params, hyper, planner_init(agent, (a, e)))
            flat = disturbances.reshape(a * e, episode_length, -1)
            _, ro = rollout_jit(env, step_scan, carry, keys, (a, e), episode_length, disturbances=flat)
            return ro.reward.sum(0).reshape(a, e)

        def evaluate(params, hyper, disturbances, keys, progress=None):
            return np.asarray(dist.gather(_eval_jit(params, hyper, *shard_agents((disturbances, keys), mesh))))

    return evaluate


# --------------------------------------------------------------------------------------------------
# The episode loop with checkpoints and resume
# --------------------------------------------------------------------------------------------------
class Stopped(Exception):
    """``run_group`` stopped cleanly after a checkpoint (a time limit or a signal); resume to continue."""

    def __init__(self, episode: int, why: str = "stop requested"):
        super().__init__(f"{why}: stopped after episode {episode} with its checkpoint saved; rerun with --resume")
        self.episode = episode


class TimeLimitReached(Stopped):
    """``run_group`` stopped at its wall-clock deadline after checkpointing."""

    def __init__(self, episode: int):
        super().__init__(episode, "time limit reached")


class RunAheadError(ValueError):
    """The run folder holds more episodes than asked for (a run cannot go back)."""


def check_run_dir(run_dir: str, config: dict, config_defaults: Optional[dict] = None,
                  resume: bool = False, episodes: Optional[int] = None) -> Optional[int]:
    """The checks :func:`run_group` makes before it trains in ``run_dir``, reading only metadata: the newest
    readable checkpoint's episode (``None`` when there is none). ``runio.RunExistsError`` if there is one and
    ``resume`` is false, ``ConfigMismatchError`` if it was written by another config, :class:`RunAheadError` if it
    holds more than ``episodes``. The sweep calls it for every group before it writes anything."""
    from lira_jax.checkpoint import RunCheckpointer

    ckdir = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(ckdir):
        return None
    ckpt = RunCheckpointer(ckdir, config, defaults=config_defaults)
    try:
        latest = ckpt.latest_episode()
        if latest is None:
            return None
        _refuse_without_resume(run_dir, latest, resume)
        found = ckpt.latest_readable()
        latest = found[0] if found else None
    finally:
        ckpt.close()
    if latest is not None and episodes is not None and latest > episodes:
        raise RunAheadError(f"{run_dir} holds a run of {latest} episodes; --episodes {episodes} would go back "
                            f"(allowed: --episodes >= {latest}, or another --out directory)")
    return latest


def _refuse_without_resume(run_dir: str, latest: int, resume: bool) -> None:
    if not resume:
        raise runio.RunExistsError(f"{run_dir} already holds a checkpoint (episode {latest}); pass --resume "
                                   "to continue it, or choose another --out directory")


def _by_condition(labels: Sequence[dict]) -> dict:
    """``{condition: agent indices}`` in the order of first appearance."""
    out: dict = {}
    for i, lab in enumerate(labels):
        out.setdefault(lab.get("condition", "agents"), []).append(i)
    return out


def _postfix(groups: dict, stats: dict, metrics: dict) -> dict:
    """The progress bar's numbers: each condition's mean score and λ (means over its seeds only)."""
    return {c: f"{np.mean(stats['score'][i]):.0f}/λ{np.mean(metrics['lambda'][i]):.2f}" for c, i in groups.items()}


def run_group(trainer: Trainer, *, labels: Sequence[dict], hypers, init_keys, run_keys, run_dir: str,
              config: dict, config_defaults: Optional[dict] = None, resume: bool = False,
              progress: bool = True, desc: str = "train", deadline: Optional[float] = None,
              tensorboard: bool = False, log: Optional[Callable[[str], None]] = None,
              stop: Optional[threading.Event] = None, on_checkpoint: Optional[Callable[[int], None]] = None):
    """Train one group for ``trainer.config.episodes`` episodes, writing ``run_dir/metrics.jsonl`` (one line
    per agent and episode) and orbax checkpoints in ``run_dir/checkpoints``; resume from the newest one that
    verifies (the metrics file is rewritten from its history).

    ``labels[i]`` (e.g. task/condition/seed) is copied into every metrics row of agent i. ``run_keys`` [A]:
    agent i's random numbers of episode ``ep`` (environment, planner, exploration, adversary, replay order)
    derive from ``fold_in(run_keys[i], ep)`` alone, so an agent's run does not depend on the other agents of
    its group. Returns ``(state, history)``. A resumed run produces the same numbers as an uninterrupted one: the
    checkpoint holds the whole state. ``config`` is the run's fingerprint (a checkpoint written by another config
    is refused), ``config_defaults`` the defaults of its fields (``RunCheckpointer``). ``log``: where notes go (the
    estimate after the first episode, set-aside checkpoints; default: the progress bar's ``write``, else standard
    error). ``stop`` set (e.g. by a signal): after the running episode, checkpoint and raise :class:`Stopped`;
    ``deadline`` the same with :class:`TimeLimitReached`. ``on_checkpoint(episode)`` runs after each checkpoint.
    """
    from lira_jax.checkpoint import RunCheckpointer

    cfg = trainer.config
    primary = dist.is_primary()  # across processes the primary alone writes the folder's shared files
    os.makedirs(run_dir, exist_ok=True)
    metrics_path = os.path.join(run_dir, "metrics.jsonl")
    bar = None
    if progress and primary:
        from tqdm.auto import tqdm
        bar = tqdm(total=cfg.episodes, desc=desc, unit="ep", dynamic_ncols=True)
    if log is None:
        log = bar.write if bar is not None else (lambda line: print(line, file=sys.stderr, flush=True))
    if not primary:
        log = lambda line: None  # noqa: E731
    ckpt = RunCheckpointer(os.path.join(run_dir, "checkpoints"), config, defaults=config_defaults, log=log)
    writer = None
    try:
        state = trainer.init(init_keys, hypers)
        history: list[dict] = []
        start = 0
        if ckpt.latest_episode() is not None:
            _refuse_without_resume(run_dir, ckpt.latest_episode(), resume)
        restored = ckpt.restore_latest(state.agents, state.buffers)
        if restored is not None:
            latest, agents, buffers, saved_key, meta = restored
            if meta.get("extra", {}).get("eval_only") and latest < cfg.episodes:
                raise runio.EvalOnlyCheckpointError(
                    f"{run_dir}: its checkpoint (episode {latest}) is evaluation-only (checkpoint.slim: no buffers, "
                    f"no optimizer states); it cannot train on to episode {cfg.episodes}. Evaluate it with its own "
                    f"--episodes {latest}, or resume the full checkpoint it came from")
            if not np.array_equal(np.asarray(jax.random.key_data(saved_key)),
                                  np.asarray(jax.random.key_data(run_keys))):
                raise RuntimeError("checkpoint PRNG key differs from this run's key (same config fingerprint)")
            state = GroupState(agents=agents, buffers=buffers)
            history = meta["history"]
            start = latest
            # the metrics file may hold episodes after the checkpoint: rewrite it from the saved history
            if primary:
                runio.write_jsonl_atomic(metrics_path, history)
        elif primary and os.path.exists(metrics_path):
            os.remove(metrics_path)
        if bar is not None:
            bar.update(start)
        steps = cfg.episode_length
        conditions = _by_condition(labels)
        if tensorboard and primary:
            from tensorboardX import SummaryWriter

            writer = SummaryWriter(os.path.join(run_dir, "tensorboard"))
        for ep in range(start, cfg.episodes):
            pair = jax.vmap(jax.random.split)(fold_in(run_keys, ep))  # [A, 2]
            k_collect, k_learn = pair[:, 0], pair[:, 1]
            t0 = time.perf_counter()
            state, ro = trainer.collect(state, k_collect)
            if dist.count() > 1:  # this process's agents → every agent's
                stats = dist.gather(episode_stats(dist.to_local(ro)))
            else:
                stats = episode_stats(ro)
            t1 = time.perf_counter()
            state, m = trainer.learn(state, k_learn)
            t2 = time.perf_counter()
            rows = []
            for i, lab in enumerate(labels):
                row = {**lab, "agent": i, "episode": ep + 1, **{k: float(v[i]) for k, v in stats.items()}}
                row.update({k: float(v[i]) for k, v in m.items()})
                row.update(wall_collect_s=t1 - t0, wall_learn_s=t2 - t1,
                           env_steps_per_s=len(labels) * steps / max(t1 - t0, 1e-9))
                if np.isfinite(float(ro.policy_s)):  # host driver: where the collection time went
                    row.update(wall_policy_s=float(ro.policy_s), wall_env_s=float(ro.env_s))
                rows.append(row)
            if primary:
                runio.append_jsonl(metrics_path, rows)
            history.extend(rows)
            if writer is not None:
                for row in rows:
                    prefix = f"{row.get('condition', 'agent')}/seed{row.get('seed', row['agent'])}"
                    for k, v in row.items():
                        if isinstance(v, float):
                            writer.add_scalar(f"{prefix}/{k}", v, row["episode"])
                writer.flush()
            last = ep + 1 == cfg.episodes
            # decided together: every process checkpoints and stops after the same episode
            out_of_time = dist.any_process(deadline is not None and time.perf_counter() > deadline)
            stopping = dist.any_process(stop is not None and stop.is_set())
            if (ep + 1) % cfg.checkpoint_every == 0 or last or out_of_time or stopping:
                # written in the background while the next episode runs; the last one (and the one before a
                # stop) is complete and sealed before this returns
                ckpt.save(ep + 1, state.agents, state.buffers, run_keys, history, wait=last or out_of_time or stopping)
                if on_checkpoint is not None:
                    on_checkpoint(ep + 1)
            if stopping and not last:
                raise Stopped(ep + 1, "stop requested by a signal")
            if out_of_time and not last:
                raise TimeLimitReached(ep + 1)
            if ep == start and not last:  # the first episode includes the compile: an upper bound
                left = cfg.episodes - ep - 1
                log(f"{desc}: first episode {t2 - t0:.1f} s (with compilation); the other {left} "
                    f"will take at most ≈ {left * (t2 - t0) / 60:.1f} min")
            if bar is not None:
                bar.update(1)
                bar.set_postfix(_postfix(conditions, stats, m), refresh=False)
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        ckpt.close()
    return state, history
