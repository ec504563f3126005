"""Tests of lira_jax.quadruped.link (codec, HostLink, RobotLink) and lira_jax.quadruped.faults (fault proxy).

Loopback (127.0.0.1) and ephemeral ports only; every thread started here is joined before the test ends.
"""
from __future__ import annotations

import itertools
import math
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib

import numpy as np
import pytest

from lira_jax.quadruped import faults as F
from lira_jax.quadruped import link as L

LO = ("127.0.0.1", 0)
OBS84 = np.linspace(-3.0, 3.0, 84).astype(np.float32)


# ------------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------------


def valid_packets():
    """One valid datagram of every type (plus variants), with the message it encodes."""
    msgs = [
        L.Hello(seq=1, token=0, timestamp=12.5, nonce=0xDEADBEEF12345678),
        L.Ack(seq=2, token=0xABCDEF0123456789, timestamp=1.0, nonce=7, obs_dim=84, action_dim=4, disturbance_dim=2,
              control_period_s=0.05, max_force_N=150.0),
        L.Obs(seq=3, token=99, timestamp=-4.0, episode=5, step=17, last_cmd_seq=41, robot_time=1234.5678, phase=0.25,
              obs=OBS84, first=False, terminated=False),
        L.Obs(seq=4, token=99, timestamp=0.0, episode=6, step=0, last_cmd_seq=0, robot_time=0.0, phase=0.0,
              obs=np.ones(84, np.float32), first=True, terminated=True),
        L.Obs(seq=5, token=99, timestamp=0.0, episode=1, step=2**32 - 1, last_cmd_seq=2**32 - 1, robot_time=1e9,
              phase=0.999, obs=np.full(L.MAX_OBS_DIM, -1e30, np.float32), first=False, terminated=True),
        L.Cmd(seq=6, token=99, timestamp=3.0, episode=5, answers_seq=3,
              action=np.array([1.0, -1.0, 0.5, -0.25], np.float32), force_N=np.array([150.0, -150.0], np.float32)),
        L.Cmd(seq=7, token=99, timestamp=3.0, episode=5, answers_seq=3, action=np.array([0.1], np.float32),
              force_N=np.zeros(0, np.float32)),
        L.Reset(seq=8, token=99, timestamp=3.0, episode=2**32 - 1),
        L.Estop(seq=9, token=99, timestamp=3.0, episode=0, reason=L.Reason.OBS_TIMEOUT),
        L.Estop(seq=10, token=99, timestamp=3.0, episode=12, reason=4321),
        L.Bye(seq=2**32 - 1, token=2**64 - 1, timestamp=3.0, reason=L.Reason.HOST_SHUTDOWN),
    ]
    return [(m, L.encode(m)) for m in msgs]


def assert_same(a, b):
    assert type(a) is type(b)
    for f in a.__dataclass_fields__:
        x, y = getattr(a, f), getattr(b, f)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert np.array_equal(np.asarray(x, np.float32), np.asarray(y, np.float32)), f
        elif isinstance(x, float):
            assert float(np.float32(x)) == pytest.approx(y, rel=1e-7) or x == y, f
        else:
            assert x == y, f


def frame_obs(payload_fields=None, n=None, floats=None, flags=0, token=99, seq=3, ts=0.0):
    """An OBS frame with a raw payload (valid CRC), for building malformed-but-well-framed cases."""
    f = dict(episode=1, step=0, last_cmd=0, robot_time=0.0, phase=0.0)
    f.update(payload_fields or {})
    floats = OBS84 if floats is None else np.asarray(floats, np.float32)
    n = len(floats) if n is None else n
    payload = struct.pack("<IIIdfH", f["episode"], f["step"], f["last_cmd"], f["robot_time"], f["phase"], n)
    return L.pack_frame(L.MsgType.OBS, payload + floats.astype("<f4").tobytes(), token=token, seq=seq, timestamp=ts,
                        flags=flags)


def frame_cmd(action, force, na=None, nf=None, token=99):
    action, force = np.asarray(action, "<f4"), np.asarray(force, "<f4")
    payload = struct.pack("<IIHH", 1, 1, len(action) if na is None else na, len(force) if nf is None else nf)
    return L.pack_frame(L.MsgType.CMD, payload + action.tobytes() + force.tobytes(), token=token, seq=1, timestamp=0.0)


def wait_until(pred, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


class ToyRobot:
    """A RobotLink served in a thread with deterministic toy dynamics: the OBS after a CMD carries the
    applied action in obs[0:4], the step in obs[4] and the applied force in obs[5:7]."""

    def __init__(self, **robot_kwargs):
        self.link = L.RobotLink(LO, **robot_kwargs)
        self.restart_request = threading.Event()
        self._stop = threading.Event()
        self.error = None
        self.hellos = self.stops = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def address(self):
        return self.link.address

    def _run(self):
        step = 0
        try:
            while not self._stop.is_set():
                if self.restart_request.is_set():
                    self.restart_request.clear()
                    self.link.restart()
                    step = 0
                m = self.link.poll(0.01)
                if isinstance(m, L.Hello):
                    self.hellos += 1
                elif isinstance(m, (L.Estop, L.Bye)):
                    self.stops += 1
                elif isinstance(m, L.Reset):
                    step = 0
                    self.link.send_obs(np.zeros(84), step=0, robot_time=0.0, phase=0.0, first=True)
                elif isinstance(m, L.Cmd):
                    step += 1
                    o = np.zeros(84)
                    o[0:4], o[4], o[5:7] = m.action, step, m.force_N
                    self.link.send_obs(o, step=step, robot_time=0.05 * step, phase=(step % 8) / 8)
        except BaseException as e:  # surfaced by stop()
            self.error = e

    def stop(self):
        self._stop.set()
        self._thread.join(5.0)
        assert not self._thread.is_alive()
        self.link.close()
        if self.error is not None:
            raise self.error


class FakeRobot:
    """A raw UDP socket playing the robot by hand: answers HELLO with ACK (in a thread), records everything
    else it receives; the test sends crafted packets with send()."""

    def __init__(self, answer_hello=True, dims=(84, 4, 2)):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(LO)
        self.sock.settimeout(0.01)
        self.token = 0x1234567890ABCDEF
        self.answer_hello, self.dims = answer_hello, dims
        self.seq = itertools.count(1)
        self.host = None
        self.received = []
        self.hellos = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def address(self):
        return self.sock.getsockname()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except (socket.timeout, OSError):
                continue
            msg = L.decode(data)
            self.host = addr
            if isinstance(msg, L.Hello):
                self.hellos += 1
                if self.answer_hello:
                    self.sock.sendto(L.encode_ack(token=self.token, seq=next(self.seq), timestamp=time.monotonic(),
                                                  nonce=msg.nonce, obs_dim=self.dims[0], action_dim=self.dims[1],
                                                  disturbance_dim=self.dims[2]), addr)
            else:
                self.received.append(msg)

    def send_raw(self, data):
        self.sock.sendto(data, self.host)

    def obs(self, episode, step, *, seq=None, token=None, first=False, last_cmd_seq=0, ts=None, n=84):
        seq = next(self.seq) if seq is None else seq
        return seq, L.encode_obs(token=self.token if token is None else token, seq=seq,
                                 timestamp=time.monotonic() if ts is None else ts, episode=episode, step=step,
                                 last_cmd_seq=last_cmd_seq, robot_time=0.05 * step, phase=0.0,
                                 obs=np.full(n, float(step)), first=first)

    def send_obs(self, episode, step, **kw):
        seq, data = self.obs(episode, step, **kw)
        self.send_raw(data)
        return seq

    def of_type(self, cls):
        return [m for m in list(self.received) if isinstance(m, cls)]

    def stop(self):
        self._stop.set()
        self._thread.join(5.0)
        self.sock.close()


@pytest.fixture
def fake():
    f = FakeRobot()
    yield f
    f.stop()


def host_for(addr, **kw):
    kw.setdefault("hello_retry_s", 0.02)
    kw.setdefault("reset_retry_s", 0.02)
    return L.HostLink(addr, bind=LO, **kw)


def connected_host_with_episode(fake, **kw):
    """A HostLink whose episode 1 was started against the FakeRobot; returns (host, first obs)."""
    kw.setdefault("obs_timeout_s", 5.0)
    host = host_for(fake.address, **kw)
    host.connect(timeout=2.0)
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("obs", host.reset(timeout=2.0)))
    t.start()
    assert wait_until(lambda: fake.of_type(L.Reset))
    fake.send_obs(1, 0, first=True)
    t.join()
    assert result["obs"] is not None and result["obs"].first and host.episode_active
    return host, result["obs"]


def nonzero(counters):
    return {k: v for k, v in counters.items() if v}


# ------------------------------------------------------------------------------------------------------
# codec
# ------------------------------------------------------------------------------------------------------


def test_round_trip_every_type():
    kinds = set()
    for msg, data in valid_packets():
        out = L.decode(data)
        assert_same(out, msg)
        assert L.encode(out) == data  # decode∘encode is the identity on the bytes, too
        kinds.add(type(msg))
    assert kinds == {L.Hello, L.Ack, L.Obs, L.Cmd, L.Reset, L.Estop, L.Bye}
    # the encode_* helpers produce the same bytes as encode(dataclass)
    assert L.encode_reset(token=99, seq=8, timestamp=3.0, episode=2**32 - 1) == valid_packets()[7][1]


def test_wire_layout_offsets():
    """Pins the byte layout documented in docs/link_protocol.md §2-§3."""
    data = L.encode_obs(token=0x0102030405060708, seq=0x0A0B0C0D, timestamp=2.5, episode=3, step=4, last_cmd_seq=5,
                        robot_time=6.5, phase=0.125, obs=OBS84, first=True, terminated=True)
    assert L.HEADER_SIZE == 30 and L.CRC_SIZE == 4 and L.MAX_DATAGRAM == 512 and L.PROTOCOL_VERSION == 1
    assert len(data) == 30 + 26 + 4 * 84 + 4 == 396
    assert data[0:4] == b"LIRA" and data[4] == 1 and data[5] == L.MsgType.OBS == 3
    assert struct.unpack_from("<H", data, 6)[0] == L.OBS_FIRST | L.OBS_TERMINATED == 3
    assert struct.unpack_from("<Q", data, 8)[0] == 0x0102030405060708
    assert struct.unpack_from("<I", data, 16)[0] == 0x0A0B0C0D
    assert struct.unpack_from("<d", data, 20)[0] == 2.5
    assert struct.unpack_from("<H", data, 28)[0] == 26 + 4 * 84
    assert struct.unpack_from("<IIIdfH", data, 30) == (3, 4, 5, 6.5, 0.125, 84)
    assert np.array_equal(np.frombuffer(data, "<f4", 84, 56), OBS84)
    assert struct.unpack_from("<I", data, 392)[0] == zlib.crc32(data[:392])
    cmd = L.encode_cmd(token=1, seq=1, timestamp=0.0, episode=7, answers_seq=9, action=[0.5, 0, 0, -1], force_N=[10, -20])
    assert len(cmd) == 30 + 12 + 24 + 4 == 70
    assert struct.unpack_from("<IIHH", cmd, 30) == (7, 9, 4, 2)
    assert list(np.frombuffer(cmd, "<f4", 6, 42)) == [0.5, 0, 0, -1, 10, -20]
    ack = L.encode_ack(token=5, seq=1, timestamp=0.0, nonce=11)
    assert len(ack) == 30 + 22 + 4 and struct.unpack_from("<QHHH", ack, 30) == (11, 84, 4, 2)
    assert len(L.encode_hello(seq=1, timestamp=0.0, nonce=3)) == 42
    assert len(L.encode_estop(token=1, seq=1, timestamp=0.0, episode=2, reason=1)) == 40
    assert len(L.encode_bye(token=1, seq=1, timestamp=0.0)) == 36
    assert len(L.encode_reset(token=1, seq=1, timestamp=0.0, episode=1)) == 38


def _bad_cases():
    obs = L.encode_obs(token=99, seq=3, timestamp=0.0, episode=1, step=0, last_cmd_seq=0, robot_time=0.0, phase=0.0,
                       obs=OBS84)
    flipped = bytearray(obs)
    flipped[100] ^= 0x10
    hello = lambda token=0, nonce=5: L.pack_frame(L.MsgType.HELLO, struct.pack("<Q", nonce), token=token, seq=1,
                                                  timestamp=0.0)
    ack = lambda *v: L.pack_frame(L.MsgType.ACK, struct.pack("<QHHHff", *v), token=5, seq=1, timestamp=0.0)
    small = lambda t, payload, token=99, flags=0, ts=0.0: L.pack_frame(t, payload, token=token, seq=1, timestamp=ts,
                                                                        flags=flags)
    nan = float("nan")
    return [
        (L.Oversized, b"\x00" * 513),
        (L.Oversized, obs + b"\x00" * 200),
        (L.Oversized, L.pack_frame(L.MsgType.OBS, b"\x00" * 600, token=99, seq=1, timestamp=0.0)),
        (L.BadLength, b""),
        (L.BadLength, obs[:33]),
        (L.BadLength, obs[:-1]),
        (L.BadLength, obs + b"\x00"),
        (L.BadMagic, b"LIRX" + obs[4:]),
        (L.BadMagic, b"\x00" * 40),
        (L.BadVersion, L.pack_frame(L.MsgType.OBS, obs[30:-4], token=99, seq=3, timestamp=0.0, version=2)),
        (L.BadVersion, L.pack_frame(L.MsgType.OBS, obs[30:-4], token=99, seq=3, timestamp=0.0, version=0)),
        (L.BadChecksum, bytes(flipped)),
        (L.BadChecksum, obs[:-4] + b"\x00\x00\x00\x00"),
        (L.UnknownType, small(0, b"")),
        (L.UnknownType, small(8, b"\x00\x00")),
        (L.UnknownType, small(255, b"")),
        (L.BadPayload, hello(token=3)),  # HELLO with a token
        (L.BadPayload, hello(nonce=0)),
        (L.BadPayload, small(L.MsgType.HELLO, b"\x00" * 7, token=0)),
        (L.BadPayload, small(L.MsgType.OBS, obs[30:-4], token=0)),  # no token where one must be
        (L.BadLength, ack(1, 84, 4, 2, 0.05, 150.0)[:-5]),  # truncated datagram: the length check comes first
        (L.BadPayload, L.pack_frame(L.MsgType.ACK, struct.pack("<QHHHff", 1, 84, 4, 2, 0.05, 150.0)[:-1], token=5,
                                    seq=1, timestamp=0.0)),
        (L.BadPayload, ack(1, 0, 4, 2, 0.05, 150.0)),
        (L.BadPayload, ack(1, 200, 4, 2, 0.05, 150.0)),
        (L.BadPayload, ack(1, 84, 0, 2, 0.05, 150.0)),
        (L.BadPayload, ack(1, 84, 100, 100, 0.05, 150.0)),
        (L.BadPayload, ack(1, 84, 4, 2, 0.0, 150.0)),
        (L.BadPayload, ack(1, 84, 4, 2, -0.05, 150.0)),
        (L.BadPayload, ack(1, 84, 4, 2, 0.05, 151.0)),
        (L.BadPayload, small(L.MsgType.OBS, b"\x00" * 25)),
        (L.BadPayload, frame_obs(n=0, floats=[])),
        (L.BadPayload, frame_obs(n=85)),  # declared 85 floats, carries 84
        (L.BadPayload, frame_obs(n=83)),
        (L.BadPayload, frame_obs(flags=0x4)),  # undefined OBS flag
        (L.BadPayload, small(L.MsgType.CMD, b"\x00" * 11)),
        (L.BadPayload, frame_cmd([1.5, 0, 0, 0], [0, 0])),  # action beyond ±1
        (L.BadPayload, frame_cmd([0, 0, 0, 0], [0, 150.01])),  # force beyond ±150 N
        (L.BadPayload, frame_cmd([], [0, 0])),  # no action
        (L.BadPayload, frame_cmd([0, 0, 0, 0], [0, 0], na=5)),
        (L.BadPayload, L.pack_frame(L.MsgType.CMD, frame_cmd([0] * 4, [0] * 2)[30:-4], token=99, seq=1,
                                    timestamp=0.0, flags=1)),  # flags on CMD
        (L.BadPayload, small(L.MsgType.RESET, struct.pack("<I", 0))),
        (L.BadPayload, small(L.MsgType.RESET, b"\x01\x00\x00")),
        (L.BadPayload, small(L.MsgType.ESTOP, b"\x00\x00")),
        (L.BadPayload, small(L.MsgType.BYE, b"\x00\x00\x00")),
        (L.NonFinite, frame_obs(floats=np.r_[OBS84[:-1], nan])),
        (L.NonFinite, frame_obs(floats=np.r_[np.inf, OBS84[1:]])),
        (L.NonFinite, frame_obs({"robot_time": nan})),
        (L.NonFinite, frame_obs({"phase": float("inf")})),
        (L.NonFinite, frame_cmd([0, nan, 0, 0], [0, 0])),
        (L.NonFinite, frame_cmd([0, 0, 0, 0], [-np.inf, 0])),
        (L.NonFinite, small(L.MsgType.RESET, struct.pack("<I", 1), ts=nan)),
        (L.NonFinite, ack(1, 84, 4, 2, nan, 150.0)),
    ]


@pytest.mark.parametrize("error, data", _bad_cases(), ids=lambda v: v.__name__ if isinstance(v, type) else "")
def test_decode_rejects_malformed(error, data):
    with pytest.raises(error):
        L.decode(data)


def test_every_error_class_is_exercised():
    assert {e for e, _ in _bad_cases()} == {L.Oversized, L.BadLength, L.BadMagic, L.BadVersion, L.BadChecksum,
                                            L.UnknownType, L.BadPayload, L.NonFinite}
    assert all(issubclass(e, L.DecodeError) and issubclass(e, L.LinkError) for e, _ in _bad_cases())


def test_encode_validates_arguments():
    ok = dict(token=1, seq=1, timestamp=0.0, episode=1, step=0, last_cmd_seq=0, robot_time=0.0, phase=0.0, obs=OBS84)
    for bad in (dict(obs=np.r_[OBS84[:-1], np.nan]), dict(obs=np.full(84, 1e39)), dict(token=0), dict(step=2**32),
                dict(seq=-1), dict(obs=np.zeros(L.MAX_OBS_DIM + 1)), dict(obs=[]), dict(phase=np.inf),
                dict(timestamp=np.nan), dict(step=1.0)):
        with pytest.raises(ValueError):
            L.encode_obs(**{**ok, **bad})
    with pytest.raises(ValueError):
        L.encode_cmd(token=1, seq=1, timestamp=0.0, episode=1, answers_seq=1, action=[1.01, 0, 0, 0], force_N=[0, 0])
    with pytest.raises(ValueError):
        L.encode_cmd(token=1, seq=1, timestamp=0.0, episode=1, answers_seq=1, action=[0, 0, 0, 0], force_N=[0, 151])
    with pytest.raises(ValueError):
        L.encode(L.Hello(seq=1, token=5, timestamp=0.0, nonce=1))
    with pytest.raises(ValueError):
        L.encode_ack(token=1, seq=1, timestamp=0.0, nonce=1, obs_dim=0)


def test_fuzz_decode_raises_only_decode_errors():
    rng = np.random.default_rng(0)
    valid = [d for _, d in valid_packets()]
    decoded = rejected = 0

    def check(data, must_fail=False):
        nonlocal decoded, rejected
        try:
            msg = L.decode(data)
        except L.DecodeError:
            rejected += 1
            return
        assert not must_fail, data
        assert isinstance(msg, L.Message)
        decoded += 1

    for _ in range(1500):  # random bytes
        check(rng.integers(0, 256, rng.integers(0, 600), dtype=np.uint8).tobytes())
    for _ in range(1500):  # random bytes behind a plausible header start
        body = rng.integers(0, 256, rng.integers(0, 500), dtype=np.uint8).tobytes()
        check(b"LIRA\x01" + bytes([rng.integers(0, 9)]) + body)
    for d in valid:  # every truncation and every single-bit flip of every valid packet is rejected
        for k in range(len(d)):
            check(d[:k], must_fail=True)
        for bit in range(len(d) * 8):
            b = bytearray(d)
            b[bit // 8] ^= 1 << (bit % 8)
            check(bytes(b), must_fail=True)
    for _ in range(2000):  # payload mutations re-framed with a valid CRC: reach the per-type payload checks
        d = valid[rng.integers(len(valid))]
        p = bytearray(d[30:-4])
        for _ in range(rng.integers(1, 4)):
            if p and rng.random() < 0.7:
                p[rng.integers(len(p))] = rng.integers(0, 256)
            elif rng.random() < 0.5:
                p = p[: rng.integers(0, len(p) + 1)]
            else:
                p += rng.integers(0, 256, rng.integers(1, 8), dtype=np.uint8).tobytes()
        mtype, flags, token = d[5], struct.unpack_from("<H", d, 6)[0], struct.unpack_from("<Q", d, 8)[0]
        if rng.random() < 0.2:
            mtype = int(rng.integers(0, 10))
        if rng.random() < 0.2:
            flags = int(rng.integers(0, 8))
        check(L.pack_frame(mtype, bytes(p), token=token, seq=1, timestamp=0.0, flags=flags))
    assert rejected > 10000 and decoded > 100  # both branches exercised


# ------------------------------------------------------------------------------------------------------
# HostLink / RobotLink on loopback
# ------------------------------------------------------------------------------------------------------


def test_lockstep_exchange_and_clipping():
    robot = ToyRobot(lockstep=True)
    host = host_for(robot.address)
    try:
        host.connect(timeout=2.0)
        assert host.connected and host.control_period_s == pytest.approx(0.05) and host.robot_max_force_N == 150.0
        obs = host.reset(timeout=2.0)
        assert obs.first and obs.step == 0 and obs.episode == 1 and host.episode_active
        rng = np.random.default_rng(1)
        for k in range(1, 201):
            a, f = rng.uniform(-1.3, 1.3, 4), rng.uniform(-200, 200, 2)
            seq = host.send_cmd(a, f, answers_seq=obs.seq)
            nxt = host.recv_obs(timeout=1.0)
            assert nxt is not None and nxt.step == k and nxt.last_cmd_seq == seq
            assert host.transition_valid(obs, nxt)
            assert np.array_equal(nxt.obs[0:4], np.clip(a, -1, 1).astype(np.float32))
            assert np.array_equal(nxt.obs[5:7], np.clip(f, -150, 150).astype(np.float32))
            obs = nxt
        host.estop(L.Reason.EPISODE_END)
        assert not host.episode_active and host.end_reason == "episode_end"
        assert host.send_cmd(np.zeros(4), np.zeros(2), obs.seq) is None
        c = host.counters
        assert c["obs_returned"] == 201 and c["cmds_sent"] == 200 and c["cmds_clipped"] > 100 and c["timeouts"] == 0
        assert all(c[k] == 0 for k in ("malformed", "oversized", "foreign_sender", "bad_token", "duplicate",
                                       "out_of_order", "stale", "internal_errors"))
        assert c["cmds_inactive"] == 1
        assert wait_until(lambda: robot.link.counters["estop_received"] == 3) and robot.link.stopped
        rc = robot.link.counters
        assert rc["cmds"] == 201 and rc["sessions"] == 1 and rc["internal_errors"] == 0  # 200 + the zero-stride CMD
    finally:
        host.close()
        robot.stop()


def test_host_filters_and_counts(fake):
    host, first = connected_host_with_episode(fake)
    try:
        ep = host.episode
        seq1, obs1 = fake.obs(ep, 1)
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        other.bind(LO)
        try:
            other.sendto(obs1, host.address)  # a genuine packet from a foreign address
            assert host.recv_obs(timeout=0.05) is None and host.counters["foreign_sender"] == 1
        finally:
            other.close()
        fake.send_obs(ep, 1, token=fake.token + 1)
        assert host.recv_obs(timeout=0.05) is None and host.counters["bad_token"] == 1
        fake.send_raw(obs1)
        got = host.recv_obs(timeout=1.0)
        assert got is not None and got.step == 1 and got.seq == seq1
        fake.send_raw(obs1)  # the same datagram again
        assert host.recv_obs(timeout=0.05) is None and host.counters["duplicate"] == 1
        s_a, pkt_a = fake.obs(ep, 2)
        s_b, pkt_b = fake.obs(ep, 3)
        fake.send_raw(pkt_b)
        assert host.recv_obs(timeout=1.0).step == 3
        fake.send_raw(pkt_a)  # older sequence number, arriving late
        assert host.recv_obs(timeout=0.05) is None and host.counters["out_of_order"] == 1
        fake.send_obs(ep + 1, 4)  # another episode
        fake.send_obs(ep, 3)  # a step already delivered
        fake.send_obs(ep, 4, ts=time.monotonic() - 1.0)  # 1 s old (max_age_s = 0.25)
        assert host.recv_obs(timeout=0.05) is None and host.counters["stale"] == 3
        fake.send_obs(ep, 5, n=10)
        assert host.recv_obs(timeout=0.05) is None and host.counters["bad_dims"] == 1
        fake.send_raw(b"\x00" * 700)
        fake.send_raw(b"LIRA" + b"\x00" * 40)
        fake.send_raw(obs1[:-1] + bytes([obs1[-1] ^ 1]))
        fake.send_raw(L.encode_cmd(token=fake.token, seq=next(fake.seq), timestamp=0.0, episode=ep, answers_seq=1,
                                   action=np.zeros(4), force_N=np.zeros(2)))
        assert host.recv_obs(timeout=0.05) is None
        c = host.counters
        assert c["oversized"] == 1 and c["malformed"] == 2 and c["bad_version"] == 1 and c["bad_checksum"] == 1
        assert c["unexpected_type"] == 1
        fake.send_obs(ep, 6)
        fake.send_obs(ep, 7)
        time.sleep(0.02)
        got = host.recv_obs(timeout=1.0)  # both waiting: the newest is returned
        assert got.step == 7 and host.counters["superseded"] == 1
        fake.send_raw(L.encode_ack(token=fake.token, seq=next(fake.seq), timestamp=0.0, nonce=12345))
        assert host.recv_obs(timeout=0.05) is None and host.counters["stale"] == 4  # ACK of no handshake of ours
        assert host.episode_active and host.counters["safe_stops"] == 0 and host.counters["internal_errors"] == 0
    finally:
        host.close()


def test_timeout_sends_safe_stop_and_ends_episode(fake):
    host, obs = connected_host_with_episode(fake, obs_timeout_s=0.15, cmd_resend_s=0.05)
    try:
        seq = host.send_cmd([0.5, 0.5, 0, 0], [10.0, 0.0], answers_seq=obs.seq)
        t0 = time.monotonic()
        assert host.recv_obs() is None  # the fake robot never answers
        assert 0.14 <= time.monotonic() - t0 < 3.0  # not before the timeout; loose bound above
        assert not host.episode_active and host.end_reason == "obs_timeout"
        c = host.counters
        assert c["safe_stops"] == 1 and c["timeouts"] == 1 and c["cmds_resent"] >= 1
        assert wait_until(lambda: len(fake.of_type(L.Estop)) == 3)
        cmds = fake.of_type(L.Cmd)
        assert cmds[0].seq == seq and all(m.answers_seq == obs.seq for m in cmds)
        zero = cmds[-1]  # the zero-stride CMD precedes the ESTOPs
        assert np.all(zero.action == 0) and np.all(zero.force_N == 0) and zero.seq < fake.of_type(L.Estop)[0].seq
        assert all(m.reason == L.Reason.OBS_TIMEOUT and m.episode == obs.episode for m in fake.of_type(L.Estop))
        assert host.recv_obs(timeout=0.01) is None  # no episode: immediate None
        # a late observation of the ended episode is never delivered (no transition without a matching OBS)
        fake.send_obs(obs.episode, 1, last_cmd_seq=seq)
        assert host.recv_obs(timeout=0.05) is None and host.counters["stale"] == 1
    finally:
        host.close()


def test_transition_valid_requires_matching_command(fake):
    host, obs = connected_host_with_episode(fake)
    try:
        seq = host.send_cmd(np.zeros(4), np.zeros(2), answers_seq=obs.seq)
        fake.send_obs(obs.episode, 1, last_cmd_seq=seq + 100)  # reports a command we never sent
        nxt = host.recv_obs(timeout=1.0)
        assert nxt is not None and not host.transition_valid(obs, nxt)
        seq2 = host.send_cmd(np.zeros(4), np.zeros(2), answers_seq=nxt.seq)
        fake.send_obs(obs.episode, 3, last_cmd_seq=seq2)  # skips a step (real-time robot, slow host)
        nxt2 = host.recv_obs(timeout=1.0)
        assert nxt2.step == 3 and not host.transition_valid(nxt, nxt2)
        seq3 = host.send_cmd(np.zeros(4), np.zeros(2), answers_seq=nxt2.seq)
        fake.send_obs(obs.episode, 4, last_cmd_seq=seq3)
        assert host.transition_valid(nxt2, host.recv_obs(timeout=1.0))
    finally:
        host.close()


def test_nonfinite_command_is_never_sent(fake):
    host, obs = connected_host_with_episode(fake)
    try:
        with pytest.raises(ValueError, match="non-finite"):
            host.send_cmd([np.nan, 0, 0, 0], [0, 0], answers_seq=obs.seq)
        assert not host.episode_active and host.end_reason == "nonfinite_command"
        assert wait_until(lambda: len(fake.of_type(L.Estop)) == 3)
        assert fake.of_type(L.Estop)[0].reason == L.Reason.NONFINITE_COMMAND
        assert all(np.all(m.action == 0) for m in fake.of_type(L.Cmd))
        with pytest.raises(ValueError):
            host.send_cmd(np.zeros(3), np.zeros(2), answers_seq=obs.seq)
    finally:
        host.close()


def test_robot_estop_and_bye_end_the_episode(fake):
    host, obs = connected_host_with_episode(fake)
    try:
        fake.send_raw(L.encode_estop(token=fake.token, seq=next(fake.seq), timestamp=0.0, episode=obs.episode,
                                     reason=L.Reason.ROBOT_FAULT))
        t0 = time.monotonic()
        assert host.recv_obs() is None and time.monotonic() - t0 < 1.0
        assert host.end_reason == "robot_estop_robot_fault" and host.counters["estop_received"] == 1
        fake.send_raw(L.encode_bye(token=fake.token, seq=next(fake.seq), timestamp=0.0))
        assert wait_until(lambda: host.recv_obs(timeout=0.01) is None and not host.connected)
        hellos = fake.hellos
        t = threading.Thread(target=lambda: host.reset(timeout=2.0))
        t.start()  # no session: reset() handshakes again first
        assert wait_until(lambda: fake.hellos > hellos and fake.of_type(L.Reset) and
                          fake.of_type(L.Reset)[-1].episode == 2)
        fake.send_obs(2, 0, first=True)
        t.join()
        assert host.episode_active and host.episode == 2 and host.counters["sessions"] == 2
    finally:
        host.close()


def test_copied_hello_cannot_lock_the_host_out():
    """A copy of the host's HELLO that reaches the robot first from another address (a foreign sender) opens
    a session there and spends the nonce. That session, never used, must not hold the robot, and the host
    must draw a new nonce instead of repeating the spent one forever."""
    robot = ToyRobot(lockstep=True)
    thief = RawHost()
    host = host_for(robot.address, rehandshake_after_s=0.1)
    try:
        nonce = 0x5EED
        thief.send(robot, L.encode_hello(seq=1, timestamp=time.monotonic(), nonce=nonce))
        assert isinstance(thief.recv(), L.Ack) and robot.link.host_addr == thief.sock.getsockname()
        host._start_handshake("test")
        host._nonce = nonce  # the host's pending HELLO is the one the thief copied (connect() would draw its own)
        t0 = time.monotonic()
        while host.session_token is None and time.monotonic() - t0 < 2.0:
            host._handshake_tick()
            host._pump()
            time.sleep(0.005)
        c = host.counters
        assert host.session_token is not None, nonzero(c)
        assert c["nonce_refreshes"] >= 1 and robot.link.counters["stale"] >= 1, (nonzero(c), nonzero(robot.link.counters))
        assert robot.link.host_addr == host.address
        obs = host.reset(timeout=2.0)
        assert obs is not None and obs.first
        # the host has used its token: now the session is live and another address is refused
        thief.send(robot, L.encode_hello(seq=2, timestamp=time.monotonic(), nonce=0xBEEF))
        assert wait_until(lambda: robot.link.counters["hello_refused"] >= 1)
        assert robot.link.host_addr == host.address
    finally:
        host.close()
        robot.stop()
        thief.close()


def test_reset_rehandshakes_when_robot_stays_silent():
    fake = FakeRobot()
    host = host_for(fake.address, rehandshake_after_s=0.1)
    try:
        host.connect(timeout=1.0)
        assert host.reset(timeout=0.5) is None  # the fake robot ignores RESET
        c = host.counters
        assert c["rehandshakes"] >= 2 and c["hellos_sent"] >= 3 and c["reset_timeouts"] == 1
        assert fake.hellos >= 3 and not host.episode_active and host.end_reason == "reset_timeout"
    finally:
        host.close()
        fake.stop()


def test_robot_restart_mid_episode():
    robot = ToyRobot(lockstep=True)
    host = host_for(robot.address, obs_timeout_s=1.0)
    try:
        host.connect(timeout=2.0)
        token0 = host.session_token
        obs = host.reset(timeout=2.0)
        for _ in range(5):
            host.send_cmd(np.zeros(4), np.zeros(2), obs.seq)
            obs = host.recv_obs()
        robot.restart_request.set()
        assert wait_until(lambda: robot.link.counters["restarts"] == 1)
        host.send_cmd(np.zeros(4), np.zeros(2), obs.seq)
        t0 = time.monotonic()
        # the rebooted robot answers the old token with BYE(UNKNOWN_SESSION): the episode ends at once
        assert host.recv_obs() is None and time.monotonic() - t0 < 0.9  # before obs_timeout_s = 1 s
        assert host.end_reason == "robot_bye_unknown_session" and not host.connected
        obs = host.reset(timeout=2.0)  # re-handshake, new token, new episode
        assert obs is not None and obs.first and host.session_token not in (None, token0)
        assert host.counters["session_changes"] == 1 and host.counters["sessions"] == 2
        for k in range(1, 6):
            seq = host.send_cmd(np.zeros(4), np.zeros(2), obs.seq)
            nxt = host.recv_obs()
            assert nxt.step == k and nxt.last_cmd_seq == seq and host.transition_valid(obs, nxt)
            obs = nxt
    finally:
        host.close()
        robot.stop()


def test_incompatible_robot_and_handshake_timeout():
    robot = ToyRobot(obs_dim=10)
    try:
        with pytest.raises(L.IncompatibleRobot, match="10/4/2"):
            host_for(robot.address).connect(timeout=2.0)
    finally:
        robot.stop()
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(LO)
    host = host_for(silent.getsockname())
    try:
        t0 = time.monotonic()
        with pytest.raises(L.HandshakeError, match="no ACK"):
            host.connect(timeout=0.2)
        assert time.monotonic() - t0 < 1.0 and host.counters["hellos_sent"] >= 5
    finally:
        host.close()
        silent.close()


class RawHost:
    """A raw socket playing the host by hand against a RobotLink."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(LO)
        self.sock.settimeout(0.5)
        self.seq = itertools.count(1)
        self.token = None

    def send(self, robot, data):
        self.sock.sendto(data, robot.address)

    def recv(self):
        try:
            return L.decode(self.sock.recvfrom(2048)[0])
        except socket.timeout:
            return None

    def close(self):
        self.sock.close()


def test_robot_link_filters_and_counts():
    robot = L.RobotLink(LO, lockstep=True, max_force_N=100.0)
    h, h2 = RawHost(), RawHost()
    now = time.monotonic
    try:
        hello = L.encode_hello(seq=next(h.seq), timestamp=now(), nonce=77)
        h.send(robot, hello)
        assert isinstance(robot.poll(1.0), L.Hello)
        ack = h.recv()
        assert isinstance(ack, L.Ack) and ack.nonce == 77 and ack.max_force_N == 100.0 and robot.session_active
        tok = ack.token
        h.send(robot, hello)  # our ACK was "lost": the same ACK again, no new session
        assert robot.poll(0.05) is None
        again = h.recv()
        assert again.token == tok and again.seq == ack.seq and robot.counters["acks_resent"] == 1
        h.send(robot, L.encode_reset(token=tok, seq=next(h.seq), timestamp=now(), episode=1))
        assert isinstance(robot.poll(1.0), L.Reset) and robot.episode == 1
        h2.send(robot, L.encode_hello(seq=1, timestamp=now(), nonce=78))  # someone else, while our host is live
        assert robot.poll(0.05) is None and robot.counters["hello_refused"] == 1 and robot.session_token == tok
        buf = np.zeros(84)
        first_seq = robot.send_obs(buf, step=0, robot_time=0.0, phase=0.0, first=True)
        buf[:] = 7.0  # the robot reuses its buffer: a later resend must still carry what was observed
        assert h.recv().first
        h.send(robot, L.encode_reset(token=tok, seq=next(h.seq), timestamp=now(), episode=1))  # retransmitted RESET
        assert robot.poll(0.05) is None and robot.counters["duplicate_reset"] == 1
        resent = h.recv()
        assert resent.first and resent.step == 0 and resent.seq > first_seq and np.all(resent.obs == 0)

        def cmd(answers, seq=None, token=tok, episode=1, force=(0.0, 0.0), ts=None):
            return L.encode_cmd(token=token, seq=next(h.seq) if seq is None else seq,
                                timestamp=now() if ts is None else ts, episode=episode, answers_seq=answers,
                                action=[0.1, 0.2, 0.3, 0.4], force_N=force)

        c1 = cmd(first_seq, force=(140.0, -20.0))
        h2.send(robot, c1)  # a genuine command from a foreign address
        assert robot.poll(0.05) is None and robot.counters["foreign_sender"] == 1
        h.send(robot, cmd(first_seq, token=tok ^ 1))
        assert robot.poll(0.05) is None and robot.counters["bad_token"] == 1
        bye = h.recv()  # we told it we don't know that token
        assert isinstance(bye, L.Bye) and bye.reason == L.Reason.UNKNOWN_SESSION and bye.token == tok ^ 1
        h.send(robot, c1)
        got = robot.poll(1.0)
        assert isinstance(got, L.Cmd) and np.array_equal(got.force_N, np.float32([100.0, -20.0]))  # clipped to 100
        assert robot.counters["forces_clipped"] == 1 and robot.last_cmd_seq == got.seq
        h.send(robot, c1)
        assert robot.poll(0.05) is None and robot.counters["duplicate"] == 1
        h.send(robot, cmd(first_seq))  # a second command for the same step (lock-step: one per step)
        assert robot.poll(0.05) is None and robot.counters["duplicate_cmd"] == 1
        s1 = robot.send_obs(np.ones(84), step=1, robot_time=0.05, phase=0.1)
        assert h.recv().last_cmd_seq == got.seq
        h.send(robot, cmd(first_seq))  # answers an older OBS: the host missed ours -> it is sent again
        assert robot.poll(0.05) is None and robot.counters["late_cmd"] == 1
        r = h.recv()
        assert r.step == 1 and r.seq > s1 and robot.counters["obs_resent"] == 2
        late, _ = next(h.seq), next(h.seq)  # reserve two sequence numbers, send them in the wrong order
        h.send(robot, cmd(s1, seq=late + 1))
        assert isinstance(robot.poll(1.0), L.Cmd)
        h.send(robot, cmd(s1, seq=late))
        assert robot.poll(0.05) is None and robot.counters["out_of_order"] == 1
        robot.send_obs(np.ones(84), step=2, robot_time=0.1, phase=0.2)
        h.recv()
        h.send(robot, cmd(robot.latest_obs_seq, episode=7))
        h.send(robot, cmd(robot.latest_obs_seq, ts=now() - 2.0))
        assert robot.poll(0.05) is None and robot.counters["stale"] == 2, str(nonzero(robot.counters))
        h.send(robot, hello)  # a late copy of the HELLO of this session (a new sequence number does not matter)
        assert robot.poll(0.05) is None and robot.counters["acks_resent"] == 2 and robot.session_token == tok
        assert isinstance(h.recv(), L.Ack)
        h.send(robot, L.encode_estop(token=tok, seq=next(h.seq), timestamp=now(), episode=1, reason=1))
        assert isinstance(robot.poll(1.0), L.Estop) and robot.stopped
        h.send(robot, cmd(robot.latest_obs_seq))
        assert robot.poll(0.05) is None and robot.counters["cmd_after_stop"] == 1
        h.send(robot, b"garbage")
        h.send(robot, L.encode_obs(token=tok, seq=next(h.seq), timestamp=now(), episode=1, step=0, last_cmd_seq=0,
                                   robot_time=0.0, phase=0.0, obs=OBS84))
        assert robot.poll(0.05) is None
        assert robot.counters["bad_length"] == 1 and robot.counters["unexpected_type"] == 1
        h.send(robot, L.encode_bye(token=tok, seq=next(h.seq), timestamp=now()))
        assert isinstance(robot.poll(1.0), L.Bye) and not robot.session_active and robot.host_silent_s() == math.inf
        assert robot.send_obs(np.zeros(84), step=3, robot_time=0.0, phase=0.0) is None
        h2.send(robot, L.encode_hello(seq=1, timestamp=now(), nonce=80))  # the session is free again
        assert isinstance(robot.poll(1.0), L.Hello) and robot.host_addr == h2.sock.getsockname()
        h2.recv()
        h2.send(robot, hello)  # a HELLO of a past session (its nonce was used) arriving very late: not a new session
        assert robot.poll(0.05) is None and robot.counters["stale"] == 3 and robot.host_addr == h2.sock.getsockname()
        assert robot.counters["internal_errors"] == 0
    finally:
        robot.close()
        h.close()
        h2.close()


def test_realtime_robot_transitions_and_safe_stop():
    """Real-time robot (streams an OBS every 5 ms with the latest command in force): a host that is late
    sees superseded observations and invalid transitions, never a wrong stored one; when the stream stops
    the safe-stop rule ends the episode and the robot receives the ESTOP."""
    link = L.RobotLink(LO, lockstep=False)
    pause, stop, errors = threading.Event(), threading.Event(), []

    def run():
        step, active, action = 0, False, np.zeros(4)
        try:
            while not stop.is_set():
                while (m := link.poll(0.0)) is not None:
                    if isinstance(m, L.Reset):
                        step, active, action = 0, True, np.zeros(4)
                        link.send_obs(np.zeros(84), step=0, robot_time=0.0, phase=0.0, first=True)
                    elif isinstance(m, L.Cmd):
                        action = m.action
                    elif isinstance(m, L.Estop):
                        active = False
                if active and not pause.is_set():
                    step += 1
                    o = np.zeros(84)
                    o[0:4] = action
                    link.send_obs(o, step=step, robot_time=0.005 * step, phase=0.0)
                time.sleep(0.005)
        except BaseException as e:
            errors.append(e)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    host = host_for(link.address, obs_timeout_s=0.2)
    try:
        host.connect(timeout=2.0)
        obs = host.reset(timeout=2.0)
        valid = invalid = 0
        rng = np.random.default_rng(4)
        for k in range(60):
            if k % 4 == 3:
                time.sleep(0.02)  # a slow planning step: the robot moves on with the old command
            a = rng.uniform(-1, 1, 4)
            host.send_cmd(a, np.zeros(2), answers_seq=obs.seq)
            nxt = host.recv_obs()
            assert nxt is not None and nxt.step > obs.step
            if host.transition_valid(obs, nxt):
                valid += 1
                assert np.array_equal(nxt.obs[0:4], a.astype(np.float32))  # the command really was in force
            else:
                invalid += 1
            obs = nxt
        assert valid > 10 and invalid > 5 and host.counters["superseded"] > 0
        pause.set()
        t0 = time.monotonic()
        assert host.recv_obs() is None and host.end_reason == "obs_timeout"
        assert 0.15 < time.monotonic() - t0 < 3.0
        assert wait_until(lambda: link.stopped)
    finally:
        host.close()
        stop.set()
        t.join(5.0)
        link.close()
    assert not errors and not t.is_alive()


def test_links_survive_mutated_packets_with_valid_token():
    """Well-framed packets with the right token and address but mutated payloads reach the deepest checks
    of both links: nothing raises, nothing is an internal error, and the exchange still works after."""
    robot = ToyRobot(lockstep=True)
    host = host_for(robot.address)
    rng = np.random.default_rng(5)
    try:
        host.connect(timeout=2.0)
        obs = host.reset(timeout=2.0)
        host.send_cmd(np.zeros(4), np.zeros(2), obs.seq)
        obs = host.recv_obs()
        tok = host.session_token
        seeds = [d for _, d in valid_packets()]
        to_host = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for i in range(1500):
                d = seeds[rng.integers(len(seeds))]
                p = bytearray(d[30:-4])
                if p:
                    for _ in range(rng.integers(1, 3)):
                        p[rng.integers(len(p))] = rng.integers(0, 256)
                mtype = int(rng.integers(1, 8))
                flags = int(rng.integers(0, 4)) if mtype == L.MsgType.OBS else 0
                frame = L.pack_frame(mtype, bytes(p), token=tok, seq=int(rng.integers(1, 2**32)),
                                     timestamp=time.monotonic(), flags=flags)
                if i % 2:  # to the robot, from the host's own socket (its address and token)
                    host._ep.sock.sendto(frame, robot.address)
                else:  # to the host, "from the robot": the robot link's socket
                    robot.link._ep.sock.sendto(frame, host.address)
                if i % 50 == 0:
                    host.recv_obs(timeout=0.001)
        finally:
            to_host.close()
        host.recv_obs(timeout=0.05)
        assert host.counters["internal_errors"] == 0 and robot.link.counters["internal_errors"] == 0
        # whatever state that left (sequence windows pushed up, the session maybe ended by a mutated BYE),
        # a new session and episode work at once
        host.connect(timeout=2.0)
        obs = host.reset(timeout=2.0)
        assert obs is not None
        for k in range(1, 11):
            seq = host.send_cmd(np.full(4, 0.5), np.zeros(2), obs.seq)
            nxt = host.recv_obs()
            assert nxt is not None and nxt.last_cmd_seq == seq and host.transition_valid(obs, nxt)
            obs = nxt
    finally:
        host.close()
        robot.stop()


def test_robot_allowlist_refuses_other_hosts():
    robot = L.RobotLink(LO, allowed_hosts=("127.0.0.2",))
    h = RawHost()
    try:
        h.send(robot, L.encode_hello(seq=1, timestamp=time.monotonic(), nonce=5))
        h.send(robot, L.encode_reset(token=7, seq=2, timestamp=time.monotonic(), episode=1))
        assert robot.poll(0.05) is None and not robot.session_active
        assert robot.counters["foreign_sender"] == 2 and robot.counters["sent"] == 0  # not even a BYE reply
    finally:
        robot.close()
        h.close()


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="obs_timeout_s"):
        L.HostLinkConfig(obs_timeout_s=0)
    with pytest.raises(ValueError, match="max_force_N"):
        L.RobotLinkConfig(max_force_N=200.0)
    with pytest.raises(ValueError, match="obs_dim"):
        L.HostLinkConfig(obs_dim=500)
    with pytest.raises(ValueError, match="allowed_hosts"):
        L.RobotLinkConfig(allowed_hosts="127.0.0.1")
    with pytest.raises(ValueError, match="loss"):
        F.FaultConfig(loss=1.5)
    with pytest.raises(ValueError, match="delay_spike_s"):
        F.FaultConfig(delay_spike_s=(0.3, 0.1))
    with pytest.raises(ValueError, match="ensure_each_by"):
        F.FaultConfig(ensure_each_by=0)
    with pytest.raises(ValueError, match="ensure_each_by"):
        F.FaultConfig(ensure_each_by=True)
    with pytest.raises(ValueError, match="loopback"):
        F.FaultProxy(("10.1.2.3", 5000))
    with pytest.raises(ValueError, match="cmd_loss"):
        F.FaultConfig(cmd_loss=-0.1)
    with pytest.raises(ValueError, match="port"):
        F.FaultProxy(("127.0.0.1", 5000), port=70000)
    for cls in (L.HostLinkConfig, L.RobotLinkConfig):
        for bad in (32, 2**31 + 1, 1.5e4):
            with pytest.raises(ValueError, match="seq_window"):
                cls(seq_window=bad)
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="cmd_stall_steps"):
            L.HostLinkConfig(cmd_stall_steps=bad)
    with pytest.raises(ValueError, match="cmd_resend_s.*below obs_timeout_s"):
        L.HostLinkConfig(cmd_resend_s=0.25)  # = obs_timeout_s: the safe stop would come first
    cfg = L.HostLinkConfig()
    assert (cfg.cmd_resend_s, cfg.obs_timeout_s, cfg.cmd_stall_steps, cfg.seq_window) == (0.02, 0.25, 5, 2**16)
    assert L.HostLinkConfig(cmd_stall_steps=None, cmd_resend_s=None).cmd_stall_steps is None


def test_link_module_is_light():
    code = ("import sys, lira_jax.quadruped.link, lira_jax.quadruped.faults; "
            "bad = [m for m in ('jax', 'torch', 'mujoco', 'flax') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# ------------------------------------------------------------------------------------------------------
# sequence window and wrap-around, the command-stall rule, the terminating OBS (docs §5.3, §5.4, §5.7)
# ------------------------------------------------------------------------------------------------------


def test_seq_window_is_bounded_and_wraps():
    from lira_jax.quadruped.link.transport import SeqWindow, next_seq, seq_older

    top = 2**32 - 1
    w = SeqWindow(1000)
    assert w.check(top - 2) is None
    assert [w.check(s) for s in (top - 1, top, 1, 2)] == [None] * 4  # wraps to 1 (0 is never sent)
    assert w.check(top) == "duplicate" and w.check(1) == "duplicate"  # the bitmap reaches across the wrap
    assert w.check(4) is None and w.check(3) == "out_of_order" and w.check(3) == "duplicate"
    assert w.check(4 + 999) is None  # the far edge of the window
    assert w.check(1003 + 1000) == "out_of_window"  # one beyond it: dropped and counted ...
    assert w.highest == 1003 and w.check(1004) is None  # ... and the genuine stream goes on
    assert w.check(1004 - 500) == "out_of_order"  # late, beyond the bitmap but within the window
    assert w.check(1004 + 2**31) == "out_of_window"  # half-way round: neither ahead nor behind
    default = SeqWindow()
    assert default.window == 2**16 and default.check(10) is None and default.check(10) == "duplicate"
    assert default.check(0xFFFFFFF0) == "out_of_window" and default.check(9) == "out_of_window"  # before the first
    assert default.check(11) is None and default.check(10) == "duplicate"
    assert next_seq(top) == 1 and next_seq(5) == 6
    assert seq_older(top, 1) and not seq_older(1, top) and not seq_older(7, 7) and seq_older(3, 7)


def test_forged_far_ahead_sequence_number_does_not_jam_either_side(fake):
    """One packet with the session's token and sequence number 0xFFFFFFF0 used to make every later genuine
    packet look old. Both receivers drop it as out_of_window, and the genuine stream goes on."""
    host, first = connected_host_with_episode(fake)
    try:
        ep = host.episode
        fake.send_obs(ep, 1, seq=0xFFFFFFF0)
        fake.send_raw(L.encode_estop(token=fake.token, seq=0xFFFFFFF1, timestamp=0.0, episode=ep))
        assert host.recv_obs(timeout=0.05) is None and host.counters["out_of_window"] == 2 and host.episode_active
        for step in (1, 2, 3):
            fake.send_obs(ep, step)  # the robot's genuine counter
            got = host.recv_obs(timeout=1.0)
            assert got is not None and got.step == step
        c = host.counters
        assert c["out_of_order"] == c["duplicate"] == c["internal_errors"] == 0 and c["obs_returned"] == 4
    finally:
        host.close()
    robot, h = L.RobotLink(LO), RawHost()
    try:
        h.send(robot, L.encode_hello(seq=next(h.seq), timestamp=time.monotonic(), nonce=99))
        assert isinstance(robot.poll(1.0), L.Hello)
        tok = h.recv().token
        h.send(robot, L.encode_reset(token=tok, seq=next(h.seq), timestamp=time.monotonic(), episode=1))
        assert isinstance(robot.poll(1.0), L.Reset)
        first_seq = robot.send_obs(np.zeros(84), step=0, robot_time=0.0, phase=0.0, first=True)

        def cmd(seq):
            return L.encode_cmd(token=tok, seq=seq, timestamp=time.monotonic(), episode=1, answers_seq=first_seq,
                                action=np.zeros(4), force_N=np.zeros(2))

        h.send(robot, cmd(0xFFFFFFF0))
        assert robot.poll(0.05) is None and robot.counters["out_of_window"] == 1
        for _ in range(3):
            h.send(robot, cmd(next(h.seq)))
            assert isinstance(robot.poll(1.0), L.Cmd)
        assert robot.counters["cmds"] == 3 and robot.counters["out_of_order"] == 0
    finally:
        robot.close()
        h.close()


def test_sequence_numbers_wrap_on_both_sides():
    """Both counters start 40 short of 2^32 and wrap to 1 during a lock-step exchange with 20 % loss: every
    step completes with the commanded values and nothing is dropped as out of the window. Then the robot's
    late-CMD rule is checked across its wrap by hand."""
    robot = ToyRobot(lockstep=True)
    robot.link._seq = 2**32 - 40  # its ACK is 2^32 - 39
    proxy = F.FaultProxy(robot.address, F.FaultConfig(seed=1, loss=0.2, max_duration_s=60.0)).start()
    host = host_for(proxy.address, cmd_resend_s=0.005, obs_timeout_s=1.0)
    host._seq = 2**32 - 40
    try:
        host.connect(timeout=5.0)
        obs = host.reset(timeout=5.0)
        for k in range(1, 121):
            a = np.full(4, (k % 7) / 7.0)
            host.send_cmd(a, np.zeros(2), answers_seq=obs.seq)
            nxt = host.recv_obs()
            assert nxt is not None and nxt.step == k and host.transition_valid(obs, nxt), (k, nonzero(host.counters))
            assert np.array_equal(nxt.obs[0:4], a.astype(np.float32))
            obs = nxt
        assert 0 < host._seq < 1000 and 0 < robot.link._seq < 1000  # both wrapped
    finally:
        host.close()
        proxy.stop()
        robot.stop()
    hc, rc = host.counters, robot.link.counters
    assert hc["out_of_window"] == rc["out_of_window"] == 0 and hc["cmds_resent"] > 0 and rc["late_cmd"] > 0
    assert hc["commands_ignored"] == hc["safe_stops"] == hc["internal_errors"] == rc["internal_errors"] == 0
    # a CMD answering the OBS before the robot's wrap is older than the one after it
    link, h = L.RobotLink(LO, lockstep=True), RawHost()
    try:
        link._seq = 2**32 - 3
        cmd = _raw_episode(link, h, nonce=5)

        s0 = link.send_obs(np.zeros(84), step=0, robot_time=0.0, phase=0.0, first=True)
        h.recv()
        h.send(link, cmd(s0))
        assert isinstance(link.poll(1.0), L.Cmd)
        s1 = link.send_obs(np.ones(84), step=1, robot_time=0.05, phase=0.1)
        assert (s0, s1) == (2**32 - 1, 1)
        h.recv()
        h.send(link, cmd(s0))  # the host missed step 1 and resends: late, so step 1 is sent again
        assert link.poll(0.05) is None and link.counters["late_cmd"] == 1 and link.counters["duplicate_cmd"] == 0
        again = h.recv()
        assert again.step == 1 and again.seq == 2
        h.send(link, cmd(again.seq))
        assert isinstance(link.poll(1.0), L.Cmd)
    finally:
        link.close()
        h.close()


def test_robot_that_ignores_commands_is_stopped_and_rehandshaken(fake):
    """A robot that keeps sending OBS but stops applying commands (its last_cmd_seq does not advance) is
    stopped after cmd_stall_steps (5) such OBS in a row while the host keeps commanding: ESTOP
    (COMMANDS_IGNORED), the episode ends, no transition is valid, and the next reset() handshakes."""
    host, obs = connected_host_with_episode(fake)
    assert host.config.cmd_stall_steps == 5
    try:
        ep = host.episode
        # a lagging robot: four OBS without a newer command, then one reports the newest: no stop
        cmd = host.send_cmd(np.zeros(4), np.zeros(2), obs.seq)
        for step in range(1, 6):
            fake.send_obs(ep, step, last_cmd_seq=cmd if step == 5 else 0)
            nxt = host.recv_obs(timeout=1.0)
            assert nxt is not None and nxt.step == step and host.transition_valid(obs, nxt) == (step == 5)
            obs = nxt
            if step < 5:
                cmd = host.send_cmd(np.zeros(4), np.zeros(2), nxt.seq)
        acked = nxt.last_cmd_seq
        # OBS that the host did not command (no send_cmd in between) do not count
        for step in range(6, 12):
            fake.send_obs(ep, step, last_cmd_seq=acked)
            assert host.recv_obs(timeout=1.0).step == step
        # now it commands every step, and the robot goes on reporting the same old command
        delivered = []
        for step in range(12, 17):
            prev = host.send_cmd(np.full(4, 0.5), np.zeros(2), obs.seq) and obs
            fake.send_obs(ep, step, last_cmd_seq=acked)
            nxt = host.recv_obs(timeout=1.0)
            if nxt is None:
                break
            assert not host.transition_valid(prev, nxt)
            delivered.append(nxt.step)
            obs = nxt
        assert delivered == [12, 13, 14, 15]  # the fifth is not delivered: the stop came instead
        assert not host.episode_active and host.end_reason == "commands_ignored" and not host.connected
        c = host.counters
        assert c["commands_ignored"] == 1 and c["safe_stops"] == 1 and c["timeouts"] == 0
        assert wait_until(lambda: len(fake.of_type(L.Estop)) == 3)
        assert all(m.reason == L.Reason.COMMANDS_IGNORED and m.episode == ep for m in fake.of_type(L.Estop))
        zero = fake.of_type(L.Cmd)[-1]
        assert np.all(zero.action == 0) and zero.seq < fake.of_type(L.Estop)[0].seq
        assert host.recv_obs(timeout=0.05) is None
        hellos = fake.hellos
        t = threading.Thread(target=lambda: host.reset(timeout=2.0))
        t.start()  # the session was dropped: reset() handshakes first
        assert wait_until(lambda: fake.hellos > hellos and fake.of_type(L.Reset)[-1].episode == ep + 1)
        fake.send_obs(ep + 1, 0, first=True)
        t.join()
        assert host.episode_active and host.counters["sessions"] == 2
    finally:
        host.close()


def _raw_episode(link, h, nonce):
    """Handshake and RESET episode 1 on ``link`` from the raw host ``h``; returns ``cmd(answers_seq) -> bytes``."""
    h.send(link, L.encode_hello(seq=next(h.seq), timestamp=time.monotonic(), nonce=nonce))
    assert isinstance(link.poll(1.0), L.Hello)
    tok = h.recv().token
    h.send(link, L.encode_reset(token=tok, seq=next(h.seq), timestamp=time.monotonic(), episode=1))
    assert isinstance(link.poll(1.0), L.Reset)

    def cmd(answers):
        return L.encode_cmd(token=tok, seq=next(h.seq), timestamp=time.monotonic(), episode=1,
                            answers_seq=answers, action=np.zeros(4), force_N=np.zeros(2))

    return cmd


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_robot_resends_the_terminating_obs(lockstep):
    """A lost OBS with the terminated flag used to leave the host waiting for its timeout (the robot ignored
    every later CMD). A CMD that answers an older OBS gets that OBS again; other CMDs after it are ignored."""
    link, h = L.RobotLink(LO, lockstep=lockstep), RawHost()
    try:
        cmd = _raw_episode(link, h, nonce=6)

        s0 = link.send_obs(np.zeros(84), step=0, robot_time=0.0, phase=0.0, first=True)
        h.recv()
        h.send(link, cmd(s0))
        assert isinstance(link.poll(1.0), L.Cmd)
        s1 = link.send_obs(np.ones(84), step=1, robot_time=0.05, phase=0.1, terminated=True)
        assert h.recv().terminated and link.stopped  # suppose the host never got it
        h.send(link, cmd(s0))  # its resend of the last command
        assert link.poll(0.05) is None and link.counters["late_cmd"] == 1
        again = h.recv()
        assert again.terminated and again.step == 1 and again.seq > s1 and np.all(again.obs == 1)
        h.send(link, cmd(again.seq))  # answers the terminating OBS itself: the episode is over
        assert link.poll(0.05) is None and link.counters["cmd_after_stop"] == 1 and h.recv() is None
    finally:
        link.close()
        h.close()


# ------------------------------------------------------------------------------------------------------
# fault injection
# ------------------------------------------------------------------------------------------------------


def test_lockstep_survives_fault_proxy():
    """20 % loss, delay spikes, duplicates, reordering, garbage, wrong tokens, a foreign sender and a robot
    restart mid-episode: 300 lock-step steps complete, the stored transitions are exactly right, and the
    counters on both ends report the faults."""
    robot = ToyRobot(lockstep=True)
    cfg = F.FaultConfig(seed=3, loss=0.2, delay_spike_prob=0.05, delay_spike_s=(0.05, 0.2), duplicate_prob=0.05,
                        reorder_prob=0.05, reorder_hold_s=0.01, garbage_prob=0.05, wrong_token_prob=0.03,
                        foreign_prob=0.05, restart_after_packets=250, max_duration_s=60.0)
    proxy = F.FaultProxy(robot.address, cfg, on_restart=robot.restart_request.set).start()
    host = host_for(proxy.address, cmd_resend_s=0.005, obs_timeout_s=0.5, rehandshake_after_s=0.3,
                    hello_retry_s=0.01, reset_retry_s=0.01)
    steps = valid = wrong = episodes = 0
    rng = np.random.default_rng(2)
    try:
        host.connect(timeout=5.0)
        while steps < 300:
            obs = host.reset(timeout=5.0)
            assert obs is not None
            episodes += 1
            for _ in range(75):
                a, f = rng.uniform(-1, 1, 4), rng.uniform(-150, 150, 2)
                host.send_cmd(a, f, answers_seq=obs.seq)
                nxt = host.recv_obs()
                steps += 1
                if nxt is None:
                    break
                if host.transition_valid(obs, nxt):
                    valid += 1
                    wrong += not (np.array_equal(nxt.obs[0:4], a.astype(np.float32))
                                  and np.array_equal(nxt.obs[5:7], f.astype(np.float32)))
                obs = nxt
                if steps >= 300:
                    break
            host.estop(L.Reason.EPISODE_END)
    finally:
        host.close()
        proxy.stop()
        robot.stop()
    hc, rc, ps = host.counters, robot.link.counters, proxy.stats
    summary = f"host {nonzero(hc)}\nrobot {nonzero(rc)}\nproxy {nonzero(ps)}"
    assert proxy.error is None, summary
    assert steps == 300 and wrong == 0 and valid >= 270 and episodes >= 4, summary
    # the proxy did inject every kind of fault ...
    for k in ("dropped", "delayed", "duplicated", "garbage", "wrong_token", "foreign", "reordered"):
        assert ps[k] > 0, (k, summary)
    assert ps["restarts"] == 1
    # ... and both ends saw and counted them, without an internal error
    for c in (hc, rc):
        assert c["malformed"] + c["oversized"] > 0 and c["foreign_sender"] > 0 and c["bad_token"] > 0, summary
        assert c["duplicate"] + c["out_of_order"] > 0 and c["internal_errors"] == 0, summary
    # the restart forces one new session; a lost or late RESET under load may force another re-handshake
    assert hc["cmds_resent"] > 0 and hc["session_changes"] >= 1 and rc["restarts"] == 1 and rc["sessions"] >= 2
    assert rc["obs_resent"] > 0, summary


def test_fault_proxy_ensure_each_by_forces_every_enabled_fault():
    """With probabilities far too small to fire in a short run, ensure_each_by still makes every enabled fault
    happen (once each) soon after that many datagrams, and a fault whose probability is 0 never."""
    robot = ToyRobot(lockstep=True)
    tiny = 1e-12
    cfg = F.FaultConfig(seed=0, loss=tiny, delay_spike_prob=tiny, delay_spike_s=(0.01, 0.02), duplicate_prob=tiny,
                        reorder_prob=tiny, reorder_hold_s=0.01, garbage_prob=tiny, wrong_token_prob=tiny,
                        foreign_prob=0.0, ensure_each_by=6, max_duration_s=30.0)
    proxy = F.FaultProxy(robot.address, cfg).start()
    host = host_for(proxy.address, cmd_resend_s=0.005, obs_timeout_s=0.5, hello_retry_s=0.01, reset_retry_s=0.01)
    try:
        host.connect(timeout=5.0)
        obs = host.reset(timeout=5.0)
        for _ in range(20):
            host.send_cmd(np.zeros(4), np.zeros(2), answers_seq=obs.seq)
            obs = host.recv_obs() or obs
    finally:
        host.close()
        proxy.stop()
        robot.stop()
    ps = proxy.stats
    for k in ("dropped", "delayed", "held", "duplicated", "garbage", "wrong_token"):
        assert ps[k] == 1, (k, nonzero(ps))
    assert ps["foreign"] == 0, nonzero(ps)


def test_fault_proxy_command_line_and_command_loss():
    """``python -m lira_jax.quadruped.faults`` on a fixed port: HELLO, RESET and OBS pass, every CMD is
    dropped (--cmd-loss 1), so the lock-step robot never answers and the host's safe stop ends the episode;
    SIGINT prints the stats. Bad arguments exit 2 before binding anything."""
    import json
    import os
    import signal

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    bad = subprocess.run([sys.executable, "-m", "lira_jax.quadruped.faults", "--robot", "10.0.0.1:5"], cwd=root,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "127.0.0.1:PORT" in bad.stderr
    robot = ToyRobot(lockstep=True)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(LO)
    port = s.getsockname()[1]
    s.close()
    proc = subprocess.Popen([sys.executable, "-m", "lira_jax.quadruped.faults", "--robot",
                             f"127.0.0.1:{robot.address[1]}", "--port", str(port), "--cmd-loss", "1", "--duration",
                             "60"], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    host = host_for(("127.0.0.1", port))
    try:
        assert proc.stdout.readline().startswith(f"fault proxy: 127.0.0.1:{port} -> ")
        host.connect(timeout=5.0)
        obs = host.reset(timeout=5.0)
        assert obs is not None and obs.first
        host.send_cmd(np.zeros(4), np.zeros(2), obs.seq)
        assert host.recv_obs() is None and host.end_reason == "obs_timeout"
    finally:
        host.close()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
        robot.stop()
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["error"] is None and stats["stats"]["cmds_dropped"] >= 2 and stats["stats"]["forwarded_to_host"] >= 2
    assert robot.link.counters["cmds"] == 0 and robot.link.counters["resets"] == 1
