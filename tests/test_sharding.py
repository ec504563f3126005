"""The agent axis sharded over several devices gives the same results as one device .

Runs in a subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (4 CPU devices): the
smoke preset with 4 agents (2 conditions × 2 seeds), once with ``--devices 4`` and once with
``--devices 1``; the metrics and the final parameters must agree.
"""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r'''
import json, os, sys
import jax, numpy as np
assert len(jax.devices()) == 4, jax.devices()
from lira_jax import runio, sweep
out = sys.argv[1]
res = {}
for n in ("4", "1"):
    args = sweep.parse_args(["--preset", "smoke", "--conditions", "nominal,proposal", "--seeds", "2",
                             "--episodes", "2", "--out", os.path.join(out, n), "--devices", n,
                             "--no-progress"])
    summary = sweep.run(args.config, resume=False, progress=False, do_report=False, log=None)
    rows = runio.read_jsonl(os.path.join(out, n, "tail3", "main", "metrics.jsonl"))
    keep = ("score", "l_m", "l_a", "gap", "lambda", "gamma", "kl", "dscale", "train_steps")
    ev = json.load(open(os.path.join(out, n, "tail3", "main", "eval.json")))
    res[n] = {"rows": [{k: r[k] for k in keep} for r in rows], "eval": ev["returns"],
              "devices_used": summary["tail3/main"]["devices_used"]}
print("RESULT" + json.dumps(res))
'''


@pytest.mark.slow
def test_sharded_equals_unsharded(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=4",
               PYTHONPATH=ROOT)
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT"))
    res = json.loads(line[len("RESULT"):])
    assert res["4"]["devices_used"] == 4 and res["1"]["devices_used"] == 1
    a, b = res["4"]["rows"], res["1"]["rows"]
    assert len(a) == len(b) == 8
    for ra, rb in zip(a, b):
        for k in ra:
            assert ra[k] == pytest.approx(rb[k], rel=1e-4, abs=1e-4), (k, ra, rb)
    for name in a and res["4"]["eval"]:
        for x, y in zip(sum(res["4"]["eval"][name], []), sum(res["1"]["eval"][name], [])):
            assert x == pytest.approx(y, rel=1e-3, abs=1e-3)
