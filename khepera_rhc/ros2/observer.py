"""The ROS 2 out topics of one robot, as a run observer: built from each logged row (`event.row`) and
handed to an outlet (a DDS node, an rmw_zenoh node, a bag), which owns the wire.

The messages are filled through the outlet's `types` namespace: the Cyclone DDS classes of
khepera_rhc.ros2.idl or rosbags' classes, whose fields are the same (the `.msg` files'), so each message
is written once, here.

Times: a message is stamped on the wall clock. The run's step 0 is taken as the wall time when its row
is published, less its t (0): so /NAME/odom carries epoch + t_sample (when the encoders were sampled)
and /NAME/reference epoch + t (the step's reference time, k Ts), and a bag holds both of the CSV's times.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from drivers.protocol import encoder_delta
from khepera_rhc.observers import RunInfo, RunObserver, StepEvent
from khepera_rhc.params import RobotParams
from khepera_rhc.results import StepStatus
from khepera_rhc.ros2 import MATCH_GRACE

COVARIANCE_UNKNOWN = np.zeros(36)  # REP 145 would say -1 in [0] for "unknown"; rviz2 and nav2 read zeros


class Outlet(Protocol):
    """Where a robot's ROS 2 messages go."""

    types: Any  # a namespace with the message classes (Odometry, Header, Time, ...)

    def publish(self, leaf: str, message: Any, stamp_ns: int) -> None: ...
    def unmatched(self) -> str | None: ...  # what has not matched yet ("no subscriber on /k/odom"), or None


def yaw_quaternion(types: Any, theta: float) -> Any:
    return types.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def header(types: Any, stamp_ns: int, frame: str) -> Any:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return types.Header(stamp=types.Time(sec=sec, nanosec=nanosec), frame_id=frame)


def pose(types: Any, x: float, y: float, theta: float) -> Any:
    return types.Pose(position=types.Point(x=x, y=y, z=0.0), orientation=yaw_quaternion(types, theta))


def pose_stamped(types: Any, stamp_ns: int, frame: str, x: float, y: float, theta: float) -> Any:
    return types.PoseStamped(header=header(types, stamp_ns, frame), pose=pose(types, x, y, theta))


def odometry(
    types: Any, stamp_ns: int, name: str, x: float, y: float, theta: float, speed: float, turn_rate: float
) -> Any:
    return types.Odometry(
        header=header(types, stamp_ns, f"{name}/odom"),
        child_frame_id=f"{name}/base_link",
        pose=types.PoseWithCovariance(pose=pose(types, x, y, theta), covariance=COVARIANCE_UNKNOWN),
        twist=types.TwistWithCovariance(
            twist=types.Twist(
                linear=types.Vector3(x=speed, y=0.0, z=0.0), angular=types.Vector3(x=0.0, y=0.0, z=turn_rate)
            ),
            covariance=COVARIANCE_UNKNOWN,
        ),
    )


def transform(types: Any, stamp_ns: int, name: str, x: float, y: float, theta: float) -> Any:
    return types.TFMessage(
        transforms=[
            types.TransformStamped(
                header=header(types, stamp_ns, f"{name}/odom"),
                child_frame_id=f"{name}/base_link",
                transform=types.Transform(
                    translation=types.Vector3(x=x, y=y, z=0.0), rotation=yaw_quaternion(types, theta)
                ),
            )
        ]
    )


def path(types: Any, stamp_ns: int, name: str, points: np.ndarray) -> Any:
    """The planned path; each pose heads along the path (to the next point), its stamp the path's."""
    frame = f"{name}/odom"
    headings = _headings(points)
    poses = [pose_stamped(types, stamp_ns, frame, float(p[0]), float(p[1]), h) for p, h in zip(points, headings)]
    return types.Path(header=header(types, stamp_ns, frame), poses=poses)


def _headings(points: np.ndarray) -> list[float]:
    if len(points) < 2:
        return [0.0] * len(points)
    step = np.diff(points, axis=0)
    headings = np.arctan2(step[:, 1], step[:, 0])
    return [*map(float, headings), float(headings[-1])]


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


class Ros2Observer(RunObserver):
    """A run observer publishing one robot's out topics on an outlet. `on_step(event)` reads `event.row`
    (the logged CSV row) only."""

    def __init__(
        self,
        outlet: Outlet,
        name: str,
        robot: RobotParams,
        clock: Callable[[], float] = time.time,
        warn: Callable[[str], None] | None = None,
    ):
        self.outlet = outlet
        self.name = name
        self.robot = robot
        self.clock = clock
        self.warn = warn
        self._epoch: int | None = None  # wall time of t = 0, ns
        self._first_wall = 0.0
        self._previous: Any = None  # the previous row: the twist is that of the step's encoder deltas
        self._heading = 0.0  # of the reference, held while it stands still
        self._checked = warn is None

    def on_start(self, info: RunInfo) -> None:
        if info.reference_path is not None and len(info.reference_path):
            now = _ns(self.clock())
            self.outlet.publish("planned_path", path(self.outlet.types, now, self.name, info.reference_path), now)

    def on_step(self, event: StepEvent) -> None:
        row = event.row
        now = self.clock()
        log_ns = _ns(now)  # the bag's log time, the same for the step's messages
        if self._epoch is None:
            self._epoch, self._first_wall = log_ns - _ns(row.t), now
        types, name = self.outlet.types, self.name
        t_sample = row.t if row.t_sample is None else row.t_sample
        sampled = self._epoch + _ns(t_sample)
        if math.isfinite(row.x) and math.isfinite(row.y) and math.isfinite(row.theta):
            speed, turn_rate = self._twist(row, t_sample)
            self.outlet.publish(
                "odom", odometry(types, sampled, name, row.x, row.y, row.theta, speed, turn_rate), log_ns
            )
            self.outlet.publish("tf", transform(types, sampled, name, row.x, row.y, row.theta), log_ns)
        # A step held for want of a streamed point has no reference (the CSV's indices leave it out too).
        if row.status != StepStatus.no_reference and math.isfinite(row.x_ref) and math.isfinite(row.y_ref):
            previous = self._previous
            if previous is not None and math.isfinite(previous.x_ref) and math.isfinite(previous.y_ref):
                dx, dy = row.x_ref - previous.x_ref, row.y_ref - previous.y_ref
                if math.hypot(dx, dy) > 1e-9:
                    self._heading = math.atan2(dy, dx)
            reference = pose_stamped(
                types, self._epoch + _ns(row.t), f"{name}/odom", row.x_ref, row.y_ref, self._heading
            )
            self.outlet.publish("reference", reference, log_ns)
        self._previous = row
        if not self._checked and now - self._first_wall >= MATCH_GRACE:
            self._checked = True
            missing = self.outlet.unmatched()
            if missing and self.warn is not None:
                self.warn(missing)

    def _twist(self, row: Any, t_sample: float) -> tuple[float, float]:
        """v (m/s) and omega (rad/s) of the encoder deltas since the previous row; 0 without them."""
        previous = self._previous
        if previous is None or None in (row.enc_left, row.enc_right, previous.enc_left, previous.enc_right):
            return 0.0, 0.0
        before = previous.t if previous.t_sample is None else previous.t_sample
        dt = t_sample - before
        if not dt > 0:
            return 0.0, 0.0
        step = self.robot.metres_per_pulse
        left = encoder_delta(row.enc_left, previous.enc_left) * step
        right = encoder_delta(row.enc_right, previous.enc_right) * step
        return (left + right) / 2 / dt, (right - left) / self.robot.wheel_distance / dt

    def on_end(self, summary: Any) -> None:
        from khepera_rhc.observers.zenoh_io import to_json  # the summary as every other channel sends it

        self.outlet.publish("summary", self.outlet.types.String(data=to_json(summary)), _ns(self.clock()))
