"""The tests' own ROS 2 peer over DDS, independent of khepera_rhc.ros2: its types are written here from the
ROS 2 Jazzy `.msg` files (std_msgs, geometry_msgs, nav_msgs, tf2_msgs), with the rosidl DDS names
(`nav_msgs::msg::dds_::Odometry_`) and topics `rt/NAME`, as rmw_cyclonedds_cpp has them; its Cyclone DDS
configuration is its own: the loopback, unicast discovery, no multicast (the tests run in a private
network namespace).
"""

import threading
import time
from dataclasses import dataclass

from cyclonedds.core import Listener, Policy, Qos
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

LOOPBACK = (
    '<CycloneDDS><Domain Id="any"><General><Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>'
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    '<MaxAutoParticipantIndex>32</MaxAutoParticipantIndex><Peers><Peer Address="127.0.0.1"/></Peers>'
    "</Discovery></Domain></CycloneDDS>"
)


# builtin_interfaces/msg/Time: int32 sec, uint32 nanosec
@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


# std_msgs/msg/Header: builtin_interfaces/Time stamp, string frame_id
@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str


# std_msgs/msg/Empty: no field; rosidl gives its DDS struct one uint8
@dataclass
class Empty(IdlStruct, typename="std_msgs::msg::dds_::Empty_"):
    structure_needs_at_least_one_member: uint8 = 0


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header
    pose: Pose


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class Path(IdlStruct, typename="nav_msgs::msg::dds_::Path_"):
    header: Header
    poses: sequence[PoseStamped]


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped]


def ros_qos(latched: bool = False):
    """ROS 2's default profile (reliable, volatile, keep last 10), or the latched one (transient local)."""
    return Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)),
        Policy.Durability.TransientLocal if latched else Policy.Durability.Volatile,
        Policy.History.KeepLast(1 if latched else 10),
        Policy.DataRepresentation(use_cdrv0_representation=True),
    )


_DOMAINS: dict[int, Domain] = {}
# Every peer stays alive until the process leaves (tests/ros2_netns.py ends it with os._exit): a reader
# deleted while Cyclone DDS's thread runs its Python listener can crash the interpreter.
_ALIVE: list = []


class Peer:
    """A participant on `domain` that subscribes and publishes ROS 2 topics by name."""

    def __init__(self, domain: int = 0):
        _ALIVE.append(self)  # never collected: see _ALIVE
        if domain not in _DOMAINS:  # one configuration per domain and process (Cyclone DDS's rule)
            _DOMAINS[domain] = Domain(domain, LOOPBACK)
        self.participant = DomainParticipant(domain)
        self._topics = {}
        self.lock = threading.Lock()
        self.received: dict[str, list[tuple[float, object]]] = {}
        self.readers = {}
        self.writers = {}

    def topic(self, name: str, kind):
        if name not in self._topics:
            self._topics[name] = Topic(self.participant, "rt" + name, kind)
        return self._topics[name]

    def subscribe(self, name: str, kind, latched: bool = False, on_message=None):
        """Keep every message of `name` with its arrival time (monotonic), in `received[name]`."""
        self.received.setdefault(name, [])

        def on_data(reader):
            for sample in reader.take(N=100):
                if isinstance(sample, kind):
                    with self.lock:
                        self.received[name].append((time.monotonic(), sample))
                    if on_message is not None:
                        on_message(sample)

        self.readers[name] = DataReader(
            self.participant, self.topic(name, kind), qos=ros_qos(latched), listener=Listener(on_data_available=on_data)
        )
        return self.readers[name]

    def publisher(self, name: str, kind, latched: bool = False):
        self.writers[name] = DataWriter(self.participant, self.topic(name, kind), qos=ros_qos(latched))
        return self.writers[name]

    def messages(self, name: str) -> list:
        with self.lock:
            return [m for _, m in self.received.get(name, [])]

    def arrivals(self, name: str) -> list[float]:
        with self.lock:
            return [t for t, _ in self.received.get(name, [])]

    def wait_for(self, condition, timeout: float, what: str) -> None:
        """Poll `condition()` until true (or fail after `timeout` s): matching and messages, not sleeps."""
        end = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > end:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
            time.sleep(0.02)


def stamp(seconds: float) -> Time:
    total = round(seconds * 1e9)
    return Time(sec=total // 1_000_000_000, nanosec=total % 1_000_000_000)


def pose_stamped(seconds: float, x: float, y: float, frame: str = "khepera/odom") -> PoseStamped:
    return PoseStamped(
        header=Header(stamp=stamp(seconds), frame_id=frame),
        pose=Pose(position=Point(x=x, y=y, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
    )


# rmw_dds_common/msg (Jazzy): Gid (uint8[16] data), NodeEntitiesInfo, ParticipantEntitiesInfo, on the
# topic ros_discovery_info (no rt/ prefix): how `ros2 node list` learns a participant's nodes.
@dataclass
class Gid(IdlStruct, typename="rmw_dds_common::msg::dds_::Gid_"):
    data: array[uint8, 16]


@dataclass
class NodeEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"):
    node_namespace: str
    node_name: str
    reader_gid_seq: sequence[Gid]
    writer_gid_seq: sequence[Gid]


@dataclass
class ParticipantEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"):
    gid: Gid
    node_entities_info_seq: sequence[NodeEntitiesInfo]


def subscribe_graph(peer: Peer) -> None:
    """ros_discovery_info, kept in peer.received["ros_discovery_info"]."""
    name = "ros_discovery_info"
    peer.received.setdefault(name, [])
    topic = Topic(peer.participant, name, ParticipantEntitiesInfo)

    def on_data(reader):
        for sample in reader.take(N=100):
            if isinstance(sample, ParticipantEntitiesInfo):
                with peer.lock:
                    peer.received[name].append((time.monotonic(), sample))

    peer.readers[name] = DataReader(
        peer.participant, topic, qos=ros_qos(latched=True), listener=Listener(on_data_available=on_data)
    )
