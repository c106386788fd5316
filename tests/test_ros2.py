"""ROS 2 over DDS and rmw_zenoh, and ROS 2 bags, end to end: the installed CLI, the mock robot, and the
tests' own peers (tests/ros2_peer.py for DDS, a plain Zenoh router and subscriber for rmw_zenoh,
rosbags' Reader for bags), never khepera_rhc.ros2's own classes.

DDS discovery and Zenoh's defaults could reach the network: every test that opens one runs inside a
private network namespace (`unshare -n`, then `ip link set lo up`), re-executed there by `in_netns`;
where that is not permitted it is skipped, saying why. Every wait is for a condition, bounded in time.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.cli_runs import KHEPERA, TS, Run, speeds, wheel_commands

pytest.importorskip("cyclonedds")
pytest.importorskip("rosbags")
pytestmark = pytest.mark.realtime

ROOT = Path(__file__).resolve().parents[1]
NETNS = "KHEPERA_RHC_TEST_NETNS"  # set inside the namespace: the test body runs there


@functools.cache
def _unshare_problem() -> str | None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip is not installed"
    done = subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True, text=True)
    if done.returncode != 0:
        return f"unshare -n is not permitted here ({done.stderr.strip()[:120]}); it needs root or user namespaces"
    return None


def in_netns(test):
    """Run the test body in a private network namespace with only the loopback up: this pytest re-runs
    the one test there, and fails with its output if it failed."""

    @functools.wraps(test)
    def wrapper(*args, **kwargs):
        if os.environ.get(NETNS) == "1":
            return test(*args, **kwargs)
        problem = _unshare_problem()
        if problem:
            pytest.skip(f"the ROS 2 tests run in a private network namespace: {problem}")
        node = os.environ["PYTEST_CURRENT_TEST"].rsplit(" ", 1)[0]
        inner = f"ip link set lo up && exec {shlex.quote(sys.executable)} -m pytest -n 0 -q -p no:cacheprovider {shlex.quote(node)}"
        done = subprocess.run(
            ["unshare", "-n", "sh", "-c", inner],
            cwd=ROOT,
            env={**os.environ, NETNS: "1"},
            capture_output=True,
            text=True,
            timeout=280,
        )
        assert done.returncode == 0, f"in the network namespace:\n{done.stdout[-8000:]}\n{done.stderr[-3000:]}"

    return wrapper


def khepera(workdir: Path, name: str, *args: str) -> tuple[subprocess.Popen[str], Path]:
    log = workdir / f"{name}.csv"
    argv = [*KHEPERA, *args, "--no-live", "--log", str(log)]
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=workdir)
    return process, log


def finish(process: subprocess.Popen[str], log: Path, timeout: float = 90.0) -> Run:
    started = time.monotonic()
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        out, err = process.communicate()
    return Run(
        list(map(str, process.args)),
        process.returncode,
        out,
        err,
        time.monotonic() - started,
        log,
        log.with_suffix(".mock.jsonl"),
    )


def rows_of(log: Path) -> list[dict[str, str]]:
    with open(log, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def yaw(q) -> float:
    return 2 * math.atan2(q.z, q.w)


def eight(t: float) -> tuple[float, float]:  # as tests/zenoh_planner.py
    return 0.6 * math.sin(t / 3.5), 0.6 * math.sin(t / 7)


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
    robot, log = khepera(tmp_path, "out", "track", "circle", "--mock", "--ros2", "dds", "--duration", "9")
    try:
        peer.wait_for(lambda: len(peer.messages("/khepera/odom")) >= 5, 40, "5 messages on /khepera/odom")
        # A subscriber that joins late still gets the planned path (transient local), as rviz2 would.
        late = Peer()
        late.subscribe("/khepera/planned_path", PathMsg, latched=True)
        late.wait_for(lambda: late.messages("/khepera/planned_path"), 20, "the planned path, joining late")
        peer.wait_for(lambda: peer.messages("/khepera/summary"), 40, "the summary")
    finally:
        run = finish(robot, log)
    assert run.returncode == 0, run.describe()
    rows = rows_of(log)
    odom = peer.messages("/khepera/odom")
    assert len(odom) == len(rows) > 50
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
        [*KHEPERA, "fleet", str(fleet_file), "--duration", "3", "--log-dir", str(tmp_path / "logs"), "--no-live"]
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


# --- DDS in ---------------------------------------------------------------------------------------

STREAM_START = "0,0,0"
STREAM_POINTS = 40
STAMP_BASE = 1000.0  # s: the publisher's first stamp (a zero stamp would mean "no t")


@in_netns
def test_dds_in_streamed_points_track_like_zenoh_refuse_outside_the_workspace_and_end(tmp_path):
    """The same points of the eight, one per step (answering each odometry message), over DDS and over
    Zenoh: both complete after their end message, with IAE within 10 %; a point beyond --workspace
    is refused by both."""
    from tests.ros2_peer import Empty, Odometry, Peer, pose_stamped

    peer = Peer()
    poses = peer.publisher("/khepera/reference_pose", type(pose_stamped(0, 0, 0)))
    end = peer.publisher("/khepera/reference_end", Empty)
    sent = {"n": 0}

    def answer(_message) -> None:
        n = sent["n"]
        if n == 5:  # beyond the 2 m workspace, and NaN: both refused, the robot never goes there
            poses.write(pose_stamped(STAMP_BASE + n * TS - 0.01, 5.0, 0.0))
            poses.write(pose_stamped(0.0, float("nan"), 0.0))
        if n < STREAM_POINTS:
            x, y = eight(n * TS)
            poses.write(pose_stamped(STAMP_BASE + n * TS, x, y))
        elif n == STREAM_POINTS:
            end.write(Empty())
        sent["n"] = n + 1

    peer.subscribe("/khepera/odom", Odometry, on_message=answer)
    args = ("--start", STREAM_START, "--workspace", "2", "--reference-timeout", "1")
    robot, log = khepera(tmp_path, "dds", "track", "ros2", "--mock", "--ros2", "dds", *args)
    peer.wait_for(lambda: peer.readers["/khepera/odom"].get_matched_publications(), 40, "the run's /khepera/odom")
    peer.wait_for(lambda: poses.get_matched_subscriptions(), 20, "the run's /khepera/reference_pose reader")
    # Held until the first point: the first odometry message asks for it.
    dds = finish(robot, log)
    assert dds.returncode == 0, dds.describe()
    summary = dds.summary
    assert summary["exit"] == "completed" and summary["trajectory"] == "ros2"
    assert summary["ros2"]["received_points"] == STREAM_POINTS and summary["ros2"]["rejected_points"] == 2
    assert "from the start, over 2 m" in summary["ros2"]["first_rejection"]
    rows = rows_of(log)
    assert max(math.hypot(float(r["x"]), float(r["y"])) for r in rows) < 1.0

    from tests.test_zenoh import free_port, planner

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zargs = ("--start", STREAM_START, "--workspace", "2", "--reference-timeout", "1", "--zenoh-listen", endpoint)
    robot, zlog = khepera(tmp_path, "zenoh", "track", "zenoh", "--mock", *zargs)
    with planner(endpoint, "khepera", STREAM_POINTS, "--bad-at", "5"):
        over_zenoh = finish(robot, zlog)
    assert over_zenoh.returncode == 0, over_zenoh.describe()
    zsummary = over_zenoh.summary
    assert zsummary["exit"] == "completed" and zsummary["zenoh"]["received_points"] == STREAM_POINTS
    assert summary["metrics"]["IAE"] == pytest.approx(zsummary["metrics"]["IAE"], rel=0.10)


@in_netns
def test_dds_stop_ends_the_run_as_remote_stop_and_the_robot_is_sent_d00(tmp_path):
    from tests.ros2_peer import Empty, Odometry, Peer

    peer = Peer()
    peer.subscribe("/khepera/odom", Odometry)
    stop = peer.publisher("/khepera/stop", Empty)
    robot, log = khepera(tmp_path, "stop", "track", "circle", "--mock", "--ros2", "dds", "--duration", "60")
    try:
        peer.wait_for(lambda: len(peer.messages("/khepera/odom")) >= 10, 40, "10 odometry messages")
        peer.wait_for(lambda: stop.get_matched_subscriptions(), 20, "the run's /khepera/stop reader")
        stopped_at = len(peer.messages("/khepera/odom"))
        stop.write(Empty())
    finally:
        run = finish(robot, log, timeout=60)
    assert run.returncode == 0, run.describe()
    assert run.summary["exit"] == "remote-stop"
    assert len(rows_of(log)) < stopped_at + 10  # at the next step boundary, give or take the delivery
    commands = wheel_commands(run.mock_entries)
    assert speeds(commands[-1]) == (0, 0), commands[-3:]


# --- bags -------------------------------------------------------------------------------------------


@in_netns
def test_a_bag_holds_every_step_report_prints_the_csv_indices_and_nothing_matched_is_said_once(tmp_path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    bag = tmp_path / "bag"
    args = ("track", "circle", "--mock", "--ros2", "dds", "--duration", "5", "--rosbag", str(bag))
    run = finish(*khepera(tmp_path, "bagged", *args))
    assert run.returncode == 0, run.describe()
    # No subscriber: said once on stderr, naming the topic.
    warnings = [line for line in run.stderr.splitlines() if "no subscriber" in line]
    assert len(warnings) == 1 and "/khepera/odom" in warnings[0], run.stderr
    rows = rows_of(run.log)
    store = get_typestore(Stores.ROS2_JAZZY)
    counts: dict[str, int] = {}
    assert "storage_identifier: mcap" in (bag / "metadata.yaml").read_text()
    with Reader(bag) as reader:
        for connection, _, data in reader.messages():
            message = store.deserialize_cdr(data, connection.msgtype)  # every message decodes
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
            if connection.topic == "/khepera/summary":
                assert json.loads(message.data)["steps"] == len(rows)
    assert counts["/khepera/odom"] == counts["/tf"] == counts["/khepera/reference"] == len(rows)
    assert counts["/khepera/planned_path"] == counts["/khepera/summary"] == 1

    def indices(target: Path) -> str:
        done = subprocess.run([*KHEPERA, "report", str(target)], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        return next(line for line in done.stdout.splitlines() if line.startswith("IAE"))

    assert indices(bag) == indices(run.log)

    # An existing bag is refused (exit 2, nothing moved: no log); with --overwrite it is replaced.
    again = finish(*khepera(tmp_path, "again", *args))
    assert again.returncode == 2 and "--overwrite" in again.stderr and not again.log.exists()
    other = tmp_path / "notabag"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    refused = finish(*khepera(tmp_path, "other", *args[:-1], str(other), "--overwrite"))
    assert refused.returncode == 2 and (other / "keep.txt").read_text() == "mine"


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
    import numpy as np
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


# --- rmw_zenoh ------------------------------------------------------------------------------------


def zenoh_router(endpoint: str):
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def zenoh_client(endpoint: str):
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


@in_netns
def test_rmw_zenoh_keys_hashes_attachments_and_liveliness_through_a_router(tmp_path):
    """A router the test starts, a plain subscriber on <domain>/** and @ros2_lv/**: the odometry's key is
    <domain>/khepera/odom/<DDS type>/<rosbags' RIHS01 hash>, its CDR decodes with rosbags to the CSV's
    rows, the attachments' sequence numbers count 1, 2, 3, ... and the node's and topics' tokens exist.
    Then a stop published on /khepera/stop the same way ends a second run as remote-stop."""
    import threading

    from rosbags.typesys import Stores, get_typestore

    from tests.test_zenoh import free_port

    store = get_typestore(Stores.ROS2_JAZZY)
    odom_hash = store.hash_rihs01("nav_msgs/msg/Odometry")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    domain = 7
    samples, tokens, lock = [], [], threading.Lock()
    with zenoh_router(endpoint), zenoh_client(endpoint) as client:

        def keep(sample):
            with lock:
                samples.append((str(sample.key_expr), bytes(sample.payload.to_bytes()), sample.attachment))

        def keep_token(sample):
            with lock:
                tokens.append(str(sample.key_expr))

        client.declare_subscriber(f"{domain}/**", keep)
        client.liveliness().declare_subscriber("@ros2_lv/**", keep_token, history=True)
        args = ("--ros2", "zenoh", "--ros2-router", endpoint, "--ros-domain-id", str(domain), "--duration", "4")
        run = finish(*khepera(tmp_path, "z", "track", "circle", "--mock", *args))
        assert run.returncode == 0, run.describe()
        assert "no rmw_zenoh router" not in run.stderr
        odom_key = f"{domain}/khepera/odom/nav_msgs::msg::dds_::Odometry_/{odom_hash}"
        with lock:
            odom = [(payload, attachment) for key, payload, attachment in samples if key == odom_key]
            keys = {key for key, _, _ in samples}
            live = list(tokens)
        rows = rows_of(run.log)
        assert len(odom) == len(rows) > 20, sorted(keys)
        for row, (payload, _) in zip(rows, odom):
            message = store.deserialize_cdr(payload, "nav_msgs/msg/Odometry")
            assert message.header.frame_id == "khepera/odom"
            assert message.pose.pose.position.x == pytest.approx(float(row["x"]), abs=2e-9)
        attached = [bytes(a.to_bytes()) for _, a in odom]
        assert {len(a) for a in attached} == {33} and {a[16] for a in attached} == {16}
        assert [int.from_bytes(a[:8], "little", signed=True) for a in attached] == list(range(1, len(odom) + 1))
        assert len({a[17:] for a in attached}) == 1  # one GID: one publisher
        for leaf, kind in (("tf", "tf2_msgs/msg/TFMessage"), ("khepera/summary", "std_msgs/msg/String")):
            assert f"{domain}/{leaf}/{kind.replace('/msg/', '::msg::dds_::')}_/{store.hash_rihs01(kind)}" in keys
        node = [t for t in live if "/NN/" in t]
        assert node and node[0].startswith(f"@ros2_lv/{domain}/") and node[0].endswith("/NN/%/%khepera/khepera_rhc")
        published = {t.split("/")[9] for t in live if "/MP/" in t}
        subscribed = {t.split("/")[9] for t in live if "/MS/" in t}
        assert {"%khepera%odom", "%tf", "%khepera%reference", "%khepera%planned_path"} <= published
        assert {"%khepera%reference_pose", "%khepera%reference_end", "%khepera%stop"} <= subscribed
        odom_token = next(t for t in live if "/MP/" in t and "%khepera%odom" in t)
        assert odom_token.split("/")[10:12] == ["nav_msgs::msg::dds_::Odometry_", odom_hash]

        # In: an Empty on /khepera/stop, as an rmw_zenoh publisher sends it, ends a run as remote-stop.
        empty = "std_msgs/msg/Empty"
        stop_key = f"{domain}/khepera/stop/std_msgs::msg::dds_::Empty_/{store.hash_rihs01(empty)}"
        robot, log = khepera(tmp_path, "zstop", "track", "circle", "--mock", *args[:-1], "60")
        started = time.monotonic()
        while len(rows_of(log) if log.exists() else []) < 10:
            assert time.monotonic() - started < 40 and robot.poll() is None, "the run never got going"
            time.sleep(0.05)
        cdr = store.serialize_cdr(store.types[empty](), empty)
        client.put(stop_key, bytes(cdr), attachment=bytes(33))
        stopped = finish(robot, log, timeout=60)
    assert stopped.returncode == 0, stopped.describe()
    assert stopped.summary["exit"] == "remote-stop"
    assert speeds(wheel_commands(stopped.mock_entries)[-1]) == (0, 0)


@in_netns
def test_rmw_zenoh_without_a_router_says_so_once(tmp_path):
    from tests.test_zenoh import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    run = finish(
        *khepera(
            tmp_path,
            "alone",
            "track",
            "circle",
            "--mock",
            "--ros2",
            "zenoh",
            "--ros2-router",
            endpoint,
            "--duration",
            "4",
        )
    )
    assert run.returncode == 0, run.describe()
    warnings = [line for line in run.stderr.splitlines() if "router" in line]
    assert len(warnings) == 1 and endpoint in warnings[0], run.stderr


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
    env_args = ("track", "circle", "--mock", "--ros2", "dds", "--duration", "4")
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


def test_a_posestamped_stream_is_the_json_stream_first_stamp_t0_zero_stamp_no_t():
    """The inbox feeds the same StreamedReference as Zenoh's JSON: the same points give the same windows,
    and the same bad points the same refusals."""
    from khepera_rhc.reference import StreamedReference
    from khepera_rhc.ros2.reference import RobotInbox

    now = [100.0]
    by_json = StreamedReference((0.0, 0.0, 0.0), TS, clock=lambda: now[0], max_range=2.0)
    by_ros = StreamedReference((0.0, 0.0, 0.0), TS, clock=lambda: now[0], max_range=2.0)
    inbox = RobotInbox(by_ros)
    for k in range(4):
        x, y = eight(k * TS)
        by_json.offer(json.dumps({"x": x, "y": y, "t": k * TS}))
        sec, nanosec = divmod(round((50.0 + k * TS) * 1e9), 1_000_000_000)
        assert inbox.pose(sec, nanosec, x, y) is None
        ours, theirs = by_json.window(k, 3), by_ros.window(k, 3)
        assert np.allclose(ours.position, theirs.position) and np.allclose(ours.velocity, theirs.velocity)
        now[0] += TS
    assert inbox.pose(60, 0, 5.0, 0.0) == by_json.offer(json.dumps({"x": 5.0, "y": 0.0, "t": 10.0}))
    assert "over 2 m" in (inbox.pose(61, 0, 5.0, 0.0) or "")
    assert "non-finite" in (inbox.pose(0, 0, float("nan"), 0.0) or "")  # zero stamp: no t, still checked
    assert by_ros.rejected == 3 and by_ros.received == 4
    assert inbox.pose(0, 0, 0.1, 0.1) is None  # zero stamp: the arrival time stands in for t
    inbox.end()
    assert by_ros.ended and not inbox.stop_requested()
    inbox.stop()
    assert inbox.stop_requested()
