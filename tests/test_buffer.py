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


@pytest.mark.parametrize("first", [7, 5], ids=["wrapped", "exactly-full"])
def test_checkpoint_relays_agents_rings_oldest_first_into_a_larger_capacity(tmp_path, first):
    """A run extended with more episodes restores its [agents, capacity] buffers into a larger capacity:
    each agent's rows oldest-first, the next row written after them, no empty row counted as stored. (The
    capacity of stacked buffers is their second axis; reading the first, the number of agents, skipped
    the re-layout, so new rows overwrote the oldest while empty rows were replayed as data.)"""
    from lira_jax.checkpoint import RunCheckpointer

    example = {"id": jnp.int32(0), "x": jnp.zeros(2)}
    small = jax.vmap(lambda _: B.init(5, example))(jnp.arange(3))
    offsets = jnp.array([0, 100, 200])
    for start, n in ((0, 5), (5, first - 5)):  # 7 rows: each ring holds 2..6 as [5, 6, 2, 3, 4]
        if n:
            rows = jax.vmap(lambda off: jax.tree.map(lambda r: r + off.astype(r.dtype), _rows(start, n)))(offsets)
            small = jax.vmap(B.add)(small, rows)
    ck = RunCheckpointer(tmp_path / "ck", {"run": 1})
    state = {"w": jnp.zeros(2)}
    ck.save(1, state, small, jax.random.key(0), [])
    large = jax.vmap(lambda _: B.init(8, example))(jnp.arange(3))
    _, restored, _, _ = ck.restore(1, state, large)
    np.testing.assert_array_equal(restored.size, [5, 5, 5])
    np.testing.assert_array_equal(restored.pos, [5, 5, 5])
    for a, off in enumerate((0, 100, 200)):
        np.testing.assert_array_equal(restored.data["id"][a, :5], off + np.arange(first - 5, first))
    grown = jax.vmap(B.add)(restored, jax.vmap(lambda _: _rows(50, 1))(jnp.arange(3)))
    np.testing.assert_array_equal(grown.size, [6, 6, 6])
    np.testing.assert_array_equal(grown.data["id"][:, 5], [50, 50, 50])
    np.testing.assert_array_equal(grown.data["id"][0, :5], np.arange(first - 5, first))


def test_checkpoint_written_before_the_ring_capacity_fix_restores_exactly():
    """Checkpoints of earlier versions stored the number of agents as "capacity": a wrapped ring restored into
    the same capacity must stay exactly as saved (bitwise resume), and into a larger one be re-laid."""
    from lira_jax.checkpoint import _trim_buffers, _untrim_buffers

    example = {"id": jnp.int32(0), "x": jnp.zeros(2)}
    buf = jax.vmap(lambda _: B.init(5, example))(jnp.arange(3))
    for start, n in ((0, 5), (5, 2)):
        buf = jax.vmap(B.add)(buf, jax.vmap(lambda _: _rows(start, n))(jnp.arange(3)))
    saved = _trim_buffers(buf)
    saved["capacity"] = saved.pop("ring_capacity") * 0 + 3  # the old format: the agent count
    same = _untrim_buffers(saved, jax.vmap(lambda _: B.init(5, example))(jnp.arange(3)))
    np.testing.assert_array_equal(same.pos, buf.pos)
    np.testing.assert_array_equal(same.data["id"], buf.data["id"])
    larger = _untrim_buffers(saved, jax.vmap(lambda _: B.init(8, example))(jnp.arange(3)))
    np.testing.assert_array_equal(larger.pos, [5, 5, 5])
    np.testing.assert_array_equal(larger.data["id"][:, :5], np.tile(np.arange(2, 7), (3, 1)))


def test_checkpoint_from_before_a_new_field_resumes_only_at_that_fields_default(tmp_path):
    """A config field added to the code after a checkpoint was written (so the checkpoint's config lacks it)
    is no difference while its value is its default; at another value, without the defaults, or for a field
    the code no longer has, resuming is refused and the field is named."""
    import dataclasses

    from lira_jax.checkpoint import ConfigMismatchError, RunCheckpointer, field_defaults

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        rho: float = 1.5
        gap_exclude: tuple = ()
        tags: tuple = dataclasses.field(default_factory=tuple)

    assert field_defaults(Cfg) == {"rho": 1.5, "gap_exclude": [], "tags": []}
    old = {"lira": {"rho": 1.5}, "seed": 0}  # written before gap_exclude and tags existed
    ck = RunCheckpointer(tmp_path / "ck", old, async_save=False)
    ck.save(1, {"w": jnp.zeros(2)}, B.init(2, {"x": jnp.zeros(1)}), jax.random.key(0), [])
    ck.close()
    defaults = {"lira": field_defaults(Cfg)}
    now = {"lira": dataclasses.asdict(Cfg()), "seed": 0}
    assert RunCheckpointer(tmp_path / "ck", now, defaults=defaults).check_config(1)["fingerprint"]
    for config, kw, field in ((now, {}, "gap_exclude"),  # no defaults given: a plain difference
                              ({"lira": dataclasses.asdict(Cfg(gap_exclude=(3,))), "seed": 0},
                               {"defaults": defaults}, "gap_exclude"),
                              ({"lira": {**dataclasses.asdict(Cfg()), "rho": 2.0}, "seed": 0},
                               {"defaults": defaults}, "rho"),
                              ({"lira": dataclasses.asdict(Cfg())}, {"defaults": defaults}, "seed")):
        with pytest.raises(ConfigMismatchError, match=field):
            RunCheckpointer(tmp_path / "ck", config, **kw).check_config(1)


def test_config_record_builds_the_config_and_its_defaults_from_one_description():
    """config_record: dataclass parts give asdict and field_defaults, nested dicts of them recurse, plain values
    have no default, excluded fields are in neither; the sweep's record has the fingerprint the explicit dicts had
    (so checkpoints written before the helper keep resuming)."""
    import dataclasses

    from lira_jax.checkpoint import config_record, fingerprint
    from lira_jax.lira import LiRAConfig
    from lira_jax.mpc import AccelMPPIConfig
    from lira_jax.train import TrainConfig

    lcfg = LiRAConfig(obs_dim=3, action_dim=2, disturbance_dim=2, rho=2.0)
    mcfg, tcfg = AccelMPPIConfig(horizon=5), TrainConfig(episodes=7)
    drop = ("episodes", "checkpoint_every")
    config, defaults = config_record({"lira": {"proposal": lcfg}, "mpc": mcfg, "train": tcfg, "seed": 3,
                                      "labels": ["a", "b"]}, exclude={"train": drop})
    explicit = {"lira": {"proposal": dataclasses.asdict(lcfg)}, "mpc": dataclasses.asdict(mcfg),
                "train": {k: v for k, v in dataclasses.asdict(tcfg).items() if k not in drop}, "seed": 3,
                "labels": ["a", "b"]}
    assert config == explicit and fingerprint(config) == fingerprint(explicit)
    assert set(defaults) == {"lira", "mpc", "train"}  # plain values have no default
    assert defaults["lira"]["proposal"]["rho"] == 1.5 != lcfg.rho and "obs_dim" not in defaults["lira"]["proposal"]
    assert defaults["mpc"]["horizon"] == AccelMPPIConfig().horizon
    assert not set(drop) & set(defaults["train"]) and not set(drop) & set(config["train"])
    assert set(defaults["train"]) == set(config["train"])


def test_quadruped_checkpoint_record_tolerates_a_new_host_field_at_its_default(tmp_path):
    """The quadruped host's checkpoint carries the same upgrade tolerance as the sweep's: a saved config without
    a host or learner field resumes while that field is at its default, and is refused when it is not."""
    import dataclasses

    from lira_jax.checkpoint import ConfigMismatchError, RunCheckpointer
    from lira_jax.quadruped import host as H

    cfg = H.HostConfig()
    config, defaults = H.checkpoint_record(cfg)
    assert "episodes" not in config["host"] and "episodes" not in defaults["host"]
    field = next(f.name for f in dataclasses.fields(H.HostConfig)
                 if f.name in config["host"] and isinstance(config["host"][f.name], bool))
    old = {**config, "host": {k: v for k, v in config["host"].items() if k != field},
           "learner": {k: v for k, v in config["learner"].items() if k != "gap_exclude"}}
    ck = RunCheckpointer(tmp_path / "ck", old, async_save=False)
    ck.save(1, {"w": jnp.zeros(2)}, B.init(2, {"x": jnp.zeros(1)}), jax.random.key(0), [])
    ck.close()
    assert RunCheckpointer(tmp_path / "ck", config, defaults=defaults).check_config(1)
    flipped, flipped_defaults = H.checkpoint_record(dataclasses.replace(cfg, **{field: not getattr(cfg, field)}))
    with pytest.raises(ConfigMismatchError, match=field):
        RunCheckpointer(tmp_path / "ck", flipped, defaults=flipped_defaults).check_config(1)


def test_reading_a_checkpoints_config_or_slimming_it_logs_no_read_only_notices(tmp_path, caplog):
    """saved_config and slim open orbax read-only on purpose; orbax's two warnings about it are dropped (and
    only while they read: the filter is removed afterwards)."""
    import logging

    from lira_jax.checkpoint import RunCheckpointer, saved_config, slim

    ck = RunCheckpointer(tmp_path / "ck", {"run": 1}, async_save=False)
    ck.save(3, {"w": jnp.ones(2)}, B.init(2, {"x": jnp.zeros(1)}), jax.random.key(0), [])
    ck.close()
    with caplog.at_level(logging.INFO):
        assert saved_config(tmp_path / "ck") == {"run": 1}
        assert slim(tmp_path / "ck", tmp_path / "slim") == 3
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING and r.name == "absl"]
    assert not logging.getLogger("absl").filters
