"""Runs that cannot lie: the sweep under faults, on the smoke preset (loopback only, bounded in time).

Every resumed run must equal the uninterrupted reference run (the shared ``reference_run``: 3 episodes, bitwise on
the CPU); a damaged checkpoint is named, set aside and replaced by the one before it; a refused command changes
no file.
"""
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, SMOKE_ARGS, SMOKE_EPISODES, smoke_sweep
from test_train import _final_params, _rows

CKPT = os.path.join("tail3", "main", "checkpoints")


def _cli(out, *extra, episodes=SMOKE_EPISODES):
    return [sys.executable, "-m", "lira_jax.sweep", *SMOKE_ARGS, "--out", str(out), "--episodes", str(episodes),
            *extra]


def _env():
    return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)  # with the session's compilation cache


def _equal_to_reference(out, ref_out):
    assert _rows(out) == _rows(ref_out)
    s1, p1 = _final_params(ref_out)
    s2, p2 = _final_params(out)
    assert s1 == s2 == SMOKE_EPISODES and len(p1) == len(p2)
    for a, b in zip(p1, p2):
        np.testing.assert_array_equal(a, b)


def _tree_hashes(root):
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def _largest_file(folder):
    files = [os.path.join(d, f) for d, _, fs in os.walk(folder) for f in fs]
    return max(files, key=os.path.getsize)


def _kill_when(out, ready, *extra, timeout=600):
    """Start the CLI, SIGKILL it once ``ready(out)`` holds; returns nothing (the folder is what is left)."""
    proc = subprocess.Popen(_cli(out, "--no-eval", *extra), env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None and not ready(out):
        time.sleep(0.01)
    assert proc.poll() is None, "the sweep ended before it could be killed: " + proc.stderr.read().decode()[-2000:]
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def _metrics_lines(out):
    path = os.path.join(out, "tail3", "main", "metrics.jsonl")
    return sum(1 for _ in open(path)) if os.path.exists(path) else 0


def _writing_a_checkpoint(out):
    ck = os.path.join(out, CKPT)
    return os.path.isdir(ck) and any("tmp" in n for n in os.listdir(ck))


@pytest.mark.slow
@pytest.mark.parametrize("moment", ["mid_episode", "mid_checkpoint_write"])
def test_kill_9_then_resume_equals_the_uninterrupted_run(reference_run, tmp_path, moment):
    ref_out, _ = reference_run
    out = tmp_path / moment
    if moment == "mid_episode":  # during episode 2 (the first episode's rows are written)
        _kill_when(out, lambda o: _metrics_lines(o) >= 2)
    else:  # while orbax writes a checkpoint into its temporary folder
        _kill_when(out, _writing_a_checkpoint)
    for line in open(os.path.join(out, "tail3", "main", "metrics.jsonl")):
        json.loads(line)  # no torn line
    inv = [json.loads(line) for line in open(os.path.join(out, "tail3", "main", "invocations.jsonl"))]
    assert len(inv) == 1 and inv[0]["status"] == "running"  # written at the start, so the killed command counts
    smoke_sweep(out, "--resume", "--no-eval")
    _equal_to_reference(out, ref_out)
    assert not any("tmp" in n for n in os.listdir(os.path.join(out, CKPT)))  # no half-written checkpoint left


def test_kill_9_during_the_test_then_resume_tests_again(reference_run, tmp_path):
    ref_out, _ = reference_run
    out = tmp_path / "mid_test"
    shutil.copytree(ref_out, out)
    os.remove(os.path.join(out, "tail3", "main", "eval.json"))
    proc = subprocess.Popen(_cli(out, "--resume"), env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    inv = os.path.join(out, "tail3", "main", "invocations.jsonl")
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None and sum(1 for _ in open(inv)) < 2:
        time.sleep(0.01)
    time.sleep(1.0)  # into the test episodes
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    smoke_sweep(out, "--resume")
    with open(os.path.join(out, "tail3", "main", "eval.json")) as f, \
            open(os.path.join(ref_out, "tail3", "main", "eval.json")) as g:
        assert json.load(f)["returns"] == json.load(g)["returns"]


@pytest.mark.parametrize("damage", ["flip_state_byte", "flip_buffers_bit", "truncate_latest", "edit_history"])
def test_a_damaged_latest_checkpoint_is_named_set_aside_and_the_previous_one_resumes(reference_run, tmp_path,
                                                                                  capfd, damage):
    """The checkpoint of episode 3 is damaged; --resume names it, sets it aside, resumes from episode 2 and retrains
    episode 3 to the uninterrupted run's numbers. No traceback, one line per set-aside checkpoint."""
    ref_out, _ = reference_run
    out = tmp_path / damage
    shutil.copytree(ref_out, out)
    step = os.path.join(out, CKPT, str(SMOKE_EPISODES))
    if damage == "flip_state_byte":
        path = _largest_file(os.path.join(step, "state"))
        data = bytearray(open(path, "rb").read())
        data[len(data) // 2:len(data) // 2 + 8] = bytes(b ^ 0xFF for b in data[len(data) // 2:len(data) // 2 + 8])
        open(path, "wb").write(bytes(data))
    elif damage == "flip_buffers_bit":
        path = _largest_file(os.path.join(step, "buffers"))
        data = bytearray(open(path, "rb").read())
        data[len(data) // 3] ^= 0x01
        open(path, "wb").write(bytes(data))
    elif damage == "truncate_latest":
        path = _largest_file(os.path.join(step, "state"))
        with open(path, "r+b") as f:
            f.truncate(os.path.getsize(path) // 2)
        os.remove(os.path.join(step, "buffers", "manifest.ocdbt"))
    else:  # the metadata's history edited: the metrics a resume would copy
        path = os.path.join(step, "meta", "metadata")
        meta = json.load(open(path))
        meta["history"][0]["score"] = 1e6
        json.dump(meta, open(path, "w"))
    capfd.readouterr()
    smoke_sweep(out, "--resume", "--no-eval")
    err = capfd.readouterr().err
    assert f"checkpoint {SMOKE_EPISODES} in" in err and "set aside" in err and "trying the previous one" in err
    assert "Traceback" not in err and "Event loop is closed" not in err
    assert len([line for line in err.splitlines() if "set aside" in line]) == 1
    assert os.listdir(os.path.join(out, "tail3", "main", "rejected_checkpoints"))
    _equal_to_reference(out, ref_out)


def test_no_checkpoint_that_verifies_is_one_clear_refusal(reference_run, tmp_path, capfd):
    from lira_jax import sweep

    ref_out, _ = reference_run
    out = tmp_path / "all_damaged"
    shutil.copytree(ref_out, out)
    for ep in os.listdir(os.path.join(out, CKPT)):
        path = _largest_file(os.path.join(out, CKPT, ep, "state"))
        with open(path, "ab") as f:
            f.write(b"x")
    capfd.readouterr()
    with pytest.raises(SystemExit) as e:
        sweep.main(SMOKE_ARGS + ["--out", str(out), "--episodes", str(SMOKE_EPISODES), "--resume", "--no-eval"])
    assert e.value.code == 2
    err = capfd.readouterr().err
    assert "no checkpoint verifies" in err and "new --out directory" in err and "Traceback" not in err


def test_a_second_sweep_on_the_same_folder_is_refused_while_the_first_runs(reference_run, tmp_path):
    ref_out, _ = reference_run
    out = tmp_path / "locked"
    shutil.copytree(ref_out, out)
    first = subprocess.Popen(_cli(out, "--resume", "--no-eval", episodes=SMOKE_EPISODES + 2), env=_env(), cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lock = os.path.join(out, ".lock")
    deadline = time.time() + 600
    while time.time() < deadline and first.poll() is None and f"PID {first.pid} " not in open(lock).read():
        time.sleep(0.05)
    second = subprocess.run(_cli(out, "--resume", "--no-eval", episodes=SMOKE_EPISODES + 2), env=_env(), cwd=ROOT,
                            capture_output=True, text=True, timeout=600)
    assert first.wait(timeout=600) == 0, first.stderr.read()[-2000:]
    assert second.returncode == 2 and f"is in use by PID {first.pid}" in second.stderr, second.stderr[-2000:]
    rows = _rows(out)
    assert [r["episode"] for r in rows] == sorted(r["episode"] for r in rows)  # no episode written twice
    assert len(rows) == 2 * (SMOKE_EPISODES + 2)
    # a stale lock (its holder was killed) does not block: the kernel released it with the process
    assert "PID" in open(lock).read()
    smoke_sweep(out, "--resume", "--no-eval", episodes=SMOKE_EPISODES + 2)


def test_sigterm_stops_cleanly_and_the_resume_equals_the_uninterrupted_run(reference_run, tmp_path):
    ref_out, _ = reference_run
    out = tmp_path / "term"
    proc = subprocess.Popen(_cli(out, "--no-eval"), env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None and _metrics_lines(out) < 2:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=600)[1]
    assert proc.returncode == 3, err[-2000:]
    assert "SIGTERM: stopping after this episode's checkpoint" in err and "rerun with --resume" in err
    assert "Traceback" not in err
    inv = [json.loads(line) for line in open(os.path.join(out, "tail3", "main", "invocations.jsonl"))]
    assert [r["status"] for r in inv] == ["stopped"] and inv[0]["wall_s"] > 0
    stopped_at = max(r["episode"] for r in _rows(out))
    assert stopped_at < SMOKE_EPISODES and _final_params(out)[0] == stopped_at
    smoke_sweep(out, "--resume", "--no-eval")
    _equal_to_reference(out, ref_out)


def test_resume_with_fewer_episodes_is_refused_and_changes_no_file(reference_run, tmp_path, capfd):
    from lira_jax import sweep

    ref_out, _ = reference_run
    out = tmp_path / "fewer"
    shutil.copytree(ref_out, out)
    before = _tree_hashes(out)
    capfd.readouterr()
    with pytest.raises(SystemExit) as e:
        sweep.main(SMOKE_ARGS + ["--out", str(out), "--episodes", str(SMOKE_EPISODES - 1), "--resume"])
    assert e.value.code == 2
    err = capfd.readouterr().err
    assert f"holds a run of {SMOKE_EPISODES} episodes" in err and f"--episodes >= {SMOKE_EPISODES}" in err
    assert _tree_hashes(out) == before


def test_a_damaged_eval_json_is_named_and_tested_again(reference_run, tmp_path, capfd):
    from lira_jax import report

    ref_out, _ = reference_run
    out = tmp_path / "eval"
    shutil.copytree(ref_out, out)
    path = os.path.join(out, "tail3", "main", "eval.json")
    good = json.load(open(path))
    with open(path, "w") as f:
        f.write(json.dumps(good)[:200])
    with pytest.raises(ValueError, match="eval.json is damaged"):
        report.write_summary(os.path.join(out, "tail3"))
    capfd.readouterr()
    smoke_sweep(out, "--resume", report=True)
    assert "is damaged" in capfd.readouterr().out
    assert json.load(open(path))["returns"] == good["returns"]


def test_resume_on_an_empty_folder_says_it_starts_a_new_run(tmp_path, capsys):
    from lira_jax import sweep

    out = tmp_path / "empty"
    out.mkdir()
    args = sweep.parse_args(SMOKE_ARGS + ["--out", str(out), "--episodes", "1", "--resume", "--no-eval"])
    sweep.run(args.config, resume=True, progress=False, do_eval=False, do_report=False)
    assert "holds no checkpoint yet, so this starts a new run" in capsys.readouterr().out


def test_checkpoints_never_sealed_mean_no_checkpoint_yet(reference_run, tmp_path, capfd):
    """A kill between orbax's commit and the digest leaves an unsealed checkpoint: it is set aside like a damaged
    one, and when only unsealed ones were there the run starts again from the first episode (no refusal)."""
    from lira_jax.checkpoint import DIGEST_FILE

    ref_out, _ = reference_run
    out = tmp_path / "unsealed"
    shutil.copytree(ref_out, out)
    for ep in os.listdir(os.path.join(out, CKPT)):
        os.remove(os.path.join(out, CKPT, ep, DIGEST_FILE))
    capfd.readouterr()
    smoke_sweep(out, "--resume", "--no-eval")
    err = capfd.readouterr().err
    assert "never sealed" in err and "starting from the first episode" in err
    _equal_to_reference(out, ref_out)
