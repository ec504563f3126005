"""Tests of lira_jax.buffer: ring storage and one-epoch replay of every stored row exactly once."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import buffer as B


def _rows(start, n):
    ids = jnp.arange(start, start + n)
    return {"id": ids.astype(jnp.int32), "x": jnp.stack([ids, -ids], -1).astype(jnp.float32)}


def test_add_and_ring_overwrite():
    buf = B.init(10, {"id": jnp.int32(0), "x": jnp.zeros(2)})
    buf = B.add(buf, _rows(0, 7))
    assert int(buf.size) == 7 and int(buf.pos) == 7
    buf = B.add(buf, _rows(7, 6))  # 13 rows into 10: rows 0..2 overwritten by 10..12
    assert int(buf.size) == 10 and int(buf.pos) == 3
    assert sorted(np.asarray(buf.data["id"]).tolist()) == list(range(3, 13))
    np.testing.assert_array_equal(buf.data["x"][:, 0], buf.data["id"])
    with pytest.raises(ValueError, match="capacity"):
        B.init(0, {"id": 0})
    with pytest.raises(ValueError, match="do not fit"):
        B.add(buf, _rows(0, 11))


@pytest.mark.parametrize("size,batch", [(1, 32), (31, 32), (32, 32), (33, 32), (100, 32), (64, 8)])
def test_epoch_replays_every_row_exactly_once(size, batch):
    cap = 128
    buf = B.add(B.init(cap, {"id": jnp.int32(0), "x": jnp.zeros(2)}), _rows(0, size))
    perm = B.epoch_permutation(jax.random.key(3), buf)
    nb = B.num_minibatches(size, batch)
    chunk = 3  # replay in fixed-size chunks, as the training loop does

    def step(count, rows, mask):
        return count + jnp.sum(mask), (rows["id"], mask)

    seen = []
    total = 0
    run = jax.jit(lambda c, s: B.replay(step, c, buf, perm, s, chunk, batch))
    for start in range(0, nb, chunk):
        total, (ids, mask) = run(total, start)
        seen.extend(np.asarray(ids)[np.asarray(mask)].tolist())
    assert int(total) == size
    assert sorted(seen) == list(range(size))  # each stored row once, nothing else
    # the order is shuffled (for sizes where that is detectable)
    if size >= 31:
        assert seen != list(range(size))
    # all minibatches but the last are full
    sizes = [min(batch, size - i * batch) for i in range(nb)]
    assert sum(sizes) == size and all(s == batch for s in sizes[:-1])


def test_permutation_differs_between_epochs_and_vmaps():
    buf = B.add(B.init(64, {"id": jnp.int32(0)}), {"id": jnp.arange(50, dtype=jnp.int32)})
    p1 = B.epoch_permutation(jax.random.key(0), buf)
    p2 = B.epoch_permutation(jax.random.key(1), buf)
    assert not np.array_equal(p1[:50], p2[:50])
    assert sorted(np.asarray(p1[:50]).tolist()) == list(range(50))
    bufs = jax.vmap(lambda k: buf)(jnp.arange(3))
    perms = jax.vmap(B.epoch_permutation)(jax.random.split(jax.random.key(0), 3), bufs)
    for p in perms:
        assert sorted(np.asarray(p[:50]).tolist()) == list(range(50))
