# mypy: disable-error-code="type-arg,valid-type"
# (cyclonedds' array[float64, 36] and sequence[T] are run-time IDL annotations, not generic types)
"""The ROS 2 messages this project speaks, as Cyclone DDS IDL types, written once from the `.msg` files
of ROS 2 Jazzy (common_interfaces and rcl_interfaces, whose definitions have not changed since Humble):

    builtin_interfaces/msg/Time      int32 sec, uint32 nanosec
    std_msgs/msg/Header              builtin_interfaces/Time stamp, string frame_id
    std_msgs/msg/String              string data
    std_msgs/msg/Empty               (no field: IDL needs one, uint8 structure_needs_at_least_one_member)
    geometry_msgs/msg/Point          float64 x, y, z
    geometry_msgs/msg/Quaternion     float64 x, y, z, w
    geometry_msgs/msg/Vector3        float64 x, y, z
    geometry_msgs/msg/Pose           Point position, Quaternion orientation
    geometry_msgs/msg/PoseStamped    Header header, Pose pose
    geometry_msgs/msg/PoseWithCovariance   Pose pose, float64[36] covariance
    geometry_msgs/msg/Twist          Vector3 linear, Vector3 angular
    geometry_msgs/msg/TwistWithCovariance  Twist twist, float64[36] covariance
    geometry_msgs/msg/Transform      Vector3 translation, Quaternion rotation
    geometry_msgs/msg/TransformStamped     Header header, string child_frame_id, Transform transform
    nav_msgs/msg/Odometry            Header header, string child_frame_id, PoseWithCovariance pose,
                                     TwistWithCovariance twist
    nav_msgs/msg/Path                Header header, PoseStamped[] poses
    tf2_msgs/msg/TFMessage           TransformStamped[] transforms

The DDS type names are what rosidl gives them (`nav_msgs::msg::dds_::Odometry_`): a reader or writer
of rmw_cyclonedds_cpp matches by that name. Field names equal rosbags' classes', so one builder
(khepera_rhc.ros2.messages) fills either.
"""

# No `from __future__ import annotations`: cyclonedds resolves the field types at run time.

from dataclasses import dataclass

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str = ""


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str = ""


@dataclass
class Empty(IdlStruct, typename="std_msgs::msg::dds_::Empty_"):
    structure_needs_at_least_one_member: uint8 = 0


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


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


# The ROS 2 graph over DDS (rmw_dds_common, Jazzy: Gid is uint8[16]): each participant publishes its
# nodes and their readers' and writers' GIDs on `ros_discovery_info`, which `ros2 node list` reads.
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
