"""Checkpoint and resume of a whole training run with orbax.

What is saved (after every ``checkpoint_every`` episodes): every agent's parameters, optimizer state, the
auto-tuned λ/γ/Δ parameters, the hyper-parameter pytree, the planner's warm-start state, every replay
buffer (only its filled rows), raw PRNG key data (``jax.random.key_data``, never typed keys), the episode
counter, the per-episode metric history and a fingerprint of the configuration.

Orbax writes each checkpoint to a temporary directory and renames it when complete, so a run killed
mid-save keeps its previous checkpoint. A checkpoint written by a different configuration is refused
with the list of differing fields.

``slim`` copies a finished run's last checkpoint without its buffers and optimizer states (an
*evaluation-only* checkpoint, ≈ a quarter of the state and none of the buffer rows): a run directory holding
only such a checkpoint resumes straight to its evaluation and report on another machine, and refuses to
train further.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization

from lira_jax import buffer as buffer_lib


class ConfigMismatchError(ValueError):
    """Raised when resuming from a checkpoint written by a different configuration."""


#: the parts of the saved state that an evaluation-only checkpoint (``slim``) drops: only training needs them
SLIM_DROPS = (("lira", "opt_state"),)


def _merge(like: dict, saved: dict) -> dict:
    """``saved`` where it has a value, ``like`` elsewhere (state dicts of the same structure)."""
    if not isinstance(like, dict):
        return saved
    return {k: (_merge(v, saved[k]) if k in saved else v) for k, v in like.items()}


def fingerprint(config: dict) -> str:
    """A stable hash of a JSON-able configuration dict."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _json(x):
    return json.loads(json.dumps(x, default=str))


def field_defaults(cls) -> dict:
    """``{field: default}`` of the dataclass ``cls``'s fields that have a default (JSON-normalized): the value a
    run written before a field existed behaved as, by the convention that a new option defaults to the old
    behaviour."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return _json(out)


def config_record(parts: dict, exclude: Optional[dict] = None) -> tuple[dict, dict]:
    """The configuration a checkpoint's fingerprint covers and its defaults (for ``RunCheckpointer(defaults=)``),
    both built from ``parts`` so that the two cannot drift apart. ``parts``: ``{name: value}`` where a value is a
    dataclass instance (recorded with ``dataclasses.asdict``; its defaults from :func:`field_defaults`), a dict
    of such values (recursed into) or any other JSON-able value (recorded as is, no default). ``exclude``:
    ``{name: field names}`` of a dataclass part left out of both (settings that may change on resume)."""
    exclude = exclude or {}
    config, defaults = {}, {}
    for name, value in parts.items():
        drop = set(exclude.get(name, ()))
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            config[name] = {k: v for k, v in dataclasses.asdict(value).items() if k not in drop}
            defaults[name] = {k: v for k, v in field_defaults(type(value)).items() if k not in drop}
        elif isinstance(value, dict) and any(dataclasses.is_dataclass(v) for v in value.values()):
            config[name], defaults[name] = config_record(value)
        else:
            config[name] = value
    return config, _json(defaults)


_MISSING = "<missing>"


ITEMS = ("state", "buffers", "meta")  # the items of every checkpoint


class _DropReadOnlyNotices(logging.Filter):
    """orbax logs two warnings whenever a manager is opened read-only, as ours are on purpose (to read a
    checkpoint's config, or to slim one): they say nothing is wrong, so they are dropped."""

    def filter(self, record):
        msg = record.getMessage()
        return not (msg.startswith("Given directory is read only")
                    or msg.startswith("CheckpointManagerOptions.read_only=True"))


@contextlib.contextmanager
def _read_only_manager(directory: str):
    """An orbax CheckpointManager of ``directory`` (state, buffers, meta) that can only read."""
    log, quiet = logging.getLogger("absl"), _DropReadOnlyNotices()
    log.addFilter(quiet)
    try:
        with ocp.CheckpointManager(directory, item_names=ITEMS,
                                   options=ocp.CheckpointManagerOptions(read_only=True, create=False,
                                                                        save_interval_steps=0)) as mgr:
            yield mgr
    finally:
        log.removeFilter(quiet)


def saved_config(directory: str) -> Optional[dict]:
    """The configuration recorded in the latest checkpoint of ``directory`` (None if it holds none)."""
    directory = os.path.abspath(os.fspath(directory))
    if not os.path.isdir(directory):
        return None
    with _read_only_manager(directory) as mgr:
        step = mgr.latest_step()
        if step is None:
            return None
        return mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"].get("config")


def _diff(a: dict, b: dict, prefix="", defaults=None) -> list[str]:
    """The differing fields of the saved config ``a`` and the current ``b``. A field missing from ``a`` (added to
    the code after the checkpoint was written) whose current value is its default in ``defaults`` (a dict of the
    same nesting) is no difference."""
    out = []
    defaults = defaults if isinstance(defaults, dict) else {}
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, _MISSING), b.get(k, _MISSING)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff(va, vb, f"{prefix}{k}.", defaults.get(k))
        elif va == _MISSING and k in defaults and not isinstance(defaults[k], dict) and vb == defaults[k]:
            continue
        elif va != vb:
            out.append(f"{prefix}{k}: checkpoint {va!r} vs now {vb!r}")
    return out


def _trim_buffers(buffers: buffer_lib.Buffer):
    """Host copy of the buffers with only the filled rows (rows [0, size) while not yet wrapped)."""
    sizes = np.asarray(jax.device_get(buffers.size))
    n = int(sizes.max()) if sizes.size else 0
    data = jax.tree.map(lambda x: np.asarray(jax.device_get(x[:, :max(n, 1)])), buffers.data)
    return {"data": serialization.to_state_dict(data), "size": sizes, "pos": np.asarray(buffers.pos),
            "ring_capacity": np.asarray(buffer_lib.stacked_capacity(buffers))}


def _untrim_buffers(saved, like: buffer_lib.Buffer) -> buffer_lib.Buffer:
    """Rebuild full-capacity buffers. Same capacity: exact. Another capacity (a run extended with more
    episodes): rows are re-laid oldest-first, which needs every agent's rows to fit."""
    data_like = like.data
    cap = buffer_lib.stacked_capacity(like)
    size = np.asarray(saved["size"])
    pos = np.asarray(saved["pos"])
    if "ring_capacity" in saved:
        old_cap = int(saved["ring_capacity"])
    else:
        # written before the ring capacity was stored correctly ("capacity" held the number of agents): a
        # full ring (pos != size) shows the old capacity as its size; with none full the rows are in order
        full = pos != size
        old_cap = int(size[full].max()) if np.any(full) else cap
    rows = serialization.from_state_dict(jax.tree.map(lambda x: np.asarray(x[:, :1]), data_like),
                                         saved["data"])
    if old_cap != cap:
        if np.any(size > cap):
            raise ValueError(f"checkpoint buffers hold {int(size.max())} rows, which do not fit a buffer of "
                             f"capacity {cap}")

        def oldest_first(x):
            out = np.array(x)
            for i in range(x.shape[0]):
                if pos[i] != size[i]:  # the ring was full: the oldest row sits at pos
                    out[i, : size[i]] = np.roll(x[i, : size[i]], -int(pos[i]), axis=0)
            return out

        rows = jax.tree.map(oldest_first, rows)
        pos = size % cap

    def pad(x_like, x):
        full = np.zeros(x_like.shape, x_like.dtype)
        full[:, : x.shape[1]] = x
        return jnp.asarray(full)

    data = jax.tree.map(pad, data_like, rows)
    return buffer_lib.Buffer(data=data, size=jnp.asarray(size, jnp.int32), pos=jnp.asarray(pos, jnp.int32))


class RunCheckpointer:
    """Save / restore the state of one training group in ``directory`` (orbax CheckpointManager)."""

    def __init__(self, directory: str, config: dict, keep: int = 2, async_save: bool = True,
                 defaults: Optional[dict] = None):
        """``defaults`` (same nesting as ``config``, e.g. from :func:`field_defaults`): a checkpoint whose config
        lacks a field that ``config`` has at its default value still resumes (it was written before the field
        existed). ``async_save``: ``save`` returns once the state is copied to host memory and orbax writes it in a
        background thread (a 0.4 GB checkpoint costs ≈ 2 s to write: 40 of them were ≈ 80 s of the Tail3
        paper run). Orbax commits a checkpoint atomically when its write has finished, so a run killed
        mid-write resumes from the one before. ``wait`` (and ``close``) blocks until the write is done."""
        # orbax refuses relative paths (tensorstore kvstore specs are absolute); a user's --out may be relative
        directory = os.path.abspath(os.fspath(directory))
        self.directory = directory
        self.config = config
        self.fingerprint = fingerprint(config)
        self.defaults = _json(defaults or {})
        self._mgr = ocp.CheckpointManager(
            directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                                 enable_async_checkpointing=async_save),
            item_names=ITEMS)

    def latest_episode(self) -> Optional[int]:
        return self._mgr.latest_step()

    def check_config(self, episode: int) -> dict:
        """The saved metadata of ``episode``; ConfigMismatchError if its config differs from ours."""
        meta = self._mgr.restore(episode, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        if meta.get("fingerprint") != self.fingerprint:
            saved, now = meta.get("config", {}), _json(self.config)
            diffs = _diff(saved, now, defaults=self.defaults)
            if not diffs and _diff(saved, now):  # only fields added since, at their defaults
                return meta
            raise ConfigMismatchError(
                f"checkpoint in {self.directory} (episode {episode}) was written by a different "
                f"configuration; refusing to resume. Differences: " + ("; ".join(diffs) or "unknown")
                + ". Use a new --out directory, or rerun with the original settings.")
        return meta

    def save(self, episode: int, state, buffers: buffer_lib.Buffer, key, history: list, extra=None,
             wait: bool = False):
        """Save after ``episode`` episodes; ``state`` is any pytree of arrays (typed keys not allowed).
        Everything is copied to host memory before this returns (the caller may go on changing ``history``);
        with ``async_save`` the write continues in the background unless ``wait``."""
        tree = serialization.to_state_dict(jax.device_get(state))
        meta = {"fingerprint": self.fingerprint, "config": json.loads(json.dumps(self.config, default=str)),
                "episode": int(episode), "key_data": np.asarray(jax.random.key_data(key)).tolist(),
                "history": [dict(row) for row in history], "extra": dict(extra or {})}
        self._mgr.save(int(episode), args=ocp.args.Composite(
            state=ocp.args.StandardSave(tree), buffers=ocp.args.StandardSave(_trim_buffers(buffers)),
            meta=ocp.args.JsonSave(meta)), force=True)
        if wait:
            self.wait()

    def wait(self):
        """Block until a background write has been committed."""
        self._mgr.wait_until_finished()

    def restore(self, episode: int, state_like, buffers_like: buffer_lib.Buffer):
        """(state, buffers, key, meta) of ``episode``, shaped like the given fresh state and buffers. For an
        evaluation-only checkpoint (``meta["extra"]["eval_only"]``, written by ``slim``) the dropped parts come
        from ``state_like`` and the buffers are ``buffers_like``."""
        meta = self.check_config(episode)
        eval_only = bool(meta.get("extra", {}).get("eval_only"))
        items = dict(state=ocp.args.StandardRestore())
        if not eval_only:
            items["buffers"] = ocp.args.StandardRestore()
        restored = self._mgr.restore(episode, args=ocp.args.Composite(**items))
        like = serialization.to_state_dict(jax.device_get(state_like))
        saved = _merge(like, restored["state"]) if eval_only else restored["state"]
        state = serialization.from_state_dict(jax.device_get(state_like), saved)
        state = jax.tree.map(lambda like, x: jnp.asarray(x, like.dtype), state_like, state)
        buffers = buffers_like if eval_only else _untrim_buffers(restored["buffers"], buffers_like)
        key = jax.random.wrap_key_data(jnp.asarray(meta["key_data"], jnp.uint32))
        return state, buffers, key, meta

    def close(self):
        self._mgr.close()  # waits for a background write first


def slim(src: str, dst: str, episode: Optional[int] = None) -> int:
    """Write an evaluation-only copy of checkpoint ``episode`` (default: the latest) of the checkpoint directory
    ``src`` into the new checkpoint directory ``dst``: the state without ``SLIM_DROPS`` (optimizer states), no
    buffers, the same metadata and fingerprint, marked ``eval_only``. Returns the episode. A run whose
    ``checkpoints`` directory holds it restores its parameters, λ/γ/Δ and planner state, evaluates and reports,
    but does not train further (``train.run_group`` refuses)."""
    src, dst = os.path.abspath(os.fspath(src)), os.path.abspath(os.fspath(dst))
    if os.path.exists(dst) and os.listdir(dst):
        raise FileExistsError(f"{dst} is not empty: slim writes a new checkpoint directory")
    with _read_only_manager(src) as mgr:
        episode = mgr.latest_step() if episode is None else int(episode)
        if episode is None or episode not in mgr.all_steps():
            raise FileNotFoundError(f"no checkpoint {'' if episode is None else episode} in {src} "
                                    f"(has {sorted(mgr.all_steps())})")
        r = mgr.restore(episode, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                         meta=ocp.args.JsonRestore()))
    state, meta = dict(r["state"]), dict(r["meta"])
    for path in SLIM_DROPS:
        node = state
        for k in path[:-1]:
            node = node.get(k, {})
        node.pop(path[-1], None)
    meta["extra"] = {**dict(meta.get("extra") or {}), "eval_only": True}
    with ocp.CheckpointManager(dst, item_names=ITEMS,
                               options=ocp.CheckpointManagerOptions(create=True,
                                                                    enable_async_checkpointing=False)) as mgr:
        mgr.save(episode, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                  meta=ocp.args.JsonSave(meta)))
    return episode
