"""Zenoh in and out (issue 11): the state of every step and the summary out, the streamed reference and
the remote stop in. Keys, for a robot NAME:

    khepera/NAME/state      out, one JSON object per step: the CSV row's columns (NaN/None -> null)
    khepera/NAME/summary    out, the JSON summary, once at the end
    khepera/NAME/reference  in, {"x": m, "y": m[, "t": s]}; {"end": true} ends the run
    khepera/NAME/cmd        in, {"stop": true}: stop at the next step boundary (exit remote-stop)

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
from typing import TYPE_CHECKING, Any  # Any: the zenoh extra's session and samples (untyped), and JSON values

from khepera_rhc.errors import UsageError
from khepera_rhc.observers import RunObserver, StepEvent

if TYPE_CHECKING:
    from khepera_rhc.reference import StreamedReference
    from khepera_rhc.results import RunSummary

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


class StatePublisher(RunObserver):
    """An observer: each logged row on khepera/NAME/state, the summary on khepera/NAME/summary."""

    def __init__(self, session: Any, name: str):
        self._state = session.declare_publisher(key(name, "state"))
        self._summary = session.declare_publisher(key(name, "summary"))

    def on_step(self, event: StepEvent) -> None:
        self._state.put(to_json(dataclasses.asdict(event.row)))

    def on_end(self, summary: RunSummary) -> None:
        self._summary.put(to_json(summary))


class RemoteCommands:
    """khepera/NAME/cmd: {"stop": true} sets the stop flag; anything else is counted and logged once."""

    def __init__(self, session: Any, name: str):
        self.key = key(name, "cmd")
        self._lock = threading.Lock()
        self._stop = False
        self.rejected = 0
        self._subscriber = session.declare_subscriber(key(name, "cmd"), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            message = json.loads(sample.payload.to_bytes())
            stop = isinstance(message, dict) and message.get("stop") is True
        except (ValueError, UnicodeDecodeError):
            stop = False
        with self._lock:
            if stop:
                self._stop = True
                return
            self.rejected += 1
            first = self.rejected == 1
        if first:
            log.warning('%s: ignored a message that is not {"stop": true} (further ones are only counted)', self.key)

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


STATE_FIELDS = ("x", "y", "theta", "cmd_left", "cmd_right")  # what a neighbour's state must hold


class OtherRobots:
    """The robots of other processes, as they publish on khepera/*/state: each one's latest state (the
    fields of STATE_FIELDS, finite numbers) and when it came (time.monotonic()); a robot that published
    its summary has ended. `own` names are this process's robots, never their own neighbours."""

    def __init__(self, session: Any, own: set[str]):
        self._own = set(own)
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[dict[str, float], float]] = {}
        self._ended: set[str] = set()
        self.rejected = 0
        self._subscribers = [
            session.declare_subscriber(key("*", "state"), self._on_state),
            session.declare_subscriber(key("*", "summary"), self._on_summary),
        ]

    def _name(self, sample: Any) -> str | None:
        parts = str(sample.key_expr).split("/")
        return parts[1] if len(parts) == 3 and parts[1] not in self._own else None

    def _on_state(self, sample: Any) -> None:
        import time

        received = time.monotonic()
        name = self._name(sample)
        if name is None:
            return
        try:
            message = json.loads(sample.payload.to_bytes())
            state = {f: float(message[f]) for f in STATE_FIELDS}
            good = all(math.isfinite(v) for v in state.values())
        except (ValueError, UnicodeDecodeError, TypeError, KeyError):
            good = False
        with self._lock:
            if good:
                self._latest[name] = (state, received)
            else:
                self.rejected += 1

    def _on_summary(self, sample: Any) -> None:
        name = self._name(sample)
        if name is not None:
            with self._lock:
                self._ended.add(name)

    def latest(self) -> dict[str, tuple[dict[str, float], float, bool]]:
        """name -> (state, when it came, whether that robot's run has ended)."""
        with self._lock:
            return {name: (state, at, name in self._ended) for name, (state, at) in self._latest.items()}
