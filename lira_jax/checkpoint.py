"""Checkpoint and resume of a whole training run with orbax.

What is saved (after every ``checkpoint_every`` episodes): every agent's parameters, optimizer state, the
auto-tuned λ/γ/Δ parameters, the hyper-parameter pytree, the planner's warm-start state, every replay
buffer (only its filled rows), raw PRNG key data (``jax.random.key_data``, never typed keys), the episode
counter, the per-episode metric history and a fingerprint of the configuration.

Orbax writes each checkpoint to a temporary directory and renames it when complete, so a run killed
mid-save keeps its previous checkpoint. After the commit a digest of the checkpoint's arrays, key and history is
written beside them (``DIGEST_FILE``) and checked on restore: a checkpoint that fails the check or cannot be read is
set aside and the run resumes from the newest one that verifies. A checkpoint written by a different configuration
is refused with the list of differing fields.

``slim`` copies a finished run's last checkpoint without its buffers and optimizer states (an
*evaluation-only* checkpoint, ≈ a quarter of the state and none of the buffer rows): a run directory holding
only such a checkpoint resumes straight to its evaluation and report on another machine, and refuses to
train further.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import sys
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization

from lira_jax import buffer as buffer_lib
from lira_jax import distributed as dist


class ConfigMismatchError(ValueError):
    """Raised when resuming from a checkpoint written by a different configuration."""


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not match its digest."""


class Unsealed(CheckpointError):
    """A committed checkpoint without its digest: the run stopped between the two (no damage, just not done)."""


class NoVerifiedCheckpoint(RuntimeError):
    """A run folder holds checkpoints, and none of them verifies."""


#: the file in a checkpoint's folder that lists every other file of it with its size and hash
DIGEST_FILE = "lira_digest.json"
#: ``meta["verified_by"]`` of checkpoints sealed by a digest file (older ones have none)
_DIGEST_FORMAT = "files-blake2b128/v1"


def _hash_file(path: str) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _files(step_dir: str) -> dict:
    """``{relative path: size}`` of a checkpoint folder's files but the digest file."""
    out = {}
    for root, _, files in os.walk(step_dir):
        for name in files:
            rel = os.path.relpath(os.path.join(root, name), step_dir)
            if rel != DIGEST_FILE:
                out[rel] = os.path.getsize(os.path.join(root, name))
    return dict(sorted(out.items()))


def seal(step_dir: str) -> None:
    """Write the digest file of a committed checkpoint: every other file of it (its arrays, its metadata with the key
    and the history, orbax's records) with its size and hash; atomic, so it exists only when complete."""
    files = {rel: [size, _hash_file(os.path.join(step_dir, rel))] for rel, size in _files(step_dir).items()}
    tmp = os.path.join(step_dir, DIGEST_FILE + ".tmp")
    with open(tmp, "w") as f:
        json.dump({"format": _DIGEST_FORMAT, "files": files}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, os.path.join(step_dir, DIGEST_FILE))


def verify(step_dir: str) -> None:
    """CheckpointError naming the first file of ``step_dir`` that is missing, added, truncated or changed since
    :func:`seal`, or a missing digest."""
    path = os.path.join(step_dir, DIGEST_FILE)
    if not os.path.exists(path):
        raise Unsealed("it was never sealed by its digest (the run stopped right after writing it)")
    try:
        with open(path) as f:
            want = json.load(f)["files"]
    except (OSError, ValueError, KeyError, TypeError):
        raise CheckpointError("its digest file is damaged") from None
    have = _files(step_dir)
    for rel, (size, h) in want.items():
        if rel not in have:
            raise CheckpointError(f"its file {rel} is missing")
        if have[rel] != size:
            raise CheckpointError(f"its file {rel} has {have[rel]} bytes, {size} when written (truncated or changed)")
        if _hash_file(os.path.join(step_dir, rel)) != h:
            raise CheckpointError(f"its file {rel} was changed or damaged since it was written")
    extra = sorted(set(have) - set(want))
    if extra:
        raise CheckpointError(f"it holds files that were not written with it: {', '.join(extra[:3])}")


def _summary(e: BaseException) -> str:
    """One line of an exception (orbax and tensorstore errors carry pages of context)."""
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text[:240]}{'…' if len(text) > 240 else ''}"


#: the parts of the saved state that an evaluation-only checkpoint (``slim``) drops: only training needs them
SLIM_DROPS = (("lira", "opt_state"),)


def _merge(like: dict, saved: dict) -> dict:
    """``saved`` where it has a value, ``like`` elsewhere (state dicts of the same structure)."""
    if not isinstance(like, dict):
        return saved
    return {k: (_merge(v, saved[k]) if k in saved else v) for k, v in like.items()}


def _with_new_hypers(like: dict, saved: dict) -> dict:
    """``saved`` with the hyperparameter leaves it lacks (added to ``LiRAHyper`` after it was written) taken from
    ``like``, i.e. from the run's config, which the fingerprint has already matched at their defaults."""
    if not (isinstance(like, dict) and isinstance(saved, dict)):
        return saved
    return {k: ({**like[k], **v} if k == "hyper" and isinstance(like.get(k), dict) and isinstance(v, dict)
                else _with_new_hypers(like.get(k), v)) for k, v in saved.items()}


def fingerprint(config: dict) -> str:
    """A stable hash of a JSON-able configuration dict."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _json(x):
    """``x`` as it reads back from a JSON file (what a restored checkpoint's metadata holds)."""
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
    """The configuration recorded in the newest checkpoint of ``directory`` whose metadata reads (None if none)."""
    directory = os.path.abspath(os.fspath(directory))
    if not os.path.isdir(directory):
        return None
    with _read_only_manager(directory) as mgr:
        for step in sorted(mgr.all_steps(), reverse=True):
            try:
                return mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"].get("config")
            except Exception:  # noqa: BLE001  (unreadable metadata: the resume names it; look at the one before)
                continue
    return None


def _diff(a: dict, b: dict, prefix="", defaults=None) -> list[str]:
    """The differing fields of the saved config ``a`` and the current ``b``. A field missing from ``a`` (added to
    the code after the checkpoint was written) whose current value is its default in ``defaults`` (a dict of the
    same nesting) is no difference, and so is a field missing from ``b`` (retired since) saved at that default."""
    out = []
    defaults = defaults if isinstance(defaults, dict) else {}
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, _MISSING), b.get(k, _MISSING)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff(va, vb, f"{prefix}{k}.", defaults.get(k))
        elif va == _MISSING and k in defaults and not isinstance(defaults[k], dict) and vb == defaults[k]:
            continue
        elif vb == _MISSING and k in defaults and not isinstance(defaults[k], dict) and va == defaults[k]:
            continue  # a field the code no longer has, saved at the value the code now behaves as
        elif va != vb:
            out.append(f"{prefix}{k}: checkpoint {va!r} vs now {vb!r}")
    return out


def _trim_buffers(buffers: buffer_lib.Buffer):
    """The buffers with only the filled rows (rows [0, size) while not yet wrapped): host copies, or across several
    processes global arrays (each process writes its agents' rows) cut at the row count every process agrees on."""
    sizes = dist.gather(buffers.size)  # every agent's (one process: a host copy)
    n = max(int(np.max(sizes)) if np.size(sizes) else 0, 1)
    keep = (lambda x: x) if dist.count() > 1 else (lambda x: np.asarray(jax.device_get(x)))
    data = jax.tree.map(lambda x: keep(x[:, :n]), buffers.data)
    return {"data": serialization.to_state_dict(data), "size": keep(buffers.size), "pos": keep(buffers.pos),
            "ring_capacity": np.asarray(buffer_lib.stacked_capacity(buffers))}


def _abstract(tree):
    """Restore targets: each leaf's shape, dtype and sharding."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)), tree)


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
    """Save / restore the state of one training group in ``directory`` (orbax CheckpointManager), verified."""

    def __init__(self, directory: str, config: dict, keep: int = 2, async_save: bool = True,
                 defaults: Optional[dict] = None, log: Optional[Callable[[str], None]] = None):
        """``defaults`` (same nesting as ``config``, e.g. from :func:`field_defaults`): a checkpoint whose config
        lacks a field that ``config`` has at its default value still resumes (it was written before the field
        existed). ``async_save``: ``save`` returns once the state is copied to host memory and orbax writes it in a
        background thread while training goes on; another thread writes its digest as soon as orbax has committed
        it. ``log``: where the one-line notes about set-aside checkpoints go (default: standard error)."""
        # orbax refuses relative paths (tensorstore kvstore specs are absolute); a user's --out may be relative
        directory = os.path.abspath(os.fspath(directory))
        self.directory = directory
        self.config = config
        self.fingerprint = fingerprint(config)
        self.defaults = _json(defaults or {})
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self._keep, self._async = keep, async_save
        self._sealing = None  # the background sealing of the last write
        self._hasher = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="ckpt-digest")
        self._mgr = self._open()

    def _open(self):
        return ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=self._keep, create=True, cleanup_tmp_directories=True,
                                                 enable_async_checkpointing=self._async),
            item_names=ITEMS)

    def latest_episode(self) -> Optional[int]:
        return self._mgr.latest_step()

    def episodes(self) -> list:
        """The episodes of the checkpoints in the folder, newest first."""
        return sorted(self._mgr.all_steps(), reverse=True)

    def _step_dir(self, episode: int) -> str:
        return os.path.join(self.directory, str(int(episode)))

    def read_meta(self, episode: int) -> dict:
        """The saved metadata of ``episode`` (CheckpointError if it cannot be read)."""
        try:
            return self._mgr.restore(episode, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # noqa: BLE001  (orbax raises many kinds; all mean "unreadable")
            raise CheckpointError(f"its metadata cannot be read ({_summary(e)})") from None

    def check_config(self, episode: int, meta: Optional[dict] = None) -> dict:
        """The saved metadata of ``episode``; ConfigMismatchError if its config differs from ours."""
        meta = self.read_meta(episode) if meta is None else meta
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

    def _check_layout(self, episode: int, meta: dict) -> None:
        if meta.get("processes", 1) != dist.count():
            raise ConfigMismatchError(
                f"checkpoint {episode} in {self.directory} was written by {meta.get('processes', 1)} process(es); "
                f"this run has {dist.count()}. Resume with the same number of processes (the agents' numbers do "
                "not depend on it, but a checkpoint's shards are laid out by it)")

    def latest_readable(self) -> Optional[tuple[int, dict]]:
        """``(episode, meta)`` of the newest checkpoint whose metadata reads and matches our config (checked
        without reading its arrays; ConfigMismatchError otherwise), or ``None`` when there is no checkpoint.
        NoVerifiedCheckpoint when there are checkpoints and no metadata reads."""
        eps = self.episodes()
        for ep in eps:
            try:
                meta = self.read_meta(ep)
            except CheckpointError:
                continue
            self._check_layout(ep, meta)
            return ep, self.check_config(ep, meta)
        if eps:
            raise NoVerifiedCheckpoint(f"{self.directory}: none of the checkpoints {eps} can be read; start the run "
                                       "again in a new --out directory")
        return None

    def save(self, episode: int, state, buffers: buffer_lib.Buffer, key, history: list, extra=None,
             wait: bool = False):
        """Save after ``episode`` episodes; ``state`` is any pytree of arrays (typed keys not allowed).
        Everything is copied to host memory before this returns (the caller may go on changing ``history``);
        with ``async_save`` the write continues in the background unless ``wait``."""
        self._seal()
        # across processes global arrays: orbax writes every process's shards
        tree = serialization.to_state_dict(state if dist.count() > 1 else jax.device_get(state))
        trimmed = _trim_buffers(buffers)
        rows = int(jax.tree.leaves(trimmed["data"])[0].shape[1])
        meta = {"fingerprint": self.fingerprint, "config": _json(self.config),
                "episode": int(episode), "key_data": np.asarray(jax.random.key_data(key)).tolist(),
                "history": _json([dict(row) for row in history]), "extra": dict(extra or {}),
                "verified_by": _DIGEST_FORMAT, "buffer_rows": rows, "processes": dist.count()}
        self._mgr.save(int(episode), args=ocp.args.Composite(
            state=ocp.args.StandardSave(tree), buffers=ocp.args.StandardSave(trimmed),
            meta=ocp.args.JsonSave(meta)), force=True)
        if dist.is_primary():  # the primary commits the step once every process has written its part
            self._sealing = self._hasher.submit(self._seal_when_committed, int(episode))
        if wait:
            self.wait()

    def _seal_when_committed(self, episode: int) -> None:
        """In the background: as soon as orbax has committed ``episode``, hash its files into its digest file."""
        while self._mgr.is_saving_in_progress():
            time.sleep(0.01)
        self._mgr.check_for_errors()
        seal(self._step_dir(episode))

    def _seal(self):
        """Wait until the last write is committed and sealed."""
        if self._sealing is not None:
            future, self._sealing = self._sealing, None
            future.result()

    def wait(self):
        """Block until a background write has been committed and sealed by its digest (on every process)."""
        self._mgr.wait_until_finished()
        self._seal()
        dist.barrier(f"sealed {self.directory}")

    def restore(self, episode: int, state_like, buffers_like: buffer_lib.Buffer):
        """(state, buffers, key, meta) of ``episode``, shaped like the given fresh state and buffers, after checking
        its digest (CheckpointError if it cannot be read or does not verify; ConfigMismatchError for another config).
        For an evaluation-only checkpoint (``meta["extra"]["eval_only"]``, written by ``slim``) the dropped parts
        come from ``state_like`` and the buffers are ``buffers_like``."""
        self._seal()  # a write of this checkpointer's own is complete first
        meta = self.check_config(episode)
        self._check_layout(episode, meta)
        if meta.get("verified_by"):
            self._verify_everywhere(episode)  # before orbax opens a file that may be damaged
        else:
            self.log(f"checkpoint {episode} in {self.directory} was written before checkpoints carried a digest: "
                     "resuming it unverified")
        eval_only = bool(meta.get("extra", {}).get("eval_only"))
        if dist.count() > 1:
            if eval_only:
                raise CheckpointError("it is evaluation-only, which a run over several processes cannot open")
            return self._restore_global(episode, meta, state_like, buffers_like)
        items = dict(state=ocp.args.StandardRestore())
        if not eval_only:
            items["buffers"] = ocp.args.StandardRestore()
        try:
            restored = self._mgr.restore(episode, args=ocp.args.Composite(**items))
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"its arrays cannot be read ({_summary(e)})") from None
        try:
            like = serialization.to_state_dict(jax.device_get(state_like))
            saved = _merge(like, restored["state"]) if eval_only else _with_new_hypers(like, restored["state"])
            state = serialization.from_state_dict(jax.device_get(state_like), saved)
            state = jax.tree.map(lambda like, x: jnp.asarray(x, like.dtype), state_like, state)
            buffers = buffers_like if eval_only else _untrim_buffers(restored["buffers"], buffers_like)
            key = jax.random.wrap_key_data(jnp.asarray(meta["key_data"], jnp.uint32))
        except (KeyError, ValueError, TypeError) as e:
            raise CheckpointError(f"its content does not fit this run ({_summary(e)})") from None
        return state, buffers, key, meta

    def _verify_everywhere(self, episode: int) -> None:
        """:func:`verify` on the primary (the folder is shared); every process gets its verdict."""
        error = ""
        if dist.is_primary():
            try:
                verify(self._step_dir(episode))
            except CheckpointError as e:
                error = ("U" if isinstance(e, Unsealed) else "D") + str(e)
        if dist.count() > 1:
            code = np.frombuffer(error.encode()[:512].ljust(512), np.uint8)
            error = bytes(np.asarray(dist.from_primary(code), np.uint8)).decode(errors="replace").rstrip()
        if error:
            raise (Unsealed if error[0] == "U" else CheckpointError)(error[1:])

    def _restore_global(self, episode: int, meta: dict, state_like, buffers_like: buffer_lib.Buffer):
        """Restore into global arrays laid out like ``state_like`` and ``buffers_like`` (several processes)."""
        cap = buffer_lib.stacked_capacity(buffers_like)
        rows = int(meta.get("buffer_rows", 0))
        if not 0 < rows <= cap:
            raise CheckpointError(f"its buffers hold {rows} rows, which a buffer of {cap} rows across processes "
                                  "cannot take (extend a run in one process)")
        like_buf = {"data": serialization.to_state_dict(jax.tree.map(lambda x: x[:, :rows], buffers_like.data)),
                    "size": buffers_like.size, "pos": buffers_like.pos,
                    "ring_capacity": np.asarray(cap)}
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(_abstract(serialization.to_state_dict(state_like))),
            buffers=ocp.args.StandardRestore(_abstract(like_buf)))
        try:
            restored = self._mgr.restore(episode, args=args)
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"its arrays cannot be read ({_summary(e)})") from None
        if int(np.asarray(restored["buffers"]["ring_capacity"])) != cap:
            raise CheckpointError(f"its buffers have another capacity than {cap} rows (extend a run in one process)")
        state = serialization.from_state_dict(state_like, restored["state"])
        data = jax.tree.map(lambda like, x: jnp.zeros_like(like).at[:, :rows].set(x), buffers_like.data,
                            serialization.from_state_dict(buffers_like.data, restored["buffers"]["data"]))
        buffers = buffer_lib.Buffer(data=data, size=restored["buffers"]["size"], pos=restored["buffers"]["pos"])
        key = jax.random.wrap_key_data(jnp.asarray(meta["key_data"], jnp.uint32))
        return state, buffers, key, meta

    def restore_latest(self, state_like, buffers_like: buffer_lib.Buffer):
        """``(episode, state, buffers, key, meta)`` of the newest checkpoint that verifies, or ``None`` when the
        folder has none. A checkpoint that does not verify is set aside (moved to ``rejected_checkpoints/`` beside
        this folder) with one line naming it and why; NoVerifiedCheckpoint when none is left. Only unsealed
        checkpoints (a run stopped between writing and sealing its only checkpoint) mean no checkpoint yet: ``None``."""
        tried, damaged = [], False
        for ep in self.episodes():
            try:
                return (ep,) + self.restore(ep, state_like, buffers_like)
            except CheckpointError as e:
                where = self._set_aside(ep)
                tried.append(f"{ep} ({e})")
                damaged = damaged or not isinstance(e, Unsealed)
                self.log(f"checkpoint {ep} in {self.directory}: {e}; set aside as {where}; trying the previous one")
        if tried and not damaged:
            self.log(f"{self.directory}: no sealed checkpoint is left; starting from the first episode")
            return None
        if tried:
            raise NoVerifiedCheckpoint(f"{self.directory}: no checkpoint verifies: " + "; ".join(tried)
                                       + ". Start the run again in a new --out directory.")
        return None

    def _set_aside(self, episode: int) -> str:
        dest_dir = os.path.join(os.path.dirname(self.directory), "rejected_checkpoints")
        dest = os.path.join(dest_dir, f"{episode}-{time.strftime('%Y%m%dT%H%M%S')}")
        self._mgr.close()
        if dist.is_primary():  # the folder is shared: one process moves it
            os.makedirs(dest_dir, exist_ok=True)
            os.replace(self._step_dir(episode), dest)
        dist.barrier(f"set aside {self.directory}/{episode}")
        self._mgr = self._open()
        return dest

    def close(self):
        try:
            self._seal()
        finally:
            self._mgr.close()  # waits for a background write first
            self._hasher.shutdown(wait=True)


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
        meta = dict(mgr.restore(episode, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])
        if meta.get("verified_by"):  # copy only what verifies
            verify(os.path.join(src, str(episode)))
        state = dict(mgr.restore(episode, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"])
    for path in SLIM_DROPS:
        node = state
        for k in path[:-1]:
            node = node.get(k, {})
        node.pop(path[-1], None)
    meta["extra"] = {**dict(meta.get("extra") or {}), "eval_only": True}
    meta["verified_by"] = _DIGEST_FORMAT
    with ocp.CheckpointManager(dst, item_names=ITEMS,
                               options=ocp.CheckpointManagerOptions(create=True,
                                                                    enable_async_checkpointing=False)) as mgr:
        mgr.save(episode, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                  meta=ocp.args.JsonSave(meta)))
    seal(os.path.join(dst, str(episode)))
    return episode


def slim_run(run_dir: str, out_dir: str, episode: Optional[int] = None) -> list[tuple[str, int]]:
    """An evaluation-only copy of a whole sweep folder: every file but the checkpoints copied, and each group's
    latest (or ``episode``'s) checkpoint written by :func:`slim`. ``--resume`` on the copy evaluates and reports
    without training (e.g. on another machine). Returns ``[(group folder relative to run_dir, episode), ...]``."""
    import shutil

    if not os.path.isdir(run_dir):
        raise FileNotFoundError(f"{run_dir} is not a directory")
    if os.path.exists(out_dir) and os.listdir(out_dir):
        raise FileExistsError(f"{out_dir} exists and is not empty")
    groups = []
    for root, dirs, files in os.walk(run_dir):
        rel = os.path.relpath(root, run_dir)
        dest = os.path.normpath(os.path.join(out_dir, rel))
        os.makedirs(dest, exist_ok=True)
        if "checkpoints" in dirs:
            dirs.remove("checkpoints")
            groups.append((rel, slim(os.path.join(root, "checkpoints"), os.path.join(dest, "checkpoints"), episode)))
        for f in files:
            shutil.copy2(os.path.join(root, f), os.path.join(dest, f))
    if not groups:
        raise FileNotFoundError(f"{run_dir} holds no checkpoints directory")
    return groups
