"""The benchmarks, one entry point: ``python scripts/bench.py NAME [options]`` (``NAME --help`` for each).

    train_step  LiRA's train step, 1 agent and many vmapped agents (steps/s)
    replay      one replay epoch of the training loop (the learning phase of an episode)
    mpc         one AccelMPPI control step (latency, p99; real-time headroom)
    policy      one control step of the training policy as the host driver calls it
    env         the worm's physics: native MuJoCo and MJX, steps/s and per-step latency
    episode     one training episode (collection + learning), 1 agent vs many

Each writes a JSON record and a Markdown table beside it (default ``results/bench/NAME_<platform>.json``) and
names the device, the JAX version and the matmul precision it ran with.
"""
import os
import runpy
import sys

HERE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "benchmarks")
NAMES = ("train_step", "replay", "mpc", "policy", "env", "episode")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        raise SystemExit(0 if argv else 2)
    name, rest = argv[0], argv[1:]
    if name not in NAMES:
        print(f"scripts/bench.py: unknown benchmark {name!r}; allowed: {', '.join(NAMES)}", file=sys.stderr)
        raise SystemExit(2)
    sys.argv = [f"scripts/bench.py {name}"] + rest
    runpy.run_path(os.path.join(HERE, f"{name}.py"), run_name="__main__")


if __name__ == "__main__":
    main()
