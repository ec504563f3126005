"""Put what a GPU command brought back into the repository: the small files of a run, in the layout the reports read.

    python experiments/gpu_harness/unpack_results.py SOURCE DEST [--job NAME] [--force]

SOURCE is what came back through ``$OUT``: a ``results.tgz`` of ``experiments/gpu_harness/gpu_paper_run.sh`` (also
through ``gpu_paper_session.sh``), or a job directory of ``experiments/concurrency/gpu_concurrent_session.sh``'s
``jobs.tar`` (``NAME/``, with ``results.tgz`` and perhaps ``gap_decomposition_gpu.{json,md}``), or that ``jobs.tar``
(or its first part, ``jobs.tar.part_aa``: the parts beside it are joined) with ``--job NAME``. DEST becomes the run's
directory in the repository, e.g. ``results/tail3_ablations/no_rnf``: ``sweep.json``, ``<task>/summary.md`` and figures, and per group
``metrics.jsonl.gz`` (gzipped, as the committed runs are), ``eval*.json`` and ``invocations.jsonl``. Checkpoints and
evaluation-only copies are never unpacked (too large for the repository). The gap decomposition, where there is one,
goes beside ``sweep.json``. An existing DEST is refused unless ``--force`` (then files are replaced and none deleted,
except a plain ``metrics.jsonl`` where the gzipped one is written: the readers take the plain file first).
Afterwards run ``python -m lira_jax.report DEST/<task>`` to redraw the figures and ``scripts/reproduction_report.py``.
"""
from __future__ import annotations

import argparse
import glob
import gzip
import io
import os
import sys
import tarfile

SKIP_DIRS = ("checkpoints",)


def _kept(name: str) -> bool:
    """A job's file worth unpacking: its run's tarball and its gap decomposition (not its log or slim copy)."""
    return name == "results.tgz" or name.startswith("gap_decomposition_gpu.")


def _members(tar: tarfile.TarFile):
    """The regular files of a run's tarball worth keeping: none under a checkpoints directory."""
    for m in tar.getmembers():
        parts = os.path.normpath(m.name).split(os.sep)
        if not m.isfile() or any(p in SKIP_DIRS for p in parts) or ".." in parts or os.path.isabs(m.name):
            continue
        yield m, os.path.join(*[p for p in parts if p != "."])


def unpack_tgz(data: bytes, dest: str) -> list[str]:
    """Unpack a run's ``results.tgz`` (bytes) into ``dest``; ``metrics.jsonl`` files are gzipped. The paths written."""
    written = []
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:*") as tar:
        for m, rel in _members(tar):
            body = tar.extractfile(m).read()
            path = os.path.join(dest, rel)
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            if os.path.basename(rel) == "metrics.jsonl":
                path += ".gz"
                body = gzip.compress(body, compresslevel=9, mtime=0)
                stale = path[:-3]
                if os.path.exists(stale):  # runio.read_jsonl reads a plain metrics.jsonl before the .gz beside it
                    os.remove(stale)
            with open(path, "wb") as f:
                f.write(body)
            written.append(path)
    return written


def _job_files(source: str, job: str | None) -> dict[str, bytes]:
    """{file name: bytes} of one job (results.tgz, gap_decomposition_gpu.*), or {"results.tgz": ...} for a tarball."""
    if os.path.isdir(source):
        return {n: open(os.path.join(source, n), "rb").read() for n in os.listdir(source) if _kept(n)}
    if source.endswith((".tgz", ".tar.gz")):
        return {"results.tgz": open(source, "rb").read()}
    if job is None:
        raise SystemExit(f"{source}: a jobs.tar needs --job NAME (which of its jobs to unpack)")
    parts = sorted(glob.glob(source[: -len("aa")] + "*")) if source.endswith(".part_aa") else [source]
    data = b"".join(open(p, "rb").read() for p in parts)
    out = {}
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
        for m in tar.getmembers():
            parts_ = os.path.normpath(m.name).split(os.sep)
            if m.isfile() and len(parts_) == 2 and parts_[0] == job:
                out[parts_[1]] = tar.extractfile(m).read()
    if not out:
        raise SystemExit(f"{source}: no job {job!r} in it")
    return {n: b for n, b in out.items() if _kept(n)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source")
    ap.add_argument("dest")
    ap.add_argument("--job", default=None, help="the job of a jobs.tar to unpack")
    ap.add_argument("--force", action="store_true", help="unpack over an existing DEST")
    args = ap.parse_args(argv)
    if not os.path.exists(args.source):
        ap.error(f"{args.source}: no such file or directory")
    if os.path.exists(args.dest) and not args.force:
        ap.error(f"{args.dest} exists; --force unpacks over it (replacing files, deleting none)")
    files = _job_files(args.source, args.job)
    if "results.tgz" not in files:
        raise SystemExit(f"{args.source}: no results.tgz (the job wrote none: see its log)")
    os.makedirs(args.dest, exist_ok=True)
    written = unpack_tgz(files.pop("results.tgz"), args.dest)
    for name, body in files.items():
        path = os.path.join(args.dest, name)
        with open(path, "wb") as f:
            f.write(body)
        written.append(path)
    if not any(p.endswith("sweep.json") for p in written):
        print(f"warning: {args.source} had no sweep.json; the reports need one", file=sys.stderr)
    for p in sorted(written):
        print(p)


if __name__ == "__main__":
    main()
