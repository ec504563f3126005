"""The host side of the link: :class:`HostLink` (handshake, observations in, commands out, the safe stop).

Implements docs/link_protocol.md §5 for the host: the session (§5.1), episodes (§5.2), sequence numbers and
staleness (§5.3), the safe-stop rule (§5.4), which transitions the learner may store (§5.5), robot restarts
(§5.6) and closing (§5.8); its settings are §7's. Nothing that arrives from the network makes it raise.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Tuple

import numpy as np

from lira_jax import checks
from lira_jax.quadruped import ACTION_DIM, DISTURBANCE_DIM, OBS_DIM
from lira_jax.quadruped.link.codec import (ACTION_LIMIT, F32, FORCE_LIMIT_N, U32, Ack, AnyMessage, Bye, Cmd, Estop,
                                           HandshakeError, Hello, IncompatibleRobot, Obs, Reason, Reset, check_uint,
                                           encode)
from lira_jax.quadruped.link.transport import (DEFAULT_SEQ_WINDOW, AgeEstimator, LinkEnd, SeqWindow,
                                               check_link_config, check_seconds, new_random64, resolve_ipv4,
                                               seq_older)


def _reason_name(code: int) -> str:
    try:
        return Reason(code).name.lower()
    except ValueError:
        return f"reason_{code}"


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
    cmd_resend_s: Optional[float] = 0.02  # recv_obs() resends the last CMD this often: 12 fit obs_timeout_s
    max_age_s: Optional[float] = 0.25  # drop an OBS older than this beyond the best delay seen (None: off)
    cmd_stall_steps: Optional[int] = 5  # ESTOP + new session after this many OBS acking no newer CMD (None: off)
    seq_window: int = DEFAULT_SEQ_WINDOW  # accept robot packets at most this far ahead of the newest (docs §5.3)
    estop_repeats: int = 3  # ESTOP datagrams sent per stop (UDP may lose one)
    max_drain: int = 256  # datagrams read per wait at most (a flood can't stall the loop)

    def __post_init__(self):
        need = check_link_config(self)
        need(checks.is_int(self.estop_repeats, 1), "estop_repeats", "an integer >= 1")
        need(self.cmd_stall_steps is None or checks.is_int(self.cmd_stall_steps, 1), "cmd_stall_steps",
             "None or an integer >= 1 (control steps)")
        check_seconds(need, self, ("obs_timeout_s", "handshake_timeout_s", "hello_retry_s", "reset_timeout_s",
                                   "reset_retry_s", "rehandshake_after_s"))
        check_seconds(need, self, ("cmd_resend_s", "max_age_s"), optional=True)
        need(self.cmd_resend_s is None or self.cmd_resend_s < self.obs_timeout_s, "cmd_resend_s",
             f"None or a number of s below obs_timeout_s = {self.obs_timeout_s!r} (a resend after the safe stop "
             "never happens)")


_HOST_COUNTERS = (
    "superseded", "timeouts", "safe_stops", "estops_sent", "session_changes", "rehandshakes", "incompatible",
    "hellos_sent", "nonce_refreshes", "resets_sent", "reset_timeouts", "cmds_sent", "cmds_resent", "cmds_clipped",
    "cmds_inactive", "obs_returned", "episodes", "commands_ignored",
)


class HostLink(LinkEnd):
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
        self.robot_addr = resolve_ipv4(robot_addr)
        super().__init__(bind, _HOST_COUNTERS, clock)
        # session
        self._token: Optional[int] = None
        self._nonce: Optional[int] = None  # pending HELLO nonce
        self._session_nonce: Optional[int] = None
        self._last_hello = -math.inf
        self._handshake_since = -math.inf  # when the pending nonce was drawn
        self._had_session = False
        self._incompatible: Optional[Ack] = None
        self._robot_seq = SeqWindow(self.config.seq_window)
        self._age = AgeEstimator()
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
        self._acked_cmd = 0  # newest CMD seq an OBS of this episode reported as applied (0: none)
        self._stalled = 0  # OBS in a row that reported no newer CMD while we sent one
        self._cmd_since_obs = False  # send_cmd was called since the last delivered OBS

    # ---- properties -----------------------------------------------------------------------------------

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
        self._acked_cmd, self._stalled, self._cmd_since_obs = 0, 0, False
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
        (``episode_active`` False, ``end_reason`` "obs_timeout"). Command-stall rule: when cmd_stall_steps
        OBS in a row, each after a send_cmd, report no newer CMD of ours as applied, it sends the same stop
        with ESTOP(COMMANDS_IGNORED), ends the episode (``end_reason`` "commands_ignored") and drops the
        session (the next reset() handshakes); that OBS is not returned. Returns None at once when no
        episode is active. While waiting, the last CMD is resent every cmd_resend_s (lock-step loss recovery)."""
        self._require_open()
        cfg = self.config
        start = self._clock()
        deadline = math.inf if timeout is None else start + float(timeout)
        while True:
            best = self._pump()
            if self._phase != "active":
                return None
            if best is not None:
                if self._commands_ignored(best):
                    return None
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
        answers_seq = check_uint("answers_seq", answers_seq, U32)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(f))):
            self._stop(Reason.NONFINITE_COMMAND, "nonfinite_command")
            raise ValueError(f"non-finite command (action {a}, force {f}); safe stop sent instead")
        if self._phase != "active" or self._token is None:
            self._c["cmds_inactive"] += 1
            return None
        limit = self._force_limit()
        a32 = np.clip(a, -ACTION_LIMIT, ACTION_LIMIT).astype(F32)
        f32 = np.clip(f, -limit, limit).astype(F32)
        if np.any(a32 != a.astype(F32)) or np.any(f32 != f.astype(F32)):
            self._c["cmds_clipped"] += 1
        now = self._clock()
        seq = self._send_cmd_packet(answers_seq, a32, f32)
        self._c["cmds_sent"] += 1
        self._last_cmd = (answers_seq, a32, f32)
        self._last_cmd_sent = self._watch_ref = now
        self._cmd_since_obs = True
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

    # ---- internals ------------------------------------------------------------------------------------

    def _nonzero_counters(self) -> Dict[str, int]:
        return {k: v for k, v in self._c.items() if v}

    def _force_limit(self) -> float:
        lim = self.config.max_force_N
        return lim if self.robot_max_force_N is None else min(lim, self.robot_max_force_N)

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

    def _commands_ignored(self, obs: Obs) -> bool:
        """The command-stall rule (docs §5.4) for the OBS about to be delivered: True after the stop."""
        sent, self._cmd_since_obs = self._cmd_since_obs, False
        seq = obs.last_cmd_seq
        if (seq != 0 and (self._acked_cmd == 0 or seq_older(self._acked_cmd, seq))
                and any(seq in seqs for seqs in self._cmd_seqs.values())):
            self._acked_cmd, self._stalled = seq, 0
            return False
        if not sent or self.config.cmd_stall_steps is None:
            return False  # no command since the last OBS: nothing it could have applied
        self._stalled += 1
        if self._stalled < self.config.cmd_stall_steps:
            return False
        self._c["commands_ignored"] += 1
        self._c["safe_stops"] += 1
        self._stop(Reason.COMMANDS_IGNORED, "commands_ignored")
        # a session whose commands do not get through is suspect (e.g. a jammed sequence window): open a new one
        self._token = self._session_nonce = None
        return True

    def _stop(self, reason: int, end_reason: str) -> None:
        if self._token is not None:
            if self._episode >= 1:
                answers = self._last_obs.seq if self._last_obs is not None else 0
                self._send(Cmd(seq=0, token=self._token, timestamp=0.0, episode=self._episode, answers_seq=answers,
                               action=np.zeros(self.config.action_dim, F32),
                               force_N=np.zeros(self.config.disturbance_dim, F32)))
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
        self._nonce = new_random64()
        self._last_hello = -math.inf
        self._handshake_since = self._clock()

    def _handshake_tick(self) -> None:
        now = self._clock()
        if self._nonce is not None and now - self._handshake_since >= self.config.rehandshake_after_s:
            # the robot may count an unanswered nonce as spent, and never answers a spent one (docs §5.1)
            self._nonce = new_random64()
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
        msg = self._decode(data)
        if msg is None:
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
            # not sequence-filtered: a rebooted robot's BYE(UNKNOWN_SESSION) comes from a fresh sequence counter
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
        self._robot_seq = SeqWindow(self.config.seq_window)
        self._robot_seq.check(msg.seq)
        self._age = AgeEstimator()
        self._last_robot_packet = now
        self.control_period_s = msg.control_period_s
        self.robot_max_force_N = msg.max_force_N


__all__ = ["HostLinkConfig", "HostLink"]
