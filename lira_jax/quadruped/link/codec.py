"""The link's wire format: constants, message types, errors, the message dataclasses, ``encode`` and ``decode``.

Pure functions over bytes (no sockets), with the standard library and numpy only. Layouts and limits:
docs/link_protocol.md §1 (constants), §2 (framing), §3 (the order of the receiver's checks) and §4 (messages).
:func:`decode` raises only a :class:`DecodeError` subclass, whatever the bytes.
"""
from __future__ import annotations

import enum
import math
import struct
import zlib
from dataclasses import dataclass
from typing import ClassVar, Optional, Union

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

#: Largest values of the unsigned fields (u16, u32: sequence numbers, u64: tokens and nonces).
U16, U32, U64 = 0xFFFF, 0xFFFFFFFF, 0xFFFFFFFFFFFFFFFF

# payload layouts (fixed parts; arrays of float32 follow where noted)
_HELLO = struct.Struct("<Q")  # nonce
_ACK = struct.Struct("<QHHHff")  # nonce, obs_dim, action_dim, disturbance_dim, control_period_s, max_force_N
_OBS = struct.Struct("<IIIdfH")  # episode, step, last_cmd_seq, robot_time, phase, n  (+ n float32)
_CMD = struct.Struct("<IIHH")  # episode, answers_seq, n_action, n_force  (+ n_action + n_force float32)
_RESET = struct.Struct("<I")  # episode
_ESTOP = struct.Struct("<IH")  # episode (0 = whatever is current), reason
_BYE = struct.Struct("<H")  # reason
#: Dtype of every float array on the wire.
F32 = np.dtype("<f4")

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
    COMMANDS_IGNORED = 10  # host -> robot: the robot's last_cmd_seq stopped advancing (docs §5.4)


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


def check_uint(name: str, value, limit: int) -> int:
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
        out = arr.astype(F32)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be finite in float32, got {arr}")
    if bound is not None and np.any(np.abs(out) > bound):
        raise ValueError(f"{name} must be within ±{bound}, got {arr}")
    return out


def encode(msg: AnyMessage) -> bytes:
    """Encode a message dataclass into one datagram. Raises ``ValueError`` for values the format can't
    carry (out-of-range integers, non-finite floats, a token on HELLO or none elsewhere, ...)."""
    seq = check_uint("seq", msg.seq, U32)
    token = check_uint("token", msg.token, U64)
    ts = _check_float("timestamp", msg.timestamp)
    if isinstance(msg, Hello):
        if token != 0:
            raise ValueError(f"HELLO carries token 0, got {token}")
    elif token == 0:
        raise ValueError(f"{type(msg).__name__} needs a nonzero session token")
    flags = 0
    if isinstance(msg, Hello):
        payload = _HELLO.pack(check_uint("nonce", msg.nonce, U64))
    elif isinstance(msg, Ack):
        dims = [check_uint(n, getattr(msg, n), U16) for n in ("obs_dim", "action_dim", "disturbance_dim")]
        _validate_dims(*dims, err=ValueError)
        period = _check_float("control_period_s", msg.control_period_s)
        force = _check_float("max_force_N", msg.max_force_N)
        if not period > 0 or not 0 <= force <= FORCE_LIMIT_N:
            raise ValueError(f"control_period_s must be > 0 and max_force_N in [0, {FORCE_LIMIT_N}], "
                             f"got {period}, {force}")
        payload = _ACK.pack(check_uint("nonce", msg.nonce, U64), *dims, period, force)
    elif isinstance(msg, Obs):
        obs = _as_f32("obs", msg.obs, max_len=MAX_OBS_DIM)
        _as_f32("phase", [msg.phase], max_len=1)
        payload = _OBS.pack(check_uint("episode", msg.episode, U32), check_uint("step", msg.step, U32),
                            check_uint("last_cmd_seq", msg.last_cmd_seq, U32),
                            _check_float("robot_time", msg.robot_time), float(msg.phase), obs.size) + obs.tobytes()
        flags = (OBS_FIRST if msg.first else 0) | (OBS_TERMINATED if msg.terminated else 0)
    elif isinstance(msg, Cmd):
        action = _as_f32("action", msg.action, max_len=MAX_CMD_FLOATS, bound=ACTION_LIMIT)
        force = np.asarray(msg.force_N, dtype=np.float64).reshape(-1)
        force = (_as_f32("force_N", force, max_len=MAX_CMD_FLOATS, bound=FORCE_LIMIT_N) if force.size
                 else force.astype(F32))
        if action.size + force.size > MAX_CMD_FLOATS:
            raise ValueError(f"action + force must have at most {MAX_CMD_FLOATS} elements")
        payload = _CMD.pack(check_uint("episode", msg.episode, U32), check_uint("answers_seq", msg.answers_seq, U32),
                            action.size, force.size) + action.tobytes() + force.tobytes()
    elif isinstance(msg, Reset):
        payload = _RESET.pack(check_uint("episode", msg.episode, U32))
    elif isinstance(msg, Estop):
        payload = _ESTOP.pack(check_uint("episode", msg.episode, U32), check_uint("reason", msg.reason, U16))
    elif isinstance(msg, Bye):
        payload = _BYE.pack(check_uint("reason", msg.reason, U16))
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
    arr = np.frombuffer(payload, dtype=F32, count=count, offset=offset).copy()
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


__all__ = [
    "PROTOCOL_VERSION", "MAGIC", "DEFAULT_ROBOT_PORT", "MAX_DATAGRAM", "HEADER", "CRC", "HEADER_SIZE", "CRC_SIZE",
    "MAX_PAYLOAD", "FORCE_LIMIT_N", "ACTION_LIMIT", "MAX_OBS_DIM", "MAX_CMD_FLOATS", "OBS_FIRST", "OBS_TERMINATED",
    "MsgType", "Reason", "LinkError", "DecodeError", "Oversized", "BadLength", "BadMagic", "BadVersion",
    "BadChecksum", "UnknownType", "BadPayload", "NonFinite", "HandshakeError", "IncompatibleRobot",
    "Message", "Hello", "Ack", "Obs", "Cmd", "Reset", "Estop", "Bye", "AnyMessage", "pack_frame", "encode", "decode",
    "encode_hello", "encode_ack", "encode_obs", "encode_cmd", "encode_reset", "encode_estop", "encode_bye",
]
