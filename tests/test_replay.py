"""One replay epoch (lira_jax.replay.make_epoch): every stored row once, metrics over the applied steps only."""
import jax
import jax.numpy as jnp
import numpy as np

from lira_jax import buffer as buffer_lib
from lira_jax import replay


def _learner(skip_all: bool):
    """A toy train step: the state counts applied steps and sums the rows seen; it skips every step if asked."""

    def train_step(state, batch):
        rows, mask = batch
        skip = jnp.asarray(skip_all) & jnp.any(mask)
        applied = jnp.any(mask) & ~skip
        seen = jnp.sum(jnp.where(mask, rows[:, 0], 0.0))
        new = {"steps": state["steps"] + applied, "sum": state["sum"] + jnp.where(applied, seen, 0.0)}
        m = {"loss": seen / jnp.maximum(jnp.sum(mask), 1), "nonfinite": skip.astype(jnp.float32),
             "skipped": skip.astype(jnp.float32)}
        return new, m

    return train_step


def _buffer(rows: int, capacity: int = 64):
    buf = buffer_lib.init(capacity, jnp.zeros(1))
    return buffer_lib.add(buf, jnp.arange(1.0, rows + 1.0)[:, None])


def test_an_epoch_replays_every_row_once_and_averages_the_applied_steps():
    epoch = replay.make_epoch(_learner(False), lambda rows, mask: (rows, mask), ("loss",), batch_size=4, chunk=3,
                              agents_axis=False)
    state, m = epoch({"steps": jnp.int32(0), "sum": jnp.float32(0)}, _buffer(37), jax.random.key(0))
    assert int(state["steps"]) == 10 == m["train_steps"]  # ceil(37 / 4)
    assert float(state["sum"]) == sum(range(1, 38))  # each row once
    assert m["skipped_steps"] == 0 and np.isfinite(m["loss"])


def test_an_epoch_whose_every_step_was_skipped_reports_missing_metrics_not_zeros():
    epoch = replay.make_epoch(_learner(True), lambda rows, mask: (rows, mask), ("loss",), batch_size=4, chunk=3,
                              agents_axis=False)
    state, m = epoch({"steps": jnp.int32(0), "sum": jnp.float32(0)}, _buffer(9), jax.random.key(0))
    assert int(state["steps"]) == 0 and m["train_steps"] == 0
    assert m["skipped_steps"] == 3 and m["nonfinite_steps"] == 3
    assert np.isnan(m["loss"])  # missing, not a 0 that looks like a real loss


def test_agents_on_a_leading_axis_each_get_their_own_means():
    epoch = replay.make_epoch(_learner(False), lambda rows, mask: (rows, mask), ("loss",), batch_size=4, chunk=8,
                              agents_axis=True)
    bufs = jax.tree.map(lambda *x: jnp.stack(x), _buffer(8), _buffer(8))
    states = {"steps": jnp.zeros(2, jnp.int32), "sum": jnp.zeros(2)}
    states, m = epoch(states, bufs, jax.random.split(jax.random.key(1), 2))
    np.testing.assert_array_equal(m["train_steps"], [2, 2])
    np.testing.assert_array_equal(np.asarray(states["sum"]), [36.0, 36.0])
    assert m["loss"].shape == (2,)
