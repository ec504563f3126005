"""Run files (lira_jax.runio): atomic writes, JSONL that survives a kill, the host's record."""
import json
import os

import pytest


def test_machine_info_names_the_xla_runtime_options(monkeypatch):
    """XLA_FLAGS (e.g. CUDA-graph options) changes a wall time, not a result: the record of a run names them."""
    from lira_jax import runio

    for flags in ("--xla_gpu_graph_min_graph_size=1", None):
        runio._machine_info.cache_clear()
        if flags is None:
            monkeypatch.delenv("XLA_FLAGS", raising=False)
        else:
            monkeypatch.setenv("XLA_FLAGS", flags)
        info = runio.machine_info()
        assert info.get("xla_flags") == flags and info["jax"]
    runio._machine_info.cache_clear()


