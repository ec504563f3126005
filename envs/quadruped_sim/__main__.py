"""``python -m envs.quadruped_sim --port P [--mode realtime|lockstep] [--seed S]``: serve the simulated robot.

Binds 127.0.0.1 unless ``--host`` says otherwise; runs until Ctrl-C (or ``--duration``), then prints its
statistics as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def main(argv=None) -> int:
    from .model import MODES, QuadrupedConfig

    p = argparse.ArgumentParser(prog="python -m envs.quadruped_sim", description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, default=None, help="UDP port (default: the protocol's default port)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; 0.0.0.0 = all)")
    p.add_argument("--mode", choices=MODES, default="realtime")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--sensor-noise", type=float, default=0.0, help="x nominal sensor noise (default 0)")
    p.add_argument("--restart-after-steps", type=int, default=None,
                   help="simulate one robot reboot after this many control steps (fault tests)")
    p.add_argument("--allow-host", action="append", default=None, help="IPv4 allowed to connect (repeatable)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    try:
        config = QuadrupedConfig(sensor_noise_scale=a.sensor_noise)
        from .server import serve

        # explicit handlers: a process started in the background inherits SIGINT ignored (no KeyboardInterrupt)
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        stats = serve(a.port, host=a.host, mode=a.mode, seed=a.seed, config=config, duration_s=a.duration, stop=stop,
                      restart_after_steps=a.restart_after_steps, allowed_hosts=a.allow_host,
                      log=None if a.quiet else (lambda line: print(line, flush=True)))
    except (ValueError, ImportError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(stats, sort_keys=True), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
