"""The simulated robot's side of the link: :func:`serve` runs :class:`QuadrupedSim` behind
``lira_jax.quadruped.link.RobotLink`` (protocol: docs/link_protocol.md).

Two modes:

* ``"lockstep"`` — time advances only when a CMD arrives: each accepted CMD runs one control step
  (5 ticks = 50 ms of robot time) and is answered with the next OBS, so a test or a learning run goes as
  fast as the host can compute (no deadlines, reproducible).
* ``"realtime"`` — the robot's internal 100 Hz loop runs on the wall clock: one tick per 10 ms with the
  latest accepted command, an OBS every 5 ticks (20 Hz). If no CMD arrives for ``watchdog_timeout``
  (0.25 s) the robot makes a safe stop (zero stride, no virtual force, stiffness kept) until commands
  return — a real robot's watchdog.

In both modes: RESET starts a new episode (the robot is placed standing, settles for ``settle_time`` and
sends the first OBS); ESTOP stops walking until the next RESET (the physics keeps running in real time,
no OBS is sent); a new HELLO or a BYE stops the episode. When the robot falls or leaves the field, the
OBS of that step carries the terminated flag and the episode ends on the robot's side (safe stop).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable, Optional

import numpy as np

from lira_jax import checks

from .model import MODES, QuadrupedConfig
from .sim import QuadrupedSim


def _link_module():
    try:
        from lira_jax.quadruped import link
    except ImportError as err:  # pragma: no cover - only without the link module
        raise ImportError("envs.quadruped_sim.serve needs lira_jax.quadruped.link (RobotLink); "
                          f"it could not be imported: {err}") from err
    return link


def serve(port: Optional[int] = None, *, host: str = "127.0.0.1", mode: str = "realtime", seed: int = 0,
          config: Optional[QuadrupedConfig] = None, duration_s: Optional[float] = None,
          stop: Optional[threading.Event] = None, on_ready: Optional[Callable[[tuple], None]] = None,
          restart_after_steps: Optional[int] = None, allowed_hosts: Optional[tuple] = None,
          log: Optional[Callable[[str], None]] = None) -> dict:
    """Serve the simulated robot on UDP ``host:port`` until ``stop`` is set, ``duration_s`` elapsed or
    Ctrl-C; returns statistics (episodes, steps, falls, watchdog stops, tick timing, link counters).

    Args:
      port: UDP port (``None``: ``link.DEFAULT_ROBOT_PORT``; 0: an ephemeral port, see ``on_ready``).
      host: address to bind (loopback by default; ``"0.0.0.0"`` to accept a host on the network).
      mode: ``"lockstep"`` or ``"realtime"``.
      seed: episode k is reset with seed ``seed + k`` (initial joint perturbation, sensor noise).
      config: :class:`QuadrupedConfig` of the robot.
      duration_s: stop after this many wall-clock seconds (None: no limit).
      stop: a ``threading.Event`` that ends the loop when set (for running the server in a thread).
      on_ready: called with the bound ``(host, port)`` once the socket is open.
      restart_after_steps: simulate a robot reboot once, after this many control steps in total: the link
        forgets its session (``RobotLink.restart``) and the episode is dropped (fault-injection tests).
      allowed_hosts: IPv4 addresses allowed to open a session (None: any).
      log: a function taking one line of text (e.g. ``print``), or None for silence.
    """
    checks.require(mode in MODES, "serve", "mode", mode, f"one of {MODES}")
    checks.require(duration_s is None or duration_s > 0, "serve", "duration_s", duration_s, "None or > 0 (s)")
    checks.require(restart_after_steps is None or (isinstance(restart_after_steps, int) and restart_after_steps >= 1),
                   "serve", "restart_after_steps", restart_after_steps, "None or an integer >= 1")
    link_mod = _link_module()
    cfg = config if config is not None else QuadrupedConfig()
    sim = QuadrupedSim(seed=seed, config=cfg)
    stop = stop if stop is not None else threading.Event()
    port = link_mod.DEFAULT_ROBOT_PORT if port is None else int(port)
    overrides = {"lockstep": mode == "lockstep", "control_period_s": cfg.command_period,
                 "max_force_N": cfg.max_force}
    if allowed_hosts is not None:
        overrides["allowed_hosts"] = tuple(allowed_hosts)
    say = log if log is not None else (lambda line: None)
    stats = {"mode": mode, "episodes": 0, "steps": 0, "falls": 0, "out_of_field": 0, "estops": 0,
             "watchdog_stops": 0, "restarts": 0, "ticks": 0, "tick_overruns": 0, "max_tick_late_s": 0.0}
    t_start = time.monotonic()
    with link_mod.RobotLink((host, port), **overrides) as link:
        if on_ready is not None:
            on_ready(link.address)
        say(f"quadruped_sim: serving on {link.address[0]}:{link.address[1]} ({mode})")
        loop = _lockstep_loop if mode == "lockstep" else _realtime_loop
        try:
            loop(link_mod, link, sim, cfg, seed, stats, stop, duration_s, t_start, restart_after_steps, say)
        except KeyboardInterrupt:
            say("quadruped_sim: interrupted")
        stats["link_counters"] = {k: v for k, v in link.counters.items() if v}
    stats["wall_s"] = time.monotonic() - t_start
    return stats


# ----------------------------------------------------------------------------------------------------

class _Episode:
    """What the server knows about the current episode."""

    def __init__(self):
        self.active = False       # an episode is running: the robot steps and sends OBS
        self.action = np.zeros(4)
        self.force = np.zeros(2)
        self.last_cmd = -math.inf
        self.silent = False       # the watchdog has stopped the robot


def _start_episode(link, sim, seed, stats, ep: _Episode, now: float) -> None:
    obs = sim.reset(seed=seed + stats["episodes"])
    stats["episodes"] += 1
    ep.active, ep.action, ep.force, ep.last_cmd, ep.silent = True, np.zeros(4), np.zeros(2), now, False
    link.send_obs(obs, step=0, robot_time=sim.time, phase=sim.phase, first=True)


def _send_step(link, sim, stats, ep: _Episode, obs, info, say) -> None:
    stats["steps"] += 1
    link.send_obs(obs, step=info["step"], robot_time=sim.time, phase=sim.phase, terminated=info["terminated"])
    if info["terminated"]:
        ep.active = False
        sim.estop(True)
        stats["falls"] += int(info["fallen"])
        stats["out_of_field"] += int(info["out_of_field"] and not info["fallen"])
        say(f"quadruped_sim: episode {stats['episodes']} ended at step {info['step']} "
            f"({'fell' if info['fallen'] else 'out of the field'})")


def _stop_episode(sim, ep: _Episode) -> None:
    ep.active = False
    sim.estop(True)


def _maybe_restart(link, sim, stats, ep, restart_after_steps, say) -> None:
    if restart_after_steps is not None and stats["restarts"] == 0 and stats["steps"] >= restart_after_steps:
        stats["restarts"] += 1
        link.restart()
        _stop_episode(sim, ep)
        say("quadruped_sim: simulated reboot (session forgotten)")


def _handle(link_mod, link, sim, seed, stats, ep: _Episode, msg, now: float, say) -> bool:
    """Act on a message returned by poll; returns True for an accepted CMD."""
    if isinstance(msg, link_mod.Reset):
        _start_episode(link, sim, seed, stats, ep, now)
        return False
    if isinstance(msg, link_mod.Cmd):
        if not ep.active:
            return False
        ep.action = np.asarray(msg.action, dtype=float)
        ep.force = np.asarray(msg.force_N, dtype=float)
        ep.last_cmd = now
        ep.silent = False
        return True
    if isinstance(msg, link_mod.Estop):
        if ep.active:                   # ESTOP is sent repeatedly: count and log the first one
            stats["estops"] += 1
            say("quadruped_sim: ESTOP")
        _stop_episode(sim, ep)
        return False
    # Hello (a new session) or Bye (the host left): stop and wait for a RESET
    _stop_episode(sim, ep)
    return False


def _lockstep_loop(link_mod, link, sim, cfg, seed, stats, stop, duration_s, t_start, restart_after_steps, say):
    ep = _Episode()
    while not stop.is_set() and (duration_s is None or time.monotonic() - t_start < duration_s):
        msg = link.poll(timeout=0.05)
        if msg is None:
            continue
        if _handle(link_mod, link, sim, seed, stats, ep, msg, time.monotonic(), say):
            obs, info = sim.step(ep.action, ep.force)
            _send_step(link, sim, stats, ep, obs, info, say)
            _maybe_restart(link, sim, stats, ep, restart_after_steps, say)


def _realtime_loop(link_mod, link, sim, cfg, seed, stats, stop, duration_s, t_start, restart_after_steps, say):
    ep = _Episode()
    dt = cfg.control_timestep
    clock = time.monotonic
    t_next = clock() + dt
    ticks = 0                     # ticks of the current episode
    while not stop.is_set() and (duration_s is None or clock() - t_start < duration_s):
        # messages until the next tick is due
        while True:
            now = clock()
            msg = link.poll(timeout=max(0.0, t_next - now))
            if msg is not None:
                _handle(link_mod, link, sim, seed, stats, ep, msg, clock(), say)
                if isinstance(msg, link_mod.Reset):
                    ticks = 0
                    t_next = clock() + dt   # the first OBS went out now; the next one 5 ticks later
            if clock() >= t_next:
                break
        now = clock()
        late = now - t_next
        stats["max_tick_late_s"] = max(stats["max_tick_late_s"], late)
        # the physics runs from the first RESET on, also between episodes (the robot stands after a stop)
        if stats["episodes"] > 0:
            action, force = ep.action, ep.force
            if ep.active and now - ep.last_cmd > cfg.watchdog_timeout:
                if not ep.silent:
                    ep.silent = True
                    stats["watchdog_stops"] += 1
                    say("quadruped_sim: no command for %.2f s: safe stop" % (now - ep.last_cmd))
            if ep.silent or not ep.active:
                action, force = np.concatenate([np.zeros(2), ep.action[2:]]), np.zeros(2)
            sim.tick(action, force)
            stats["ticks"] += 1
            if ep.active:
                ticks += 1
                if ticks % cfg.ticks_per_command == 0:
                    obs, info = sim.end_step()
                    _send_step(link, sim, stats, ep, obs, info, say)
                    _maybe_restart(link, sim, stats, ep, restart_after_steps, say)
        t_next += dt
        if clock() - t_next > 5 * dt:     # fell behind by more than half a control period: resynchronize
            stats["tick_overruns"] += 1
            t_next = clock() + dt
