"""Fault-injection UDP proxy for testing the link (``lira_jax.quadruped.link``) on one machine
(docs/link_protocol.md §9).

The proxy sits between a :class:`~lira_jax.quadruped.link.HostLink` and a robot (a
:class:`~lira_jax.quadruped.link.RobotLink`, e.g. ``envs.quadruped_sim``)::

    HostLink  --->  proxy.address  [FaultProxy thread]  proxy.robot_side_address  --->  robot
              <---                                                                <---

and forwards every datagram in a background thread after applying seeded random faults: loss, delay
spikes, duplicates, reordering, garbage datagrams (random bytes, truncations, bit flips, oversized, bad
magic/version/type/length/payload/CRC, NaN payloads — all sent from the proxy's legitimate addresses, so
they reach the decoders), copies re-framed with a wrong session token, a *foreign sender* (a third socket
spraying copies of genuine packets, with their real or a wrong token, at both ends from an address neither
end has configured), one-way command loss (``cmd_loss``: the robot keeps observing but gets no CMD), and a
simulated robot restart (the ``on_restart`` callback, called once, e.g. to make the simulated robot call
``RobotLink.restart()`` mid-episode so that its session token changes).

Safety: loopback only. Every socket binds 127.0.0.1, the robot address must be 127.0.0.1, and every send
is checked to go to 127.0.0.1. The thread stops by itself after ``max_duration_s`` or ``max_packets``.
Decisions come from ``random.Random(seed)`` in arrival order (the thread timing of a run still varies).

    cfg = FaultConfig(seed=0, loss=0.2, delay_spike_prob=0.05, duplicate_prob=0.05, reorder_prob=0.05,
                      garbage_prob=0.05, wrong_token_prob=0.03, foreign_prob=0.05)
    with FaultProxy(robot.address, cfg, on_restart=robot_restart_event.set) as proxy:
        host = HostLink(proxy.address, bind=("127.0.0.1", 0))
        ...
    print(proxy.stats)

As a process (``main``): ``python -m lira_jax.quadruped.faults --robot 127.0.0.1:47211 --port 47300 --loss 0.2``,
then point the host at 127.0.0.1:47300.
"""
from __future__ import annotations

import heapq
import math
import random
import selectors
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Tuple

from lira_jax import checks
from lira_jax.quadruped.link.codec import (CRC_SIZE, HEADER, HEADER_SIZE, MAX_DATAGRAM, PROTOCOL_VERSION, MsgType,
                                           pack_frame)

LOOPBACK = "127.0.0.1"

#: Kinds of garbage datagrams (and the decode error each is built to provoke).
GARBAGE_KINDS = ("random", "truncated", "bit_flip", "oversized", "bad_magic", "bad_version", "unknown_type",
                 "bad_length", "bad_payload", "non_finite", "bad_checksum")


@dataclass(frozen=True)
class FaultConfig:
    """Fault probabilities (per forwarded datagram, both directions) and the proxy's bounds.

    ``ensure_each_by``: from that many datagrams (both directions) on, a fault whose probability is > 0 and
    that has not happened yet is forced; its own draw is still made, so a run stays reproducible in arrival
    order. None: faults are purely random, and a short run may see none of a rare one.
    """

    seed: int = 0
    loss: float = 0.0
    cmd_loss: float = 0.0  # drop a host->robot CMD (on top of loss; 1.0: a robot that observes but gets no command)
    delay_spike_prob: float = 0.0
    delay_spike_s: Tuple[float, float] = (0.05, 0.3)
    duplicate_prob: float = 0.0
    duplicate_delay_s: Tuple[float, float] = (0.0, 0.02)
    reorder_prob: float = 0.0  # hold the datagram for reorder_hold_s so that later ones overtake it
    reorder_hold_s: float = 0.03
    garbage_prob: float = 0.0  # inject one garbage datagram (GARBAGE_KINDS) towards the same receiver
    wrong_token_prob: float = 0.0  # inject a copy re-framed with a wrong session token (valid CRC)
    foreign_prob: float = 0.0  # the foreign socket sends a copy (real or wrong token) to the same receiver
    restart_after_s: Optional[float] = None  # call on_restart once, this long after start ...
    restart_after_packets: Optional[int] = None  # ... or after this many host->robot datagrams
    max_packets: int = 100_000  # datagrams received + injected; the thread stops after that
    max_duration_s: float = 120.0
    ensure_each_by: Optional[int] = None  # force every enabled fault once by this many datagrams (None: off)

    def __post_init__(self):
        need = checks.fields(self)
        for name in ("loss", "cmd_loss", "delay_spike_prob", "duplicate_prob", "reorder_prob", "garbage_prob",
                     "wrong_token_prob", "foreign_prob"):
            need(checks.is_real(getattr(self, name), 0.0, 1.0), name, "a probability in [0, 1]")
        for name in ("delay_spike_s", "duplicate_delay_s"):
            v = getattr(self, name)
            need(isinstance(v, tuple) and len(v) == 2 and all(checks.is_real(x) for x in v)
                 and 0.0 <= v[0] <= v[1] <= 10.0, name, "a (low, high) tuple with 0 <= low <= high <= 10 (s)")
        need(checks.is_real(self.reorder_hold_s, hi=10.0) and self.reorder_hold_s > 0, "reorder_hold_s",
             "a number in (0, 10] (s)")
        need(self.restart_after_s is None or checks.is_real(self.restart_after_s, 0.0, finite=False),
             "restart_after_s", "None or a number >= 0 (s)")
        need(self.restart_after_packets is None or checks.is_int(self.restart_after_packets, 0),
             "restart_after_packets", "None or an integer >= 0")
        need(checks.is_int(self.max_packets, 1), "max_packets", "an integer >= 1")
        need(checks.is_real(self.max_duration_s, hi=3600.0) and self.max_duration_s > 0, "max_duration_s",
             "a number in (0, 3600] (s)")
        need(self.ensure_each_by is None or checks.is_int(self.ensure_each_by, 1), "ensure_each_by",
             "None or an integer >= 1 (datagrams)")


_STATS = ("from_host", "from_robot", "forwarded_to_robot", "forwarded_to_host", "dropped", "cmds_dropped", "delayed",
          "held",
          "reordered", "duplicated", "garbage", "wrong_token", "foreign", "restarts", "ignored", "foreign_replies",
          "send_errors") + tuple(f"garbage_{k}" for k in GARBAGE_KINDS)


def _require_loopback(addr: Tuple[str, int], what: str) -> Tuple[str, int]:
    host, port = addr
    infos = socket.getaddrinfo(host, int(port), socket.AF_INET, socket.SOCK_DGRAM)
    ip = infos[0][4][0] if infos else None
    if ip != LOOPBACK:
        raise ValueError(f"FaultProxy works on loopback only: {what} {addr!r} resolves to {ip!r}, not {LOOPBACK}")
    return ip, int(port)


def _loopback_socket(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((LOOPBACK, port))
        s.setblocking(False)
    except BaseException:
        s.close()
        raise
    return s


class FaultProxy:
    """A lossy, misbehaving UDP path between a host and a robot on 127.0.0.1 (see the module docstring)."""

    def __init__(self, robot_addr: Tuple[str, int], config: Optional[FaultConfig] = None, *,
                 on_restart: Optional[Callable[[], None]] = None, port: int = 0) -> None:
        self.config = config if config is not None else FaultConfig()
        self.robot_addr = _require_loopback(robot_addr, "robot address")
        self._on_restart = on_restart
        self._rng = random.Random(self.config.seed)
        checks.require(checks.is_int(port, 0, 65535), "FaultProxy", "port", port, "an integer in [0, 65535] (0: any)")
        self._host_sock = _loopback_socket(port)  # the host sends here (its "robot address")
        self._robot_sock = _loopback_socket()  # the robot sees the host at this address
        self._foreign_sock = _loopback_socket()  # an address nobody configured
        self._host_addr: Optional[Tuple[str, int]] = None
        self._stats: Dict[str, int] = {k: 0 for k in _STATS}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._heap: list = []
        self._tiebreak = 0
        self._arrivals = {"to_robot": 0, "to_host": 0}
        self._released = {"to_robot": -1, "to_host": -1}
        self._restarted = False
        self.error: Optional[BaseException] = None
        self.stop_reason: Optional[str] = None

    # ---- public ---------------------------------------------------------------------------------------

    @property
    def address(self) -> Tuple[str, int]:
        """Where the host must send (give it to HostLink as the robot address)."""
        return self._host_sock.getsockname()

    @property
    def robot_side_address(self) -> Tuple[str, int]:
        """The address the robot sees the host's packets come from."""
        return self._robot_sock.getsockname()

    @property
    def foreign_address(self) -> Tuple[str, int]:
        return self._foreign_sock.getsockname()

    @property
    def stats(self) -> Dict[str, int]:
        """Copy of what the proxy did (counts per fault; ``reordered`` counts datagrams actually overtaken)."""
        with self._lock:
            return dict(self._stats)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> "FaultProxy":
        if self._thread is not None:
            raise RuntimeError("FaultProxy already started")
        self._thread = threading.Thread(target=self._run, name="lira-fault-proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread (if running), close the sockets. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        for s in (self._host_sock, self._robot_sock, self._foreign_sock):
            s.close()

    def __enter__(self) -> "FaultProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- thread ---------------------------------------------------------------------------------------

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._stats[key] += n

    def _run(self) -> None:
        cfg = self.config
        sel = selectors.DefaultSelector()
        try:
            for s in (self._host_sock, self._robot_sock, self._foreign_sock):
                sel.register(s, selectors.EVENT_READ)
            start = time.monotonic()
            end = start + cfg.max_duration_s
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= end:
                    self.stop_reason = "max_duration_s"
                    break
                if self._total() >= cfg.max_packets:
                    self.stop_reason = "max_packets"
                    break
                if not self._restarted and self._on_restart is not None and (
                        (cfg.restart_after_s is not None and now - start >= cfg.restart_after_s)
                        or (cfg.restart_after_packets is not None
                            and self._stats["from_host"] >= cfg.restart_after_packets)):
                    self._restarted = True
                    self._count("restarts")
                    self._on_restart()
                while self._heap and self._heap[0][0] <= now:
                    self._release(heapq.heappop(self._heap))
                wait = 0.01 if not self._heap else min(0.01, max(0.0, self._heap[0][0] - now))
                for key, _ in sel.select(wait):
                    self._drain(key.fileobj)
            else:
                self.stop_reason = "stopped"
        except BaseException as err:  # reported through .error; the test asserts it is None
            self.error = err
        finally:
            sel.close()

    def _total(self) -> int:
        s = self._stats
        return s["from_host"] + s["from_robot"] + s["garbage"] + s["wrong_token"] + s["foreign"] + s["duplicated"]

    def _drain(self, sock: socket.socket) -> None:
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            if sock is self._host_sock:
                if addr[0] != LOOPBACK:
                    self._count("ignored")
                    continue
                self._host_addr = addr
                self._count("from_host")
                self._route(data, "to_robot")
            elif sock is self._robot_sock:
                if addr != self.robot_addr:
                    self._count("ignored")
                    continue
                self._count("from_robot")
                self._route(data, "to_host")
            else:
                self._count("foreign_replies")  # e.g. the robot's BYE(UNKNOWN_SESSION) to the foreign sender

    def _schedule(self, due: float, sock: socket.socket, data: bytes, direction: str, index: Optional[int]) -> None:
        self._tiebreak += 1
        heapq.heappush(self._heap, (due, self._tiebreak, sock, data, direction, index))

    def _release(self, item) -> None:
        _, _, sock, data, direction, index = item
        dest = self.robot_addr if direction == "to_robot" else self._host_addr
        if dest is None:
            return
        if dest[0] != LOOPBACK:  # never reached (addresses are checked on entry); a hard guard all the same
            raise RuntimeError(f"FaultProxy refuses to send to non-loopback {dest!r}")
        try:
            sock.sendto(data, dest)
        except OSError:
            self._count("send_errors")
            return
        if index is not None:  # a genuine datagram (not a copy or an injection)
            self._count("forwarded_" + direction)
            if index < self._released[direction]:
                self._count("reordered")
            else:
                self._released[direction] = index
        # the time spent is bounded by max_packets: every injection counts towards it

    def _route(self, data: bytes, direction: str) -> None:
        cfg, r = self.config, self._rng
        now = time.monotonic()
        out = self._robot_sock if direction == "to_robot" else self._host_sock
        index = self._arrivals[direction]
        self._arrivals[direction] += 1
        due = cfg.ensure_each_by is not None and sum(self._arrivals.values()) >= cfg.ensure_each_by
        done = self.stats if due else None  # a copy, taken only once forcing is due

        def hit(prob: float, stat: str) -> bool:  # the draw is made either way
            return (r.random() < prob) or (due and prob > 0.0 and done[stat] == 0)

        if hit(cfg.garbage_prob, "garbage"):
            kind = r.choice(GARBAGE_KINDS)
            self._schedule(now, out, self._garbage(data, kind), direction, None)
            self._count("garbage")
            self._count("garbage_" + kind)
        if hit(cfg.wrong_token_prob, "wrong_token"):
            self._schedule(now, out, self._retoken(data), direction, None)
            self._count("wrong_token")
        if hit(cfg.foreign_prob, "foreign"):
            copy = data if r.random() < 0.5 else self._retoken(data)
            self._schedule(now, self._foreign_sock, copy, direction, None)
            self._count("foreign")
        if hit(cfg.loss, "dropped"):
            self._count("dropped")
            return
        # drawn only when enabled, so that the other faults of a seed stay what they were
        if (cfg.cmd_loss > 0.0 and direction == "to_robot" and len(data) > 5 and data[5] == MsgType.CMD
                and hit(cfg.cmd_loss, "cmds_dropped")):
            self._count("cmds_dropped")
            return
        delay = 0.0
        if hit(cfg.delay_spike_prob, "delayed"):
            delay = r.uniform(*cfg.delay_spike_s)
            self._count("delayed")
        elif hit(cfg.reorder_prob, "held"):
            delay = cfg.reorder_hold_s
            self._count("held")
        self._schedule(now + delay, out, data, direction, index)
        if hit(cfg.duplicate_prob, "duplicated"):
            self._schedule(now + delay + r.uniform(*cfg.duplicate_delay_s), out, data, direction, None)
            self._count("duplicated")

    # ---- packet surgery -------------------------------------------------------------------------------

    @staticmethod
    def _parse(data: bytes):
        if len(data) < HEADER_SIZE + CRC_SIZE:
            return None
        magic, version, mtype, flags, token, seq, ts, plen = HEADER.unpack_from(data)
        return dict(msg_type=mtype, flags=flags, token=token, seq=seq, timestamp=ts, version=version,
                    payload=data[HEADER_SIZE:len(data) - CRC_SIZE])

    def _retoken(self, data: bytes) -> bytes:
        h = self._parse(data)
        if h is None:
            return data
        token = h["token"]
        while token in (0, h["token"]):
            token = self._rng.getrandbits(64)
        payload = h.pop("payload")
        h["token"] = token  # (on a HELLO, which carries none, this makes a malformed HELLO)
        return pack_frame(h.pop("msg_type"), payload, **h)

    def _garbage(self, data: bytes, kind: str) -> bytes:
        r = self._rng
        h = self._parse(data)
        if kind == "random" or h is None:
            return r.randbytes(r.randrange(0, 700))
        if kind == "truncated":
            return data[: r.randrange(0, len(data))]
        if kind == "bit_flip":
            b = bytearray(data)
            i = r.randrange(len(b) * 8)
            b[i // 8] ^= 1 << (i % 8)
            return bytes(b)
        if kind == "oversized":
            return data + r.randbytes(MAX_DATAGRAM + 1 - len(data) + r.randrange(0, 1000))
        if kind == "bad_magic":
            return b"LIRB" + data[4:]
        if kind == "bad_checksum":
            b = bytearray(data)
            b[-1 - r.randrange(CRC_SIZE)] ^= 1 + r.randrange(255)
            return bytes(b)
        payload = h.pop("payload")
        mtype = h.pop("msg_type")
        if kind == "bad_version":
            h["version"] = PROTOCOL_VERSION + 1 + r.randrange(250)
        elif kind == "unknown_type":
            mtype = r.choice((0, 8, 99, 255))
        elif kind == "bad_length":
            frame = bytearray(pack_frame(mtype, payload, **h))
            frame[HEADER_SIZE - 2:HEADER_SIZE] = (len(payload) + 1 + r.randrange(100)).to_bytes(2, "little")
            return bytes(frame)  # the header's length disagrees with the datagram's
        elif kind == "bad_payload":
            payload = payload[:-1] if payload else b"\x00"
        elif kind == "non_finite":
            if mtype in (MsgType.OBS, MsgType.CMD) and len(payload) >= 4:
                payload = payload[:-4] + (b"\x00\x00\xc0\x7f" if r.random() < 0.5 else b"\x00\x00\x80\x7f")
            else:
                h["timestamp"] = math.nan
        return pack_frame(mtype, payload, **h)


#: FaultConfig probabilities the command line sets (``--loss``, ``--cmd-loss``, ``--delay-spike-prob``, ...).
_CLI_PROBABILITIES = ("loss", "cmd_loss", "delay_spike_prob", "duplicate_prob", "reorder_prob", "garbage_prob",
                      "wrong_token_prob", "foreign_prob")


def main(argv=None) -> int:
    """``python -m lira_jax.quadruped.faults --robot 127.0.0.1:PORT [--port P] [--loss X] ...``: the proxy as a
    process (e.g. between ``python -m lira_jax.quadruped`` and ``python -m envs.quadruped_sim``) until Ctrl-C,
    SIGTERM or ``--duration``; prints its address when ready and its stats as one JSON line at the end.
    Exit codes: 0 done, 1 the proxy's thread failed, 2 bad arguments (nothing bound)."""
    import argparse
    import json
    import signal
    import sys

    def robot(text: str):
        host, sep, port = text.rpartition(":")
        if not sep or host != LOOPBACK:
            raise ValueError(text)
        return host, int(port)

    p = argparse.ArgumentParser(prog="python -m lira_jax.quadruped.faults",
                                description="fault-injecting UDP proxy between a host and a robot on loopback "
                                            "(docs/link_protocol.md §9)")
    p.add_argument("--robot", required=True, help=f"the robot's {LOOPBACK}:PORT",
                   type=checks.arg("--robot", robot, lambda a: 1 <= a[1] <= 65535,
                                   f"{LOOPBACK}:PORT, PORT in 1..65535"))
    p.add_argument("--port", type=checks.arg("--port", int, lambda v: 0 <= v <= 65535, "an integer in [0, 65535]"),
                   default=0, help="UDP port the host sends to (default 0: any free one, printed)")
    p.add_argument("--seed", type=checks.int_arg("--seed", 0), default=0)
    for name in _CLI_PROBABILITIES:
        flag = "--" + name.replace("_", "-")
        p.add_argument(flag, type=checks.arg(flag, float, lambda v: 0.0 <= v <= 1.0, "a probability in [0, 1]"),
                       default=0.0)
    p.add_argument("--duration", type=checks.seconds_arg("--duration"), default=3600.0,
                   help="stop after this many seconds (default and maximum 3600)")
    try:
        a = p.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        cfg = FaultConfig(seed=a.seed, max_duration_s=a.duration, max_packets=10**9,
                          **{name: getattr(a, name) for name in _CLI_PROBABILITIES})
        proxy = FaultProxy(a.robot, cfg, port=a.port)
    except (ValueError, OSError) as err:
        print(f"{p.prog}: error: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):  # explicit: a background process inherits SIGINT ignored
        signal.signal(sig, lambda *_: stop.set())
    with proxy:
        print(f"fault proxy: {proxy.address[0]}:{proxy.address[1]} -> {a.robot[0]}:{a.robot[1]}", flush=True)
        while not stop.is_set() and proxy.running:
            stop.wait(0.1)
    print(json.dumps({"stats": proxy.stats, "stop_reason": proxy.stop_reason or "signal",
                      "error": None if proxy.error is None else repr(proxy.error)}, sort_keys=True), flush=True)
    return 1 if proxy.error is not None else 0


__all__ = ["LOOPBACK", "GARBAGE_KINDS", "FaultConfig", "FaultProxy", "main"]


if __name__ == "__main__":
    raise SystemExit(main())
