"""``python -m lira_jax.quadruped --robot HOST:PORT [--episodes N] [--out DIR] [--resume] ...``

LiRA's host loop (``lira_jax.quadruped.host``) against a robot that speaks the link protocol
(docs/link_protocol.md), e.g. the simulated one: ``python -m envs.quadruped_sim --port 47211 --mode
realtime``. Exit codes: 0 done, 1 robot/link failure, 2 bad arguments (before anything is compiled or
sent), 130 stopped by Ctrl-C / SIGTERM (after ESTOP; the last complete episode is checkpointed, continue
with ``--resume``).
"""
from __future__ import annotations

import argparse
import ipaddress
import math
import os
import sys

from lira_jax import checks
from lira_jax.quadruped.link import HostLinkConfig  # light (no jax): its defaults are the options' defaults

EXIT_OK, EXIT_LINK, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
PRECISIONS = ("default", "high", "highest")
#: = lira_jax.quadruped.host.CONDITIONS (repeated so that bad arguments fail before jax is imported)
CONDITIONS = ("proposal_state", "nominal")
_LINK = HostLinkConfig()


def _host_port(text: str):
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ValueError(text)
    return host, int(port)


def _is_robot_address(addr) -> bool:
    host, port = addr
    if not 1 <= port <= 65535:
        return False
    try:
        return ipaddress.ip_address(host).version == 4  # the link is UDP over IPv4
    except ValueError:
        return all(part and (part.isalnum() or "-" in part) for part in host.split("."))


_robot = checks.arg("--robot", _host_port, _is_robot_address,
                    "HOST:PORT with an IPv4 address or a host name and a port in 1..65535, e.g. 192.168.1.20:47211")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m lira_jax.quadruped",
                                description="LiRA host loop for a quadruped over the UDP link protocol "
                                            "(docs/quadruped.md, 'Host loop').")
    p.add_argument("--robot", type=_robot, required=True, help="the robot's HOST:PORT (UDP)")
    p.add_argument("--episodes", type=checks.int_arg("--episodes"), default=160,
                   help="episodes in total (paper: 160); a resumed run may raise it (default 160)")
    p.add_argument("--out", default=os.path.join("runs", "quadruped"),
                   help="run directory: metrics.jsonl, checkpoints/, summary.json (default runs/quadruped)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--condition", choices=CONDITIONS, default="proposal_state",
                   help="proposal_state: LiRA with state-dependent lambda (paper); nominal: adversary = prior")
    p.add_argument("--seed", type=checks.int_arg("--seed", 0), default=0)
    p.add_argument("--rho", type=checks.arg("--rho", float, lambda v: math.isfinite(v) and v > 0,
                                            "a finite number > 0"), default=1.5,
                   help="light-robust tolerance rho of eq:light_robust (paper 1.5; docs/deviations.md)")
    p.add_argument("--episode-length", type=checks.int_arg("--episode-length"), default=600,
                   help="control steps per episode at most (paper: 600 = 30 s)")
    p.add_argument("--lockstep", action="store_true",
                   help="no wall-clock deadline: the planner runs all K iterations (robot in lock-step mode)")
    p.add_argument("--candidates", type=checks.int_arg("--candidates"), default=256,
                   help="AccelMPPI candidates per iteration (paper: 256 on the robot; a multiple of 4)")
    p.add_argument("--horizon", type=checks.int_arg("--horizon"), default=12, help="planning horizon H (12)")
    p.add_argument("--iterations", type=checks.int_arg("--iterations"), default=4,
                   help="AccelMPPI iterations per step at most, K (4)")
    p.add_argument("--batch-size", type=checks.int_arg("--batch-size"), default=32,
                   help="replay minibatch size (paper: 32)")
    p.add_argument("--buffer-capacity", type=checks.int_arg("--buffer-capacity"), default=102400,
                   help="replay buffer rows (paper: 102,400; FIFO when full)")
    p.add_argument("--replay-chunk", type=checks.int_arg("--replay-chunk"), default=32,
                   help="minibatches per compiled replay call (speed only)")
    p.add_argument("--planner-reset", choices=("run", "episode"), default="run",
                   help="planner prior N(0, I) once per run and warm-started across episodes (run), or at "
                        "every episode start (episode)")
    p.add_argument("--send-margin-ms", default=4.0,
                   type=checks.arg("--send-margin-ms", float, lambda v: math.isfinite(v) and 0 <= v < 50,
                                   "a number of ms in [0, 50)"),
                   help="ms reserved in each 50 ms period after the MPC for sending the command (4)")
    p.add_argument("--obs-timeout", type=checks.seconds_arg("--obs-timeout"), default=_LINK.obs_timeout_s,
                   help="s without an observation before the host's safe stop (ESTOP) ends the episode "
                        f"({_LINK.obs_timeout_s:g})")
    p.add_argument("--cmd-resend", type=checks.seconds_arg("--cmd-resend"), default=_LINK.cmd_resend_s,
                   help="s between resends of the last command while its observation has not come (loss "
                        f"recovery; below --obs-timeout) ({_LINK.cmd_resend_s:g})")
    p.add_argument("--cmd-stall-steps", type=checks.int_arg("--cmd-stall-steps", 0), default=_LINK.cmd_stall_steps,
                   help="observations in a row that report no newer command as applied before the host's safe stop "
                        f"and a new handshake (0: off) ({_LINK.cmd_stall_steps})")
    p.add_argument("--obs-stats", default=None,
                   help='JSON {"obs_mean": [84], "obs_std": [84]}: fixed q-VAE input statistics (default none)')
    p.add_argument("--no-explore", action="store_true", help="no exploration noise")
    p.add_argument("--no-learn", action="store_true", help="collect only (no learning phase)")
    p.add_argument("--no-terminate-on-clip", action="store_true",
                   help="run on when the clip of r1 or r2 activates (episodes end at --episode-length, a fall or a "
                        "safe stop; e.g. to measure the link)")
    p.add_argument("--checkpoint-every", type=checks.int_arg("--checkpoint-every"), default=1,
                   help="checkpoint after every N episodes (1), and always at the end and on Ctrl-C")
    p.add_argument("--snapshot-every", type=checks.int_arg("--snapshot-every", 0), default=0,
                   help="save the parameters every N episodes (and before learning) under snapshots/ (0: off)")
    p.add_argument("--matmul-precision", choices=PRECISIONS, default="highest")
    p.add_argument("--quiet", action="store_true", help="no per-episode lines")
    return p


def _existing_checkpoint(out: str):
    d = os.path.join(out, "checkpoints")
    if not os.path.isdir(d):
        return None
    steps = [int(n) for n in os.listdir(d) if n.isdigit()]
    return max(steps) if steps else None


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits 2 on bad arguments (0 for --help)
        return int(e.code or 0)

    def usage(msg: str) -> int:
        parser.print_usage(sys.stderr)
        print(f"{parser.prog}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE

    from lira_jax.quadruped import host as H

    shift = scale = ()
    if args.obs_stats is not None:
        try:
            shift, scale = H.load_obs_statistics(args.obs_stats)
        except ValueError as err:
            return usage(f"--obs-stats: {err}")
    try:
        cfg = H.HostConfig(episodes=args.episodes, episode_length=args.episode_length, condition=args.condition,
                           rho=args.rho, seed=args.seed, lockstep=args.lockstep, num_candidates=args.candidates,
                           horizon=args.horizon, iterations=args.iterations, batch_size=args.batch_size,
                           buffer_capacity=args.buffer_capacity, replay_chunk=args.replay_chunk,
                           planner_reset=args.planner_reset,
                           send_margin_s=args.send_margin_ms / 1e3, explore=not args.no_explore,
                           learn=not args.no_learn, terminate_on_clip=not args.no_terminate_on_clip,
                           obs_shift=shift, obs_scale=scale, checkpoint_every=args.checkpoint_every,
                           snapshot_every=args.snapshot_every)
        link_config = {"obs_timeout_s": args.obs_timeout, "cmd_resend_s": args.cmd_resend,
                       "cmd_stall_steps": args.cmd_stall_steps or None}
        HostLinkConfig(**link_config)  # e.g. --cmd-resend not below --obs-timeout: refused before any compile
    except ValueError as err:
        return usage(str(err))
    latest = _existing_checkpoint(args.out)
    if latest is not None and not args.resume:
        return usage(f"{args.out} already holds a checkpoint (episode {latest}); pass --resume to continue it, "
                     "or choose another --out")
    if latest is not None:
        from lira_jax.checkpoint import ConfigMismatchError, RunCheckpointer

        ck_config, ck_defaults = H.checkpoint_record(cfg)
        ck = RunCheckpointer(os.path.join(args.out, "checkpoints"), ck_config, defaults=ck_defaults)
        try:
            ck.check_config(latest)
        except ConfigMismatchError as err:
            return usage(str(err))
        finally:
            ck.close()

    import jax

    jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    from lira_jax.quadruped import link as L

    log = (lambda line: None) if args.quiet else (lambda line: print(line, flush=True))
    loop = H.HostLoop(cfg, log=log)
    try:
        summary = loop.run(args.robot, args.out, resume=args.resume, link_config=link_config)
    except H.Interrupted as err:
        print(f"{parser.prog}: {err}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        print(f"{parser.prog}: aborted; the last complete episode is checkpointed", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (L.LinkError, OSError) as err:
        print(f"{parser.prog}: link error: {err}", file=sys.stderr)
        return EXIT_LINK
    print(f"done: {summary['episodes']} episodes, {summary['steps']} steps, "
          f"{summary['deadline_misses']} deadline misses; results in {args.out}", flush=True)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
