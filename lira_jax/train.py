"""The episode loop of Alg. 1 for many agents at once: collect with MPC + adversary, then replay all.

A *group* is a set of agents (seeds × conditions) that share one compiled program (equal
``LiRAConfig.structure()``); every function here acts on the whole group, vmapped over the agent axis.

Per episode (paper section "Numerical verification", appendices "Learning conditions", "MPC conditions"):

1. **Collect** ``episode_length`` control steps: AccelMPPI on the disturbance-marginalized model's mean
   rollout gives the action (+ exploration noise with the plan's scale), the adversary samples d, the
   env steps with head torques = action and tail torques = d; (s, a, s', r, d) are stored with no graph.
   Two drivers behind one interface (``collect_host`` / ``collect_jit``):
   - ``host``: native MuJoCo stepped from Python, a jitted vmapped policy per control step;
   - ``jit``: one jitted ``lax.scan`` over the whole episode with MJX physics and the planner inside.
2. **Learn**: one epoch over the whole buffer, uniformly shuffled without replacement, minibatches of at
   most 32, one ``train_step`` each, inside ``lax.scan`` (chunks of ``replay_chunk`` minibatches per call,
   so every epoch length reuses one compiled program).

Episode loop, metrics files, checkpoints and resume: :func:`run_group`.
"""
from __future__ import annotations

import functools
import json
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from lira_jax import agent as agent_lib
from lira_jax import buffer as buffer_lib
from lira_jax import lira

COLLECTORS = ("host", "jit")
HOST_WAITS = ("block", "spin", "auto")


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
    replay_chunk: int = 32
    # minibatch steps per iteration of the replay's compiled loop (lax.scan unroll): fewer loop iterations,
    # a larger program; the same steps in the same order, compiled (and so rounded) differently: equal up to
    # float32 rounding, not bitwise
    replay_unroll: int = 1
    collect: str = "host"
    explore: bool = True
    checkpoint_every: int = 1
    # host driver: how the loop waits for each control step's action. "block": jax.device_get sleeps until
    # the device is done; "spin": poll the result (the calling thread stays awake, so the physics that follows
    # starts sooner); "auto": spin on accelerators, block on a CPU (where a spinning thread would take a core
    # from XLA's own). Results never depend on it.
    host_wait: str = "block"
    # host driver: cut the group's agents into this many equal slices whose control steps alternate, so that
    # the host steps one slice's physics while the device plans the next slice's actions (rollout_host).
    # Every agent computes the same things; the device runs the policy at the slice's batch size, which may
    # round differently on a GPU (bitwise equal on a CPU, tested), so it is part of the checkpoint fingerprint
    host_slices: int = 1

    def __post_init__(self):
        for f in ("episodes", "episode_length", "buffer_capacity", "batch_size", "replay_chunk",
                  "replay_unroll", "checkpoint_every", "host_slices"):
            v = getattr(self, f)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"TrainConfig.{f}: got {v!r}; allowed: an integer >= 1")
        if self.collect not in COLLECTORS:
            raise ValueError(f"TrainConfig.collect: got {self.collect!r}; allowed: {COLLECTORS}")
        if self.host_wait not in HOST_WAITS:
            raise ValueError(f"TrainConfig.host_wait: got {self.host_wait!r}; allowed: {HOST_WAITS}")
        if self.episode_length > self.buffer_capacity:
            raise ValueError(f"TrainConfig.episode_length={self.episode_length} exceeds "
                             f"buffer_capacity={self.buffer_capacity}")


@flax.struct.dataclass
class GroupState:
    agents: agent_lib.AgentState  # leaves [A, ...]
    buffers: buffer_lib.Buffer  # leaves [A, capacity, ...]


# --------------------------------------------------------------------------------------------------
# Policy functions shared by both drivers
# --------------------------------------------------------------------------------------------------
def _fold_in(keys, data):
    """``jax.random.fold_in`` of every key of a key array (any shape) with the same ``data``."""
    flat = keys.reshape(-1)
    return jax.vmap(jax.random.fold_in, in_axes=(0, None))(flat, data).reshape(keys.shape)


def _train_policy(agent: agent_lib.Agent, explore: bool):
    """(params, hyper, planner, obs [A, O], keys [A], t) -> (planner, action [A, a], d [A, k]).

    Agent i's randomness at step t is ``fold_in(keys[i], t)``: it depends on its own key only, never on
    which other agents share the program.
    """

    def policy(params, hyper, planner, obs, keys, t):
        keys = _fold_in(keys, t)
        out = jax.vmap(agent.act, in_axes=(0, 0, 0, 0, 0, None))(params, hyper, planner, obs, keys, explore)
        return out.planner, out.action, out.disturbance

    return policy


def _eval_policy(agent: agent_lib.Agent):
    """Policy for E episodes per agent without exploration: obs [A, E, O], keys [A, E]; disturbance is
    ignored."""

    def per_agent(params, hyper, planner, obs, keys):
        out = jax.vmap(agent.act, in_axes=(None, None, 0, 0, 0, None))(params, hyper, planner, obs, keys, False)
        return out.planner, out.action

    def policy(params, hyper, planner, obs, keys, t):
        return jax.vmap(per_agent)(params, hyper, planner, obs, _fold_in(keys, t))

    return policy


def _planner_init(agent: agent_lib.Agent, batch_shape):
    p = agent.planner.init()
    return jax.tree.map(lambda x: jnp.broadcast_to(x, tuple(batch_shape) + x.shape), p)


# --------------------------------------------------------------------------------------------------
# Drivers
# --------------------------------------------------------------------------------------------------
class Rollout(NamedTuple):
    obs: Any  # [T+1, B, O] (host: numpy)
    action: Any  # [T, B, a]
    disturbance: Any  # [T, B, k]
    reward: Any  # [T, B]
    # host driver only: seconds spent in the jitted policy (incl. transfers) and in native physics
    policy_s: float = float("nan")
    env_s: float = float("nan")


def _check_keys(keys, batch_shape):
    if not (hasattr(keys, "dtype") and jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key)):
        raise ValueError(f"keys: expected a typed PRNG key array (jax.random.key) of shape {tuple(batch_shape)}, "
                         f"got {type(keys).__name__} {getattr(keys, 'dtype', '')}")
    if tuple(keys.shape) != tuple(batch_shape):
        raise ValueError(f"keys: shape {tuple(keys.shape)}, expected one key per episode {tuple(batch_shape)}")


def rollout_host(env, step_fn: Callable, carry, keys, batch_shape, steps: int,
                 disturbances: Optional[np.ndarray] = None, progress: Optional[Callable] = None,
                 mesh=None, wait: str = "block", slices: int = 1) -> tuple:
    """Native-MuJoCo driver: ``step_fn(carry, obs, keys, t) -> (carry, action, d)`` is jitted; the env runs
    on the host. ``keys`` (shape ``batch_shape``): one key per episode, for its initial state and its
    policy. ``disturbances`` [B, T, k] replaces the policy's d (test disturbances). ``wait``: see
    :attr:`TrainConfig.host_wait`.

    ``slices`` > 1 (see :attr:`TrainConfig.host_slices`): the first axis of ``batch_shape`` (the agents; every
    leaf of ``carry`` has it first) is cut into that many equal slices, each with its own ``step_fn`` calls and
    its own physics, taken in turn: while the host steps slice j's physics, the device computes the actions of
    the slices after it (dispatched earlier, asynchronously). Every episode's computation is the same (its
    randomness depends on its own key only); the returned carry is the slices' carries concatenated."""
    if wait not in HOST_WAITS:
        raise ValueError(f"rollout_host: wait={wait!r}; allowed: {HOST_WAITS}")
    if not (isinstance(slices, int) and not isinstance(slices, bool) and slices >= 1):
        raise ValueError(f"rollout_host: slices={slices!r}; allowed: an integer >= 1")
    if batch_shape[0] % slices:
        raise ValueError(f"rollout_host: slices={slices} does not divide the {batch_shape[0]} agents")
    if slices > 1 and mesh is not None:
        raise ValueError("rollout_host: slices > 1 with a device mesh is not supported (use slices=1)")
    spin = wait == "spin" or (wait == "auto" and jax.default_backend() != "cpu")
    b = int(np.prod(batch_shape))
    _check_keys(keys, batch_shape)
    per, rows = batch_shape[0] // slices, b // slices  # agents and episodes per slice
    slice_shape = (per,) + tuple(batch_shape[1:])
    agents = [slice(j * per, (j + 1) * per) for j in range(slices)]  # slice j's agents, and its flat episodes:
    episodes = [slice(j * rows, (j + 1) * rows) for j in range(slices)]
    reset_keys = _fold_in(keys, 0).reshape(b)
    # each slice's worms are reset from their own keys: the same initial states as one reset of the batch
    env_states = [env.reset_batch(reset_keys[e], rows) for e in episodes]
    obs = np.zeros((steps + 1, b, env.obs_size), np.float32)
    act = np.zeros((steps, b, env.action_size), np.float32)
    dist = np.zeros((steps, b, env.disturbance_size), np.float32)
    rew = np.zeros((steps, b), np.float32)
    for e, es in zip(episodes, env_states):
        obs[0, e] = es.obs
    policy_keys = shard_agents(_fold_in(keys, 1), mesh)  # unchanged without a mesh
    if slices == 1:
        carries, slice_keys = [carry], [policy_keys]
    else:
        carries = [jax.tree.map(lambda x, s=s: x[s], carry) for s in agents]
        slice_keys = [policy_keys[s] for s in agents]
    pending = [None] * slices
    policy_s = env_s = 0.0

    def dispatch(j, t):  # asynchronous: returns once the device has the work
        o = obs[t, episodes[j]].reshape(slice_shape + (env.obs_size,))
        o = shard_agents(o, mesh) if mesh is not None else jnp.asarray(o)
        carries[j], a, d = step_fn(carries[j], o, slice_keys[j], t)
        pending[j] = (a, d)

    t0 = time.perf_counter()
    for j in range(slices if steps > 0 else 0):  # no step, no call: the carry comes back unchanged
        dispatch(j, 0)
    policy_s += time.perf_counter() - t0
    for t in range(steps):
        for j, e in enumerate(episodes):
            t0 = time.perf_counter()
            a, d = pending[j]
            if spin:
                while not a.is_ready():  # one program computes a and d: both are ready together
                    time.sleep(0)  # lets other Python threads (a checkpoint write) take the GIL
            a, d = jax.device_get((a, d))  # one synchronisation for both
            a = a.reshape(rows, -1)
            d = d.reshape(rows, -1) if disturbances is None else disturbances[e, t]
            t1 = time.perf_counter()
            env_states[j] = env.step_batch(env_states[j], a, d)
            t2 = time.perf_counter()
            env_s += t2 - t1
            policy_s += t1 - t0
            act[t, e], dist[t, e], rew[t, e] = a, d, env_states[j].reward
            obs[t + 1, e] = env_states[j].obs
            if t + 1 < steps:
                t3 = time.perf_counter()
                dispatch(j, t + 1)
                policy_s += time.perf_counter() - t3
        if progress is not None:
            progress(t)
    carry = carries[0] if slices == 1 else jax.tree.map(lambda *x: jnp.concatenate(x), *carries)
    return carry, Rollout(obs, act, np.clip(dist, -1.0, 1.0), rew, policy_s, env_s)


def rollout_jit(env, step_fn: Callable, carry, keys, batch_shape, steps: int, disturbances=None):
    """MJX driver: the whole episode in one ``lax.scan`` (call it inside ``jax.jit``); ``keys`` as in
    :func:`rollout_host`."""
    b = int(np.prod(batch_shape))
    _check_keys(keys, batch_shape)
    env_state = env.reset_batch(_fold_in(keys, 0).reshape(b), b)
    policy_keys = _fold_in(keys, 1)
    step_env = jax.vmap(env.step)

    def body(c, t):
        carry, es = c
        o = es.obs.reshape(tuple(batch_shape) + (env.obs_size,))
        carry, a, d = step_fn(carry, o, policy_keys, t)
        a = a.reshape(b, -1)
        d = d.reshape(b, -1) if disturbances is None else disturbances[:, t]
        es2 = step_env(es, a, d)
        return (carry, es2), (es.obs, a, jnp.clip(d, -1.0, 1.0), es2.reward, es2.obs)

    (carry, _), (o, a, d, r, o_next) = jax.lax.scan(body, (carry, env_state), jnp.arange(steps))
    obs = jnp.concatenate([o, o_next[-1:]], axis=0)
    return carry, Rollout(obs, a, d, r)


# --------------------------------------------------------------------------------------------------
# The group trainer
# --------------------------------------------------------------------------------------------------
class Trainer(NamedTuple):
    agent: agent_lib.Agent
    env: Any
    config: TrainConfig
    init: Callable  # (keys [A], hypers [A]) -> GroupState
    collect: Callable  # (state, keys [A], progress=None) -> (state with the episode stored, Rollout)
    learn: Callable  # (state, keys [A]) -> (state, metrics {name: [A]})


def agent_mesh(num_agents: int, devices=None):
    """A 1-D ``jax.sharding.Mesh`` (axis "agents") over the largest number of ``devices`` (default: all
    local devices) that divides ``num_agents``; every agent's whole state lives on one device."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("agent_mesh: no devices")
    n = max(k for k in range(1, len(devices) + 1) if num_agents % k == 0)
    return jax.sharding.Mesh(np.asarray(devices[:n]), ("agents",))


def shard_agents(tree, mesh):
    """Place every leaf of ``tree`` (leading agent axis) on ``mesh``, split along that axis."""
    if mesh is None:
        return tree
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("agents"))
    return jax.device_put(tree, sharding)


def make_trainer(agent: agent_lib.Agent, env, config: TrainConfig, mesh=None) -> Trainer:
    """Build the collect / learn functions of one group for ``env`` (backend "mujoco" for
    ``collect="host"``, "mjx" for ``collect="jit"``).

    ``mesh`` (see :func:`agent_mesh`): shard the agent axis over several devices; every jitted function
    then runs SPMD (each device holds whole agents, so no communication is needed). ``None``: one device.
    """
    want = "mujoco" if config.collect == "host" else "mjx"
    if config.host_slices > 1 and (config.collect != "host" or mesh is not None):
        raise ValueError(f"make_trainer: host_slices={config.host_slices} needs collect='host' on one device "
                         f"(got collect={config.collect!r}, mesh={'yes' if mesh is not None else 'none'}); "
                         "use host_slices=1")
    if env.backend != want:
        raise ValueError(f"make_trainer: collect={config.collect!r} needs an env with backend={want!r}, "
                         f"got {env.backend!r}")
    cfg_l = agent.learner.config
    if (env.obs_size, env.action_size, env.disturbance_size) != (cfg_l.obs_dim, cfg_l.action_dim,
                                                                cfg_l.disturbance_dim):
        raise ValueError(f"make_trainer: env sizes (obs, action, disturbance) = "
                         f"{(env.obs_size, env.action_size, env.disturbance_size)} differ from the agent's "
                         f"{(cfg_l.obs_dim, cfg_l.action_dim, cfg_l.disturbance_dim)}")
    learner = agent.learner
    policy = _train_policy(agent, config.explore)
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

    def step_fn(carry, obs, key, t):
        params, hyper, planner = carry
        planner, a, d = policy(params, hyper, planner, obs, key, t)
        return (params, hyper, planner), a, d

    if config.collect == "host":
        # params and hyper are inputs only: returning them (as step_fn does) would make XLA write copies
        # of every parameter leaf at every control step
        _policy_host = jax.jit(policy)

        def step_host(carry, obs, key, t):
            params, hyper, planner = carry
            planner, a, d = _policy_host(params, hyper, planner, obs, key, t)
            return (params, hyper, planner), a, d

        def rollout(params, hyper, keys, progress):
            a = jax.tree.leaves(hyper)[0].shape[0]
            planner = shard_agents(_planner_init(agent, (a,)), mesh)
            carry, ro = rollout_host(env, step_host, (params, hyper, planner), keys, (a,),
                                     config.episode_length, progress=progress, mesh=mesh,
                                     wait=config.host_wait, slices=config.host_slices)
            return carry[2], ro
    else:
        @jax.jit
        def _rollout_jit(params, hyper, keys):
            a = jax.tree.leaves(hyper)[0].shape[0]
            carry, ro = rollout_jit(env, step_fn, (params, hyper, _planner_init(agent, (a,))), keys, (a,),
                                    config.episode_length)
            return carry[2], ro

        def rollout(params, hyper, keys, progress):
            return _rollout_jit(params, hyper, shard_agents(keys, mesh))

    @jax.jit
    def store(buffers, obs, action, disturbance, reward):
        # [T(+1), A, ...] -> per-agent rows [A, T, ...]
        rows = Transition(s=obs[:-1], a=action, s_next=obs[1:], r=reward[..., None], d=disturbance)
        rows = jax.tree.map(lambda x: jnp.swapaxes(jnp.asarray(x, jnp.float32), 0, 1), rows)
        return jax.vmap(buffer_lib.add)(buffers, rows)

    def _replay_one(lira_state, buf, perm, start, num_batches):
        def step(carry, rows, mask):
            st, sums, count = carry
            batch = lira.Batch(rows.s, rows.a, rows.s_next, rows.r, rows.d, mask)
            st, m = learner.train_step(st, batch)
            # the episode's metrics average the applied steps; a skipped one (non-finite, LiRAConfig.skip_nonfinite)
            # is only counted
            used = jnp.any(mask) & (m["skipped"] == 0)
            sums = {k: sums[k] + (m[k] if k in lira.COUNTED_METRICS else jnp.where(used, m[k], 0.0))
                    for k in sums}
            return (st, sums, count + used.astype(jnp.float32)), None

        zeros = {k: jnp.zeros(()) for k in _metric_keys() + lira.COUNTED_METRICS}
        (st, sums, count), _ = buffer_lib.replay(step, (lira_state, zeros, jnp.zeros(())), buf, perm,
                                                 start, num_batches, config.batch_size,
                                                 unroll=min(config.replay_unroll, num_batches))
        return st, sums, count

    # Two compiled chunk sizes: full chunks, then small ones for the rest of the epoch (≤ 7 padded steps).
    small = min(8, config.replay_chunk)
    replay_fns = {n: jax.jit(jax.vmap(functools.partial(_replay_one, num_batches=n), in_axes=(0, 0, 0, None)),
                             donate_argnums=(0,))
                  for n in sorted({config.replay_chunk, small})}
    permute = jax.jit(jax.vmap(buffer_lib.epoch_permutation))

    def learn(state: GroupState, keys):
        a = state.agents.planner.mean.shape[0]
        _check_keys(keys, (a,))
        size = int(jax.device_get(state.buffers.size[0]))
        perm = permute(shard_agents(keys, mesh), state.buffers)
        nb = buffer_lib.num_minibatches(size, config.batch_size)
        lira_state = state.agents.lira
        total = {k: np.zeros(a) for k in _metric_keys() + lira.COUNTED_METRICS}
        count = np.zeros(a)
        start = 0
        while start < nb:
            n = config.replay_chunk if nb - start >= config.replay_chunk else small
            lira_state, sums, c = replay_fns[n](lira_state, state.buffers, perm, jnp.int32(start))
            sums, c = jax.device_get((sums, c))
            for k in total:
                total[k] += sums[k]
            count += c
            start += n
        metrics = {k: v / np.maximum(count, 1) for k, v in total.items() if k not in lira.COUNTED_METRICS}
        metrics["train_steps"] = count
        metrics["nonfinite_steps"] = total["nonfinite"]  # steps with a non-finite gradient or update
        metrics["skipped_steps"] = total["skipped"]  # ... of which not applied (all of them by default)
        return state.replace(agents=state.agents.replace(lira=lira_state)), metrics

    def collect(state: GroupState, keys, progress=None):
        """One episode per agent (agent i's randomness from ``keys[i]`` only); the transitions are appended
        to each agent's buffer."""
        planner, ro = rollout(state.agents.lira.params, state.agents.lira.hyper, keys, progress)
        buffers = store(state.buffers, ro.obs, ro.action, ro.disturbance, ro.reward)
        return state.replace(agents=state.agents.replace(planner=planner), buffers=buffers), ro

    return Trainer(agent=agent, env=env, config=config, init=init, collect=collect, learn=learn)


def _metric_keys():
    return ("loss", "l_m", "l_a", "gap", "lambda", "gamma", "slack", "residual", "kl", "mmb_mean", "mmb_mid")



def episode_stats(ro: Rollout) -> dict:
    """Per-agent episode numbers from a training rollout: score (return), the disturbance scale (``dscale``,
    the sample standard deviation of d over the episode's steps and tail joints, as in the paper's figures)
    and a robust one (``dscale_robust`` = 1.4826 × median |d|, which equals σ for d ~ N(0, σ²)). The two
    differ when a few samples sit far out, e.g. at the box bound d_max: the standard deviation follows those,
    the robust scale follows the core of the distribution."""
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
    policy = _eval_policy(agent)

    def step_fn(carry, obs, key, t):
        params, hyper, planner = carry
        planner, a = policy(params, hyper, planner, obs, key, t)
        return (params, hyper, planner), a, jnp.zeros(a.shape[:-1] + (env.disturbance_size,))

    if collect == "host":
        # params and hyper as inputs only, as in make_trainer's host driver: a jitted step_fn would write
        # copies of every parameter leaf at every control step
        _policy_host = jax.jit(policy)

        def step_host(carry, obs, key, t):
            params, hyper, planner = carry
            planner, a = _policy_host(params, hyper, planner, obs, key, t)
            return (params, hyper, planner), a, jnp.zeros(a.shape[:-1] + (env.disturbance_size,))

        def evaluate(params, hyper, disturbances, keys, progress=None):
            a, e = disturbances.shape[:2]
            carry = (params, hyper, shard_agents(_planner_init(agent, (a, e)), mesh))
            flat = np.asarray(disturbances).reshape(a * e, episode_length, -1)
            _, ro = rollout_host(env, step_host, carry, keys, (a, e), episode_length, disturbances=flat,
                                 progress=progress, mesh=mesh)
            return np.asarray(ro.reward).sum(0).reshape(a, e)
    else:
        @jax.jit
        def _eval_jit(params, hyper, disturbances, keys):
            a, e = disturbances.shape[:2]
            carry = (params, hyper, _planner_init(agent, (a, e)))
            flat = disturbances.reshape(a * e, episode_length, -1)
            _, ro = rollout_jit(env, step_fn, carry, keys, (a, e), episode_length, disturbances=flat)
            return ro.reward.sum(0).reshape(a, e)

        def evaluate(params, hyper, disturbances, keys, progress=None):
            return np.asarray(_eval_jit(params, hyper, *shard_agents((jnp.asarray(disturbances), keys), mesh)))

    return evaluate


# --------------------------------------------------------------------------------------------------
# Files: incremental metrics (JSONL) and atomic JSON
# --------------------------------------------------------------------------------------------------
def write_text_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and ``os.replace`` (never a half-written file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json_atomic(path: str, obj) -> None:
    """Write JSON to ``path`` atomically (``write_text_atomic``); numpy scalars and arrays are converted."""
    write_text_atomic(path, json.dumps(obj, indent=1, default=_json_default))


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def cpu_model() -> str:
    """The host CPU's model name (``/proc/cpuinfo``; else what ``platform`` knows)."""
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """What a wall time depends on besides the card: the host (name, CPU model, CPU count) and the software
    (python, jax, jaxlib, mujoco, and XLA_FLAGS when set: XLA's runtime options change how fast the same programs
    run). Recorded with every sweep invocation (``invocations.jsonl``), so that timings
    of runs on different hosts of the same card can be told apart. Never raises (it is written while a run stops):
    what cannot be read is left out. A fresh dict each call."""
    try:
        return dict(_machine_info())
    except Exception as e:  # noqa: BLE001  (a record of the host must not turn a checkpointed stop into a crash)
        return {"error": f"{type(e).__name__}: {e}"}


@functools.lru_cache(maxsize=1)
def _machine_info() -> dict:
    import platform

    info = dict(host=platform.node(), cpu=cpu_model(), cpu_count=os.cpu_count(), python=platform.python_version(),
                jax=jax.__version__)
    try:
        import jaxlib

        info["jaxlib"] = jaxlib.__version__
    except (ImportError, AttributeError):
        pass
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    if os.environ.get("XLA_FLAGS"):
        info["xla_flags"] = os.environ["XLA_FLAGS"]
    return info


def append_jsonl(path: str, rows: Sequence[dict]) -> None:
    """Append rows as complete lines with one ``write`` call, then fsync (a kill never splits a line)."""
    data = "".join(json.dumps(r, default=_json_default) + "\n" for r in rows).encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)


def read_jsonl(path: str) -> list[dict]:
    """Rows of a JSONL file (or of ``path + ".gz"`` when only that exists); a torn last line is ignored."""
    import gzip

    rows = []
    opener = open
    if not os.path.exists(path):
        if not os.path.exists(path + ".gz"):
            return rows
        path, opener = path + ".gz", gzip.open
    with opener(path, "rt") as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return rows


# --------------------------------------------------------------------------------------------------
# The episode loop with checkpoints and resume
# --------------------------------------------------------------------------------------------------
class RunExistsError(RuntimeError):
    """A run directory already holds a checkpoint and --resume was not given."""


class EvalOnlyCheckpointError(RuntimeError):
    """An evaluation-only checkpoint (``checkpoint.slim``) was asked to train further."""


class TimeLimitReached(Exception):
    """``run_group`` stopped at its wall-clock deadline after checkpointing; resume to continue."""

    def __init__(self, episode: int):
        super().__init__(f"time limit reached after episode {episode}; checkpoint saved, rerun with --resume")
        self.episode = episode


def check_run_dir(run_dir: str, config: dict, config_defaults: Optional[dict] = None,
                  resume: bool = False) -> Optional[int]:
    """The checks :func:`run_group` makes before it trains in ``run_dir``, without building anything: the latest
    checkpoint's episode (``None`` when there is none); :class:`RunExistsError` if there is one and ``resume`` is
    false, ``ConfigMismatchError`` if it was written by another config. ``lira_jax.sweep.run`` calls it for
    every group before it writes the run's ``sweep.json``, so a refused invocation leaves that file alone."""
    from lira_jax.checkpoint import RunCheckpointer

    ckdir = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(ckdir):
        return None
    ckpt = RunCheckpointer(ckdir, config, defaults=config_defaults)
    try:
        latest = ckpt.latest_episode()
        if latest is not None:
            _refuse_without_resume(run_dir, latest, resume)
            ckpt.check_config(latest)
    finally:
        ckpt.close()
    return latest


def _refuse_without_resume(run_dir: str, latest: int, resume: bool) -> None:
    if not resume:
        raise RunExistsError(f"{run_dir} already holds a checkpoint (episode {latest}); pass --resume "
                             "to continue it, or choose another --out directory")


def run_group(trainer: Trainer, *, labels: Sequence[dict], hypers, init_keys, run_keys, run_dir: str,
              config: dict, config_defaults: Optional[dict] = None, resume: bool = False,
              progress: bool = True, desc: str = "train",
              deadline: Optional[float] = None, tensorboard: bool = False):
    """Train one group for ``trainer.config.episodes`` episodes, writing ``run_dir/metrics.jsonl`` (one line
    per agent and episode) and orbax checkpoints in ``run_dir/checkpoints``; resume from the latest one.

    ``labels[i]`` (e.g. task/condition/seed) is copied into every metrics row of agent i. ``run_keys`` [A]:
    agent i's random numbers of episode ``ep`` (environment, planner, exploration, adversary, replay order)
    derive from ``fold_in(run_keys[i], ep)`` alone, so an agent's run does not depend on the other agents of
    its group (the sweep derives them from each agent's label: ``lira_jax.sweep.agent_keys``). Returns ``(state, history)``. A resumed run produces the same numbers
    as an uninterrupted one: the checkpoint holds the whole state. ``config`` is the run's fingerprint (a
    checkpoint written by another config is refused), ``config_defaults`` the defaults of its fields
    (``RunCheckpointer``: a checkpoint from before a field existed resumes while the field is at its default).
    """
    from lira_jax.checkpoint import RunCheckpointer

    cfg = trainer.config
    os.makedirs(run_dir, exist_ok=True)
    metrics_path = os.path.join(run_dir, "metrics.jsonl")
    ckpt = RunCheckpointer(os.path.join(run_dir, "checkpoints"), config, defaults=config_defaults)
    state = trainer.init(init_keys, hypers)
    history: list[dict] = []
    start = 0
    latest = ckpt.latest_episode()
    if latest is not None:
        _refuse_without_resume(run_dir, latest, resume)
        agents, buffers, saved_key, meta = ckpt.restore(latest, state.agents, state.buffers)
        if meta.get("extra", {}).get("eval_only") and latest < cfg.episodes:
            raise EvalOnlyCheckpointError(
                f"{run_dir}: its checkpoint (episode {latest}) is evaluation-only (checkpoint.slim: no buffers, no "
                f"optimizer states); it cannot train on to episode {cfg.episodes}. Evaluate it with its own "
                f"--episodes {latest}, or resume the full checkpoint it came from")
        if not np.array_equal(np.asarray(jax.random.key_data(saved_key)),
                              np.asarray(jax.random.key_data(run_keys))):
            raise RuntimeError("checkpoint PRNG key differs from this run's key (same config fingerprint)")
        state = GroupState(agents=agents, buffers=buffers)
        history = meta["history"]
        start = latest
        # the metrics file may hold episodes after the checkpoint: rewrite it from the saved history
        tmp = metrics_path + ".resume"
        if os.path.exists(tmp):
            os.remove(tmp)
        append_jsonl(tmp, history)
        os.replace(tmp, metrics_path)
    elif os.path.exists(metrics_path):
        os.remove(metrics_path)

    steps = cfg.episode_length
    writer = None
    if tensorboard:
        from tensorboardX import SummaryWriter

        writer = SummaryWriter(os.path.join(run_dir, "tensorboard"))
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=cfg.episodes, initial=start, desc=desc, unit="ep", dynamic_ncols=True)
    try:
        for ep in range(start, cfg.episodes):
            pair = jax.vmap(jax.random.split)(_fold_in(run_keys, ep))  # [A, 2]
            k_collect, k_learn = pair[:, 0], pair[:, 1]
            t0 = time.perf_counter()
            state, ro = trainer.collect(state, k_collect)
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
            append_jsonl(metrics_path, rows)
            history.extend(rows)
            if writer is not None:
                for row in rows:
                    prefix = f"{row.get('condition', 'agent')}/seed{row.get('seed', row['agent'])}"
                    for k, v in row.items():
                        if isinstance(v, float):
                            writer.add_scalar(f"{prefix}/{k}", v, row["episode"])
                writer.flush()
            out_of_time = deadline is not None and time.perf_counter() > deadline
            if (ep + 1) % cfg.checkpoint_every == 0 or ep + 1 == cfg.episodes or out_of_time:
                # written in the background while the next episode runs; the last one (and the one before a
                # deadline stop) is complete before this returns
                ckpt.save(ep + 1, state.agents, state.buffers, run_keys, history,
                          wait=out_of_time or ep + 1 == cfg.episodes)
            if out_of_time and ep + 1 < cfg.episodes:
                raise TimeLimitReached(ep + 1)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(score=f"{np.mean(stats['score']):.1f}", lam=f"{np.mean(m['lambda']):.2f}",
                                collect=f"{t1 - t0:.1f}s", learn=f"{t2 - t1:.1f}s")
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        ckpt.close()
    return state, history
