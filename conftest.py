"""Test configuration (tests/ and experiments/): CPU-only JAX, float32 by default, small compiles.

One persistent JAX compilation cache for the whole session (the xdist workers and the tests' subprocesses
inherit it through the environment): many tests compile the same programs (the smoke preset's episode, training
and evaluation steps), which is most of a small CPU sweep's time. Every test still runs all of its steps; only XLA's
compile of a program already compiled in this session is skipped. The cache starts empty on every run (a fresh temporary
directory, removed at the end); set ``JAX_COMPILATION_CACHE_DIR`` yourself to keep one between runs.
"""
import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the controller (or a run without xdist) makes it
    _cache = tempfile.mkdtemp(prefix="lira_jax_tests_jaxcache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


# --------------------------------------------------------------------------------------------------
# A smoke sweep shared by the tests of the loop, the sweep and the lab scripts that reopen a run
# --------------------------------------------------------------------------------------------------
import pytest  # noqa: E402

ROOT = os.path.dirname(os.path.abspath(__file__))
SMOKE_EPISODES = 3
SMOKE_ARGS = ["--preset", "smoke", "--conditions", "nominal,proposal", "--no-progress"]


def smoke_sweep(out, *extra, episodes=SMOKE_EPISODES, report=False):
    """``python -m lira_jax.sweep`` on the smoke preset (nominal + proposal, one seed each) in-process."""
    from lira_jax import sweep

    args = sweep.parse_args(SMOKE_ARGS + ["--out", str(out), "--episodes", str(episodes), *extra])
    return sweep.run(args.config, resume=args.resume, progress=False, do_eval=not args.no_eval, do_report=report,
                     log=None)


@pytest.fixture(scope="session")
def reference_run(tmp_path_factory):
    """An uninterrupted smoke run with its test and report: ``(out, summary)``."""
    out = tmp_path_factory.mktemp("ref")
    return out, smoke_sweep(out, report=True)
