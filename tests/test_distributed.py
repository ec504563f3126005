"""One sweep across processes (``--distributed``): 2 processes × 2 CPU devices on loopback against 1 process × 4.

Bitwise on the CPU: each device computes the same agents with the same programs either way, and the host steps
each process's own worms; only the metrics' gathering crosses processes. Bounded in time, loopback only.
"""
import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT

ARGS = ["--preset", "smoke", "--conditions", "nominal,proposal", "--seeds", "2", "--episodes", "3", "--no-progress"]
VOLATILE = ("wall_collect_s", "wall_learn_s", "env_steps_per_s", "wall_policy_s", "wall_env_s")
#: a process that loses its peer must stop within this many seconds (the runtime's heartbeat is 20 s)
PEER_LOST_BOUND_S = 90


def _env(devices: int):
    return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT,
                XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cmd(out, *extra):
    return [sys.executable, "-m", "lira_jax.sweep", *ARGS, "--out", str(out), *extra]


def _two(out, *extra, timeout=600):
    """Both processes of a 2-process run: ``[(returncode, stdout + stderr), ...]``."""
    port = _port()
    procs = [subprocess.Popen(_cmd(out, "--distributed", f"127.0.0.1:{port},2,{i}", *extra), env=_env(2), cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=timeout) for p in procs]
    return [(p.returncode, o + e) for p, (o, e) in zip(procs, outs)]


def _rows(out):
    from lira_jax.runio import read_jsonl

    return [{k: v for k, v in r.items() if k not in VOLATILE}
            for r in read_jsonl(os.path.join(out, "tail3", "main", "metrics.jsonl"))]


def _final_state(out, like=None):
    """The last checkpoint's arrays, restored in this process (a multi-process one through ``like``'s layout)."""
    import jax
    import orbax.checkpoint as ocp

    mgr = ocp.CheckpointManager(os.path.join(out, "tail3", "main", "checkpoints"), item_names=("state", "buffers", "meta"))
    if like is None:
        items = {k: ocp.args.StandardRestore() for k in ("state", "buffers")}
    else:
        sh = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        items = {k: ocp.args.StandardRestore(jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype, sharding=sh), like[k]))
            for k in ("state", "buffers")}
    restored = mgr.restore(mgr.latest_step(), args=ocp.args.Composite(**items))
    mgr.close()
    return {k: restored[k] for k in ("state", "buffers")}


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    out = tmp_path_factory.mktemp("one_process")
    r = subprocess.run(_cmd(out), env=_env(4), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


@pytest.mark.slow
def test_two_processes_equal_one_with_as_many_devices(one_process, tmp_path):
    out = tmp_path / "two"
    results = _two(out)
    for code, err in results:
        assert code == 0, err[-3000:]
    assert "2 devices in each of 2 processes; tail3: 2 agents per process" in results[0][1]  # the start block
    assert _rows(out) == _rows(one_process)
    with open(os.path.join(out, "tail3", "main", "eval.json")) as f, \
            open(os.path.join(one_process, "tail3", "main", "eval.json")) as g:
        assert json.load(f)["returns"] == json.load(g)["returns"]
    ref = _final_state(one_process)
    got = _final_state(out, like=ref)
    import jax

    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert os.path.exists(os.path.join(out, "tail3", "summary.md"))  # the primary's report covers every agent
    inv = [json.loads(line) for line in open(os.path.join(out, "tail3", "main", "invocations.jsonl"))]
    assert len(inv) == 1 and inv[0]["processes"] == 2  # one record per command, by the primary


@pytest.mark.slow
def test_a_killed_process_stops_the_other_and_the_resume_equals_the_uninterrupted_run(one_process, tmp_path):
    out = tmp_path / "killed"
    port = _port()
    procs = [subprocess.Popen(_cmd(out, "--no-eval", "--distributed", f"127.0.0.1:{port},2,{i}"), env=_env(2),
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for i in range(2)]
    first = os.path.join(out, "tail3", "main", "checkpoints", "1", "lira_digest.json")  # episode 1, sealed
    deadline = time.time() + 600
    while time.time() < deadline and procs[0].poll() is None and not os.path.exists(first):
        time.sleep(0.02)
    assert procs[0].poll() is None and procs[1].poll() is None, procs[0].stderr.read()[-2000:]
    procs[1].send_signal(signal.SIGKILL)
    killed = time.time()
    procs[1].wait()
    code = procs[0].wait(timeout=PEER_LOST_BOUND_S + 60)
    took = time.time() - killed
    err = procs[0].stderr.read()
    assert code != 0 and took < PEER_LOST_BOUND_S, (code, took)
    assert "another process has probably stopped" in err or "another task died" in err, err[-2000:]
    ck = os.path.join(out, "tail3", "main", "checkpoints")
    sealed = [e for e in os.listdir(ck) if e.isdigit() and os.path.exists(os.path.join(ck, e, "lira_digest.json"))]
    assert sealed  # the last complete checkpoint is intact
    # another layout is refused before anything is written
    before = open(os.path.join(out, "sweep.json")).read()
    r = subprocess.run(_cmd(out, "--no-eval", "--resume"), env=_env(4), cwd=ROOT, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 2 and "written by 2 process(es); this run has 1" in r.stderr, r.stderr[-2000:]
    assert open(os.path.join(out, "sweep.json")).read() == before
    for code, err in _two(out, "--no-eval", "--resume"):
        assert code == 0, err[-3000:]
    assert _rows(out) == [r for r in _rows(one_process)]
    ref = _final_state(one_process)
    import jax

    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(_final_state(out, like=ref))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bad_distributed_arguments_are_refused_before_anything_starts(capsys):
    from lira_jax import distributed, sweep

    for bad in ("127.0.0.1,2,0", "host:12,2,2", "host:12,0,0"):
        with pytest.raises(SystemExit) as e:
            sweep.parse_args(ARGS + ["--distributed", bad])
        assert e.value.code == 2 and "--distributed" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.parse_args(ARGS + ["--distributed", "auto", "--devices", "2"])
    assert "leave --devices at all" in capsys.readouterr().err
    assert distributed.parse("10.0.0.1:1234,4,3") == {"coordinator_address": "10.0.0.1:1234", "num_processes": 4,
                                                      "process_id": 3}
    assert distributed.parse("auto") == {}
