"""An example khepera-rhc controller (docs/controllers.md): a proportional law on point B."""

import math
from dataclasses import dataclass

from khepera_rhc.controllers import Command, ReferenceWindow, RobotParams, saturated_command


@dataclass(frozen=True)
class Params:  # the [controller.pointb] keys, with their defaults
    b: float = 0.05  # m, point B ahead of the axle centre
    gain: float = 1.0  # 1/s, how fast the error of B decays


class PointB:
    name = "pointb"
    horizon = 0  # no reference samples beyond r(k)

    def __init__(self, robot: RobotParams, params: Params):
        self.robot, self.params = robot, params

    def start(self, pose, reference: ReferenceWindow) -> None:
        pass  # no state, nothing to precompute

    def step(self, pose, reference: ReferenceWindow) -> Command:
        x, y, theta = pose
        c, s, b = math.cos(theta), math.sin(theta), self.params.b
        # u = r' + K (r - B): the velocity point B should have, B = p + b (cos, sin)
        ux, uy = reference.velocity[0] + self.params.gain * (reference.position[0] - (x + b * c, y + b * s))
        # B moves with (v, omega) as B' = [[c, -b s], [s, b c]] [v, omega]: invert it
        return saturated_command(self.robot, c * ux + s * uy, (c * uy - s * ux) / b)


def make(robot: RobotParams, overrides) -> PointB:
    """Proportional law on point B (feedback linearization), saturated into the wheel limits."""
    return PointB(robot, Params(**overrides))


make.tunables = Params  # so that khepera-rhc lists and checks [controller.pointb]
