"""The learning phase of Alg. 1: one epoch over the whole replay buffer, one train step per minibatch.

Appendix "Learning conditions": "all data in the buffer are replayed uniformly at random without replacement",
in minibatches of at most 32. The epoch runs as a ``lax.scan`` over chunks of ``chunk`` minibatches (two compiled
chunk sizes, so every epoch length reuses the same programs); the host adds up each chunk's metric sums.

The episode's metrics are means over the *applied* train steps (NaN, i.e. missing, for an agent with none); the
counted indicators (``lira.COUNTED_METRICS``: non-finite and skipped steps) are sums. Used by the worm trainer
(agents stacked on a leading axis) and the quadruped learner (one agent).
"""
from __future__ import annotations

import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lira_jax import buffer as buffer_lib
from lira_jax import distributed as dist
from lira_jax.lira import COUNTED_METRICS


def make_epoch(train_step: Callable, make_batch: Callable, metric_keys: Sequence[str], *, batch_size: int,
               chunk: int, agents_axis: bool) -> Callable:
    """``epoch(state, buffer, key) -> (state, metrics)``: every stored row once, in a fresh random order.

    ``train_step(state, batch) -> (state, metrics)`` must leave the state unchanged for an all-masked batch and
    report ``skipped``; ``make_batch(rows, mask)`` builds its batch from buffer rows. ``agents_axis``: state,
    buffer and key carry a leading agent axis (vmapped), and every metric is an array over agents; otherwise
    floats. ``state`` is donated. Besides ``metric_keys`` the metrics hold ``train_steps`` (applied steps),
    ``nonfinite_steps`` and ``skipped_steps``.
    """
    metric_keys = tuple(metric_keys)
    summed = metric_keys + COUNTED_METRICS

    def replay_chunk(state, buf, perm, start, num_batches):
        def step(carry, rows, mask):
            st, sums, count = carry
            st, m = train_step(st, make_batch(rows, mask))
            used = jnp.any(mask) & (m["skipped"] == 0)  # a skipped (non-finite) step is only counted
            sums = {k: sums[k] + (m[k] if k in COUNTED_METRICS else jnp.where(used, m[k], 0.0)) for k in sums}
            return (st, sums, count + used.astype(jnp.float32)), None

        zeros = {k: jnp.zeros(()) for k in summed}
        (st, sums, count), _ = buffer_lib.replay(step, (state, zeros, jnp.zeros(())), buf, perm, start,
                                                 num_batches, batch_size)
        return st, sums, count

    small = min(8, chunk)  # the rest of an epoch: at most 7 padded steps
    over_agents = (lambda f: jax.vmap(f, in_axes=(0, 0, 0, None))) if agents_axis else (lambda f: f)
    chunks = {n: jax.jit(over_agents(functools.partial(replay_chunk, num_batches=n)), donate_argnums=(0,))
              for n in sorted({chunk, small})}
    permute = jax.jit(jax.vmap(buffer_lib.epoch_permutation) if agents_axis else buffer_lib.epoch_permutation)

    def epoch(state, buf: buffer_lib.Buffer, key):
        size = int(np.asarray(dist.to_local(buf.size)).reshape(-1)[0])  # every agent holds as many rows
        perm = permute(key, buf)
        nb = buffer_lib.num_minibatches(size, batch_size)
        shape = (jax.tree.leaves(buf.size)[0].shape[0],) if agents_axis else ()
        total = {k: np.zeros(shape) for k in summed}
        count = np.zeros(shape)
        start = 0
        while start < nb:
            n = chunk if nb - start >= chunk else small
            state, sums, c = chunks[n](state, buf, perm, jnp.int32(start))
            sums, c = dist.gather((sums, c))  # every agent's, on every process
            for k in total:
                total[k] = total[k] + np.asarray(sums[k], np.float64)
            count = count + np.asarray(c, np.float64)
            start += n
        # an agent whose every step was skipped has no epoch means: NaN (missing), never a 0 that looks real
        metrics = {k: np.where(count > 0, total[k] / np.maximum(count, 1.0), np.nan) for k in metric_keys}
        metrics["train_steps"] = count
        metrics["nonfinite_steps"] = total["nonfinite"]  # steps with a non-finite gradient or update
        metrics["skipped_steps"] = total["skipped"]  # ... of which not applied (all of them by default)
        if not agents_axis:
            metrics = {k: float(v) for k, v in metrics.items()}
        return state, metrics

    return epoch
