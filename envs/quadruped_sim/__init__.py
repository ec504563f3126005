"""A simulated quadruped of the paper's kind (sections "Real-robot demonstration", app:quad) that speaks the
robot link protocol (``lira_jax.quadruped.link``), for tests and demonstrations on one machine.

* :class:`QuadrupedSim` — the robot as a Python API: MuJoCo physics (15 kg, 4 legs × 3 hinges, 0.2 + 0.2 m
  legs) and the base controller of app:quad (oscillator trot, virtual impedance model with the virtual
  disturbance on the stance legs, action smoothing, analytical IK, joint PD); ``reset() -> obs``,
  ``step(action[4], force_xy_N[2]) -> (obs, info)``, the 84-dim observation of
  ``lira_jax.quadruped.OBS_LAYOUT``.
* :class:`PeriodicForce` — the periodic virtual horizontal test forces (~30 N and ~150 N).
* :func:`serve` / ``python -m envs.quadruped_sim --port P [--mode realtime|lockstep] [--seed S]`` — the
  robot-side server (lock-step or 100 Hz on the wall clock).

``forces`` is numpy-only; MuJoCo loads on first use of the simulator (so the host's evaluation can import
:class:`PeriodicForce` cheaply). User guide: docs/quadruped.md, section "Simulated robot".
"""

from .forces import LARGE_TEST_FORCE, NOMINAL_TEST_FORCE, PeriodicForce
from .model import QuadrupedConfig

__all__ = ["QuadrupedSim", "QuadrupedConfig", "PeriodicForce", "NOMINAL_TEST_FORCE", "LARGE_TEST_FORCE",
           "serve"]


def __getattr__(name):  # lazy: MuJoCo and the link load only when the simulator / server is used
    if name == "QuadrupedSim":
        from .sim import QuadrupedSim
        return QuadrupedSim
    if name == "serve":
        from .server import serve
        return serve
    raise AttributeError(f"module 'envs.quadruped_sim' has no attribute {name!r}")
