#!/usr/bin/env python3
"""An online planner for `khepera-rhc ... zenoh`: streams a lemniscate (a figure eight) point by point on
khepera/NAME/reference, watches the robot on khepera/NAME/state, and ends the run with {"end": true}.

Copy it and change `reference(t)` to stream your own path (a joystick, a formation controller, a
planner): the robot tracks the latest point it has received at each step, and holds still (D,0,0)
whenever no fresh point has come for --reference-timeout seconds.

    # terminal 1: the robot (here the bundled mock) waits for points, listening on the loopback
    khepera-rhc track zenoh --mock --start 0.5,0,1.5708 --zenoh-listen tcp/127.0.0.1:7447
    # terminal 2: this planner connects and streams 40 s of the lemniscate at 20 Hz
    python examples/lemniscate_planner.py --connect tcp/127.0.0.1:7447 --duration 40

Press Ctrl-C here to stop streaming: the robot is held after 0.5 s; --stop sends {"stop": true}
instead, which ends the robot's run (exit remote-stop).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import zenoh


def reference(t: float, size: float, period: float) -> tuple[float, float]:
    """The lemniscate of Gerono, x = a cos(s), y = a sin(s) cos(s), s = 2 pi t / period: starts at (a, 0)
    heading +y, one loop per period."""
    s = 2 * math.pi * t / period
    return size * math.cos(s), size * math.sin(s) * math.cos(s)


def session_config(connect: list[str], listen: list[str], path: str | None = None) -> zenoh.Config:
    """A peer session; `path` a Zenoh JSON5 file (examples/zenoh-secure/planner.json5: its certificate)."""
    config = zenoh.Config.from_file(path) if path else zenoh.Config()
    config.insert_json5("mode", '"peer"')
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect or listen:  # explicit endpoints: no multicast discovery
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
    return config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--name", default="khepera", help="the robot's --name")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    parser.add_argument("--config", metavar="FILE", help="a Zenoh JSON5 file (TLS certificates: docs/security.md)")
    parser.add_argument("--rate", type=float, default=20.0, help="points per second")
    parser.add_argument("--duration", type=float, default=40.0, help="seconds to stream, then {'end': true}")
    parser.add_argument("--size", type=float, default=0.5, help="half-width of the figure, m")
    parser.add_argument("--period", type=float, default=40.0, help="seconds per loop")
    parser.add_argument("--wait", type=float, default=30.0, help="seconds to wait for the robot's first state")
    parser.add_argument("--stop", action="store_true", help="end with {'stop': true} instead of {'end': true}")
    args = parser.parse_args()

    with zenoh.open(session_config(args.connect, args.listen, args.config)) as session:
        # zenoh.open succeeds even when every endpoint refused us (a wrong certificate, nobody there):
        # say so, rather than stream to nobody.
        time.sleep(1.0)
        linked = [str(link.dst) for link in session.info.links()]
        for endpoint in args.connect:
            if not any(dst.split("/", 1)[-1].rsplit(":", 1)[-1] == endpoint.rsplit(":", 1)[-1] for dst in linked):
                print(f"planner: no session through {endpoint} (nobody listening, or refused)", flush=True)
        points = session.declare_publisher(f"khepera/{args.name}/reference")
        commands = session.declare_publisher(f"khepera/{args.name}/cmd")
        last_state: dict = {}
        session.declare_subscriber(
            f"khepera/{args.name}/state", lambda sample: last_state.update(json.loads(sample.payload.to_bytes()))
        )
        # The robot publishes its state from its first step (held still, no-reference): start the
        # curve then, so that it begins where the robot is.
        waited = time.monotonic()
        while not last_state and time.monotonic() - waited < args.wait:
            time.sleep(0.05)
        if not last_state:
            raise SystemExit(f"no state on khepera/{args.name}/state within {args.wait:g} s: is the robot running?")
        start = time.monotonic()
        n = 0
        try:
            while (t := n / args.rate) <= args.duration:
                time.sleep(max(0.0, start + t - time.monotonic()))
                x, y = reference(t, args.size, args.period)
                points.put(json.dumps({"x": x, "y": y, "t": t}))
                if n % int(args.rate) == 0 and last_state:
                    s = last_state
                    print(f"t={t:5.1f}s robot k={s['k']} at ({s['x']:+.3f}, {s['y']:+.3f}) {s['status']}", flush=True)
                n += 1
        except KeyboardInterrupt:
            print("planner stopped: the robot holds still once its reference times out")
            return
        if args.stop:
            commands.put(json.dumps({"stop": True}))
        else:
            points.put(json.dumps({"end": True}))
        time.sleep(0.2)  # let the last message leave before the session closes


if __name__ == "__main__":
    main()
