"""ROS 2 without ROS 2 installed (issue 24): every run a ROS 2 participant, over DDS (Cyclone DDS, as
rmw_cyclonedds_cpp) or rmw_zenoh (by hand on eclipse-zenoh), and ROS 2 bags (rosbags). docs/ros2.md.

Topics, for a robot NAME (node `/NAME/khepera_rhc`):

    /NAME/odom            out  nav_msgs/Odometry, frame NAME/odom, child NAME/base_link, every step
    /tf                   out  tf2_msgs/TFMessage, the same transform, every step
    /NAME/reference       out  geometry_msgs/PoseStamped, the step's reference point, every step
    /NAME/planned_path    out  nav_msgs/Path, the whole reference when known ahead (transient local)
    /NAME/summary         out  std_msgs/String, the JSON summary at the end (transient local)
    /NAME/reference_pose  in   geometry_msgs/PoseStamped, the trajectory `ros2`
    /NAME/reference_end   in   std_msgs/Empty, ends the streamed reference
    /NAME/stop            in   std_msgs/Empty, remote stop at the next step boundary

The optional extra `.[ros2]` (cyclonedds, rosbags; eclipse-zenoh from `.[zenoh]`) is imported by the
modules of this package only, and they only when a run asks for ROS 2: this module imports none of it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from enum import StrEnum

from khepera_rhc.errors import UsageError

NODE_NAME = "khepera_rhc"
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"  # rmw_zenohd's port
STREAMED = "ros2"  # the trajectory argument of a reference streamed on /NAME/reference_pose
MATCH_GRACE = 3.0  # s after the first step: nothing matched by then is said once on stderr
MAX_DOMAIN_ID = 232  # ROS 2's limit on Linux (the port arithmetic of DDS)
INSTALL_HINT = "pip install 'khepera-rhc[ros2]'"

OUT_TOPICS = ("odom", "reference", "planned_path", "summary")  # relative to /NAME; and /tf
LATCHED = ("planned_path", "summary")  # transient local, so a late joiner (rviz2) gets them
TYPES = {
    "odom": "nav_msgs/msg/Odometry",
    "tf": "tf2_msgs/msg/TFMessage",
    "reference": "geometry_msgs/msg/PoseStamped",
    "planned_path": "nav_msgs/msg/Path",
    "summary": "std_msgs/msg/String",
    "reference_pose": "geometry_msgs/msg/PoseStamped",
    "reference_end": "std_msgs/msg/Empty",
    "stop": "std_msgs/msg/Empty",
}
DEPTH = 10  # keep last 10 on every topic but the latched ones (keep last 1)


class Transport(StrEnum):
    dds = "dds"
    zenoh = "zenoh"


class DiscoveryRange(StrEnum):
    """ROS_AUTOMATIC_DISCOVERY_RANGE, as ROS 2 (Iron and later) reads it."""

    localhost = "LOCALHOST"
    subnet = "SUBNET"
    off = "OFF"
    system_default = "SYSTEM_DEFAULT"


def topic(name: str, leaf: str) -> str:
    """The fully qualified topic name: /tf is global, the rest in the robot's namespace."""
    return "/tf" if leaf == "tf" else f"/{name}/{leaf}"


_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def check_ros_name(name: str) -> str:
    """NAME becomes the namespace /NAME and the frames NAME/odom, NAME/base_link: one ROS name token
    (letters, digits, underscores; not starting with a digit; no repeated underscores)."""
    if not _TOKEN.fullmatch(name) or "__" in name or len(name) > 200:
        raise UsageError(
            f"--name {name!r} is not a valid ROS 2 name for --ros2: letters, digits and single underscores, "
            "not starting with a digit (e.g. khepera_1)"
        )
    return name


def domain_id(option: int | None, environ: dict[str, str] | os._Environ[str] = os.environ) -> int:
    """--ros-domain-id, else ROS_DOMAIN_ID, else 0; checked."""
    if option is not None:
        value, where = option, "--ros-domain-id"
    else:
        text = environ.get("ROS_DOMAIN_ID", "").strip()
        if not text:
            return 0
        where = "ROS_DOMAIN_ID"
        try:
            value = int(text)
        except ValueError:
            raise UsageError(f"{where}={text!r}: expected an integer from 0 to {MAX_DOMAIN_ID}") from None
    if not 0 <= value <= MAX_DOMAIN_ID:
        raise UsageError(f"{where} {value}: a ROS 2 domain id is from 0 to {MAX_DOMAIN_ID}")
    return value


def discovery(
    environ: dict[str, str] | os._Environ[str] = os.environ,
) -> tuple[DiscoveryRange, tuple[str, ...]]:
    """ROS_AUTOMATIC_DISCOVERY_RANGE (unset: LOCALHOST, closed by default) and ROS_STATIC_PEERS
    (semicolon-separated hosts), as ROS 2 reads them."""
    text = environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "").strip().upper()
    try:
        reach = DiscoveryRange(text) if text else DiscoveryRange.localhost
    except ValueError:
        known = ", ".join(r.value for r in DiscoveryRange)
        raise UsageError(f"ROS_AUTOMATIC_DISCOVERY_RANGE={text!r}: expected one of {known}") from None
    peers = tuple(p.strip() for p in environ.get("ROS_STATIC_PEERS", "").split(";") if p.strip())
    for peer in peers:
        if not re.fullmatch(r"[A-Za-z0-9_.:\-\[\]]+", peer):
            raise UsageError(f"ROS_STATIC_PEERS: {peer!r} is not a host name or address")
    return reach, peers


@dataclass(frozen=True)
class Ros2Settings:
    """Everything a ROS 2 participant needs, checked before anything moves."""

    transport: Transport
    domain_id: int = 0
    router: str = DEFAULT_ROUTER  # rmw_zenoh only
    reach: DiscoveryRange = DiscoveryRange.localhost  # DDS only
    static_peers: tuple[str, ...] = ()  # DDS only


def settings(transport: str, ros_domain_id: int | None, router: str) -> Ros2Settings:
    """The options and the environment -> Ros2Settings; UsageError (exit 2) for anything wrong."""
    try:
        kind = Transport(transport)
    except ValueError:
        raise UsageError(f"--ros2 {transport!r}: expected dds or zenoh") from None
    if kind == Transport.zenoh:
        from khepera_rhc.observers.zenoh_io import check_endpoint

        check_endpoint(router)
    reach, peers = discovery()
    return Ros2Settings(kind, domain_id(ros_domain_id), router, reach, peers)


def stamp_seconds(sec: int, nanosec: int) -> float:
    return sec + nanosec * 1e-9
