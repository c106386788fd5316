"""UMBmark (Borenstein and Feng, 1996) as pure maths: the square the robot drives, the paper's formulas,
and a least-squares fit of the geometry to the logged encoder counts and the measured ends.

Frame: the start pose is the origin, x along the robot's heading at the start, y to its left. A
clockwise (CW) square turns right at each corner, a counter-clockwise (CCW) one left. An end error is the
measured (true) end minus the odometry's end. docs/calibration.md derives the formulas in this frame.

The square is the reference of the axle centre, which the tracking controllers steer by position only:
they cannot turn on the spot, so its corners are quarter circles of CORNER_RADIUS. It starts and ends
where the first side begins (after the fourth turn), speeds up from rest and slows down to rest, then
holds still, so that the robot has stopped when its last encoder reading is taken.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from khepera_rhc.params import RobotParams
from khepera_rhc.trajectories import Trajectory

Array = np.ndarray

SETTLE_TIME = 2.0  # s the reference holds still at the end: the robot stops before its last reading
RAMP_TIME = 2.0  # s to speed up from rest, and to slow down to rest at the end
CORNER_RADIUS = 0.1  # m: the corners are quarter circles (a position-tracking law cannot turn on the spot)
MIN_SIDE = 2 * CORNER_RADIUS + 0.1  # m: at least 0.1 m of straight side between the corners


def square(side: float, clockwise: bool, speed: float, corner: float = CORNER_RADIUS) -> Trajectory:
    """The axle's reference for one UMBmark square from the pose (0, 0, 0): a square of `side` with its
    corners rounded to quarter circles of radius `corner`, starting and ending where a side begins after
    the fourth turn; `speed` m/s along the path, reached and left over RAMP_TIME."""
    turn = -1.0 if clockwise else 1.0
    pieces = [(side - 2 * corner, 0.0), (math.pi / 2 * corner, turn / corner)] * 4  # (length, curvature)
    return _path(f"umbmark-{'cw' if clockwise else 'ccw'}", pieces, speed)


def straight(length: float, speed: float) -> Trajectory:
    """The axle's reference for a straight run of `length` along the start heading, from rest to rest."""
    return _path("straight", [(length, 0.0)], speed)


def _path(name: str, pieces: list[tuple[float, float]], speed: float) -> Trajectory:
    """Lines and arcs (length, curvature) from the pose (0, 0, 0), driven at `speed` with ramps, then held."""
    starts = [(0.0, 0.0, 0.0)]  # pose at the start of each piece
    for length, curvature in pieces:
        starts.append(_along(starts[-1], length, curvature))
    edges = np.cumsum([0.0] + [length for length, _ in pieces])
    total = float(edges[-1])
    moving = total / speed + RAMP_TIME  # s: the ramps' lost distance made up by one RAMP_TIME more

    def progress(t: Array) -> tuple[Array, Array, Array]:
        """Arc length, its rate and acceleration at t: (1 - cos) ramps up and down, cruising between."""
        t = np.clip(t, 0.0, moving)
        w = math.pi / RAMP_TIME
        up = speed * (t / 2 - np.sin(w * t) / (2 * w))
        rate = np.full_like(t, speed)
        accel = np.zeros_like(t)
        early, late = t < RAMP_TIME, t > moving - RAMP_TIME
        rate[early] = speed * (1 - np.cos(w * t[early])) / 2
        accel[early] = speed * w * np.sin(w * t[early]) / 2
        s = np.where(early, up, speed * (t - RAMP_TIME / 2))
        left = moving - t[late]
        s[late] = total - speed * (left / 2 - np.sin(w * left) / (2 * w))
        rate[late] = speed * (1 - np.cos(w * left)) / 2
        accel[late] = -speed * w * np.sin(w * left) / 2
        return np.clip(s, 0.0, total), rate, accel

    def sample(times: Array) -> tuple[Array, Array, Array]:
        s, rate, accel = progress(np.asarray(times, dtype=float))
        index = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(pieces) - 1)
        pos, vel, acc = (np.zeros((len(s), 2)) for _ in range(3))
        for i, (distance, piece) in enumerate(zip(s, index)):
            length, curvature = pieces[piece]
            x, y, heading = _along(starts[piece], distance - edges[piece], curvature)
            tangent = np.array([math.cos(heading), math.sin(heading)])
            normal = np.array([-math.sin(heading), math.cos(heading)])
            pos[i] = (x, y)
            vel[i] = rate[i] * tangent
            acc[i] = accel[i] * tangent + curvature * rate[i] ** 2 * normal
        return pos, vel, acc

    return Trajectory(name, moving + SETTLE_TIME, (0.0, 0.0, 0.0), sample)


def _along(pose: tuple[float, float, float], distance: float, curvature: float) -> tuple[float, float, float]:
    """The pose `distance` along a line (curvature 0) or a circle from `pose`."""
    x, y, heading = pose
    if curvature == 0.0:
        return x + distance * math.cos(heading), y + distance * math.sin(heading), heading
    turn = distance * curvature
    return (
        x + (math.sin(heading + turn) - math.sin(heading)) / curvature,
        y - (math.cos(heading + turn) - math.cos(heading)) / curvature,
        heading + turn,
    )


@dataclass(frozen=True)
class Geometry:
    """What UMBmark calibrates: the wheel distance and the two radii (their mean is kept)."""

    wheel_distance: float
    radius_left: float
    radius_right: float

    @classmethod
    def of(cls, robot: RobotParams) -> Geometry:
        return cls(robot.wheel_distance, robot.radius_left, robot.radius_right)

    @property
    def ratio(self) -> float:
        """E_d-like: right radius over left radius."""
        return self.radius_right / self.radius_left

    @property
    def mean_radius(self) -> float:
        return (self.radius_left + self.radius_right) / 2

    def with_ratio(self, ratio: float, wheel_distance: float) -> Geometry:
        """This geometry's mean radius with a new right/left ratio and wheel distance."""
        mean = self.mean_radius
        return Geometry(wheel_distance, 2 * mean / (ratio + 1), 2 * mean / (1 / ratio + 1))

    def applied(self, robot: RobotParams) -> RobotParams:
        return replace(
            robot,
            wheel_distance=self.wheel_distance,
            wheel_radius_left=self.radius_left,
            wheel_radius_right=self.radius_right,
        )


@dataclass(frozen=True)
class Formulas:
    """The paper's quantities from the CW and CCW centroids of the end errors (m)."""

    side: float
    centroid_cw: tuple[float, float]
    centroid_ccw: tuple[float, float]
    alpha: float  # rad: each 90-degree turn is short by alpha (wheelbase error)
    beta: float  # rad: each side curves left by beta (unequal wheels)
    e_max_syst: float  # m
    e_d: float  # right/left diameter ratio that would make the sides straight
    e_b: float  # actual over believed wheel distance

    def corrected(self, current: Geometry) -> Geometry:
        """The formulas' geometry: E_b times the wheel distance, E_d times the ratio, the mean radius kept."""
        return current.with_ratio(current.ratio * self.e_d, current.wheel_distance * self.e_b)


def centroid(points: Sequence[tuple[float, float]]) -> tuple[float, float]:
    array = np.asarray(points, dtype=float).reshape(-1, 2)
    return float(array[:, 0].mean()), float(array[:, 1].mean())


def e_max_syst(errors_cw: Sequence[tuple[float, float]], errors_ccw: Sequence[tuple[float, float]]) -> float:
    """E_max,syst = max(r_cw, r_ccw), the larger centroid's distance from the origin (m)."""
    return max(math.hypot(*centroid(errors_cw)), math.hypot(*centroid(errors_ccw)))


def formulas(
    side: float,
    errors_cw: Sequence[tuple[float, float]],
    errors_ccw: Sequence[tuple[float, float]],
    wheel_distance: float,
) -> Formulas:
    """alpha and beta from the centroids' x (the paper's x-based forms), then R, E_d and E_b.

    The x-based forms, not the y-based ones: with the corners rounded to radius rho, x_cw + x_ccw is still
    -4 L alpha to first order, while the y errors' lever shrinks to 2 L - 4 rho (docs/calibration.md)."""
    x_cw, y_cw = centroid(errors_cw)
    x_ccw, y_ccw = centroid(errors_ccw)
    alpha = (x_cw + x_ccw) / (-4 * side)
    beta = (x_cw - x_ccw) / (-4 * side)
    if abs(beta) < 1e-12:
        e_d = 1.0  # straight sides: R is infinite
    else:
        radius = (side / 2) / math.sin(beta / 2)
        e_d = (radius + wheel_distance / 2) / (radius - wheel_distance / 2)
    e_b = (math.pi / 2) / (math.pi / 2 - alpha)
    return Formulas(
        side,
        (x_cw, y_cw),
        (x_ccw, y_ccw),
        alpha,
        beta,
        e_max_syst(errors_cw, errors_ccw),
        e_d,
        e_b,
    )


def counts_delta(counts: Array) -> Array:
    """Differences of int32 counts along axis 0, modulo 2^32 (a counter may wrap)."""
    diff: Array = np.diff(np.asarray(counts, dtype=np.int64), axis=0)
    wrapped: Array = np.mod(diff + 2**31, 2**32) - 2**31
    return wrapped


def dead_reckon(
    counts: Array, geometry: Geometry, pulses_per_rev: int, start: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> tuple[float, float, float]:
    """The end pose the odometry (odometry.arc_step) reaches from (N, 2) left, right counts with `geometry`."""
    delta = counts_delta(counts).astype(float)
    if not len(delta):
        return start
    left = delta[:, 0] * 2 * math.pi * geometry.radius_left / pulses_per_rev
    right = delta[:, 1] * 2 * math.pi * geometry.radius_right / pulses_per_rev
    turn = (right - left) / geometry.wheel_distance
    half = turn / 2
    small = np.abs(half) <= 1e-9
    sinc = np.where(small, 1 - half**2 / 6, np.sin(half) / np.where(small, 1.0, half))
    chord = (left + right) / 2 * sinc
    heading = start[2] + np.cumsum(turn) - half
    return (
        start[0] + float(np.sum(chord * np.cos(heading))),
        start[1] + float(np.sum(chord * np.sin(heading))),
        start[2] + float(np.sum(turn)),
    )


@dataclass(frozen=True)
class Fit:
    geometry: Geometry
    residual_rms: float  # m: measured ends against the ends the fitted geometry gives
    residual_rms_before: float  # m: the same with the geometry the runs believed


def fit(
    runs: Sequence[tuple[Array, tuple[float, float]]], believed: Geometry, pulses_per_rev: int, guess: Geometry
) -> Fit:
    """The wheel distance and the radii ratio (mean radius kept) that best explain the measured ends
    from each run's encoder counts, by least squares; `guess` starts the search (the formulas' answer)."""
    from scipy.optimize import least_squares

    def residuals(geometry: Geometry) -> Array:
        out = []
        for counts, measured in runs:
            x, y, _ = dead_reckon(counts, geometry, pulses_per_rev)
            out += [x - measured[0], y - measured[1]]
        return np.array(out)

    def of(params: Array) -> Geometry:
        return believed.with_ratio(float(params[0]), float(params[1]))

    start = np.array([guess.ratio, guess.wheel_distance])
    result = least_squares(
        lambda p: residuals(of(p)),
        start,
        x_scale=[0.01, 0.01],
        bounds=([0.8, 0.5 * believed.wheel_distance], [1.25, 2.0 * believed.wheel_distance]),
    )
    best = of(result.x)
    rms = float(np.sqrt(np.mean(residuals(best) ** 2)))
    before = float(np.sqrt(np.mean(residuals(believed) ** 2)))
    return Fit(best, rms, before)
