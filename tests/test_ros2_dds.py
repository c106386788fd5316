"""ROS 2 over DDS, end to end: the installed CLI, the mock robot and the tests' own DDS peer
(tests/ros2_peer.py, its types written from the .msg files), never khepera_rhc.ros2's classes; and the
checks that need no network (bad input, the wire against rosbags, the discovery configuration).
Every test that opens DDS runs in a private network namespace (tests/ros2_netns.py); waits are for
conditions, bounded in time.
"""

from __future__ import annotations

import json
import math
import os
import subprocess

import numpy as np
import pytest

from tests.cli_runs import KHEPERA, TS
from tests.ros2_netns import finish, in_netns, khepera, rows_of, yaw

pytest.importorskip("cyclonedds")
pytest.importorskip("rosbags")
pytestmark = pytest.mark.realtime

# --- DDS out --------------------------------------------------------------------------------------


@in_netns
def test_dds_out_odom_at_one_per_step_equal_to_the_csv_with_tf_frames_and_a_late_joiner(tmp_path):
    from tests.ros2_peer import Odometry, Peer, PoseStamped, String, TFMessage
    from tests.ros2_peer import Path as PathMsg

    peer = Peer()
    peer.subscribe("/khepera/odom", Odometry)
    peer.subscribe("/tf", TFMessage)
    peer.subscribe("/khepera/reference", PoseStamped)
    peer.subscribe("/khepera/summary", String, latched=True)
    robot, log = khepera(tmp_path, "out", "track", "circle", "--mock", "--ros2", "dds", "--duration", "6")
    try:
        peer.wait_for(lambda: len(peer.messages("/khepera/odom")) >= 5, 90, "5 messages on /khepera/odom")
        # A subscriber that joins late still gets the planned path (transient local), as rviz2 would.
        late = Peer()
        late.subscribe("/khepera/planned_path", PathMsg, latched=True)
        late.wait_for(lambda: late.messages("/khepera/planned_path"), 60, "the planned path, joining late")
        peer.wait_for(lambda: peer.messages("/khepera/summary"), 90, "the summary")
    finally:
        run = finish(robot, log)
    assert run.returncode == 0, run.describe()
    rows = rows_of(log)
    odom = peer.messages("/khepera/odom")
    assert len(odom) == len(rows) > 30
    # Every pose equals its row of the CSV, to the CSV's precision (9 decimals), in order.
    for row, message in zip(rows, odom):
        p = message.pose.pose
        assert (p.position.x, p.position.y) == pytest.approx((float(row["x"]), float(row["y"])), abs=2e-9)
        assert math.remainder(yaw(p.orientation) - float(row["theta"]), 2 * math.pi) == pytest.approx(0, abs=1e-8)
        assert message.header.frame_id == "khepera/odom" and message.child_frame_id == "khepera/base_link"
    # One per step: the arrival rate is 1/Ts within 2 %, and the stamps are the sample times.
    arrivals = peer.arrivals("/khepera/odom")
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
    assert rate == pytest.approx(1 / TS, rel=0.02)
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in odom]
    sampled = [float(r["t_sample"]) for r in rows]
    assert [s - stamps[0] for s in stamps] == pytest.approx([t - sampled[0] for t in sampled], abs=1e-6)
    # The twist: the step's encoder deltas, forward speed and turn rate of the wheels.
    moving = [m.twist.twist for m in odom[5:]]
    assert all(abs(t.linear.x) < 0.3 and t.linear.y == 0.0 for t in moving) and any(t.linear.x > 0.02 for t in moving)
    # /tf carries the same transform, NAME/odom -> NAME/base_link.
    transforms = [m.transforms[0] for m in peer.messages("/tf")]
    assert len(transforms) == len(odom)
    for transform, message in zip(transforms, odom):
        assert transform.header.frame_id == "khepera/odom" and transform.child_frame_id == "khepera/base_link"
        assert transform.header.stamp == message.header.stamp
        assert transform.transform.translation.x == message.pose.pose.position.x
        assert transform.transform.rotation == message.pose.pose.orientation
    references = peer.messages("/khepera/reference")
    assert [v for r in references for v in (r.pose.position.x, r.pose.position.y)] == pytest.approx(
        [float(r[c]) for r in rows for c in ("x_ref", "y_ref")], abs=2e-9
    )
    path = late.messages("/khepera/planned_path")[0]
    assert path.header.frame_id == "khepera/odom" and len(path.poses) > 50
    first = path.poses[0].pose.position
    assert math.dist((first.x, first.y), (float(rows[0]["x_ref"]), float(rows[0]["y_ref"]))) < 0.01
    summary = json.loads(peer.messages("/khepera/summary")[0].data)
    assert summary["exit"] == "completed" and summary["steps"] == len(rows)
    assert "no subscriber" not in run.stderr


@in_netns
def test_a_fleet_of_two_mock_robots_is_seen_in_both_namespaces(tmp_path):
    from tests.ros2_peer import Odometry, Peer, subscribe_graph

    fleet_file = tmp_path / "fleet.toml"
    fleet_file.write_text(
        '[[robot]]\nname = "k1"\nmock = true\ntrajectory = "circle"\n\n'
        '[[robot]]\nname = "k2"\nmock = true\ntrajectory = "eight"\n'
    )
    peer = Peer()
    for name in ("k1", "k2"):
        peer.subscribe(f"/{name}/odom", Odometry)
    subscribe_graph(peer)
    process = subprocess.Popen(
        [
            *KHEPERA,
            "fleet",
            str(fleet_file),
            "--duration",
            "3",
            "--log-dir",
            str(tmp_path / "logs"),
            "--no-live",
            "--dead-time",
            "3",
        ]
        + ["--ros2", "dds"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    out, err = process.communicate(timeout=90)
    assert process.returncode == 0, out + err
    for name in ("k1", "k2"):
        rows = rows_of(tmp_path / "logs" / f"{name}.csv")
        messages = peer.messages(f"/{name}/odom")
        assert len(messages) == len(rows) > 10
        assert {m.header.frame_id for m in messages} == {f"{name}/odom"}
        assert messages[-1].pose.pose.position.x == pytest.approx(float(rows[-1]["x"]), abs=2e-9)
    # The ROS 2 graph (what `ros2 node list` reads): one participant with both nodes, whose writers
    # include the one that sent each robot's odometry.
    graph = peer.messages("ros_discovery_info")[-1]
    nodes = {(n.node_namespace, n.node_name): n for n in graph.node_entities_info_seq}
    assert set(nodes) == {("/k1", "khepera_rhc"), ("/k2", "khepera_rhc")}
    for name in ("k1", "k2"):
        writers = {bytes(g.data) for g in nodes[(f"/{name}", "khepera_rhc")].writer_gid_seq}
        assert len(writers) == 5 and len(nodes[(f"/{name}", "khepera_rhc")].reader_gid_seq) == 3


# --- bad input, before anything moves ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "env", "fragment"),
    [
        (("--ros2", "dds", "--name", "k-1"), {}, "not a valid ROS 2 name"),
        (("--ros2", "dds", "--name", "1k"), {}, "not a valid ROS 2 name"),
        (("--ros2", "dds", "--ros-domain-id", "300"), {}, "from 0 to 232"),
        (("--ros2", "dds"), {"ROS_DOMAIN_ID": "x"}, "ROS_DOMAIN_ID"),
        (("--ros2", "dds"), {"ROS_AUTOMATIC_DISCOVERY_RANGE": "EVERYWHERE"}, "ROS_AUTOMATIC_DISCOVERY_RANGE"),
        (("--ros2", "ddz"), {}, "expected dds or zenoh"),
        (("--ros2", "zenoh", "--ros2-router", "7447"), {}, "PROTOCOL/ADDRESS"),
    ],
)
def test_bad_ros2_input_is_refused_before_anything_moves(tmp_path, args, env, fragment):
    log = tmp_path / "bad.csv"
    done = subprocess.run(
        [*KHEPERA, "simulate", "circle", "--log", str(log), *args],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **env},
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("khepera-rhc: ") and fragment in lines[0], done.stderr
    assert not log.exists()


def test_the_trajectory_ros2_needs_a_transport_and_a_start(tmp_path):
    for args, fragment in ((("ros2", "--start", "0,0,0"), "needs --ros2"), (("ros2", "--ros2", "dds"), "--start")):
        done = subprocess.run(
            [*KHEPERA, "simulate", *args, "--log", str(tmp_path / "x.csv")], capture_output=True, text=True, timeout=60
        )
        assert done.returncode == 2 and fragment in done.stderr, done.stderr


# --- the wire, against rosbags --------------------------------------------------------------------


def test_the_dds_types_serialize_to_rosbags_cdr_bytes():
    """XCDR1 little-endian, as ROS 2: the package's Cyclone DDS types give rosbags' bytes for the same
    message (rosbags is an independent implementation of ROS 2's CDR)."""
    from rosbags.typesys import Stores, get_typestore

    from khepera_rhc.params import DEFAULT_ROBOT
    from khepera_rhc.ros2.bag import rosbags_types
    from khepera_rhc.ros2.dds import _modules
    from khepera_rhc.ros2.observer import odometry, path, pose_stamped, transform

    store = get_typestore(Stores.ROS2_JAZZY)
    _, idl = _modules()
    theirs = rosbags_types(store)
    assert DEFAULT_ROBOT.wheel_distance > 0
    stamp = 1_766_000_000_123_456_789
    for build, kind in (
        (lambda t: odometry(t, stamp, "k1", 0.5, -0.25, 2.5, 0.1, -0.3), "nav_msgs/msg/Odometry"),
        (lambda t: transform(t, stamp, "k1", 0.5, -0.25, 2.5), "tf2_msgs/msg/TFMessage"),
        (lambda t: pose_stamped(t, stamp, "k1/odom", 1.0, 2.0, 0.5), "geometry_msgs/msg/PoseStamped"),
        (lambda t: path(t, stamp, "k1", np.array([[0.0, 0.0], [0.1, 0.05], [0.2, 0.0]])), "nav_msgs/msg/Path"),
        (lambda t: t.String(data='{"exit": "completed"}'), "std_msgs/msg/String"),
    ):
        ours = bytes(build(idl).serialize())
        assert ours[:4] == b"\x00\x01\x00\x00"  # CDR little-endian (XCDR1), no options
        assert ours == bytes(store.serialize_cdr(build(theirs), kind)), kind


# --- discovery, as ROS 2 reads its variables ------------------------------------------------------------


def test_discovery_follows_ros_automatic_discovery_range_and_static_peers():
    import xml.etree.ElementTree as ET

    from khepera_rhc.ros2 import DiscoveryRange, discovery
    from khepera_rhc.ros2.dds import cyclonedds_config

    assert discovery({}) == (DiscoveryRange.localhost, ())  # unset: closed by default
    assert discovery({"ROS_AUTOMATIC_DISCOVERY_RANGE": "subnet", "ROS_STATIC_PEERS": "10.0.0.2; lab-pc"}) == (
        DiscoveryRange.subnet,
        ("10.0.0.2", "lab-pc"),
    )

    def parsed(reach, peers=()):
        domain = ET.fromstring(cyclonedds_config(reach, peers)).find("Domain")
        return (
            domain.findtext("General/AllowMulticast"),
            [i.get("address") for i in domain.findall("General/Interfaces/NetworkInterface")],
            [p.get("Address") for p in domain.findall("Discovery/Peers/Peer")],
        )

    assert parsed(DiscoveryRange.localhost) == ("false", ["127.0.0.1"], ["127.0.0.1"])
    assert parsed(DiscoveryRange.localhost, ("10.0.0.2",)) == ("false", [], ["127.0.0.1", "10.0.0.2"])
    assert parsed(DiscoveryRange.off) == ("false", ["127.0.0.1"], [])
    assert parsed(DiscoveryRange.subnet) == (None, [], [])  # Cyclone DDS's own default: multicast
    assert parsed(DiscoveryRange.subnet, ("10.0.0.2",)) == (None, [], ["10.0.0.2"])
    assert cyclonedds_config(DiscoveryRange.system_default) is None  # CYCLONEDDS_URI alone


@in_netns
def test_ros_domain_id_puts_the_run_on_that_domain_only(tmp_path):
    from tests.ros2_peer import Odometry, Peer

    elsewhere, here = Peer(domain=3), Peer(domain=4)
    elsewhere.subscribe("/khepera/odom", Odometry)
    here.subscribe("/khepera/odom", Odometry)
    env_args = ("track", "circle", "--mock", "--ros2", "dds", "--duration", "2", "--dead-time", "3")
    process = subprocess.Popen(
        [*KHEPERA, *env_args, "--no-live", "--log", str(tmp_path / "d.csv")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "ROS_DOMAIN_ID": "4"},
    )
    run = finish(process, tmp_path / "d.csv")
    assert run.returncode == 0, run.describe()
    assert len(here.messages("/khepera/odom")) == len(rows_of(run.log)) and not elsewhere.messages("/khepera/odom")
    assert "no subscriber" not in run.stderr
