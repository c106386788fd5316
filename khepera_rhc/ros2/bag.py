"""`--rosbag DIR`: the ROS 2 out topics in a ROS 2 bag (version 9, MCAP storage), with rosbags' Writer;
and the other way, a bag back to a run's columns for `report DIR`.

Each step's messages share one log time (the wall clock when the step's row was published), so the
report pairs /NAME/odom (stamped at t_sample) with /NAME/reference (stamped at the step's t) and
recovers the CSV's t, t_sample, pose, reference and error: the same indices as the CSV's.
"""

from __future__ import annotations

import json
import math
import shutil
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from khepera_rhc.errors import UsageError
from khepera_rhc.ros2 import DEPTH, INSTALL_HINT, LATCHED, TYPES, topic

BAG_MARK = "metadata.yaml"  # what makes a directory a ROS 2 bag


def is_bag(path: Path) -> bool:
    return Path(path).is_dir() and (Path(path) / BAG_MARK).is_file()


def check_bag_target(path: Path, overwrite: bool) -> Path:
    """Before anything moves: DIR must not exist, unless --overwrite and it is a bag (or empty)."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise UsageError(f"--rosbag {path} exists; pass --overwrite to replace it")
        if not path.is_dir() or path.is_symlink() or not (is_bag(path) or not any(path.iterdir())):
            raise UsageError(
                f"--rosbag {path} exists and is not a ROS 2 bag: it is not replaced, even with --overwrite"
            )
    if not path.parent.exists():
        try:
            path.parent.mkdir(parents=True)
        except OSError as exc:
            raise UsageError(f"--rosbag {path}: cannot create its directory: {exc.strerror or exc}") from None
    return path


def typestore() -> Any:
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise UsageError(f"ROS 2 bags need the ros2 extra: {INSTALL_HINT}") from None
    return get_typestore(Stores.ROS2_JAZZY)


def rosbags_types(store: Any) -> SimpleNamespace:
    """rosbags' classes under the short names khepera_rhc.ros2.observer fills."""
    names = {
        "Time": "builtin_interfaces/msg/Time",
        "Header": "std_msgs/msg/Header",
        "String": "std_msgs/msg/String",
        "Empty": "std_msgs/msg/Empty",
        "Odometry": "nav_msgs/msg/Odometry",
        "Path": "nav_msgs/msg/Path",
        "TFMessage": "tf2_msgs/msg/TFMessage",
    }
    for short in (
        "Point",
        "Quaternion",
        "Vector3",
        "Pose",
        "PoseStamped",
        "PoseWithCovariance",
        "Twist",
        "TwistWithCovariance",
        "Transform",
        "TransformStamped",
    ):
        names[short] = f"geometry_msgs/msg/{short}"
    return SimpleNamespace(**{short: store.types[full] for short, full in names.items()})


def _qos(latched: bool) -> Any:
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    forever = QosTime(0x7FFFFFFF, 0xFFFFFFFF)  # rmw's "infinite"
    return Qos(
        QosHistory.KEEP_LAST,
        1 if latched else DEPTH,
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
        forever,
        forever,
        QosLiveliness.AUTOMATIC,
        forever,
        False,
    )


class BagRecorder:
    """One bag for the run (the fleet's robots share it, a topic per robot); `outlet(name)` per robot."""

    def __init__(self, path: Path, overwrite: bool = False):
        self.path = check_bag_target(path, overwrite)
        self.overwrite = overwrite
        self.store = typestore()
        self.types = rosbags_types(self.store)
        self._lock = threading.Lock()  # a fleet's robots write from their own threads
        self._connections: dict[str, Any] = {}
        self._writer: Any = None
        self.messages = 0

    def open(self) -> BagRecorder:
        from rosbags.rosbag2 import StoragePlugin, Writer

        if self.overwrite and (self.path.exists() or self.path.is_symlink()):
            check_bag_target(self.path, True)  # still a bag (or empty): replace it
            shutil.rmtree(self.path)
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        return self

    def outlet(self, name: str) -> BagOutlet:
        return BagOutlet(self, name)

    def write(self, name: str, leaf: str, message: Any, stamp_ns: int) -> None:
        full = topic(name, leaf)
        kind = TYPES[leaf]
        data = self.store.serialize_cdr(message, kind)
        with self._lock:
            if self._writer is None:
                return
            connection = self._connections.get(full)
            if connection is None:
                connection = self._writer.add_connection(
                    full, kind, typestore=self.store, offered_qos_profiles=[_qos(leaf in LATCHED)]
                )
                self._connections[full] = connection
            self._writer.write(connection, stamp_ns, data)
            self.messages += 1

    def close(self) -> None:
        with self._lock:
            writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()

    def __enter__(self) -> BagRecorder:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


class BagOutlet:
    """A robot's Outlet into the bag."""

    def __init__(self, bag: BagRecorder, name: str):
        self.bag = bag
        self.name = name
        self.types = bag.types

    def publish(self, leaf: str, message: Any, stamp_ns: int) -> None:
        self.bag.write(self.name, leaf, message, stamp_ns)

    def unmatched(self) -> str | None:
        return None


def read_bag(path: Path) -> dict[str, dict[str, Any]]:
    """A bag of a run -> per robot NAME: the CSV's columns (t, t_sample, x, y, theta, x_ref, y_ref, error),
    its rows' statuses, its JSON summary (or None) and its message counts. UsageError if not readable."""
    store = typestore()
    from rosbags.rosbag2 import Reader

    try:
        reader = Reader(Path(path))
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds for a broken bag
        raise UsageError(f"{path} is not a readable ROS 2 bag: {exc}") from None
    steps: dict[str, dict[int, dict[str, Any]]] = {}
    summaries: dict[str, Any] = {}
    counts: dict[str, int] = {}
    try:
        for connection, log_ns, data in reader.messages():
            parts = connection.topic.strip("/").split("/")
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
            if len(parts) != 2 or parts[1] not in ("odom", "reference", "summary"):
                continue
            name, leaf = parts
            message = store.deserialize_cdr(data, connection.msgtype)
            if leaf == "summary":
                summaries[name] = json.loads(message.data)
                continue
            step = steps.setdefault(name, {}).setdefault(log_ns, {})
            stamp = message.header.stamp
            stamp_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
            step[leaf] = (stamp_ns, message.pose if leaf == "reference" else message.pose.pose)
    finally:
        reader.close()
    runs = {}
    for name, by_time in steps.items():
        runs[name] = _columns(by_time)
        runs[name]["summary"] = summaries.get(name)
        runs[name]["counts"] = {k: v for k, v in counts.items() if k.startswith(f"/{name}/")}
    for name in summaries.keys() - runs.keys():  # a run that ended before its first step
        runs[name] = {"columns": _columns({})["columns"], "statuses": [], "summary": summaries[name], "counts": {}}
    if not runs:
        raise UsageError(f"ROS 2 bag {path} holds no /NAME/odom, /NAME/reference or /NAME/summary of a run")
    return runs


def _columns(by_time: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """One row per step with odometry. The t origin is the first step with a reference: the indices
    count from it, as the CSV's do; a step without one (held for want of a streamed point) is marked
    no-reference, as in the CSV, and gets its t_sample as t."""
    rows = [by_time[k] for k in sorted(by_time) if "odom" in by_time[k]]
    epoch = next((r["reference"][0] for r in rows if "reference" in r), None)
    if epoch is None and rows:
        epoch = rows[0]["odom"][0]
    names = ("t", "t_sample", "x", "y", "theta", "x_ref", "y_ref")
    values: dict[str, list[float]] = {n: [] for n in names}
    statuses = []
    for row in rows:
        sampled, p = row["odom"]
        reference = row.get("reference")
        values["t_sample"].append((sampled - epoch) / 1e9)
        values["x"].append(p.position.x)
        values["y"].append(p.position.y)
        values["theta"].append(2 * math.atan2(p.orientation.z, p.orientation.w))
        if reference is None:
            values["t"].append((sampled - epoch) / 1e9)
            values["x_ref"].append(math.nan)
            values["y_ref"].append(math.nan)
            statuses.append("no-reference")
        else:
            values["t"].append((reference[0] - epoch) / 1e9)
            values["x_ref"].append(reference[1].position.x)
            values["y_ref"].append(reference[1].position.y)
            statuses.append("ok")
    columns = {n: np.array(v, dtype=float) for n, v in values.items()}
    columns["error"] = np.hypot(columns["x_ref"] - columns["x"], columns["y_ref"] - columns["y"])
    return {"columns": columns, "statuses": statuses}
