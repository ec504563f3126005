"""experiments/gpu_harness/unpack_results.py: what a GPU command brought back, unpacked in the layout the reports
read."""
import gzip
import importlib.util
import io
import os
import tarfile

import pytest

_spec = importlib.util.spec_from_file_location(
    "unpack_results", os.path.join(os.path.dirname(os.path.abspath(__file__)), "unpack_results.py"))
ur = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ur)

METRICS = b'{"episode": 1, "condition": "no_rnf"}\n{"episode": 2, "condition": "no_rnf"}\n'


def _tar(files: dict, mode="w:gz") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as t:
        for name, body in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(body)
            t.addfile(info, io.BytesIO(body))
    return buf.getvalue()


def _results_tgz():
    # as gpu_paper_run.sh packs it: `tar czf results.tgz --exclude=checkpoints .` (a checkpoint here anyway: skipped)
    return _tar({"./sweep.json": b"{}", "./tail3/summary.md": b"# s", "./tail3/no_rnf/metrics.jsonl": METRICS,
                 "./tail3/no_rnf/eval.json": b"{}", "./tail3/no_rnf/checkpoints/200/state": b"x" * 100})


def test_a_concurrent_sessions_job_is_unpacked_without_checkpoints_and_with_gzipped_metrics(tmp_path):
    jobs = _tar({"no_rnf/results.tgz": _results_tgz(), "no_rnf/gap_decomposition_gpu.md": b"# gap",
                 "no_rnf/log": b"log", "other/results.tgz": b"not this one"}, mode="w")
    # split in parts as the session script does (split -b 15m jobs.tar jobs.tar.part_)
    (tmp_path / "jobs.tar.part_aa").write_bytes(jobs[:1000])
    (tmp_path / "jobs.tar.part_ab").write_bytes(jobs[1000:])
    dest = tmp_path / "results" / "no_rnf"
    ur.main([str(tmp_path / "jobs.tar.part_aa"), str(dest), "--job", "no_rnf"])
    got = sorted(os.path.relpath(os.path.join(r, f), dest) for r, _, fs in os.walk(dest) for f in fs)
    assert got == ["gap_decomposition_gpu.md", "sweep.json", "tail3/no_rnf/eval.json",
                   "tail3/no_rnf/metrics.jsonl.gz", "tail3/summary.md"]
    assert gzip.decompress((dest / "tail3" / "no_rnf" / "metrics.jsonl.gz").read_bytes()) == METRICS
    with pytest.raises(SystemExit) as e:  # an existing destination is refused (argparse: exit code 2)
        ur.main([str(tmp_path / "jobs.tar.part_aa"), str(dest), "--job", "no_rnf"])
    assert e.value.code == 2
    ur.main([str(tmp_path / "jobs.tar.part_aa"), str(dest), "--job", "no_rnf", "--force"])
    with pytest.raises(SystemExit, match="no job 'nope'"):
        ur.main([str(tmp_path / "jobs.tar.part_aa"), str(tmp_path / "x"), "--job", "nope"])
    with pytest.raises(SystemExit, match="needs --job"):
        ur.main([str(tmp_path / "jobs.tar.part_aa"), str(tmp_path / "y")])


def test_a_results_tgz_alone(tmp_path):
    src = tmp_path / "results.tgz"
    src.write_bytes(_results_tgz())
    ur.main([str(src), str(tmp_path / "run")])
    assert (tmp_path / "run" / "tail3" / "no_rnf" / "metrics.jsonl.gz").exists()
    assert not (tmp_path / "run" / "tail3" / "no_rnf" / "checkpoints").exists()
