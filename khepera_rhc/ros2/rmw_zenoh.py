"""`--ros2 zenoh`: rmw_zenoh's wire format by hand on eclipse-zenoh (in progress)."""

from __future__ import annotations

from typing import Any

from khepera_rhc.errors import UsageError
from khepera_rhc.ros2 import Ros2Settings
from khepera_rhc.ros2.reference import RobotInbox


class RmwZenohSession:
    def __init__(self, settings: Ros2Settings):
        raise UsageError("--ros2 zenoh is not built yet")

    def node(self, name: str, inbox: RobotInbox) -> Any:
        raise NotImplementedError

    def close(self) -> None:
        pass
