"""Test configuration: CPU-only JAX, float32 by default, small compiles.

One persistent JAX compilation cache for the whole session (the xdist workers and the tests' subprocesses
inherit it through the environment): many tests compile the same programs (the smoke preset's episode, training
and evaluation steps), which is most of a small CPU sweep's time (measured before 20a66ad: a 4-agent, 2-episode smoke
sweep took 117 s with an empty cache and 26 s with a warm one). Every test still runs all of its steps; only XLA's compile of
a program already compiled in this session is skipped. The cache starts empty on every run (a fresh temporary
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
