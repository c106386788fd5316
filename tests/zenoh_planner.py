"""A planner process for the tests: it answers each state row of robot NAME with the next point of the
paper's eight (lock-step, so a run is reproducible), with optional pauses and bad messages, then
{"end": true}. Loopback only: it connects to the one endpoint it is given, scouting off.

    python tests/zenoh_planner.py ENDPOINT NAME POINTS [--pause-at N --pause S] [--bad-at N] [--no-end]
"""

import argparse
import json
import math
import threading
import time

import zenoh

from khepera_rhc.params import DEFAULT_ROBOT


def eight(t: float) -> tuple[float, float]:
    return 0.6 * math.sin(t / 3.5), 0.6 * math.sin(t / 7)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("endpoint")
    parser.add_argument("name")
    parser.add_argument("points", type=int)
    parser.add_argument("--ts", type=float, default=DEFAULT_ROBOT.sample_time)
    parser.add_argument("--pause-at", type=int, default=-1)
    parser.add_argument("--pause", type=float, default=0.0)
    parser.add_argument("--bad-at", type=int, default=-1, help="before this point: a NaN, a point 1 km away, junk")
    parser.add_argument("--no-end", action="store_true")
    parser.add_argument("--timeout", type=float, default=30.0)
    args = parser.parse_args()

    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", json.dumps([args.endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    done = threading.Event()
    state = {"next": 0, "resume_at": None}
    lock = threading.Lock()
    with zenoh.open(config) as session:
        reference = session.declare_publisher(f"khepera/{args.name}/reference")

        def on_state(sample) -> None:
            with lock:
                n = state["next"]
                if done.is_set():
                    return
                if n == args.pause_at and state["resume_at"] is None:
                    state["resume_at"] = time.monotonic() + args.pause
                if state["resume_at"] is not None and time.monotonic() < state["resume_at"]:
                    return
                if n == args.bad_at:
                    reference.put(json.dumps({"x": float("nan"), "y": 0.0}))  # NaN: not JSON proper
                    reference.put(json.dumps({"x": 1000.0, "y": 0.0, "t": n * args.ts}))
                    reference.put(b"not json")
                if n >= args.points:
                    if not args.no_end:
                        reference.put(json.dumps({"end": True}))
                    done.set()
                    return
                x, y = eight(n * args.ts)
                reference.put(json.dumps({"x": x, "y": y, "t": n * args.ts}))
                state["next"] = n + 1

        session.declare_subscriber(f"khepera/{args.name}/state", on_state)
        print("READY", flush=True)
        done.wait(args.timeout)
        time.sleep(0.3)  # let the last message leave


if __name__ == "__main__":
    main()
