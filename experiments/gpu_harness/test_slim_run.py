"""experiments/gpu_harness/slim_run.py: the command line around lira_jax.checkpoint.slim_run (the copy itself is
tested in tests/test_train.py)."""
import os
import subprocess
import sys
import tarfile

from conftest import SMOKE_EPISODES

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "slim_run.py")


def _slim_run(*args):
    return subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True, text=True)


def test_tar_packs_the_copy_by_its_extension(reference_run, tmp_path):
    ref_out, _ = reference_run
    out = tmp_path / "slim"
    r = _slim_run(ref_out, out, "--tar", tmp_path / "slim.txz")
    assert r.returncode == 0, r.stderr
    assert f"tail3/main: checkpoint of episode {SMOKE_EPISODES}, evaluation-only" in r.stdout
    with tarfile.open(tmp_path / "slim.txz", "r:xz") as t:  # xz, by the name; holds the copy
        assert f"./tail3/main/checkpoints/{SMOKE_EPISODES}/state/_METADATA" in t.getnames()
    ck = out / "tail3" / "main" / "checkpoints" / str(SMOKE_EPISODES)
    assert (ck / "state").is_dir() and not (ck / "buffers").exists()


def test_a_bad_tar_extension_is_a_usage_error(reference_run, tmp_path):
    ref_out, _ = reference_run
    bad = _slim_run(ref_out, tmp_path / "unused", "--tar", tmp_path / "slim.zip")
    assert bad.returncode == 2 and "must end in one of .tgz" in bad.stderr, bad.stderr
    assert not (tmp_path / "unused").exists()  # refused before anything is written
