"""scripts/bench_concurrent.py: the --configs specs (issue 5's splits of Tail3's 36 agents) parse or are refused."""
import argparse
import importlib.util
import os

import pytest

_spec = importlib.util.spec_from_file_location(
    "bench_concurrent", os.path.join(os.path.dirname(__file__), "..", "scripts", "bench_concurrent.py"))
bc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bc)


@pytest.mark.parametrize("text, want", [("1x36", (1, 36)), ("2x18", (2, 18)), ("3×12", (3, 12)), ("2X18", (2, 18))])
def test_a_config_is_processes_by_agents(text, want):
    assert bc.parse_config(text, argparse.ArgumentParser()) == want


@pytest.mark.parametrize("text", ["2x", "0x12", "2x0", "2x18x1", "a", "²x3", "-1x3", ""])
def test_a_bad_config_is_a_usage_error(text, capsys):
    with pytest.raises(SystemExit) as e:
        bc.parse_config(text, argparse.ArgumentParser(prog="bench_concurrent.py"))
    assert e.value.code == 2 and "PROCESSESxAGENTS" in capsys.readouterr().err
