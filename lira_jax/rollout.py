"""Episode drivers for many agents at once, and the placement of agents on devices.

Two drivers behind one interface, ``step_fn(carry, obs, keys, t) -> (carry, action, d)``:

- :func:`rollout_host`: native MuJoCo stepped from Python, ``step_fn`` jitted, one call per control step;
- :func:`rollout_jit`: the whole episode as one ``lax.scan`` with MJX physics (call it inside ``jax.jit``).

Episode i's randomness (its initial state and its policy's samples) comes from ``keys[i]`` alone, so an agent's
episode does not depend on which other agents share the program.
"""
from __future__ import annotations

import time
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from lira_jax import agent as agent_lib
from lira_jax import distributed as multi


class Rollout(NamedTuple):
    obs: Any  # [T+1, B, O] (host: numpy)
    action: Any  # [T, B, a]
    disturbance: Any  # [T, B, k], clipped to [-1, 1] (the env's bound)
    reward: Any  # [T, B]
    # host driver only: seconds spent in the jitted policy (incl. transfers) and in native physics
    policy_s: float = float("nan")
    env_s: float = float("nan")


def fold_in(keys, data):
    """``jax.random.fold_in`` of every key of a key array (any shape) with the same ``data``."""
    flat = keys.reshape(-1)
    return jax.vmap(jax.random.fold_in, in_axes=(0, None))(flat, data).reshape(keys.shape)


def check_keys(keys, batch_shape) -> None:
    """Refuse anything but a typed PRNG key array with one key per episode."""
    if not (hasattr(keys, "dtype") and jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key)):
        raise ValueError(f"keys: expected a typed PRNG key array (jax.random.key) of shape {tuple(batch_shape)}, "
                         f"got {type(keys).__name__} {getattr(keys, 'dtype', '')}")
    if tuple(keys.shape) != tuple(batch_shape):
        raise ValueError(f"keys: shape {tuple(keys.shape)}, expected one key per episode {tuple(batch_shape)}")


# --------------------------------------------------------------------------------------------------
# Policies (one control step of every agent)
# --------------------------------------------------------------------------------------------------
def train_policy(agent: agent_lib.Agent, explore: bool):
    """(params, hyper, planner, obs [A, O], keys [A], t) -> (planner, action [A, a], d [A, k]).

    Agent i's randomness at step t is ``fold_in(keys[i], t)``."""

    def policy(params, hyper, planner, obs, keys, t):
        keys = fold_in(keys, t)
        out = jax.vmap(agent.act, in_axes=(0, 0, 0, 0, 0, None))(params, hyper, planner, obs, keys, explore)
        return out.planner, out.action, out.disturbance

    return policy


def eval_policy(agent: agent_lib.Agent):
    """The test policy, E episodes per agent, no exploration: obs [A, E, O], keys [A, E]; no disturbance."""

    def per_agent(params, hyper, planner, obs, keys):
        out = jax.vmap(agent.act, in_axes=(None, None, 0, 0, 0, None))(params, hyper, planner, obs, keys, False)
        return out.planner, out.action

    def policy(params, hyper, planner, obs, keys, t):
        return jax.vmap(per_agent)(params, hyper, planner, obs, fold_in(keys, t))

    return policy


def planner_init(agent: agent_lib.Agent, batch_shape):
    """The planner's initial state broadcast to ``batch_shape``."""
    p = agent.planner.init()
    return jax.tree.map(lambda x: jnp.broadcast_to(x, tuple(batch_shape) + x.shape), p)


# --------------------------------------------------------------------------------------------------
# Drivers
# --------------------------------------------------------------------------------------------------
def rollout_host(env, step_fn: Callable, carry, keys, batch_shape, steps: int,
                 disturbances: Optional[np.ndarray] = None, progress: Optional[Callable] = None,
                 mesh=None) -> tuple:
    """Native-MuJoCo driver: ``step_fn`` runs on the device, the env on the host. ``keys`` (shape ``batch_shape``):
    one key per episode. ``disturbances`` [B, T, k] replaces the policy's d (test disturbances).

    With a mesh over several processes each process steps only its block of the agents (``distributed``): the
    returned Rollout holds that block, the carry stays global."""
    check_keys(keys, batch_shape)
    mine = multi.local_agents(mesh, batch_shape[0])
    local_shape = (mine.stop - mine.start,) + tuple(batch_shape[1:])
    b = int(np.prod(local_shape))
    per = int(np.prod(batch_shape[1:]))
    if disturbances is not None:
        disturbances = disturbances[mine.start * per:mine.stop * per]
    env_state = env.reset_batch(fold_in(keys[mine], 0).reshape(b), b)
    obs = np.zeros((steps + 1, b, env.obs_size), np.float32)
    act = np.zeros((steps, b, env.action_size), np.float32)
    dist = np.zeros((steps, b, env.disturbance_size), np.float32)
    rew = np.zeros((steps, b), np.float32)
    obs[0] = env_state.obs
    policy_keys = shard_agents(fold_in(keys, 1), mesh)
    policy_s = env_s = 0.0
    for t in range(steps):
        t0 = time.perf_counter()
        o = multi.to_global(obs[t].reshape(local_shape + (env.obs_size,)), mesh)
        carry, a, d = step_fn(carry, o, policy_keys, t)
        a, d = multi.to_local((a, d))  # one synchronisation for both
        a = a.reshape(b, -1)
        d = d.reshape(b, -1) if disturbances is None else disturbances[:, t]
        t1 = time.perf_counter()
        env_state = env.step_batch(env_state, a, d)
        env_s += time.perf_counter() - t1
        policy_s += t1 - t0
        act[t], dist[t], rew[t] = a, d, env_state.reward
        obs[t + 1] = env_state.obs
        if progress is not None:
            progress(t)
    return carry, Rollout(obs, act, np.clip(dist, -1.0, 1.0), rew, policy_s, env_s)


def rollout_jit(env, step_fn: Callable, carry, keys, batch_shape, steps: int, disturbances=None):
    """MJX driver: the whole episode in one ``lax.scan`` (call it inside ``jax.jit``); ``keys`` as in
    :func:`rollout_host`."""
    b = int(np.prod(batch_shape))
    check_keys(keys, batch_shape)
    env_state = env.reset_batch(fold_in(keys, 0).reshape(b), b)
    policy_keys = fold_in(keys, 1)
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
# Agents on devices
# --------------------------------------------------------------------------------------------------
def agent_mesh(num_agents: int, devices=None):
    """A 1-D ``jax.sharding.Mesh`` (axis "agents") over the largest number of ``devices`` (default: all
    local devices) that divides ``num_agents``; every agent's whole state lives on one device."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("agent_mesh: no devices")
    n = max(k for k in range(1, len(devices) + 1) if num_agents % k == 0)
    return jax.sharding.Mesh(np.asarray(devices[:n]), ("agents",))


def shard_agents(tree, mesh):
    """Place every leaf of ``tree`` (leading agent axis) on ``mesh``, split along that axis. Across processes a host
    value must be the same on every process (each keeps its own block of it); a global array is resharded."""
    if mesh is None:
        return tree
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("agents"))
    if multi.count() == 1:
        return jax.device_put(tree, sharding)

    def one(x):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(one(jax.random.key_data(x)))
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return x if x.sharding == sharding else jax.device_put(x, sharding)
        full = np.asarray(x)
        return jax.make_array_from_callback(full.shape, sharding, lambda index: full[index])

    return jax.tree.map(one, tree)
