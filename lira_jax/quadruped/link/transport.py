"""What both ends of the link share: the UDP socket, the counters, the sequence window and the age estimate.

:class:`LinkEnd` is the base of ``HostLink`` and ``RobotLink``: a non-blocking IPv4 socket with bounded
draining (docs/link_protocol.md §1, §11), the counters of docs §6, and the own sequence counter. The receive
filters follow docs §5.3 (sequence numbers and staleness).
"""
from __future__ import annotations

import secrets
import selectors
import socket
from collections import deque
from typing import Callable, Dict, Iterable, Optional, Tuple

from lira_jax import checks
from lira_jax.quadruped.link.codec import (FORCE_LIMIT_N, MAX_CMD_FLOATS, MAX_DATAGRAM, MAX_OBS_DIM, U32,
                                           AnyMessage, DecodeError, Oversized, decode)

#: Counter names common to both links (each link adds its own; all start at 0). See docs §6.
COMMON_COUNTERS = (
    "received", "accepted", "malformed", "oversized", "bad_magic", "bad_version", "bad_checksum", "bad_length",
    "unknown_type", "bad_payload", "non_finite", "foreign_sender", "bad_token", "unexpected_type", "bad_dims",
    "duplicate", "out_of_order", "out_of_window", "stale", "sent", "send_errors", "recv_errors", "internal_errors",
    "sessions", "estop_received", "bye_received",
)


#: Sequence numbers are uint32 and wrap from 2^32 - 1 to 1 (0 is never sent: last_cmd_seq 0 means "none").
SEQ_MOD = 1 << 32
#: Default of ``seq_window``: how far ahead of the newest accepted number a packet may be (docs §5.3).
DEFAULT_SEQ_WINDOW = 1 << 16
#: Bounds of ``seq_window``: at least the duplicate bitmap, at most half the number space (RFC 1982).
MIN_SEQ_WINDOW, MAX_SEQ_WINDOW = 64, 1 << 31


def seq_ahead(a: int, b: int) -> int:
    """How far ``a`` is ahead of ``b`` in serial-number arithmetic: (a - b) mod 2^32."""
    return (a - b) % SEQ_MOD


def seq_older(a: int, b: int) -> bool:
    """``a`` was sent before ``b`` (RFC 1982 "less than": b is 1 .. 2^31 - 1 ahead of a)."""
    return 0 < seq_ahead(b, a) < MAX_SEQ_WINDOW


def next_seq(seq: int) -> int:
    """The number after ``seq``: +1, wrapping from 2^32 - 1 to 1."""
    return seq + 1 if seq < U32 else 1


class SeqWindow:
    """Per-session filter of a peer's sequence numbers (docs §5.3): accepts a number 1 .. window - 1 ahead
    of the newest accepted one (mod 2^32, so a wrapping stream goes on); tells duplicates (seen within the
    last 64) from late packets (behind, but not before the session's first number); drops anything else as
    out of the window, so that one forged far-off number cannot make every later genuine packet look old."""

    WIDTH = 64

    def __init__(self, window: int = DEFAULT_SEQ_WINDOW) -> None:
        self.window = int(window)
        self.highest: Optional[int] = None
        self._mask = 0  # bit i set: highest - i has been seen
        self._span = 0  # how far the newest is ahead of the session's first number (capped at the window)

    def check(self, seq: int) -> Optional[str]:
        """None if ``seq`` is new and newest (and records it), else "duplicate", "out_of_order" or
        "out_of_window"."""
        if self.highest is None:
            self._mask, self.highest = 1, seq
            return None
        ahead = seq_ahead(seq, self.highest)
        if 0 < ahead < self.window:
            self._mask = ((self._mask << min(ahead, self.WIDTH)) | 1) & ((1 << self.WIDTH) - 1)
            self.highest = seq
            self._span = min(self._span + ahead, self.window)
            return None
        back = seq_ahead(self.highest, seq)
        if back > self._span or back >= self.window:
            return "out_of_window"  # neither ahead nor sent in this session since its first packet
        if back < self.WIDTH:
            if (self._mask >> back) & 1:
                return "duplicate"
            self._mask |= 1 << back  # a second late copy of it is then a duplicate
        return "out_of_order"


class AgeEstimator:
    """Age of a packet at reading beyond the best transport delay seen lately: (now - sender timestamp)
    minus the minimum of that difference over the last ``window`` packets (the clocks need not agree)."""

    def __init__(self, window: int = 256) -> None:
        self._offsets: deque = deque(maxlen=window)

    def age(self, now: float, sender_ts: float) -> float:
        offset = now - sender_ts
        self._offsets.append(offset)
        return offset - min(self._offsets)


def resolve_ipv4(addr: Tuple[str, int]) -> Tuple[str, int]:
    host, port = addr
    port = int(port)
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} out of range")
    infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    if not infos:
        raise ValueError(f"cannot resolve {host!r} to IPv4")
    return infos[0][4][0], infos[0][4][1]


def new_random64() -> int:
    """A random nonzero 64-bit number (session tokens and HELLO nonces)."""
    return secrets.randbits(64) or 1


class Endpoint:
    """A non-blocking IPv4 UDP socket with bounded draining, error counting and a selector."""

    def __init__(self, bind: Tuple[str, int], counters: Dict[str, int], clock: Callable[[], float]) -> None:
        self._c = counters
        self.clock = clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(resolve_ipv4(bind))
            self.sock.setblocking(False)
            self._sel = selectors.DefaultSelector()
            self._sel.register(self.sock, selectors.EVENT_READ)
        except BaseException:
            self.sock.close()
            raise
        # larger than any valid datagram, so that an oversized one is seen (and Windows raises no WSAEMSGSIZE)
        self._buf = bytearray(65536)
        self.closed = False

    @property
    def address(self) -> Tuple[str, int]:
        return self.sock.getsockname()

    def send(self, data: bytes, addr: Tuple[str, int]) -> bool:
        try:
            self.sock.sendto(data, addr)
        except OSError:  # full buffer, unreachable network, ...: never fatal for a control loop
            self._c["send_errors"] += 1
            return False
        self._c["sent"] += 1
        return True

    def recv_ready(self, limit: int):
        """Yield up to ``limit`` waiting datagrams as (bytes, addr, receive time)."""
        for _ in range(limit):
            try:
                n, addr = self.sock.recvfrom_into(self._buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port-unreachable reported as ConnectionResetError on Windows
                self._c["recv_errors"] += 1
                continue
            self._c["received"] += 1
            yield bytes(self._buf[: min(n, MAX_DATAGRAM + 1)]), addr, self.clock()

    def wait(self, timeout: float) -> None:
        if timeout > 0:
            self._sel.select(timeout)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._sel.close()
            self.sock.close()


class LinkEnd:
    """One end of the link: its endpoint, counters (``COMMON_COUNTERS`` + ``extra_counters``), clock and
    sequence counter. Subclasses define ``close``. Single-threaded: call it from one thread."""

    def __init__(self, bind: Tuple[str, int], extra_counters: Iterable[str], clock: Callable[[], float]) -> None:
        self._c: Dict[str, int] = {k: 0 for k in COMMON_COUNTERS + tuple(extra_counters)}
        self._ep = Endpoint(bind, self._c, clock)
        self._clock = clock
        self._seq = 0

    @property
    def address(self) -> Tuple[str, int]:
        """Local (IP, port) this end sends from and receives on."""
        return self._ep.address

    @property
    def counters(self) -> Dict[str, int]:
        """Copy of the counters (docs §6)."""
        return dict(self._c)

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require_open(self) -> None:
        if self._ep.closed:
            raise RuntimeError(f"{type(self).__name__} is closed")

    def _next_seq(self) -> int:
        self._seq = next_seq(self._seq)
        return self._seq

    def _decode(self, data: bytes) -> Optional[AnyMessage]:
        """The message in ``data``, or None (counted under its decode error's counter)."""
        try:
            return decode(data)
        except DecodeError as err:
            if isinstance(err, Oversized):
                self._c["oversized"] += 1
            else:
                self._c["malformed"] += 1
                self._c[err.counter] += 1
            return None


# --------------------------------------------------------------------------------------------------------
# Checks both configurations share (docs §7)
# --------------------------------------------------------------------------------------------------------
def check_link_config(cfg) -> Callable[[bool, str, str], None]:
    """Check the fields both link configs have (dimensions, force limit, ``seq_window``, ``max_drain``); returns
    ``checks.fields(cfg)`` for the config's own checks."""
    need = checks.fields(cfg)
    for name in ("obs_dim", "action_dim", "max_drain"):
        need(checks.is_int(getattr(cfg, name), 1), name, "an integer >= 1")
    need(checks.is_int(cfg.disturbance_dim, 0), "disturbance_dim", "an integer >= 0")
    need(cfg.obs_dim <= MAX_OBS_DIM, "obs_dim", f"an integer in [1, {MAX_OBS_DIM}] (an OBS fits one datagram)")
    need(cfg.action_dim + cfg.disturbance_dim <= MAX_CMD_FLOATS, "action_dim",
         f"an integer >= 1 with action_dim + disturbance_dim <= {MAX_CMD_FLOATS} (a CMD fits one datagram)")
    need(checks.is_real(cfg.max_force_N, 0.0, FORCE_LIMIT_N), "max_force_N", f"a number in [0, {FORCE_LIMIT_N:g}] (N)")
    need(checks.is_int(cfg.seq_window, MIN_SEQ_WINDOW, MAX_SEQ_WINDOW), "seq_window",
         f"an integer in [{MIN_SEQ_WINDOW}, 2^31] (sequence numbers a packet may be ahead of the newest)")
    return need


def check_seconds(need, cfg, names: Iterable[str], *, optional: bool = False, finite: bool = True) -> None:
    """Each field in ``names`` is a number of seconds > 0 (finite unless ``finite=False``; None if ``optional``)."""
    allowed = ("None or " if optional else "") + ("a finite number > 0 (s)" if finite else "a number > 0 (s)")
    for name in names:
        v = getattr(cfg, name)
        need((optional and v is None) or (checks.is_real(v, finite=finite) and v > 0), name, allowed)
