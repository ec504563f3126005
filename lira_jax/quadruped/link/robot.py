"""The robot side of the link: :class:`RobotLink`, what ``envs.quadruped_sim`` serves and the reference for a
real robot's implementation (docs/link_protocol.md §8).

Implements docs §5 for the robot: the session and its refusals (§5.1), episodes (§5.2), sequence numbers and
staleness (§5.3), restarts and BYE(UNKNOWN_SESSION) (§5.6), lock-step and real-time operation (§5.7); its
settings are §7's. Nothing that arrives from the network makes it raise.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

import numpy as np

from lira_jax.quadruped import ACTION_DIM, CONTROL_PERIOD_S, DISTURBANCE_DIM, OBS_DIM
from lira_jax.quadruped.link.codec import (DEFAULT_ROBOT_PORT, F32, FORCE_LIMIT_N, U32, Ack, AnyMessage, Bye, Cmd,
                                           Estop, Hello, Obs, Reason, Reset, check_uint, encode)
from lira_jax.quadruped.link.transport import (DEFAULT_SEQ_WINDOW, AgeEstimator, LinkEnd, SeqWindow,
                                               check_link_config, check_seconds, new_random64, seq_older)


@dataclass(frozen=True)
class RobotLinkConfig:
    """Behaviour of :class:`RobotLink` (docs/link_protocol.md §5, §7). Times in seconds."""

    obs_dim: int = OBS_DIM  # announced in the ACK
    action_dim: int = ACTION_DIM
    disturbance_dim: int = DISTURBANCE_DIM
    control_period_s: float = CONTROL_PERIOD_S
    max_force_N: float = FORCE_LIMIT_N  # announced; incoming forces are clipped to it
    lockstep: bool = False  # a CMD for an older OBS resends the latest OBS; one CMD per step (docs §5.7)
    session_timeout_s: float = 2.0  # a HELLO from another address is refused while the host spoke this recently
    max_age_s: Optional[float] = 0.25  # drop a CMD older than this beyond the best delay seen (None: off)
    allowed_hosts: Optional[Tuple[str, ...]] = None  # IPv4 addresses allowed to open a session (None: any)
    unknown_session_reply_s: float = 0.1  # at most one BYE(UNKNOWN_SESSION) per this period
    seq_window: int = DEFAULT_SEQ_WINDOW  # accept host packets at most this far ahead of the newest (docs §5.3)
    max_drain: int = 256

    def __post_init__(self):
        need = check_link_config(self)
        check_seconds(need, self, ("control_period_s", "session_timeout_s", "unknown_session_reply_s"))
        check_seconds(need, self, ("max_age_s",), optional=True, finite=False)
        if self.allowed_hosts is not None:
            need(not isinstance(self.allowed_hosts, str) and all(isinstance(h, str) for h in self.allowed_hosts),
                 "allowed_hosts", "None or a tuple of IPv4 address strings")
            object.__setattr__(self, "allowed_hosts", tuple(self.allowed_hosts))


_ROBOT_COUNTERS = (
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


class RobotLink(LinkEnd):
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
        super().__init__(bind_addr, _ROBOT_COUNTERS, clock)
        self._forget()

    def _forget(self) -> None:
        self._seq = 0
        self._host: Optional[Tuple[str, int]] = None
        self._token: Optional[int] = None
        self._nonce: Optional[int] = None
        self._ack_bytes: Optional[bytes] = None
        self._host_seq = SeqWindow(self.config.seq_window)
        self._age = AgeEstimator()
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
        fields = dict(token=self._token, episode=self._episode, step=check_uint("step", step, U32),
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

    # ---- internals ------------------------------------------------------------------------------------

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
        msg = self._decode(data)
        if msg is None:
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
        latest = self._latest
        if self._stopped:
            if (latest is not None and latest.episode == self._episode and latest.fields["terminated"]
                    and seq_older(msg.answers_seq, latest.first_seq)):
                c["late_cmd"] += 1  # the host missed the OBS that ended the episode: without it, it would time out
                self._resend_latest()
                return None
            c["cmd_after_stop"] += 1
            return None
        if cfg.lockstep:
            if latest is None or latest.episode != self._episode:
                c["stale"] += 1  # nothing it could answer yet
                return None
            if seq_older(msg.answers_seq, latest.first_seq):
                c["late_cmd"] += 1  # answers an older step: the host missed our latest OBS
                self._resend_latest()
                return None
            if latest.answered:
                c["duplicate_cmd"] += 1
                return None
            latest.answered = True
        elif latest is not None and not seq_older(msg.answers_seq, latest.first_seq):
            latest.answered = True
        c["accepted"] += 1
        c["cmds"] += 1
        lim = cfg.max_force_N
        if np.any(np.abs(msg.force_N) > lim):
            c["forces_clipped"] += 1
            msg = dataclasses.replace(msg, force_N=np.clip(msg.force_N, -lim, lim).astype(F32))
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
        # live: its host has used the token (a spoofed HELLO alone must not lock the host out) and speaks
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
        token = new_random64()
        while token == old:
            token = new_random64()
        self._host, self._token, self._nonce = addr, token, msg.nonce
        self._confirmed = False
        self._old_nonces.append(msg.nonce)
        self._host_seq = SeqWindow(self.config.seq_window)
        self._host_seq.check(msg.seq)
        self._age = AgeEstimator()
        self._last_host_packet = now
        cfg = self.config
        self._ack_bytes = self._send(Ack(seq=0, token=token, timestamp=0.0, nonce=msg.nonce, obs_dim=cfg.obs_dim,
                                         action_dim=cfg.action_dim, disturbance_dim=cfg.disturbance_dim,
                                         control_period_s=cfg.control_period_s, max_force_N=cfg.max_force_N))
        return msg


__all__ = ["RobotLinkConfig", "RobotLink"]
