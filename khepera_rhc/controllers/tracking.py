"""Pieces the competitor laws share: tracking-error coordinates, LTV prediction, MPC weights, commands."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from khepera_rhc.controllers.base import wrap_angle
from khepera_rhc.errors import UsageError
from khepera_rhc.params import check_positive_definite
from khepera_rhc.reference import ReferenceWindow

Array = np.ndarray


def require(checks: Iterable[tuple[bool, str]]) -> None:
    """Raise UsageError with the message of the first failed check."""
    for ok, message in checks:
        if not ok:
            raise UsageError(message)


def positive(section: str, values: Mapping[str, float]) -> list[tuple[bool, str]]:
    """Checks for `require`: every named value is > 0."""
    return [(value > 0, f"{section}.{key} must be > 0, got {value}") for key, value in values.items()]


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

    def validate_weights(self, section: str) -> None:
        require([(self.horizon >= 1, f"{section}.horizon must be an integer >= 1, got {self.horizon}")])
        check_positive_definite(self.state_weight, f"{section}.state_weight")
        check_positive_definite(self.input_weight, f"{section}.input_weight")

    def stacked(self) -> tuple[Array, Array]:
        """Block-diagonal Qx and Qu over the horizon."""
        eye = np.eye(self.horizon)
        return np.kron(eye, np.array(self.state_weight)), np.kron(eye, np.array(self.input_weight))
