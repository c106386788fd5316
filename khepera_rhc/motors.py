"""The motors' step response as pure maths: the test's command sequence, and the fit of a first-order
lag tau and a dead time to encoder counts sampled as fast as the link allows.

Model, per wheel: the command u (speed units) switches at known instants; after a dead time the wheel's
speed v follows it as dv/dt = (u - v) / tau; the counts grow as gain * integral of v, the gain (pulses
per unit-second, 100 for the Khepera IV) fitted too, so that a speed unit need not be known exactly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Array = np.ndarray

STEP_UNITS = 40  # speed units of one step: 27 mm/s of rim on the Khepera IV, turning on the spot
HOLD_TIME = 0.6  # s each level is held: many time constants of any plausible lag
LEVELS = (0, 1, 2, 1, 0, -1, -2, -1, 0)  # in steps; as much turning back as forth


def step_sequence(step_units: int = STEP_UNITS, hold: float = HOLD_TIME) -> list[tuple[float, int, int]]:
    """(start time, left, right) of each level: the robot turns on the spot (left = -right), so its axle
    stays where it is; speed steps from rest and from motion, both ways."""
    return [(i * hold, level * step_units, -level * step_units) for i, level in enumerate(LEVELS)]


def travel(times: Array, switches: Array, commands: Array, tau: float, dead: float) -> Array:
    """Integral of the wheel speed from times[0] (at rest) to each time, in unit-seconds, for commands
    switching at `switches` (effect instants) plus the dead time."""
    times = np.asarray(times, dtype=float)
    edges = np.asarray(switches, dtype=float) + dead
    out = np.zeros_like(times)
    t, v, done = times[0], 0.0, 0.0  # where the integration stands: time, speed, travel so far
    u = 0.0
    order = np.argsort(times)
    pending = list(zip(edges, np.asarray(commands, dtype=float)))
    index = 0
    for i in order:
        target = times[i]
        while index < len(pending) and pending[index][0] <= target:
            edge, command = pending[index]
            if edge > t:
                v, part = _lag(v, u, tau, edge - t)
                done += part
                t = edge
            u = command
            index += 1
        if target > t:
            v, part = _lag(v, u, tau, target - t)
            done += part
            t = target
        out[i] = done
    return out


def _lag(v0: float, u: float, tau: float, dt: float) -> tuple[float, float]:
    """(speed after dt, its integral over dt) of a first-order lag from v0 towards u."""
    if tau <= 1e-6:
        return u, u * dt
    decay = math.exp(-dt / tau)
    return u + (v0 - u) * decay, u * dt + (v0 - u) * tau * (1 - decay)


@dataclass(frozen=True)
class WheelFit:
    tau: float  # s
    dead: float  # s
    gain: float  # pulses per unit-second
    residual_rms: float  # pulses


def fit_wheel(times: Array, counts: Array, switches: Array, commands: Array) -> WheelFit:
    """tau and the dead time by least squares (the gain solved linearly at each trial), from a coarse
    grid's best start."""
    from scipy.optimize import least_squares

    times = np.asarray(times, dtype=float)
    counts = np.asarray(counts, dtype=float) - float(counts[0])

    def gain_and_residuals(tau: float, dead: float) -> tuple[float, Array]:
        x = travel(times, switches, commands, tau, dead)
        gain = float(x @ counts / (x @ x)) if x @ x > 0 else 0.0
        return gain, gain * x - counts

    grid = [(tau, dead) for tau in (0.005, 0.02, 0.05, 0.1, 0.2, 0.4) for dead in (0.0, 0.01, 0.03)]
    start = min(grid, key=lambda p: float(np.sum(gain_and_residuals(*p)[1] ** 2)))
    result = least_squares(
        lambda p: gain_and_residuals(float(p[0]), float(p[1]))[1],
        np.array(start),
        bounds=([0.0, 0.0], [2.0, 0.5]),
        x_scale=[0.01, 0.01],
    )
    tau, dead = (float(v) for v in result.x)
    gain, residuals = gain_and_residuals(tau, dead)
    return WheelFit(tau, dead, gain, float(np.sqrt(np.mean(residuals**2))))


def percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q))
