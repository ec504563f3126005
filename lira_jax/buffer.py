"""Fixed-capacity replay buffer as a pytree, and the one-epoch shuffled minibatch schedule of Alg. 1.

Appendix "Learning conditions": capacity 102,400, batches of at most 32, and in the learning phase
"all data in the buffer are replayed uniformly at random without replacement". One epoch is
``ceil(size / batch_size)`` minibatches of a fresh random permutation of the stored rows; the last
one is partial and carries a validity mask.

The buffer is FIFO once full (the oldest rows are overwritten). All functions are pure and
vmap over agents (one buffer per agent, stacked along a leading axis).
"""
from __future__ import annotations

from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp

PAPER_CAPACITY = 102_400
PAPER_BATCH_SIZE = 32


@flax.struct.dataclass
class Buffer:
    data: Any  # pytree, each leaf [capacity, ...]
    size: jax.Array  # int32: rows stored (≤ capacity)
    pos: jax.Array  # int32: next row to write

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def stacked_capacity(buffers: Buffer) -> int:
    """Rows per ring of stacked buffers (leaves [agents, capacity, ...], as a training group holds them);
    ``Buffer.capacity`` is the leading axis, which there is the agents'."""
    return int(jax.tree.leaves(buffers.data)[0].shape[1])


def init(capacity: int, example) -> Buffer:
    """An empty buffer of ``capacity`` rows shaped like ``example`` (a pytree of one row)."""
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"buffer capacity: got {capacity!r}; allowed: an integer >= 1")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return Buffer(data=data, size=jnp.zeros((), jnp.int32), pos=jnp.zeros((), jnp.int32))


def add(buffer: Buffer, rows) -> Buffer:
    """Append ``rows`` (pytree, leaves [T, ...]) in order, overwriting the oldest rows when full."""
    cap = buffer.capacity
    t = jax.tree.leaves(rows)[0].shape[0]
    if t > cap:
        raise ValueError(f"buffer.add: {t} rows do not fit a buffer of capacity {cap}")
    idx = (buffer.pos + jnp.arange(t)) % cap
    data = jax.tree.map(lambda d, r: d.at[idx].set(r.astype(d.dtype)), buffer.data, rows)
    return Buffer(data=data, size=jnp.minimum(buffer.size + t, cap), pos=(buffer.pos + t) % cap)


def num_minibatches(size: int, batch_size: int = PAPER_BATCH_SIZE) -> int:
    """Minibatches in one epoch over ``size`` rows (host-side integer)."""
    return -(-int(size) // batch_size)


def epoch_permutation(key, buffer: Buffer) -> jax.Array:
    """A uniformly random order of the stored rows, padded with the empty rows at the end.

    Shape [capacity]; the first ``size`` entries are a permutation of the stored rows (sampling without
    replacement), the rest point to unused rows (always masked out).
    """
    cap = buffer.capacity
    u = jax.random.uniform(key, (cap,))
    u = jnp.where(jnp.arange(cap) < buffer.size, u, 2.0)  # stored rows first
    return jnp.argsort(u)


def minibatch(buffer: Buffer, perm: jax.Array, index, batch_size: int = PAPER_BATCH_SIZE):
    """Minibatch ``index`` of the epoch given by ``perm``: (rows pytree [B, ...], mask [B])."""
    pos = index * batch_size + jnp.arange(batch_size)
    mask = pos < buffer.size
    rows = perm[jnp.clip(pos, 0, buffer.capacity - 1)]
    return jax.tree.map(lambda d: d[rows], buffer.data), mask


def replay(step_fn: Callable, carry, buffer: Buffer, perm: jax.Array, start, num_batches: int,
           batch_size: int = PAPER_BATCH_SIZE, unroll: int = 1):
    """Run ``step_fn(carry, rows, mask) -> (carry, out)`` over minibatches start … start+num_batches−1.

    ``num_batches`` is static (one compile for every epoch length: the host calls this in chunks);
    minibatches past the end of the epoch come with an all-False mask, and ``step_fn`` must then leave
    the carry unchanged (``lira.train_step`` does). ``unroll``: minibatch steps per iteration of the compiled
    loop (``lax.scan(unroll=...)``); the same steps in the same order (XLA may round the unrolled program
    differently in the last bit).
    """
    def body(c, i):
        rows, mask = minibatch(buffer, perm, start + i, batch_size)
        return step_fn(c, rows, mask)

    return jax.lax.scan(body, carry, jnp.arange(num_batches), unroll=unroll)
