"""Periodic virtual horizontal test forces (paper, "Real-robot demonstration": the learned models are
tested with "two types of periodic virtual horizontal forces", a nominal one of ~30 N and one of ~150 N,
about the robot's weight).

The paper gives only the magnitudes; the waveform is this project's choice (docs/deviations.md):

* ``"pulse"`` (default): one smooth push per period, ``F(t) = A sin²(π τ / T) u_k`` with
  ``τ = t mod T`` and the direction ``u_k`` stepping through ``directions_deg`` (default +x, +y, −x, −y:
  the four directions of the paper's human-pulling test), k = floor(t / T) mod len(directions).
  Peak A at mid-period, zero at the period boundaries (no impulse at a direction change).
* ``"rotating"``: constant magnitude A in a direction turning once per ``len(directions) · T``
  (the same cycle length as the pulse train): ``F(t) = A [cos θ(t), sin θ(t)]``.

Pure numpy (no MuJoCo), so the host loop's evaluation can import it cheaply. The host sends these
forces as the CMD disturbance (N), or divided by 150 N as the normalized d.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from lira_jax import checks

SHAPES = ("pulse", "rotating")


@dataclasses.dataclass(frozen=True)
class PeriodicForce:
    """A periodic virtual horizontal force on the robot body, ``force(t) -> [2]`` in N.

    Args:
      amplitude_n: peak magnitude A, N (paper: ~30 N nominal, ~150 N large).
      period_s: T, s per push (``"pulse"``) or per quarter turn for four directions (``"rotating"``).
      shape: ``"pulse"`` or ``"rotating"``.
      directions_deg: push directions (angle from +x toward +y), used in turn.
      start_s: time shift: ``force(t)`` is the waveform at ``t + start_s``.
    """

    amplitude_n: float
    period_s: float = 4.0
    shape: str = "pulse"
    directions_deg: tuple = (0.0, 90.0, 180.0, 270.0)
    start_s: float = 0.0

    def __post_init__(self):
        need = checks.fields(self)
        need(checks.is_real(self.amplitude_n, 0.0, 150.0), "amplitude_n",
             "0..150 N (the robot clips the virtual force to ±150 N)")
        need(checks.is_real(self.period_s, finite=False) and self.period_s > 0, "period_s", "a positive number")
        need(self.shape in SHAPES, "shape", f"one of {SHAPES}")
        need(len(self.directions_deg) >= 1, "directions_deg", ">= 1 angle")

    @property
    def cycle_s(self) -> float:
        """Length of one full cycle through all directions, s."""
        return self.period_s * len(self.directions_deg)

    def __call__(self, t: float) -> np.ndarray:
        t = float(t) + self.start_s
        if self.shape == "pulse":
            k = int(math.floor(t / self.period_s)) % len(self.directions_deg)
            tau = t - math.floor(t / self.period_s) * self.period_s
            theta = math.radians(self.directions_deg[k])
            mag = self.amplitude_n * math.sin(math.pi * tau / self.period_s) ** 2
        else:  # rotating: angle advances linearly through directions_deg[0] + 360° per cycle
            theta = math.radians(self.directions_deg[0]) + 2.0 * math.pi * t / self.cycle_s
            mag = self.amplitude_n
        return np.array([mag * math.cos(theta), mag * math.sin(theta)])

    def sequence(self, steps: int, dt: float = 0.05, normalized_by: float | None = None) -> np.ndarray:
        """[steps, 2] forces at t = 0, dt, 2 dt, ... (N; or divided by ``normalized_by``, e.g. 150)."""
        out = np.stack([self(k * dt) for k in range(int(steps))]) if steps > 0 else np.zeros((0, 2))
        return out / normalized_by if normalized_by else out


#: The paper's two test forces (pulse waveform, 4 s per push).
NOMINAL_TEST_FORCE = PeriodicForce(30.0)
LARGE_TEST_FORCE = PeriodicForce(150.0)
