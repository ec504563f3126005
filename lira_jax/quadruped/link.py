"""UDP link between the LiRA host (learning + MPC) and a quadruped robot (paper app:quad: "Its target
commands and disturbances are updated from RL implemented on a laptop PC ... every 5 times (i.e. 20 fps)
via a local ethernet").

The normative specification is ``docs/link_protocol.md``; this module implements it with the standard
library (``socket``, ``struct``, ``zlib``, ``selectors``) and numpy only, so that the host loop stays light
and the same code can run on a small robot computer.

Three layers:

* the codec: message dataclasses (:class:`Hello`, :class:`Ack`, :class:`Obs`, :class:`Cmd`, :class:`Reset`,
  :class:`Estop`, :class:`Bye`), pure ``encode_*`` functions / :func:`encode`, and :func:`decode`, which
  raises only a :class:`DecodeError` subclass for any input bytes;
* :class:`HostLink`, the host side (handshake, observations in, commands out, safe stop);
* :class:`RobotLink`, the robot side (what ``envs.quadruped_sim`` serves, and a template for real robots).

Neither link raises on anything that arrives from the network: bad packets are dropped and counted in
``counters``. Both are single-threaded objects (call them from one thread).
"""
from __future__ import annotations

import dataclasses
import enum
import math
import secrets
import selectors
import socket
import struct
import time
import zlib
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Callable, ClassVar, Dict, Optional, Tuple, Union

import numpy as np

from lira_jax.quadruped import ACTION_DIM, CONTROL_PERIOD_S, DISTURBANCE_DIM, MAX_FORCE_N, OBS_DIM

# --------------------------------------------------------------------------------------------------------
# Constants (docs/link_protocol.md §1)
# --------------------------------------------------------------------------------------------------------

#: Wire format version. Any change of a layout or of a rule bumps it; receivers reject other versions.
PROTOCOL_VERSION = 1
#: First 4 bytes of every datagram.
MAGIC = b"LIRA"
#: Default UDP port of the robot (RobotLink binds it unless told otherwise; the host sends to it).
DEFAULT_ROBOT_PORT = 47211
#: Largest datagram either side sends or accepts, bytes (an 84-float OBS is 396 bytes).
MAX_DATAGRAM = 512
#: Header: magic, version u8, type u8, flags u16, session token u64, sequence u32, timestamp f64,
#: payload length u16 — little-endian, 30 bytes, then the payload, then CRC32 (u32) of header+payload.
HEADER = struct.Struct("<4sBBHQIdH")
CRC = struct.Struct("<I")
HEADER_SIZE = HEADER.size  # 30
CRC_SIZE = CRC.size  # 4
MAX_PAYLOAD = MAX_DATAGRAM - HEADER_SIZE - CRC_SIZE  # 478
#: Protocol-level bound of the virtual disturbance force per axis, N (app:quad: d ∈ [−150, 150] N).
#: A CMD beyond it is malformed; a robot may announce a lower limit in its ACK (and clips to it).
FORCE_LIMIT_N = float(MAX_FORCE_N)
#: Bound of the action scales (app:quad: a^stp, a^imp ∈ [−1, 1]).
ACTION_LIMIT = 1.0

_U16, _U32, _U64 = 0xFFFF, 0xFFFFFFFF, 0xFFFFFFFFFFFFFFFF

# payload layouts (fixed parts; arrays of float32 follow where noted)
_HELLO = struct.Struct("<Q")  # nonce
_ACK = struct.Struct("<QHHHff")  # nonce, obs_dim, action_dim, disturbance_dim, control_period_s, max_force_N
_OBS = struct.Struct("<IIIdfH")  # episode, step, last_cmd_seq, robot_time, phase, n  (+ n float32)
_CMD = struct.Struct("<IIHH")  # episode, answers_seq, n_action, n_force  (+ n_action + n_force float32)
_RESET = struct.Struct("<I")  # episode
_ESTOP = struct.Struct("<IH")  # episode (0 = whatever is current), reason
_BYE = struct.Struct("<H")  # reason
_F32 = np.dtype("<f4")

#: Largest observation vector an OBS can carry within MAX_DATAGRAM.
MAX_OBS_DIM = (MAX_PAYLOAD - _OBS.size) // 4  # 113
#: Largest action_dim + disturbance_dim a CMD can carry.
MAX_CMD_FLOATS = (MAX_PAYLOAD - _CMD.size) // 4  # 116


class MsgType(enum.IntEnum):
    """Message types (header byte 5)."""

    HELLO = 1  # host -> robot: open a session
    ACK = 2  # robot -> host: session accepted, carries the new token and the robot's dimensions
    OBS = 3  # robot -> host: one observation
    CMD = 4  # host -> robot: action scales + virtual disturbance force
    RESET = 5  # host -> robot: start a new episode
    ESTOP = 6  # either way: safe stop (zero stride, keep standing, zero virtual force)
    BYE = 7  # either way: end of the session


class Reason(enum.IntEnum):
    """Reason codes of ESTOP and BYE. Receivers accept any u16 value (an unknown reason is still a stop)."""

    UNSPECIFIED = 0
    OPERATOR = 1  # a person pressed stop
    OBS_TIMEOUT = 2  # the host saw no observation for obs_timeout_s (the safe-stop rule)
    EPISODE_END = 3  # the host ended the episode (termination or step limit)
    NONFINITE_COMMAND = 4  # the host's planner produced NaN/inf; it stopped instead of sending it
    HOST_SHUTDOWN = 5
    ROBOT_FAULT = 6  # the robot fell, hit a limit, or its own watchdog fired
    UNKNOWN_SESSION = 7  # robot -> host: "I have no session with this token" (e.g. after a reboot)
    SESSION_REPLACED = 8
    ROBOT_SHUTDOWN = 9


#: OBS flag bits.
OBS_FIRST = 0x1  # first observation of an episode (the answer to RESET)
OBS_TERMINATED = 0x2  # the robot ended the episode itself (fell / limit); no further OBS of it
_OBS_FLAGS = OBS_FIRST | OBS_TERMINATED


# --------------------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------------------


class LinkError(Exception):
    """Base of every error this module raises on purpose."""


class DecodeError(LinkError):
    """A datagram that is not a valid message. ``counter`` names the counter it is counted under."""

    counter: ClassVar[str] = "malformed"


class Oversized(DecodeError):
    """Longer than MAX_DATAGRAM."""

    counter = "oversized"


class BadLength(DecodeError):
    """Shorter than header + CRC, or the header's payload length disagrees with the datagram length."""

    counter = "bad_length"


class BadMagic(DecodeError):
    counter = "bad_magic"


class BadVersion(DecodeError):
    counter = "bad_version"


class BadChecksum(DecodeError):
    counter = "bad_checksum"


class UnknownType(DecodeError):
    counter = "unknown_type"


class BadPayload(DecodeError):
    """Payload of the wrong size for its type, undefined flags, a token where none may be (or none where
    one must be), or a field out of its range (dimensions, action beyond ±1, force beyond ±FORCE_LIMIT_N)."""

    counter = "bad_payload"


class NonFinite(DecodeError):
    """A NaN or infinity in a float field."""

    counter = "non_finite"


class HandshakeError(LinkError):
    """No valid ACK from the robot within the handshake timeout (raised by ``HostLink.connect`` only)."""


class IncompatibleRobot(HandshakeError):
    """The robot answered the handshake with dimensions other than the host expects."""


_DECODE_ERRORS = (Oversized, BadLength, BadMagic, BadVersion, BadChecksum, UnknownType, BadPayload, NonFinite)

# --------------------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Message:
    """Header fields common to all messages. ``timestamp`` is the sender's monotonic clock at sending, s."""

    seq: int
    token: int
    timestamp: float
    TYPE: ClassVar[MsgType]


@dataclass(frozen=True)
class Hello(Message):
    """host -> robot. ``token`` is 0; ``nonce`` (random, nonzero) is echoed by the ACK."""

    nonce: int
    TYPE: ClassVar[MsgType] = MsgType.HELLO


@dataclass(frozen=True)
class Ack(Message):
    """robot -> host. ``token`` (header) is the new session token; the payload echoes the HELLO nonce and
    announces the robot's dimensions, control period and force limit."""

    nonce: int
    obs_dim: int
    action_dim: int
    disturbance_dim: int
    control_period_s: float
    max_force_N: float
    TYPE: ClassVar[MsgType] = MsgType.ACK


@dataclass(frozen=True, eq=False)
class Obs(Message):
    """robot -> host. ``obs`` float32 [obs_dim] (the 84-dim layout of ``lira_jax.quadruped.OBS_LAYOUT``);
    ``step`` counts the observations of the episode (0 for the first); ``last_cmd_seq`` is the sequence
    number of the CMD applied before this observation (0 if none in this episode)."""

    episode: int
    step: int
    last_cmd_seq: int
    robot_time: float
    phase: float
    obs: np.ndarray
    first: bool = False
    terminated: bool = False
    TYPE: ClassVar[MsgType] = MsgType.OBS


@dataclass(frozen=True, eq=False)
class Cmd(Message):
    """host -> robot. ``action`` float32 [action_dim] in [−1, 1]; ``force_N`` float32 [disturbance_dim]
    in ±FORCE_LIMIT_N (the physical virtual disturbance force, N); ``answers_seq`` is the sequence number
    of the OBS this command was computed from."""

    episode: int
    answers_seq: int
    action: np.ndarray
    force_N: np.ndarray
    TYPE: ClassVar[MsgType] = MsgType.CMD


@dataclass(frozen=True)
class Reset(Message):
    """host -> robot: start episode ``episode`` (host-chosen, increasing); answered by OBS with OBS_FIRST."""

    episode: int
    TYPE: ClassVar[MsgType] = MsgType.RESET


@dataclass(frozen=True)
class Estop(Message):
    """either way: safe stop. ``episode`` 0 means "whatever episode is current"."""

    episode: int
    reason: int
    TYPE: ClassVar[MsgType] = MsgType.ESTOP


@dataclass(frozen=True)
class Bye(Message):
    """either way: the session is over."""

    reason: int
    TYPE: ClassVar[MsgType] = MsgType.BYE


AnyMessage = Union[Hello, Ack, Obs, Cmd, Reset, Estop, Bye]

# --------------------------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------------------------


def pack_frame(msg_type: int, payload: bytes, *, token: int, seq: int, timestamp: float, flags: int = 0,
               version: int = PROTOCOL_VERSION, magic: bytes = MAGIC) -> bytes:
    """Frame raw payload bytes: header + payload + CRC32. No validation of the payload; for tools and tests
    (the fault injector uses it to build well-framed but invalid packets). Use :func:`encode` otherwise."""
    head = HEADER.pack(magic, version, msg_type, flags, token, seq, timestamp, len(payload))
    body = head + bytes(payload)
    return body + CRC.pack(zlib.crc32(body))


def _check_uint(name: str, value, limit: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if not 0 <= value <= limit:
        raise ValueError(f"{name} must be in [0, {limit}], got {value}")
    return value


def _check_float(name: str, value) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def _as_f32(name: str, values, *, max_len: int, bound: Optional[float] = None) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.size < 1 or arr.size > max_len:
        raise ValueError(f"{name} must have 1..{max_len} elements, got {arr.size}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = arr.astype(_F32)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be finite in float32, got {arr}")
    if bound is not None and np.any(np.abs(out) > bound):
        raise ValueError(f"{name} must be within ±{bound}, got {arr}")
    return out


def encode(msg: AnyMessage) -> bytes:
    """Encode a message dataclass into one datagram. Raises ``ValueError`` for values the format can't
    carry (out-of-range integers, non-finite floats, a token on HELLO or none elsewhere, ...)."""
    seq = _check_uint("seq", msg.seq, _U32)
    token = _check_uint("token", msg.token, _U64)
    ts = _check_float("timestamp", msg.timestamp)
    if isinstance(msg, Hello):
        if token != 0:
            raise ValueError(f"HELLO carries token 0, got {token}")
    elif token == 0:
        raise ValueError(f"{type(msg).__name__} needs a nonzero session token")
    flags = 0
    if isinstance(msg, Hello):
        payload = _HELLO.pack(_check_uint("nonce", msg.nonce, _U64))
    elif isinstance(msg, Ack):
        dims = [_check_uint(n, getattr(msg, n), _U16) for n in ("obs_dim", "action_dim", "disturbance_dim")]
        _validate_dims(*dims, err=ValueError)
        period = _check_float("control_period_s", msg.control_period_s)
        force = _check_float("max_force_N", msg.max_force_N)
        if not period > 0 or not 0 <= force <= FORCE_LIMIT_N:
            raise ValueError(f"control_period_s must be > 0 and max_force_N in [0, {FORCE_LIMIT_N}], "
                             f"got {period}, {force}")
        payload = _ACK.pack(_check_uint("nonce", msg.nonce, _U64), *dims, period, force)
    elif isinstance(msg, Obs):
        obs = _as_f32("obs", msg.obs, max_len=MAX_OBS_DIM)
        _as_f32("phase", [msg.phase], max_len=1)
        payload = _OBS.pack(_check_uint("episode", msg.episode, _U32), _check_uint("step", msg.step, _U32),
                            _check_uint("last_cmd_seq", msg.last_cmd_seq, _U32),
                            _check_float("robot_time", msg.robot_time), float(msg.phase), obs.size) + obs.tobytes()
        flags = (OBS_FIRST if msg.first else 0) | (OBS_TERMINATED if msg.terminated else 0)
    elif isinstance(msg, Cmd):
        action = _as_f32("action", msg.action, max_len=MAX_CMD_FLOATS, bound=ACTION_LIMIT)
        force = np.asarray(msg.force_N, dtype=np.float64).reshape(-1)
        force = (_as_f32("force_N", force, max_len=MAX_CMD_FLOATS, bound=FORCE_LIMIT_N) if force.size
                 else force.astype(_F32))
        if action.size + force.size > MAX_CMD_FLOATS:
            raise ValueError(f"action + force must have at most {MAX_CMD_FLOATS} elements")
        payload = _CMD.pack(_check_uint("episode", msg.episode, _U32), _check_uint("answers_seq", msg.answers_seq, _U32),
                            action.size, force.size) + action.tobytes() + force.tobytes()
    elif isinstance(msg, Reset):
        payload = _RESET.pack(_check_uint("episode", msg.episode, _U32))
    elif isinstance(msg, Estop):
        payload = _ESTOP.pack(_check_uint("episode", msg.episode, _U32), _check_uint("reason", msg.reason, _U16))
    elif isinstance(msg, Bye):
        payload = _BYE.pack(_check_uint("reason", msg.reason, _U16))
    else:
        raise TypeError(f"not a link message: {type(msg).__name__}")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return pack_frame(msg.TYPE, payload, token=token, seq=seq, timestamp=ts, flags=flags)


def encode_hello(*, seq: int, timestamp: float, nonce: int) -> bytes:
    return encode(Hello(seq=seq, token=0, timestamp=timestamp, nonce=nonce))


def encode_ack(*, token: int, seq: int, timestamp: float, nonce: int, obs_dim: int = OBS_DIM,
               action_dim: int = ACTION_DIM, disturbance_dim: int = DISTURBANCE_DIM,
               control_period_s: float = CONTROL_PERIOD_S, max_force_N: float = FORCE_LIMIT_N) -> bytes:
    return encode(Ack(seq=seq, token=token, timestamp=timestamp, nonce=nonce, obs_dim=obs_dim, action_dim=action_dim,
                      disturbance_dim=disturbance_dim, control_period_s=control_period_s, max_force_N=max_force_N))


def encode_obs(*, token: int, seq: int, timestamp: float, episode: int, step: int, last_cmd_seq: int,
               robot_time: float, phase: float, obs, first: bool = False, terminated: bool = False) -> bytes:
    return encode(Obs(seq=seq, token=token, timestamp=timestamp, episode=episode, step=step, last_cmd_seq=last_cmd_seq,
                      robot_time=robot_time, phase=phase, obs=obs, first=first, terminated=terminated))


def encode_cmd(*, token: int, seq: int, timestamp: float, episode: int, answers_seq: int, action, force_N) -> bytes:
    return encode(Cmd(seq=seq, token=token, timestamp=timestamp, episode=episode, answers_seq=answers_seq,
                      action=action, force_N=force_N))


def encode_reset(*, token: int, seq: int, timestamp: float, episode: int) -> bytes:
    return encode(Reset(seq=seq, token=token, timestamp=timestamp, episode=episode))


def encode_estop(*, token: int, seq: int, timestamp: float, episode: int = 0,
                 reason: int = Reason.UNSPECIFIED) -> bytes:
    return encode(Estop(seq=seq, token=token, timestamp=timestamp, episode=episode, reason=int(reason)))


def encode_bye(*, token: int, seq: int, timestamp: float, reason: int = Reason.UNSPECIFIED) -> bytes:
    return encode(Bye(seq=seq, token=token, timestamp=timestamp, reason=int(reason)))


def _validate_dims(obs_dim: int, action_dim: int, disturbance_dim: int, err=BadPayload) -> None:
    if not 1 <= obs_dim <= MAX_OBS_DIM:
        raise err(f"obs_dim {obs_dim} not in [1, {MAX_OBS_DIM}]")
    if action_dim < 1 or action_dim + disturbance_dim > MAX_CMD_FLOATS:
        raise err(f"action_dim {action_dim} + disturbance_dim {disturbance_dim} not in [1, {MAX_CMD_FLOATS}]")


def _floats(payload: memoryview, offset: int, count: int, what: str) -> np.ndarray:
    arr = np.frombuffer(payload, dtype=_F32, count=count, offset=offset).copy()
    if not np.all(np.isfinite(arr)):
        raise NonFinite(f"{what} has non-finite entries")
    return arr


def _need(payload: memoryview, size: int, what: str) -> None:
    if len(payload) != size:
        raise BadPayload(f"{what} payload must be {size} bytes, got {len(payload)}")


def _decode_hello(p, flags, token, seq, ts):
    _need(p, _HELLO.size, "HELLO")
    if token != 0:
        raise BadPayload("HELLO must carry token 0")
    (nonce,) = _HELLO.unpack_from(p)
    if nonce == 0:
        raise BadPayload("HELLO nonce must be nonzero")
    return Hello(seq=seq, token=token, timestamp=ts, nonce=nonce)


def _decode_ack(p, flags, token, seq, ts):
    _need(p, _ACK.size, "ACK")
    nonce, obs_dim, action_dim, dist_dim, period, force = _ACK.unpack_from(p)
    if not (math.isfinite(period) and math.isfinite(force)):
        raise NonFinite("ACK control period / force limit not finite")
    _validate_dims(obs_dim, action_dim, dist_dim)
    if not period > 0 or not 0 <= force <= FORCE_LIMIT_N:
        raise BadPayload(f"ACK control period {period} must be > 0, force limit {force} in [0, {FORCE_LIMIT_N}]")
    return Ack(seq=seq, token=token, timestamp=ts, nonce=nonce, obs_dim=obs_dim, action_dim=action_dim,
               disturbance_dim=dist_dim, control_period_s=period, max_force_N=force)


def _decode_obs(p, flags, token, seq, ts):
    if len(p) < _OBS.size:
        raise BadPayload(f"OBS payload shorter than {_OBS.size} bytes")
    episode, step, last_cmd, robot_time, phase, n = _OBS.unpack_from(p)
    if not 1 <= n <= MAX_OBS_DIM:
        raise BadPayload(f"OBS dimension {n} not in [1, {MAX_OBS_DIM}]")
    _need(p, _OBS.size + 4 * n, "OBS")
    if not (math.isfinite(robot_time) and math.isfinite(phase)):
        raise NonFinite("OBS robot time / phase not finite")
    obs = _floats(p, _OBS.size, n, "OBS vector")
    return Obs(seq=seq, token=token, timestamp=ts, episode=episode, step=step, last_cmd_seq=last_cmd,
               robot_time=robot_time, phase=phase, obs=obs, first=bool(flags & OBS_FIRST),
               terminated=bool(flags & OBS_TERMINATED))


def _decode_cmd(p, flags, token, seq, ts):
    if len(p) < _CMD.size:
        raise BadPayload(f"CMD payload shorter than {_CMD.size} bytes")
    episode, answers, na, nf = _CMD.unpack_from(p)
    if na < 1 or na + nf > MAX_CMD_FLOATS:
        raise BadPayload(f"CMD sizes {na} + {nf} not in [1, {MAX_CMD_FLOATS}]")
    _need(p, _CMD.size + 4 * (na + nf), "CMD")
    action = _floats(p, _CMD.size, na, "CMD action")
    force = _floats(p, _CMD.size + 4 * na, nf, "CMD force")
    if np.any(np.abs(action) > ACTION_LIMIT) or np.any(np.abs(force) > FORCE_LIMIT_N):
        raise BadPayload(f"CMD beyond bounds (action ±{ACTION_LIMIT}, force ±{FORCE_LIMIT_N} N)")
    return Cmd(seq=seq, token=token, timestamp=ts, episode=episode, answers_seq=answers, action=action, force_N=force)


def _decode_reset(p, flags, token, seq, ts):
    _need(p, _RESET.size, "RESET")
    (episode,) = _RESET.unpack_from(p)
    if episode == 0:
        raise BadPayload("RESET episode must be >= 1")
    return Reset(seq=seq, token=token, timestamp=ts, episode=episode)


def _decode_estop(p, flags, token, seq, ts):
    _need(p, _ESTOP.size, "ESTOP")
    episode, reason = _ESTOP.unpack_from(p)
    return Estop(seq=seq, token=token, timestamp=ts, episode=episode, reason=reason)


def _decode_bye(p, flags, token, seq, ts):
    _need(p, _BYE.size, "BYE")
    (reason,) = _BYE.unpack_from(p)
    return Bye(seq=seq, token=token, timestamp=ts, reason=reason)


_DECODERS = {
    MsgType.HELLO: _decode_hello, MsgType.ACK: _decode_ack, MsgType.OBS: _decode_obs, MsgType.CMD: _decode_cmd,
    MsgType.RESET: _decode_reset, MsgType.ESTOP: _decode_estop, MsgType.BYE: _decode_bye,
}
_ALLOWED_FLAGS = {MsgType.OBS: _OBS_FLAGS}


def decode(data: Union[bytes, bytearray, memoryview]) -> AnyMessage:
    """Decode one datagram. Raises a :class:`DecodeError` subclass — and nothing else — for any bytes that
    are not a valid message; checks in the order of docs/link_protocol.md §3 (size, magic, version, length,
    CRC, type, timestamp, then the payload's own rules)."""
    view = memoryview(data).cast("B")
    n = len(view)
    if n > MAX_DATAGRAM:
        raise Oversized(f"{n} bytes > {MAX_DATAGRAM}")
    if n < HEADER_SIZE + CRC_SIZE:
        raise BadLength(f"{n} bytes < {HEADER_SIZE + CRC_SIZE}")
    magic, version, mtype, flags, token, seq, ts, plen = HEADER.unpack_from(view)
    if magic != MAGIC:
        raise BadMagic(f"magic {magic!r}")
    if version != PROTOCOL_VERSION:
        raise BadVersion(f"version {version}, this side speaks {PROTOCOL_VERSION}")
    if HEADER_SIZE + plen + CRC_SIZE != n:
        raise BadLength(f"payload length {plen} disagrees with datagram length {n}")
    (crc,) = CRC.unpack_from(view, n - CRC_SIZE)
    if zlib.crc32(view[: n - CRC_SIZE]) != crc:
        raise BadChecksum("CRC32 mismatch")
    if mtype not in _DECODERS:
        raise UnknownType(f"type {mtype}")
    mtype = MsgType(mtype)
    if flags & ~_ALLOWED_FLAGS.get(mtype, 0):
        raise BadPayload(f"undefined flags 0x{flags:04x} for {mtype.name}")
    if mtype != MsgType.HELLO and token == 0:
        raise BadPayload(f"{mtype.name} needs a nonzero session token")
    if not math.isfinite(ts):
        raise NonFinite("header timestamp not finite")
    return _DECODERS[mtype](view[HEADER_SIZE: n - CRC_SIZE], flags, token, seq, ts)


# --------------------------------------------------------------------------------------------------------
# Shared receive-side machinery
# --------------------------------------------------------------------------------------------------------

#: Counter names common to both links (each link adds its own; all start at 0). See docs §6.
_COMMON_COUNTERS = (
    "received", "accepted", "malformed", "oversized", "bad_magic", "bad_version", "bad_checksum", "bad_length",
    "unknown_type", "bad_payload", "non_finite", "foreign_sender", "bad_token", "unexpected_type", "bad_dims",
    "duplicate", "out_of_order", "stale", "sent", "send_errors", "recv_errors", "internal_errors",
    "sessions", "estop_received", "bye_received",
)


class _SeqWindow:
    """Per-session filter of a peer's sequence numbers: accepts only numbers above every accepted one;
    tells duplicates (seen within the last 64) from late (out-of-order) packets."""

    WIDTH = 64

    def __init__(self) -> None:
        self.highest: Optional[int] = None
        self._mask = 0  # bit i set: highest - i has been seen

    def check(self, seq: int) -> Optional[str]:
        """None if ``seq`` is new and newest (and records it), else "duplicate" or "out_of_order"."""
        if self.highest is None or seq > self.highest:
            shift = self.WIDTH if self.highest is None else min(seq - self.highest, self.WIDTH)
            self._mask = ((self._mask << shift) | 1) & ((1 << self.WIDTH) - 1)
            self.highest = seq
            return None
        back = self.highest - seq
        if back < self.WIDTH and (self._mask >> back) & 1:
            return "duplicate"
        if back < self.WIDTH:
            self._mask |= 1 << back  # a second late copy of it is then a duplicate
        return "out_of_order"


class _AgeEstimator:
    """Age of a packet at reading beyond the best transport delay seen lately: (now - sender timestamp)
    minus the minimum of that difference over the last ``window`` packets (the clocks need not agree)."""

    def __init__(self, window: int = 256) -> None:
        self._offsets: deque = deque(maxlen=window)

    def age(self, now: float, sender_ts: float) -> float:
        offset = now - sender_ts
        self._offsets.append(offset)
        return offset - min(self._offsets)


def _resolve_ipv4(addr: Tuple[str, int]) -> Tuple[str, int]:
    host, port = addr
    port = int(port)
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} out of range")
    infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    if not infos:
        raise ValueError(f"cannot resolve {host!r} to IPv4")
    return infos[0][4][0], infos[0][4][1]


class _Endpoint:
    """A non-blocking IPv4 UDP socket with bounded draining, error counting and a selector."""

    def __init__(self, bind: Tuple[str, int], counters: Dict[str, int], clock: Callable[[], float]) -> None:
        self._c = counters
        self.clock = clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(_resolve_ipv4(bind))
            self.sock.setblocking(False)
            self._sel = selectors.DefaultSelector()
            self._sel.register(self.sock, selectors.EVENT_READ)
        except BaseException:
            self.sock.close()
            raise
        # one byte larger than anything valid, so an oversized datagram is seen as such (the kernel
        # truncates silently on Linux); 64 KiB keeps Windows from raising WSAEMSGSIZE on large ones.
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


def _new_random64() -> int:
    return secrets.randbits(64) or 1


def _reason_name(code: int) -> str:
    try:
        return Reason(code).name.lower()
    except ValueError:
        return f"reason_{code}"


def _count_decode_error(c: Dict[str, int], err: DecodeError) -> None:
    if isinstance(err, Oversized):
        c["oversized"] += 1
    else:
        c["malformed"] += 1
        c[err.counter] += 1


# --------------------------------------------------------------------------------------------------------
# Host side
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HostLinkConfig:
    """Timing and filtering of :class:`HostLink` (docs/link_protocol.md §5, §7). Times in seconds."""

    obs_dim: int = OBS_DIM  # dimensions the host expects; an ACK with others raises IncompatibleRobot
    action_dim: int = ACTION_DIM
    disturbance_dim: int = DISTURBANCE_DIM
    max_force_N: float = FORCE_LIMIT_N  # host-side clip of the force (also clipped to the robot's ACK limit)
    obs_timeout_s: float = 0.25  # safe-stop rule: no OBS this long after the last OBS or CMD -> ESTOP
    handshake_timeout_s: float = 5.0  # connect() gives up after this
    hello_retry_s: float = 0.2  # HELLO retransmission period
    reset_timeout_s: float = 10.0  # reset() gives up (returns None) after this
    reset_retry_s: float = 0.1  # RESET retransmission period
    rehandshake_after_s: float = 2.0  # reset(): re-HELLO when the robot has been silent this long
    cmd_resend_s: Optional[float] = 0.1  # recv_obs(): resend the last CMD (new seq) when no OBS this long
    max_age_s: Optional[float] = 0.25  # drop an OBS older than this beyond the best delay seen (None: off)
    estop_repeats: int = 3  # ESTOP datagrams sent per stop (UDP may lose one)
    max_drain: int = 256  # datagrams read per wait at most (a flood can't stall the loop)

    def __post_init__(self):
        for name in ("obs_dim", "action_dim", "estop_repeats", "max_drain"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"HostLinkConfig.{name} must be an integer >= 1, got {v!r}")
        if not isinstance(self.disturbance_dim, int) or self.disturbance_dim < 0:
            raise ValueError(f"HostLinkConfig.disturbance_dim must be an integer >= 0, got {self.disturbance_dim!r}")
        try:
            _validate_dims(self.obs_dim, self.action_dim, self.disturbance_dim, err=ValueError)
        except ValueError as e:
            raise ValueError(f"HostLinkConfig dimensions: {e}") from None
        if not (isinstance(self.max_force_N, (int, float)) and 0 <= self.max_force_N <= FORCE_LIMIT_N):
            raise ValueError(f"HostLinkConfig.max_force_N must be in [0, {FORCE_LIMIT_N}], got {self.max_force_N!r}")
        for name in ("obs_timeout_s", "handshake_timeout_s", "hello_retry_s", "reset_timeout_s", "reset_retry_s",
                     "rehandshake_after_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"HostLinkConfig.{name} must be a finite number > 0, got {v!r}")
        for name in ("cmd_resend_s", "max_age_s"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"HostLinkConfig.{name} must be None or a finite number > 0, got {v!r}")


_HOST_COUNTERS = _COMMON_COUNTERS + (
    "superseded", "timeouts", "safe_stops", "estops_sent", "session_changes", "rehandshakes", "incompatible",
    "hellos_sent", "nonce_refreshes", "resets_sent", "reset_timeouts", "cmds_sent", "cmds_resent", "cmds_clipped",
    "cmds_inactive", "obs_returned", "episodes",
)


class HostLink:
    """Host side of the link (docs/link_protocol.md §5). Typical lock-step or real-time loop::

        with HostLink(("192.168.1.20", DEFAULT_ROBOT_PORT)) as link:
            link.connect()                                  # raises HandshakeError if nobody answers
            obs = link.reset()                              # first OBS of episode 1 (None: robot didn't answer)
            while obs is not None and not obs.terminated:
                a, d = plan(obs.obs)                        # a in [-1,1]^4, d in [-1,1]^2 (normalized)
                link.send_cmd(a, 150.0 * d, answers_seq=obs.seq)
                nxt = link.recv_obs()                       # None: timeout -> ESTOP already sent, episode over
                if nxt is not None and link.transition_valid(obs, nxt):
                    store(obs, a, d, nxt)                   # only transitions with a matching observation
                obs = nxt
            link.estop(Reason.EPISODE_END)                  # stand still while learning

    The link never raises on what arrives from the network; ``counters`` says what was dropped. It raises
    ``ValueError`` for bad arguments (and for a non-finite action/force, after sending a safe stop), and
    ``HandshakeError`` / ``IncompatibleRobot`` from :meth:`connect` (and ``IncompatibleRobot`` from
    :meth:`reset`, which would otherwise retry forever against a robot of another shape).
    """

    def __init__(self, robot_addr: Tuple[str, int], *, bind: Tuple[str, int] = ("0.0.0.0", 0),
                 config: Optional[HostLinkConfig] = None, clock: Callable[[], float] = time.monotonic,
                 **overrides) -> None:
        config = config if config is not None else HostLinkConfig()
        self.config = dataclasses.replace(config, **overrides) if overrides else config
        self.robot_addr = _resolve_ipv4(robot_addr)
        self._c: Dict[str, int] = {k: 0 for k in _HOST_COUNTERS}
        self._ep = _Endpoint(bind, self._c, clock)
        self._clock = clock
        self._seq = 0
        # session
        self._token: Optional[int] = None
        self._nonce: Optional[int] = None  # pending HELLO nonce
        self._session_nonce: Optional[int] = None
        self._last_hello = -math.inf
        self._handshake_since = -math.inf  # when the pending nonce was drawn
        self._had_session = False
        self._incompatible: Optional[Ack] = None
        self._robot_seq = _SeqWindow()
        self._age = _AgeEstimator()
        self._last_robot_packet = -math.inf  # any packet with the current token: the robot is alive
        self.control_period_s: Optional[float] = None
        self.robot_max_force_N: Optional[float] = None
        # episode
        self._episode = 0  # id of the current / last episode (host-chosen, increasing)
        self._phase = "idle"  # idle | resetting | active | ended
        self.end_reason: Optional[str] = None
        self._last_step = -1  # step of the last OBS returned in this episode
        self._best: Optional[Obs] = None
        self._last_obs: Optional[Obs] = None
        self._watch_ref = -math.inf  # time of the last accepted OBS or sent CMD (safe-stop reference)
        self._last_cmd: Optional[Tuple[int, np.ndarray, np.ndarray]] = None
        self._last_cmd_sent = -math.inf
        self._cmd_seqs: "OrderedDict[int, list]" = OrderedDict()  # answers_seq -> seqs of CMDs sent for it

    # ---- properties -----------------------------------------------------------------------------------

    @property
    def address(self) -> Tuple[str, int]:
        """Local (IP, port) the host sends from and receives on."""
        return self._ep.address

    @property
    def counters(self) -> Dict[str, int]:
        """Copy of the counters (docs §6)."""
        return dict(self._c)

    @property
    def session_token(self) -> Optional[int]:
        return self._token

    @property
    def connected(self) -> bool:
        return self._token is not None

    @property
    def episode(self) -> int:
        """Id of the current (or last) episode; 0 before the first reset."""
        return self._episode

    @property
    def episode_active(self) -> bool:
        return self._phase == "active"

    # ---- public API -----------------------------------------------------------------------------------

    def connect(self, timeout: Optional[float] = None) -> None:
        """Handshake (HELLO, retried every hello_retry_s, until an ACK with our nonce). Opens a new session
        even if one exists (the robot then issues a new token and safe-stops). Raises HandshakeError after
        ``timeout`` (default handshake_timeout_s), IncompatibleRobot if the robot's dimensions differ."""
        self._require_open()
        timeout = self.config.handshake_timeout_s if timeout is None else float(timeout)
        deadline = self._clock() + timeout
        self._start_handshake("connect")
        while True:
            self._handshake_tick()
            self._pump()
            self._raise_if_incompatible()
            if self._token is not None:
                return
            now = self._clock()
            if now >= deadline:
                raise HandshakeError(f"no ACK from robot {self.robot_addr[0]}:{self.robot_addr[1]} within "
                                     f"{timeout:.3g} s ({self._c['hellos_sent']} HELLOs sent; counters: "
                                     f"{self._nonzero_counters()})")
            self._ep.wait(min(deadline, self._last_hello + self.config.hello_retry_s) - now)

    def reset(self, timeout: Optional[float] = None) -> Optional[Obs]:
        """Start a new episode: RESET (retried every reset_retry_s) until the robot's first OBS of it, which is
        returned. Handshakes first if there is no session, and again when the robot stays silent for
        rehandshake_after_s (e.g. it rebooted). Returns None after ``timeout`` (default reset_timeout_s)."""
        self._require_open()
        cfg = self.config
        timeout = cfg.reset_timeout_s if timeout is None else float(timeout)
        now = self._clock()
        deadline = now + timeout
        self._episode += 1
        self._phase, self.end_reason = "resetting", None
        self._last_step, self._best, self._last_obs, self._last_cmd = -1, None, None, None
        self._cmd_seqs.clear()
        last_reset = -math.inf
        silent_since = now
        while True:
            now = self._clock()
            if self._token is None:
                if self._nonce is None:
                    self._start_handshake("reset")
                self._handshake_tick()
                last_reset, silent_since = -math.inf, now
                due = self._last_hello + cfg.hello_retry_s
            else:
                if max(silent_since, self._last_robot_packet) + cfg.rehandshake_after_s <= now:
                    self._c["rehandshakes"] += 1
                    self._start_handshake("rehandshake")
                    continue
                if now - last_reset >= cfg.reset_retry_s:
                    self._send(Reset(seq=0, token=self._token, timestamp=0.0, episode=self._episode))
                    self._c["resets_sent"] += 1
                    last_reset = now
                due = last_reset + cfg.reset_retry_s
            best = self._pump()
            self._raise_if_incompatible()
            if best is not None:
                return self._deliver(best)
            if self._phase != "resetting":  # the robot ended the session meanwhile: go round again
                self._phase, self.end_reason = "resetting", None
            now = self._clock()
            if now >= deadline:
                self._c["reset_timeouts"] += 1
                self._phase, self.end_reason = "ended", "reset_timeout"
                return None
            self._ep.wait(min(deadline, due) - now)

    def recv_obs(self, timeout: Optional[float] = None) -> Optional[Obs]:
        """The newest valid OBS of the current episode not returned yet (older ones waiting are dropped as
        ``superseded``), or None. Waits at most ``timeout`` (default: until the safe-stop rule fires).

        Safe-stop rule: if no OBS is accepted within obs_timeout_s of the last accepted OBS or the last
        send_cmd, the host sends a zero-stride CMD and ESTOP(OBS_TIMEOUT) and the episode ends
        (``episode_active`` False, ``end_reason`` "obs_timeout"). Returns None at once when no episode is
        active. While waiting, the last CMD is resent every cmd_resend_s (lock-step loss recovery)."""
        self._require_open()
        cfg = self.config
        start = self._clock()
        deadline = math.inf if timeout is None else start + float(timeout)
        while True:
            best = self._pump()
            if self._phase != "active":
                return None
            if best is not None:
                return self._deliver(best)
            now = self._clock()
            stop_at = self._watch_ref + cfg.obs_timeout_s
            if now >= stop_at:
                self._c["timeouts"] += 1
                self._c["safe_stops"] += 1
                self._stop(Reason.OBS_TIMEOUT, "obs_timeout")
                return None
            if now >= deadline:
                self._c["timeouts"] += 1
                return None
            wake = min(deadline, stop_at)
            if cfg.cmd_resend_s is not None and self._last_cmd is not None:
                resend_at = self._last_cmd_sent + cfg.cmd_resend_s
                if now >= resend_at:
                    self._resend_cmd()
                    resend_at = now + cfg.cmd_resend_s
                wake = min(wake, resend_at)
            self._ep.wait(wake - now)

    def send_cmd(self, action, force_xy_N, answers_seq: int) -> Optional[int]:
        """Send a CMD answering the OBS with sequence ``answers_seq``: ``action`` [action_dim] clipped to
        [−1, 1], ``force_xy_N`` [disturbance_dim] (newtons) clipped to ±min(max_force_N, robot's limit).
        Returns its sequence number, or None (counted ``cmds_inactive``) when no episode is active.
        A non-finite value is never sent: the link safe-stops and raises ValueError."""
        self._require_open()
        cfg = self.config
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        f = np.asarray(force_xy_N, dtype=np.float64).reshape(-1)
        if a.shape != (cfg.action_dim,) or f.shape != (cfg.disturbance_dim,):
            raise ValueError(f"send_cmd expects action [{cfg.action_dim}] and force [{cfg.disturbance_dim}], "
                             f"got {a.shape} and {f.shape}")
        answers_seq = _check_uint("answers_seq", answers_seq, _U32)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(f))):
            self._stop(Reason.NONFINITE_COMMAND, "nonfinite_command")
            raise ValueError(f"non-finite command (action {a}, force {f}); safe stop sent instead")
        if self._phase != "active" or self._token is None:
            self._c["cmds_inactive"] += 1
            return None
        limit = self._force_limit()
        a32 = np.clip(a, -ACTION_LIMIT, ACTION_LIMIT).astype(_F32)
        f32 = np.clip(f, -limit, limit).astype(_F32)
        if np.any(a32 != a.astype(_F32)) or np.any(f32 != f.astype(_F32)):
            self._c["cmds_clipped"] += 1
        now = self._clock()
        seq = self._send_cmd_packet(answers_seq, a32, f32)
        self._c["cmds_sent"] += 1
        self._last_cmd = (answers_seq, a32, f32)
        self._last_cmd_sent = self._watch_ref = now
        return seq

    def transition_valid(self, prev: Obs, nxt: Obs) -> bool:
        """True iff ``nxt`` is the observation that resulted from a command this link sent answering
        ``prev``: same session and episode, the next step, and ``nxt.last_cmd_seq`` one of those CMDs.
        The host loop stores a transition only when this holds (docs §5.5)."""
        if prev is None or nxt is None or prev.token != nxt.token or prev.episode != nxt.episode:
            return False
        return nxt.step == prev.step + 1 and nxt.last_cmd_seq in self._cmd_seqs.get(prev.seq, ())

    def estop(self, reason: int = Reason.OPERATOR) -> None:
        """Safe stop: a zero-stride CMD (zero action and force) then ESTOP ×estop_repeats; the episode ends.
        Use Reason.EPISODE_END at the end of every episode so that the robot stands while the host learns."""
        self._require_open()
        self._stop(int(reason), _reason_name(int(reason)))

    def close(self) -> None:
        """Safe-stop an active episode, send BYE (twice), close the socket. Idempotent."""
        if self._ep.closed:
            return
        try:
            if self._phase in ("active", "resetting"):
                self._stop(Reason.HOST_SHUTDOWN, "host_shutdown")
            if self._token is not None:
                for _ in range(2):
                    self._send(Bye(seq=0, token=self._token, timestamp=0.0, reason=Reason.HOST_SHUTDOWN))
            self._token = None
        finally:
            self._ep.close()

    def __enter__(self) -> "HostLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- internals ------------------------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._ep.closed:
            raise RuntimeError("HostLink is closed")

    def _nonzero_counters(self) -> Dict[str, int]:
        return {k: v for k, v in self._c.items() if v}

    def _force_limit(self) -> float:
        lim = self.config.max_force_N
        return lim if self.robot_max_force_N is None else min(lim, self.robot_max_force_N)

    def _next_seq(self) -> int:
        if self._seq >= _U32:
            raise RuntimeError("sequence numbers exhausted (2^32-1 packets); create a new HostLink")
        self._seq += 1
        return self._seq

    def _send(self, msg: AnyMessage) -> int:
        seq = self._next_seq()
        data = encode(dataclasses.replace(msg, seq=seq, timestamp=self._clock()))
        self._ep.send(data, self.robot_addr)
        return seq

    def _send_cmd_packet(self, answers_seq: int, a32: np.ndarray, f32: np.ndarray) -> int:
        seq = self._send(Cmd(seq=0, token=self._token, timestamp=0.0, episode=self._episode,
                             answers_seq=answers_seq, action=a32, force_N=f32))
        self._cmd_seqs.setdefault(answers_seq, []).append(seq)
        self._cmd_seqs.move_to_end(answers_seq)
        while len(self._cmd_seqs) > 8:
            self._cmd_seqs.popitem(last=False)
        return seq

    def _resend_cmd(self) -> None:
        answers_seq, a32, f32 = self._last_cmd
        self._send_cmd_packet(answers_seq, a32, f32)
        self._c["cmds_resent"] += 1
        self._last_cmd_sent = self._clock()  # not the safe-stop reference: a resend is no new command

    def _stop(self, reason: int, end_reason: str) -> None:
        if self._token is not None:
            if self._episode >= 1:
                answers = self._last_obs.seq if self._last_obs is not None else 0
                self._send(Cmd(seq=0, token=self._token, timestamp=0.0, episode=self._episode, answers_seq=answers,
                               action=np.zeros(self.config.action_dim, _F32),
                               force_N=np.zeros(self.config.disturbance_dim, _F32)))
            for _ in range(self.config.estop_repeats):
                self._send(Estop(seq=0, token=self._token, timestamp=0.0, episode=self._episode, reason=reason))
        self._c["estops_sent"] += 1
        self._end_episode(end_reason)

    def _end_episode(self, reason: str) -> None:
        if self._phase in ("active", "resetting"):
            self._phase = "ended"
            self.end_reason = reason
        self._last_cmd = None
        self._best = None

    def _start_handshake(self, why: str) -> None:
        if self._phase in ("active",):
            self._end_episode("session_changed")
        self._token = None
        self._nonce = _new_random64()
        self._last_hello = -math.inf
        self._handshake_since = self._clock()

    def _handshake_tick(self) -> None:
        now = self._clock()
        if self._nonce is not None and now - self._handshake_since >= self.config.rehandshake_after_s:
            # no ACK for this nonce for rehandshake_after_s: draw a new one. The robot may hold the old one as
            # used (a copy of our HELLO opened a session for another sender, or its ACKs are lost while it
            # already counts the nonce as spent): retrying it would never be answered (docs §5.2).
            self._nonce = _new_random64()
            self._handshake_since = now
            self._last_hello = -math.inf
            self._c["nonce_refreshes"] += 1
        if self._nonce is not None and now - self._last_hello >= self.config.hello_retry_s:
            self._send(Hello(seq=0, token=0, timestamp=0.0, nonce=self._nonce))
            self._c["hellos_sent"] += 1
            self._last_hello = now

    def _raise_if_incompatible(self) -> None:
        ack = self._incompatible
        if ack is not None:
            self._incompatible = None
            cfg = self.config
            raise IncompatibleRobot(
                f"robot {self.robot_addr[0]}:{self.robot_addr[1]} has obs/action/disturbance dims "
                f"{ack.obs_dim}/{ack.action_dim}/{ack.disturbance_dim}, host expects "
                f"{cfg.obs_dim}/{cfg.action_dim}/{cfg.disturbance_dim}")

    def _deliver(self, obs: Obs) -> Obs:
        self._best = None
        if self._phase == "resetting":
            self._phase = "active"
            self._c["episodes"] += 1
        self._last_step = obs.step
        self._last_obs = obs
        self._c["obs_returned"] += 1
        # the command this OBS reports as applied has arrived: stop resending it
        if self._last_cmd is not None and obs.last_cmd_seq in self._cmd_seqs.get(self._last_cmd[0], ()):
            self._last_cmd = None
        if obs.terminated:
            self._end_episode("robot_terminated")
        return obs

    def _pump(self) -> Optional[Obs]:
        """Read every waiting datagram (bounded); return the best OBS candidate for this episode, if any."""
        for data, addr, now in self._ep.recv_ready(self.config.max_drain):
            try:
                self._handle(data, addr, now)
            except Exception:  # last resort: a bug here must not stop a robot's control loop
                self._c["internal_errors"] += 1
        return self._best

    def _handle(self, data: bytes, addr, now: float) -> None:
        c = self._c
        if addr != self.robot_addr:
            c["foreign_sender"] += 1
            return
        try:
            msg = decode(data)
        except DecodeError as err:
            _count_decode_error(c, err)
            return
        if isinstance(msg, Ack):
            self._on_ack(msg, now)
            return
        if not isinstance(msg, (Obs, Estop, Bye)):
            c["unexpected_type"] += 1
            return
        if self._token is None or msg.token != self._token:
            c["bad_token"] += 1
            return
        if isinstance(msg, Bye):
            # Not sequence-filtered: a rebooted robot answers our token with BYE(UNKNOWN_SESSION) from a
            # fresh sequence counter. Token and address must still match.
            c["accepted"] += 1
            c["bye_received"] += 1
            self._token = None
            self._session_nonce = None
            self._end_episode("robot_bye_" + _reason_name(msg.reason))
            return
        verdict = self._robot_seq.check(msg.seq)
        if verdict is not None:
            c[verdict] += 1
            return
        self._last_robot_packet = now
        if isinstance(msg, Estop):
            if msg.episode not in (0, self._episode):
                c["stale"] += 1
                return
            c["accepted"] += 1
            c["estop_received"] += 1
            self._end_episode("robot_estop_" + _reason_name(msg.reason))
            return
        # OBS
        age = self._age.age(now, msg.timestamp)
        if msg.obs.size != self.config.obs_dim:
            c["bad_dims"] += 1
            return
        if (self._phase not in ("active", "resetting") or msg.episode != self._episode
                or msg.step <= self._last_step or (self.config.max_age_s is not None and age > self.config.max_age_s)):
            c["stale"] += 1
            return
        c["accepted"] += 1
        self._watch_ref = max(self._watch_ref, now)
        best = self._best
        if best is None or msg.step > best.step:
            if best is not None:
                c["superseded"] += 1
            self._best = msg
        else:
            c["stale"] += 1  # an older step than one already waiting: it lost the race

    def _on_ack(self, msg: Ack, now: float) -> None:
        c = self._c
        if self._nonce is None or msg.nonce != self._nonce:
            # a late or duplicated ACK of a handshake that is already done (or never ours)
            c["duplicate" if msg.nonce == self._session_nonce and msg.token == self._token else "stale"] += 1
            return
        cfg = self.config
        if (msg.obs_dim, msg.action_dim, msg.disturbance_dim) != (cfg.obs_dim, cfg.action_dim, cfg.disturbance_dim):
            c["incompatible"] += 1
            self._incompatible = msg
            return
        c["accepted"] += 1
        c["sessions"] += 1
        if self._had_session:
            c["session_changes"] += 1
        self._had_session = True
        if self._phase == "active":
            self._end_episode("session_changed")
        self._token, self._session_nonce, self._nonce = msg.token, msg.nonce, None
        self._robot_seq = _SeqWindow()
        self._robot_seq.check(msg.seq)
        self._age = _AgeEstimator()
        self._last_robot_packet = now
        self.control_period_s = msg.control_period_s
        self.robot_max_force_N = msg.max_force_N


# --------------------------------------------------------------------------------------------------------
# Robot side
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RobotLinkConfig:
    """Behaviour of :class:`RobotLink` (docs/link_protocol.md §5, §7). Times in seconds."""

    obs_dim: int = OBS_DIM  # announced in the ACK
    action_dim: int = ACTION_DIM
    disturbance_dim: int = DISTURBANCE_DIM
    control_period_s: float = CONTROL_PERIOD_S
    max_force_N: float = FORCE_LIMIT_N  # announced; incoming forces are clipped to it
    # lock-step: a CMD answering an older OBS than the latest is a retransmission -> resend the latest OBS
    # instead of returning it, and at most one CMD per OBS step is returned (docs §5.7)
    lockstep: bool = False
    session_timeout_s: float = 2.0  # a HELLO from another address is refused while the host spoke this recently
    max_age_s: Optional[float] = 0.25  # drop a CMD older than this beyond the best delay seen (None: off)
    allowed_hosts: Optional[Tuple[str, ...]] = None  # IPv4 addresses allowed to open a session (None: any)
    unknown_session_reply_s: float = 0.1  # at most one BYE(UNKNOWN_SESSION) per this period
    max_drain: int = 256

    def __post_init__(self):
        for name in ("obs_dim", "action_dim", "max_drain"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"RobotLinkConfig.{name} must be an integer >= 1, got {v!r}")
        if not isinstance(self.disturbance_dim, int) or self.disturbance_dim < 0:
            raise ValueError(f"RobotLinkConfig.disturbance_dim must be an integer >= 0, got {self.disturbance_dim!r}")
        try:
            _validate_dims(self.obs_dim, self.action_dim, self.disturbance_dim, err=ValueError)
        except ValueError as e:
            raise ValueError(f"RobotLinkConfig dimensions: {e}") from None
        if not (isinstance(self.max_force_N, (int, float)) and 0 <= self.max_force_N <= FORCE_LIMIT_N):
            raise ValueError(f"RobotLinkConfig.max_force_N must be in [0, {FORCE_LIMIT_N}], got {self.max_force_N!r}")
        for name in ("control_period_s", "session_timeout_s", "unknown_session_reply_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"RobotLinkConfig.{name} must be a finite number > 0, got {v!r}")
        if self.max_age_s is not None and not (isinstance(self.max_age_s, (int, float)) and self.max_age_s > 0):
            raise ValueError(f"RobotLinkConfig.max_age_s must be None or > 0, got {self.max_age_s!r}")
        if self.allowed_hosts is not None:
            if isinstance(self.allowed_hosts, str) or not all(isinstance(h, str) for h in self.allowed_hosts):
                raise ValueError(f"RobotLinkConfig.allowed_hosts must be a tuple of IPv4 strings, got "
                                 f"{self.allowed_hosts!r}")
            object.__setattr__(self, "allowed_hosts", tuple(self.allowed_hosts))


_ROBOT_COUNTERS = _COMMON_COUNTERS + (
    "no_session", "hello_refused", "acks_resent", "resets", "duplicate_reset", "cmds", "late_cmd", "duplicate_cmd",
    "cmd_after_stop", "forces_clipped", "obs_sent", "obs_resent", "obs_no_episode", "unknown_session_replies",
    "restarts",
)


@dataclass
class _LatestObs:
    episode: int
    step: int
    first_seq: int  # seq of the first transmission of this step's OBS
    fields: dict
    answered: bool = False  # lock-step: a CMD answering it has been returned


class RobotLink:
    """Robot side of the link (docs/link_protocol.md §5, §8): the server ``envs.quadruped_sim`` runs, and the
    reference for a real robot's implementation. Lock-step robot::

        robot = RobotLink(("0.0.0.0", DEFAULT_ROBOT_PORT), lockstep=True)
        while running:
            msg = robot.poll(timeout=0.05)
            if isinstance(msg, (Hello, Estop, Bye)): safe_stop()          # new session / stop / host gone
            elif isinstance(msg, Reset):  o = sim.reset(); robot.send_obs(o, step=0, robot_time=t, phase=p, first=True)
            elif isinstance(msg, Cmd):    o = sim.step(msg.action, msg.force_N); robot.send_obs(o, step=k, ...)
            if robot.host_silent_s() > 0.5: safe_stop()                   # the robot's own watchdog

    In real-time mode (``lockstep=False``) every valid CMD is returned; the robot applies the latest one on
    each control tick and calls :meth:`send_obs` every control period. ``poll`` answers HELLO itself (with
    an ACK) and returns the Hello only when it opened a new session. Never raises on network input.
    """

    def __init__(self, bind_addr: Tuple[str, int] = ("0.0.0.0", DEFAULT_ROBOT_PORT), *,
                 config: Optional[RobotLinkConfig] = None, clock: Callable[[], float] = time.monotonic,
                 **overrides) -> None:
        config = config if config is not None else RobotLinkConfig()
        self.config = dataclasses.replace(config, **overrides) if overrides else config
        self._c: Dict[str, int] = {k: 0 for k in _ROBOT_COUNTERS}
        self._ep = _Endpoint(bind_addr, self._c, clock)
        self._clock = clock
        self._forget()

    def _forget(self) -> None:
        self._seq = 0
        self._host: Optional[Tuple[str, int]] = None
        self._token: Optional[int] = None
        self._nonce: Optional[int] = None
        self._ack_bytes: Optional[bytes] = None
        self._host_seq = _SeqWindow()
        self._age = _AgeEstimator()
        self._last_host_packet = -math.inf
        self._confirmed = False  # the session's host has used its token (a RESET/CMD/ESTOP/BYE passed)
        self._episode: Optional[int] = None
        self._stopped = False
        self._latest: Optional[_LatestObs] = None
        self._last_cmd_seq = 0
        self._last_unknown_reply = -math.inf
        self._old_nonces: deque = deque(maxlen=64)  # nonces of past sessions: their late HELLOs are stale

    # ---- properties -----------------------------------------------------------------------------------

    @property
    def address(self) -> Tuple[str, int]:
        return self._ep.address

    @property
    def counters(self) -> Dict[str, int]:
        return dict(self._c)

    @property
    def session_active(self) -> bool:
        return self._token is not None

    @property
    def host_addr(self) -> Optional[Tuple[str, int]]:
        return self._host

    @property
    def session_token(self) -> Optional[int]:
        return self._token

    @property
    def episode(self) -> Optional[int]:
        """Current episode id (from the last RESET), None without one."""
        return self._episode

    @property
    def stopped(self) -> bool:
        """True after an ESTOP for the current episode (CMDs are then ignored until the next RESET)."""
        return self._stopped

    @property
    def last_cmd_seq(self) -> int:
        """Sequence number of the last CMD returned by poll in this episode (0 if none): reported in OBS."""
        return self._last_cmd_seq

    @property
    def latest_obs_seq(self) -> Optional[int]:
        """Sequence number of the latest OBS sent (its latest transmission)."""
        return self._latest.fields["seq"] if self._latest is not None else None

    def host_silent_s(self) -> float:
        """Seconds since the last valid packet from the host (inf without a session): the robot's watchdog."""
        return self._clock() - self._last_host_packet if self._token is not None else math.inf

    # ---- public API -----------------------------------------------------------------------------------

    def poll(self, timeout: float = 0.0) -> Optional[AnyMessage]:
        """Wait up to ``timeout`` s for the next message the robot must act on: Hello (a new session: stop
        and wait for RESET), Reset (a new episode: reset, then send_obs(..., first=True)), Cmd (apply it;
        forces already clipped to max_force_N), Estop (safe stop until the next Reset) or Bye (the host
        left: safe stop). Returns None on timeout. Other packets are handled or dropped and counted."""
        self._require_open()
        deadline = self._clock() + max(0.0, float(timeout))
        drained = 0
        while True:
            got = False
            for data, addr, now in self._ep.recv_ready(1):
                got = True
                try:
                    msg = self._handle(data, addr, now)
                except Exception:  # last resort: a bug here must not stop the robot's loop
                    self._c["internal_errors"] += 1
                    msg = None
                if msg is not None:
                    return msg
            now = self._clock()
            if got:
                # keep reading what is already waiting (poll(0) drains); a flood ends at the deadline
                drained += 1
                if drained < self.config.max_drain or now < deadline:
                    continue
                return None
            if now >= deadline:
                return None
            self._ep.wait(deadline - now)

    def send_obs(self, obs, *, step: int, robot_time: float, phase: float, first: bool = False,
                 terminated: bool = False, last_cmd_seq: Optional[int] = None) -> Optional[int]:
        """Send an OBS of the current episode; returns its sequence number, or None (counted
        ``obs_no_episode``) without a session/episode. ``last_cmd_seq`` defaults to the last CMD returned
        by poll in this episode (the one applied). Raises ValueError on a wrong size or a non-finite value."""
        self._require_open()
        arr = np.array(obs, dtype=np.float64).reshape(-1)  # a copy: a resend must not see later edits
        if arr.size != self.config.obs_dim:
            raise ValueError(f"send_obs expects {self.config.obs_dim} values, got {arr.size}")
        if self._token is None or self._episode is None:
            self._c["obs_no_episode"] += 1
            return None
        fields = dict(token=self._token, episode=self._episode, step=_check_uint("step", step, _U32),
                      last_cmd_seq=self._last_cmd_seq if last_cmd_seq is None else last_cmd_seq,
                      robot_time=float(robot_time), phase=float(phase), obs=arr, first=bool(first),
                      terminated=bool(terminated))
        seq = self._next_seq()
        fields["seq"] = seq
        data = encode(Obs(timestamp=self._clock(), **fields))
        if self._latest is not None and self._latest.episode == self._episode and self._latest.step == step:
            self._latest.fields = fields  # a repeat of the same step keeps its first seq
        else:
            self._latest = _LatestObs(self._episode, step, seq, fields)
        self._ep.send(data, self._host)
        self._c["obs_sent"] += 1
        if terminated:
            self._stopped = True  # the episode is over: its commands are ignored until the next RESET
        return seq

    def send_estop(self, reason: int = Reason.ROBOT_FAULT) -> bool:
        """Tell the host the robot stopped (it fell, hit a limit, its watchdog fired). Sent twice."""
        self._require_open()
        if self._token is None:
            return False
        for _ in range(2):
            self._send(Estop(seq=0, token=self._token, timestamp=0.0, episode=self._episode or 0, reason=int(reason)))
        self._stopped = True
        return True

    def send_bye(self, reason: int = Reason.ROBOT_SHUTDOWN) -> bool:
        """End the session from the robot side (the host must handshake again)."""
        self._require_open()
        if self._token is None:
            return False
        for _ in range(2):
            self._send(Bye(seq=0, token=self._token, timestamp=0.0, reason=int(reason)))
        self._forget_session()
        return True

    def restart(self) -> None:
        """Forget the session, token, episode and sequence counter, as a reboot would (tests and the
        simulated robot use it to simulate a robot restart). Counters are kept."""
        self._require_open()
        self._c["restarts"] += 1
        self._forget()

    def close(self) -> None:
        if not self._ep.closed:
            try:
                if self._token is not None:
                    self._send(Bye(seq=0, token=self._token, timestamp=0.0, reason=Reason.ROBOT_SHUTDOWN))
            finally:
                self._ep.close()

    def __enter__(self) -> "RobotLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- internals ------------------------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._ep.closed:
            raise RuntimeError("RobotLink is closed")

    def _next_seq(self) -> int:
        if self._seq >= _U32:
            raise RuntimeError("sequence numbers exhausted (2^32-1 packets); restart the session")
        self._seq += 1
        return self._seq

    def _send(self, msg: AnyMessage, addr=None) -> bytes:
        data = encode(dataclasses.replace(msg, seq=self._next_seq(), timestamp=self._clock()))
        self._ep.send(data, addr if addr is not None else self._host)
        return data

    def _forget_session(self) -> None:
        self._host = self._token = self._nonce = self._ack_bytes = None
        self._episode, self._latest, self._stopped, self._last_cmd_seq = None, None, False, 0

    def _reply_unknown_session(self, msg: AnyMessage, addr, now: float) -> None:
        """BYE(UNKNOWN_SESSION) echoing the sender's token, rate-limited: the host learns at once that it must
        handshake again (docs §5.6). Carries no information a sender of that token did not have."""
        if not isinstance(msg, Bye) and now - self._last_unknown_reply >= self.config.unknown_session_reply_s:
            self._last_unknown_reply = now
            self._send(Bye(seq=0, token=msg.token, timestamp=0.0, reason=Reason.UNKNOWN_SESSION), addr)
            self._c["unknown_session_replies"] += 1

    def _allowed(self, addr) -> bool:
        return self.config.allowed_hosts is None or addr[0] in self.config.allowed_hosts

    def _resend_latest(self) -> None:
        latest = self._latest
        fields = dict(latest.fields, seq=self._next_seq())
        latest.fields = fields
        self._ep.send(encode(Obs(timestamp=self._clock(), **fields)), self._host)
        self._c["obs_resent"] += 1

    def _handle(self, data: bytes, addr, now: float) -> Optional[AnyMessage]:
        c = self._c
        if not self._allowed(addr):
            c["foreign_sender"] += 1
            return None
        try:
            msg = decode(data)
        except DecodeError as err:
            _count_decode_error(c, err)
            return None
        if isinstance(msg, Hello):
            return self._on_hello(msg, addr, now)
        if not isinstance(msg, (Cmd, Reset, Estop, Bye)):
            c["unexpected_type"] += 1
            return None
        if self._token is None:
            c["no_session"] += 1
            self._reply_unknown_session(msg, addr, now)
            return None
        if addr != self._host:
            c["foreign_sender"] += 1
            return None
        if msg.token != self._token:
            c["bad_token"] += 1
            # our host uses a token we did not issue (we rebooted, or it missed our last ACK)
            self._reply_unknown_session(msg, addr, now)
            return None
        verdict = self._host_seq.check(msg.seq)
        if verdict is not None:
            c[verdict] += 1
            return None
        self._last_host_packet = now
        self._confirmed = True
        if isinstance(msg, Bye):
            c["accepted"] += 1
            c["bye_received"] += 1
            self._forget_session()
            return msg
        if isinstance(msg, Estop):
            # honoured unless it is about an older episode (a stop is never dropped for being "too new")
            if msg.episode != 0 and self._episode is not None and msg.episode < self._episode:
                c["stale"] += 1
                return None
            c["accepted"] += 1
            c["estop_received"] += 1
            self._stopped = True
            return msg
        if isinstance(msg, Reset):
            if msg.episode == self._episode:
                # a retransmitted RESET: re-send the first OBS if the host may have missed it
                c["duplicate_reset"] += 1
                latest = self._latest
                if latest is not None and latest.episode == msg.episode and latest.fields["first"] and not latest.answered:
                    self._resend_latest()
                return None
            c["accepted"] += 1
            c["resets"] += 1
            self._episode, self._stopped, self._latest, self._last_cmd_seq = msg.episode, False, None, 0
            return msg
        # CMD
        age = self._age.age(now, msg.timestamp)
        cfg = self.config
        if msg.action.size != cfg.action_dim or msg.force_N.size != cfg.disturbance_dim:
            c["bad_dims"] += 1
            return None
        if msg.episode != self._episode or (cfg.max_age_s is not None and age > cfg.max_age_s):
            c["stale"] += 1
            return None
        if self._stopped:
            c["cmd_after_stop"] += 1
            return None
        latest = self._latest
        if cfg.lockstep:
            if latest is None or latest.episode != self._episode:
                c["stale"] += 1  # nothing it could answer yet
                return None
            if msg.answers_seq < latest.first_seq:
                c["late_cmd"] += 1  # answers an older step: the host missed our latest OBS
                self._resend_latest()
                return None
            if latest.answered:
                c["duplicate_cmd"] += 1
                return None
            latest.answered = True
        elif latest is not None and msg.answers_seq >= latest.first_seq:
            latest.answered = True
        c["accepted"] += 1
        c["cmds"] += 1
        lim = cfg.max_force_N
        if np.any(np.abs(msg.force_N) > lim):
            c["forces_clipped"] += 1
            msg = dataclasses.replace(msg, force_N=np.clip(msg.force_N, -lim, lim).astype(_F32))
        self._last_cmd_seq = msg.seq
        return msg

    def _on_hello(self, msg: Hello, addr, now: float) -> Optional[Hello]:
        c = self._c
        if not self._allowed(addr):
            c["hello_refused"] += 1
            return None
        if self._token is not None and addr == self._host and msg.nonce == self._nonce:
            # the host missed our ACK: send the same one again (idempotent)
            self._ep.send(self._ack_bytes, addr)
            c["acks_resent"] += 1
            return None
        # a session is live once its host has used the token (an ACKed HELLO alone does not hold the robot:
        # a copied or spoofed HELLO must not lock the real host out) and while it keeps speaking
        live = (self._token is not None and self._confirmed
                and now - self._last_host_packet < self.config.session_timeout_s)
        if live and addr != self._host:
            c["hello_refused"] += 1  # someone else while our host is alive: never hijack a live session
            return None
        if msg.nonce in self._old_nonces:
            c["stale"] += 1  # a delayed copy of a HELLO whose handshake is over: not a new request
            return None
        c["accepted"] += 1
        c["sessions"] += 1
        old = self._token
        self._forget_session()
        token = _new_random64()
        while token == old:
            token = _new_random64()
        self._host, self._token, self._nonce = addr, token, msg.nonce
        self._confirmed = False
        self._old_nonces.append(msg.nonce)
        self._host_seq = _SeqWindow()
        self._host_seq.check(msg.seq)
        self._age = _AgeEstimator()
        self._last_host_packet = now
        cfg = self.config
        self._ack_bytes = self._send(Ack(seq=0, token=token, timestamp=0.0, nonce=msg.nonce, obs_dim=cfg.obs_dim,
                                         action_dim=cfg.action_dim, disturbance_dim=cfg.disturbance_dim,
                                         control_period_s=cfg.control_period_s, max_force_N=cfg.max_force_N))
        return msg


__all__ = [
    "PROTOCOL_VERSION", "MAGIC", "DEFAULT_ROBOT_PORT", "MAX_DATAGRAM", "HEADER_SIZE", "CRC_SIZE", "MAX_PAYLOAD",
    "FORCE_LIMIT_N", "ACTION_LIMIT", "MAX_OBS_DIM", "MAX_CMD_FLOATS", "OBS_FIRST", "OBS_TERMINATED",
    "MsgType", "Reason", "LinkError", "DecodeError", "Oversized", "BadLength", "BadMagic", "BadVersion",
    "BadChecksum", "UnknownType", "BadPayload", "NonFinite", "HandshakeError", "IncompatibleRobot",
    "Message", "Hello", "Ack", "Obs", "Cmd", "Reset", "Estop", "Bye", "pack_frame", "encode", "decode",
    "encode_hello", "encode_ack", "encode_obs", "encode_cmd", "encode_reset", "encode_estop", "encode_bye",
    "HostLinkConfig", "HostLink", "RobotLinkConfig", "RobotLink",
]
