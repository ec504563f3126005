"""experiments/concurrency/bench_concurrent.py: the --configs specs (splits of Tail3's 36 agents) parse or are
refused."""
import argparse
import importlib.util
import os

import pytest

_spec = importlib.util.spec_from_file_location(
    "bench_concurrent", os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench_concurrent.py"))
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


@pytest.mark.parametrize("with_base", [True, False])
def test_the_table_names_its_baseline_only_when_there_is_one(with_base):
    """The results table builds (its header once called a string: a TypeError after the whole benchmark had run),
    with the ratio column against the one-process row when there is one."""
    row = dict(procs=1, agents_per_proc=36, mps=False, collect_s=3.5, policy_s=2.5, env_s=1.0, learn_s=1.1,
               span_s=10.0, agent_episodes_per_s=7.8, run_200_estimate_s=1200.0)
    rows = [dict(row, throughput_vs_1_proc=1.0)] if with_base else [row]
    info = dict(device="Card", task="tail3", precision="highest", candidates=1024, steps=500, fill=2000, repeats=2)
    md = bc.markdown(rows, info, rows[0] if with_base else None)
    header = next(line for line in md if line.startswith("| processes"))
    assert ("vs 1 × 36 |" in header) == with_base and ("vs one process |" in header) != with_base
    assert header.count("|") == md[md.index(header) + 1].count("|") == md[-1].count("|") == 11
    assert md[-1].endswith("| 20.0 min |") and (("| 1.00× |" in md[-1]) == with_base)
