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
FREE_INSTANT = 0.002  # s: a command's round trip beyond which its effect instant is fitted
ROBUST_SCALE = 5.0  # pulses: residuals beyond this count less than squared (soft L1)


def step_sequence(step_units: int = STEP_UNITS, hold: float = HOLD_TIME) -> list[tuple[float, int, int]]:
    """(start time, left, right) of each level: the robot turns on the spot (left = -right), so its axle
    stays where it is; speed steps from rest and from motion, both ways."""
    return [(i * hold, level * step_units, -level * step_units) for i, level in enumerate(LEVELS)]


def travel(times: Array, switches: Array, commands: Array, tau: float, dead: float) -> Array:
    """Integral of the wheel speed from times[0] (at rest) to each time, in unit-seconds, for commands
    switching at `switches` (effect instants, in order) plus the dead time."""
    times = np.asarray(times, dtype=float)
    t0 = float(times.min())
    edges = np.maximum(np.asarray(switches, dtype=float) + dead, t0)
    # The state at each edge, in order: few edges, so a plain loop; then every sample in one go.
    starts, speeds, travelled, inputs = [t0], [0.0], [0.0], [0.0]
    for edge, command in zip(edges, np.asarray(commands, dtype=float)):
        v, part = _lag(speeds[-1], inputs[-1], tau, edge - starts[-1])
        starts.append(float(edge))
        speeds.append(v)
        travelled.append(travelled[-1] + part)
        inputs.append(float(command))
    index = np.searchsorted(np.array(starts), times, side="right") - 1
    dt = times - np.array(starts)[index]
    v0, u, done = np.array(speeds)[index], np.array(inputs)[index], np.array(travelled)[index]
    travelled_at: np.ndarray = done + u * dt
    if tau <= 1e-6:
        return travelled_at
    return np.asarray(travelled_at + (v0 - u) * tau * (1 - np.exp(-dt / tau)), dtype=float)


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


def fit_wheel(times: Array, counts: Array, sent: Array, acknowledged: Array, commands: Array) -> WheelFit:
    """tau and the dead time by least squares (the gain solved linearly at each trial), from a coarse
    grid's best start. Each command took effect somewhere between its request's writing (`sent`) and its
    reply (`acknowledged`), strict request/reply: where, is fitted too, within those bounds, so that a
    command whose round trip a loaded PC stretched does not bias the lag."""
    from scipy.optimize import least_squares

    times = np.asarray(times, dtype=float)
    counts = np.asarray(counts, dtype=float) - float(counts[0])
    sent, width = np.asarray(sent, dtype=float), np.asarray(acknowledged, dtype=float) - np.asarray(sent, dtype=float)

    def gain_and_residuals(tau: float, dead: float, where: Array) -> tuple[float, Array]:
        x = travel(times, sent + where * width, commands, tau, dead)
        gain = float(x @ counts / (x @ x)) if x @ x > 0 else 0.0
        return gain, gain * x - counts

    # Only a command whose round trip was long enough to matter gets its instant fitted; the others act
    # in the middle of theirs (a free parameter with no effect only slows the solver down).
    free = width > FREE_INSTANT
    where = np.full(len(sent), 0.5)

    def instants(params: Array) -> Array:
        placed = where.copy()
        placed[free] = params[2:]
        return placed

    grid = [(tau, dead) for tau in (0.005, 0.02, 0.05, 0.1, 0.2, 0.4) for dead in (0.0, 0.01, 0.03)]
    best = min(grid, key=lambda p: float(np.sum(gain_and_residuals(p[0], p[1], where)[1] ** 2)))
    count = int(free.sum())
    result = least_squares(
        lambda p: gain_and_residuals(float(p[0]), float(p[1]), instants(p))[1],
        np.concatenate([best, where[free]]),
        bounds=([0.0, 0.0, *np.zeros(count)], [2.0, 0.5, *np.ones(count)]),
        x_scale=[0.01, 0.01, *np.full(count, 0.1)],
        loss="soft_l1",  # a reading timed late by a loaded PC must not pull the fit
        f_scale=ROBUST_SCALE,
        tr_solver="lsmr",  # no dense SVD per iteration: fast even where BLAS threads fight for the cores
    )
    tau, dead = float(result.x[0]), float(result.x[1])
    gain, residuals = gain_and_residuals(tau, dead, instants(result.x))
    return WheelFit(tau, dead, gain, float(np.sqrt(np.mean(residuals**2))))


def percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q))
