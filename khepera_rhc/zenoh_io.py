"""Zenoh in and out (issue 11): the state of every step and the summary out, the streamed reference and
the remote stop in. Keys, for a robot NAME:

    khepera/NAME/state      out, one JSON object per step: the CSV row's columns (NaN/None -> null)
    khepera/NAME/summary    out, the JSON summary, once at the end
    khepera/NAME/reference  in, {"x": m, "y": m[, "t": s]}; {"end": true} ends the run
    khepera/NAME/cmd        in, {"stop": true}: stop at the next step boundary (exit remote-stop); any
                            "stop" key stops, whatever its value

`zenoh` (the optional extra `.[zenoh]`) is imported here only, and this module only when a run asks
for Zenoh. Callbacks run on Zenoh's threads: they only parse and hand over, under a lock.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from khepera_rhc.errors import UsageError
from khepera_rhc.observers import RunInfo

if TYPE_CHECKING:
    from khepera_rhc.loop import LoopStats
    from khepera_rhc.reference import StreamedReference
    from khepera_rhc.results import RunSummary
    from khepera_rhc.runlog import StepRow

log = logging.getLogger(__name__)

PREFIX = "khepera"


def key(name: str, leaf: str) -> str:
    return f"{PREFIX}/{name}/{leaf}"


def check_name(name: str) -> str:
    """A robot name is one key chunk: no '/', no wildcards, not empty."""
    if not name or any(c in name for c in "/*$?#") or name != name.strip():
        raise UsageError(f"--name {name!r}: a robot name is a non-empty word without '/', '*', '$', '?', '#'")
    return name


def check_endpoint(endpoint: str) -> str:
    """PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447; Zenoh itself judges the rest when the session opens."""
    protocol, _, address = endpoint.partition("/")
    if not (protocol.isalnum() and address):
        raise UsageError(f"Zenoh endpoint {endpoint!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
    return endpoint


@dataclass(frozen=True)
class ZenohSettings:
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()


def open_session(settings: ZenohSettings) -> Any:
    """A peer-mode session. With explicit endpoints, multicast and gossip scouting are off: the user said
    where the peers are (and tests stay on the loopback). ZENOH_CONFIG, when set, is the base config."""
    try:
        import zenoh
    except ImportError:
        raise UsageError("--zenoh needs the zenoh extra: pip install 'khepera-rhc[zenoh]'") from None
    try:
        config = zenoh.Config.from_env() if os.environ.get("ZENOH_CONFIG") else zenoh.Config()
        config.insert_json5("mode", '"peer"')
        if settings.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        if settings.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        if settings.connect or settings.listen:
            config.insert_json5("scouting/multicast/enabled", "false")
            config.insert_json5("scouting/gossip/enabled", "false")
        return zenoh.open(config)
    except zenoh.ZError as exc:
        endpoints = " ".join([*settings.connect, *settings.listen]) or "default"
        message = " ".join(str(exc).split())[:200]
        raise UsageError(f"cannot open a Zenoh session (endpoints {endpoints}): {message}") from None


def jsonable(value: Any) -> Any:
    """Numbers as numbers; NaN, infinities and None as null (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "as_dict"):  # the RunSummary
        return jsonable(value.as_dict())
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if value is None or isinstance(value, bool | int | str):
        return value
    if hasattr(value, "item"):  # a numpy scalar
        return jsonable(value.item())
    return str(value)


def to_json(value: Any) -> str:
    return json.dumps(jsonable(value), allow_nan=False)


class StatePublisher:
    """An observer: each logged row on khepera/NAME/state, the summary on khepera/NAME/summary."""

    def __init__(self, session: Any, name: str):
        self._state = session.declare_publisher(key(name, "state"))
        self._summary = session.declare_publisher(key(name, "summary"))

    def on_start(self, info: RunInfo) -> None:
        pass

    def on_step(self, row: StepRow, stats: LoopStats) -> None:
        self._state.put(to_json(dataclasses.asdict(row)))

    def on_end(self, summary: RunSummary) -> None:
        self._summary.put(to_json(summary))


class RemoteCommands:
    """khepera/NAME/cmd: a JSON object with a "stop" key stops the run, whatever the key's value: a
    planner that meant to stop the robot and wrote "stop": 1 or "stop": "yes" is obeyed, and told so
    (anything but true is logged as taken for a stop). Any other message is counted and logged once."""

    def __init__(self, session: Any, name: str):
        self.key = key(name, "cmd")
        self._lock = threading.Lock()
        self._stop = False
        self.rejected = 0
        self._subscriber = session.declare_subscriber(key(name, "cmd"), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            message = json.loads(sample.payload.to_bytes())
        except (ValueError, UnicodeDecodeError):
            message = None
        stop = isinstance(message, dict) and "stop" in message
        with self._lock:
            if stop:
                self._stop = True
            else:
                self.rejected += 1
            first = not stop and self.rejected == 1
        if stop and message["stop"] is not True:
            log.warning('%s: "stop": %s taken as a stop (any "stop" key stops the run)', self.key, message["stop"])
        if first:
            log.warning('%s: ignored a message without a "stop" key (further ones are only counted)', self.key)

    def stop_requested(self) -> bool:
        with self._lock:
            return self._stop


class RobotEndpoints:
    """One robot's keys on a session: its state publisher (an observer), its remote stop, and its
    streamed reference when it has one."""

    def __init__(self, session: Any, name: str, reference: StreamedReference | None = None):
        self.name = name
        self.publisher = StatePublisher(session, name)
        self.commands = RemoteCommands(session, name)
        self.reference = reference
        self._reference_subscriber = None
        if reference is not None:
            self._reference_subscriber = session.declare_subscriber(
                key(name, "reference"), lambda sample: reference.offer(sample.payload.to_bytes())
            )

    def summary_fields(self) -> dict[str, Any]:
        """The summary's `zenoh` entry: the name, and what came in that was counted and ignored."""
        fields: dict[str, Any] = {"name": self.name, "rejected_commands": self.commands.rejected}
        if self.reference is not None:
            fields.update(
                received_points=self.reference.received,
                rejected_points=self.reference.rejected,
                first_rejection=self.reference.first_rejection,
            )
        return fields
