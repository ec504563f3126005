"""Run folders on disk: atomic writes, JSONL metrics, result records, the host's description, run errors.

Every file a run writes goes through here, so that a process killed at any moment leaves either the previous
version of a file or the new one, never a half-written file, and a JSONL file never a split line.
"""
from __future__ import annotations

import functools
import gzip
import json
import os
import platform
import time
from typing import Optional, Sequence

import numpy as np


class RunExistsError(RuntimeError):
    """A run folder already holds a checkpoint and resuming was not asked for."""


class EvalOnlyCheckpointError(RuntimeError):
    """An evaluation-only checkpoint (``checkpoint.slim``) was asked to train further."""


# --------------------------------------------------------------------------------------------------
# Atomic files
# --------------------------------------------------------------------------------------------------
def write_text_atomic(path: str, text) -> None:
    """Write ``text`` (a str, or bytes) to ``path`` via a temporary file and ``os.replace`` (never a half-written
    file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb" if isinstance(text, bytes) else "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def write_json_atomic(path: str, obj) -> None:
    """Write JSON to ``path`` atomically; numpy scalars and arrays are converted."""
    write_text_atomic(path, json.dumps(obj, indent=1, default=_json_default))


def _jsonl(rows: Sequence[dict]) -> str:
    return "".join(json.dumps(r, default=_json_default) + "\n" for r in rows)


def append_jsonl(path: str, rows: Sequence[dict]) -> None:
    """Append rows as complete lines with one ``write`` call, then fsync (a kill never splits a line)."""
    data = _jsonl(rows).encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)


def write_jsonl_atomic(path: str, rows: Sequence[dict]) -> None:
    """Replace the JSONL file ``path`` by ``rows`` atomically (a kill leaves the old file or the new one)."""
    write_text_atomic(path, _jsonl(rows))


def read_jsonl(path: str) -> list[dict]:
    """Rows of a JSONL file (or of ``path + ".gz"`` when only that exists); a torn last line is ignored."""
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


def write_results(out: str, record, md_lines: Sequence[str]) -> None:
    """A benchmark's or a report's result: ``record`` as JSON in ``out`` and the Markdown ``md_lines`` beside it
    (``out`` with ``.md`` for its extension), both atomic; the Markdown is also printed."""
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    write_json_atomic(out, record)
    md = "\n".join(md_lines)
    write_text_atomic(os.path.splitext(out)[0] + ".md", md + "\n")
    print(md)


# --------------------------------------------------------------------------------------------------
# File names inside a group folder
# --------------------------------------------------------------------------------------------------
#: Prefix of the files of tests with a changed planner (``eval_planner-FIELD-VALUE[--FIELD-VALUE].json``).
EVAL_VARIANT_PREFIX = "eval_planner-"


def eval_file_name(eval_planner: Optional[dict] = None) -> str:
    """``eval.json`` for the paper's test, ``eval_planner-FIELD-VALUE[--FIELD-VALUE...].json`` (fields sorted) for the
    test with those planner fields changed."""
    if not eval_planner:
        return "eval.json"
    return EVAL_VARIANT_PREFIX + "--".join(f"{k}-{str(v).lower()}" for k, v in sorted(eval_planner.items())) + ".json"


# --------------------------------------------------------------------------------------------------
# The host a run ran on
# --------------------------------------------------------------------------------------------------
def cpu_model() -> str:
    """The host CPU's model name (``/proc/cpuinfo``; else what ``platform`` knows)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """What a wall time depends on besides the card: the host (name, CPU model and count) and the software (python,
    jax, jaxlib, mujoco, and XLA_FLAGS when set). Never raises (it is written while a run stops): what cannot be read
    is left out. A fresh dict each call."""
    try:
        return dict(_machine_info())
    except Exception as e:  # noqa: BLE001  (a record of the host must not turn a checkpointed stop into a crash)
        return {"error": f"{type(e).__name__}: {e}"}


@functools.lru_cache(maxsize=1)
def _machine_info() -> dict:
    import jax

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


# --------------------------------------------------------------------------------------------------
# One writer per run folder; one record per command
# --------------------------------------------------------------------------------------------------
LOCK_FILE = ".lock"


class RunLockedError(RuntimeError):
    """Another process is writing this run folder."""


class RunLock:
    """An exclusive ``fcntl.flock`` on ``DIR/.lock`` for as long as the holder runs (the kernel releases it when the
    process ends, however it ends, so a killed run leaves no stale lock). The file names the holder."""

    def __init__(self, directory: str):
        self.path = os.path.join(directory, LOCK_FILE)
        self._f = None

    def __enter__(self) -> "RunLock":
        import fcntl

        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        f = open(self.path, "a+")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise RunLockedError(f"{os.path.dirname(self.path)} is in use by {holder}; wait for it to end, or choose "
                                 "another --out directory") from None
        self._f = f
        return self

    def claim(self) -> None:
        """Name this process as the holder (once the run is sure to write; a refused run leaves the file as it was)."""
        self._f.seek(0)
        self._f.truncate()
        self._f.write(f"PID {os.getpid()} on {platform.node()} since {time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
        self._f.flush()

    def __exit__(self, *exc) -> None:
        if self._f is not None:
            self._f.close()  # releases the lock
            self._f = None


class InvocationRecord:
    """This command's line of ``invocations.jsonl``: written when it starts, rewritten (atomically) as it goes and
    when it ends, so a killed command still counts its time up to its last update."""

    def __init__(self, path: str, **fields):
        import uuid

        self.path = path
        self._t0 = time.perf_counter()
        self.row = {"id": uuid.uuid4().hex[:12], "status": "running", "wall_s": 0.0,
                    "time": time.strftime("%Y-%m-%dT%H:%M:%S"), **fields, "machine": machine_info()}
        append_jsonl(path, [self.row])

    def update(self, **fields) -> None:
        self.row.update(fields, wall_s=time.perf_counter() - self._t0)
        write_jsonl_atomic(self.path, [self.row if r.get("id") == self.row["id"] else r for r in read_jsonl(self.path)])


class NoRecord:
    """The record of a process that writes none (not the primary of a run over several processes)."""

    def update(self, **fields) -> None:
        pass
