"""Pieces the competitor laws share: tracking-error coordinates, LTV prediction, MPC weights, commands."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from khepera_rhc.controllers.base import wrap_angle
from khepera_rhc.errors import UsageError
from khepera_rhc.params import check_range, check_weight
from khepera_rhc.reference import ReferenceWindow

Array = np.ndarray


def require(checks: Iterable[tuple[bool, str]]) -> None:
    """Raise UsageError with the message of the first failed check."""
    for ok, message in checks:
        if not ok:
            raise UsageError(message)


GAIN_MAX = 1000.0  # a feedback gain beyond this turns any odometry noise into full-speed commands
WEIGHT_RANGE = (1e-6, 1e6)  # eigenvalues of a cost weight: beyond, the solver's numbers over- or underflow


def check_gains(section: str, values: Mapping[str, float], high: float = GAIN_MAX) -> None:
    """Every named gain in (0, high]."""
    for key, value in values.items():
        check_range(f"{section}.{key}", value, 0.0, high, above=True)


def robot_frame_error(pose: Array, reference: ReferenceWindow) -> Array:
    """[e_x, e_y, e_th]: r(k) - p_c rotated into the robot frame, and theta_r - theta wrapped to [-pi, pi)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = reference.position[0] - pose[:2]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(reference.heading[0] - pose[2])])


def prediction_matrices(a: Array, b: Array) -> tuple[Array, Array]:
    """Condensed prediction of x(i+1) = a[i] x(i) + b[i] u(i), i = 0..N-1.

    Returns F (N n x n) and G (N n x N m) with [x(1); ...; x(N)] = F x(0) + G [u(0); ...; u(N-1)].
    """
    steps, n, _ = a.shape
    m = b.shape[2]
    f = np.empty((steps * n, n))
    g = np.zeros((steps * n, steps * m))
    phi = np.eye(n)
    for i in range(steps):
        rows = slice(i * n, (i + 1) * n)
        phi = a[i] @ phi
        f[rows] = phi
        if i > 0:  # what u(0..i-1) did to x(i), carried one step further
            g[rows, : i * m] = a[i] @ g[(i - 1) * n : i * n, : i * m]
        g[rows, i * m : (i + 1) * m] = b[i]
    return f, g


def require_horizon(reference: ReferenceWindow, horizon: int, name: str) -> None:
    if reference.horizon < horizon:
        raise ValueError(f"{name} needs {horizon + 1} reference rows, got {reference.horizon + 1}")


@dataclass(frozen=True)
class MpcWeights:
    """Horizon and weights of the paper's cost (19) as the MPC competitors [4] and [12] use them."""

    horizon: int = 10  # Np
    state_weight: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 0.05))  # Qx
    input_weight: tuple[tuple[float, ...], ...] = ((0.001, 0.0), (0.0, 0.001))  # Qu

    def validate_weights(self, section: str, max_horizon: int) -> None:
        """`max_horizon`: the longest horizon whose step fits the period (docs/performance.md)."""
        require(
            [
                (
                    1 <= self.horizon <= max_horizon,
                    f"{section}.horizon must be an integer from 1 to {max_horizon} (longer steps do not fit "
                    f"the period), got {self.horizon}",
                )
            ]
        )
        check_weight(self.state_weight, f"{section}.state_weight", *WEIGHT_RANGE)
        check_weight(self.input_weight, f"{section}.input_weight", *WEIGHT_RANGE)

    def stacked(self) -> tuple[Array, Array]:
        """Block-diagonal Qx and Qu over the horizon."""
        eye = np.eye(self.horizon)
        return np.kron(eye, np.array(self.state_weight)), np.kron(eye, np.array(self.input_weight))
