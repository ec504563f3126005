"""Run a script with the fused Pallas rollout (``kernels.py``) as the planner's returns of every agent it builds.

    python experiments/pallas_rollout/with_kernel.py [--rollout pallas] SCRIPT [ARGS ...]

e.g. the policy step, a training episode and a device trace with the kernel on a GPU::

    python experiments/pallas_rollout/with_kernel.py scripts/benchmarks/policy.py --agents 36 --cases act
    python experiments/pallas_rollout/with_kernel.py scripts/benchmarks/episode.py --agents 36 --collect host
    python experiments/pallas_rollout/with_kernel.py experiments/collect_diagnosis/profile_policy.py --label pallas

Every ``lira_jax.agent.make`` call without ``returns`` gets ``kernels.returns_of(ROLLOUT)``: ``pallas`` (the default,
the Triton kernel, GPU only), ``pallas-interpret`` (the same kernel through the Pallas interpreter: any backend,
slow) or ``xla`` (nothing replaced: the baseline through the same wrapper). SCRIPT then runs as ``__main__`` with
ARGS. What SCRIPT calls the XLA rollout directly (``scripts/benchmarks/policy.py``'s ``plan`` case) stays XLA.
"""
from __future__ import annotations

import argparse
import os
import runpy
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)
import kernels  # noqa: E402


def use_kernel(rollout: str) -> None:
    """Make ``lira_jax.agent.make`` plan with ``kernels.returns_of(rollout)`` wherever its caller passes no
    ``returns``."""
    from lira_jax import agent as agent_lib

    factory = kernels.returns_of(rollout)
    if factory is None:
        return
    make = agent_lib.make

    def make_with_kernel(lira_config, *args, **kw):
        if len(args) < 2 and kw.get("returns") is None:
            kw["returns"] = factory
        return make(lira_config, *args, **kw)

    make_with_kernel.__doc__ = make.__doc__
    agent_lib.make = make_with_kernel


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rollout", default="pallas", choices=kernels.ROLLOUTS)
    ap.add_argument("script", help="a Python script, run as __main__")
    ap.add_argument("args", nargs=argparse.REMAINDER, help="its arguments")
    a = ap.parse_args(argv)
    if not os.path.isfile(a.script):
        ap.error(f"{a.script}: no such file")
    use_kernel(a.rollout)
    print(f"with_kernel: {a.script} with the planner's returns by rollout {a.rollout}", file=sys.stderr, flush=True)
    sys.argv = [a.script] + a.args
    sys.path.insert(0, os.path.dirname(os.path.abspath(a.script)))  # as `python SCRIPT` would
    runpy.run_path(a.script, run_name="__main__")


if __name__ == "__main__":
    main()
