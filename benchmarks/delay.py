#!/usr/bin/env python3
"""Delay-compensated control (issue 14, section 3): fault-free, delayed uncompensated, delayed compensated.

The delayed link is 30 ms one way each way with 5 ms jitter per direction, and the motors lag by 0.05 s
(first order), told to the controller through the config (`[robot] motor_lag = 0.05`). Every run uses the
paper's preset (`--robot paper`) and is a `khepera-rhc` subprocess, as a user runs it:

- simulate: `khepera-rhc simulate TRAJ --robot paper [--latency 30 --jitter 5 --motor-lag 0.05
  --config lag.toml] [--no-compensate]`, every controller, the eight and the circle;
- the mock in real time: `khepera-rhc track TRAJ --mock --robot paper [--mock-args '--latency 30 --jitter 5
  --motor-lag 0.05' --config lag.toml] [--no-compensate]` (rhc by default: each run takes the trajectory's
  length in wall time), with the IAE of the mock's true pose (`true_metrics`) beside the odometry's.

Targets (eight, rhc): compensated IAE within 2 % of fault-free in simulate and within 3 % on the mock,
and at least 3 % below the uncompensated IAE in both.

    python benchmarks/delay.py [--no-mock] [--mock-controllers rhc,fl-pd] [--markdown OUT.md] [--json OUT.json]
    python benchmarks/delay.py --links [--markdown OUT.md]   # issue 18: the one-round-trip schedule's table

`--links` runs the link table of issue 18 instead (eight, rhc, compensated, `--robot paper`, motor lag 0.05 s
told): 30 ms each way + 5 ms jitter; the same with three busy processes beside it (at real-time priority, the
default where allowed, and with --no-realtime); 60 ms + 5 ms; 30 ms + 5 ms
with stalls (0.2/s, 100-300 ms); each on the mock in real time and in simulate, failed steps and IAE against
the fault-free run, `t_command` (the command's lateness after its deadline) p50/p99 per latency, and the
watchdog's figures (robot_side/kh4watchdog.py: SIGKILL of the tracker to D,0,0 at the mock, and the
latency it adds to a round trip).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
import urllib.parse
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from khepera_rhc.params import PRESETS  # noqa: E402 - after the docstring's run instructions

CONTROLLERS = ["rhc", "rhc-offline", "fl-pd", "blazic", "kuhne-mpc", "klancar-mpc"]
TRAJECTORIES = ["eight", "circle"]
CONDITIONS = ["fault-free", "delayed", "compensated"]
LINK = {"latency": 30, "jitter": 5, "motor_lag": 0.05}
KHEPERA = [str(Path(sys.executable).with_name("khepera-rhc"))]


def arguments(mode: str, trajectory: str, controller: str, condition: str, config: Path, log: Path) -> list[str]:
    argv = [*KHEPERA, mode, trajectory, "--robot", "paper", "--controller", controller, "--no-live"]
    argv += ["--log", str(log)]
    if mode == "track":
        argv.append("--mock")
    if condition != "fault-free":
        argv += ["--config", str(config)]
        if mode == "simulate":
            argv += ["--latency", str(LINK["latency"]), "--jitter", str(LINK["jitter"])]
            argv += ["--motor-lag", str(LINK["motor_lag"])]
        else:
            argv += [
                "--mock-args",
                f"--latency {LINK['latency']} --jitter {LINK['jitter']} --motor-lag {LINK['motor_lag']}",
            ]
    if condition == "delayed":
        argv.append("--no-compensate")
    return argv


def run_one(mode: str, trajectory: str, controller: str, condition: str, workdir: Path) -> dict[str, Any]:
    config = workdir / "lag.toml"
    log = workdir / f"{mode}-{trajectory}-{controller}-{condition}.csv"
    argv = arguments(mode, trajectory, controller, condition, config, log)
    done = subprocess.run(argv, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=600)
    result: dict[str, Any] = {"mode": mode, "trajectory": trajectory, "controller": controller}
    result |= {"condition": condition, "command": " ".join(argv[1:]), "returncode": done.returncode}
    if done.returncode != 0:
        result["error"] = done.stderr.strip()
        return result
    summary = json.loads(log.with_suffix(".json").read_text())
    result |= {
        "IAE": summary["metrics"]["IAE"],
        "ITAE": summary["metrics"]["ITAE"],
        "delay_ms": summary.get("delay"),
        "clamps": summary["clamps"],
        "failed_steps": summary["failed_steps"],
        "deadline_misses": summary["deadline_misses"],
    }
    truth = summary.get("true_metrics")
    if truth:
        result["true_IAE"] = truth["IAE"]
    return result


def table(results: list[dict[str, Any]], mode: str, key: str = "IAE") -> str:
    rows = [r for r in results if r["mode"] == mode]
    controllers = [c for c in CONTROLLERS if any(r["controller"] == c for r in rows)]
    head = ["controller"] + [f"{t} {c}" for t in TRAJECTORIES for c in CONDITIONS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for controller in controllers:
        cells = [controller]
        for trajectory in TRAJECTORIES:
            for condition in CONDITIONS:
                found = [
                    r
                    for r in rows
                    if (r["controller"], r["trajectory"], r["condition"]) == (controller, trajectory, condition)
                ]
                cells.append(f"{found[0][key]:.3f}" if found and key in found[0] else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def verdicts(results: list[dict[str, Any]]) -> list[str]:
    out = []
    for mode, allowed in (("simulate", 2.0), ("track", 3.0)):
        iae = {
            r["condition"]: r.get("IAE")
            for r in results
            if (r["mode"], r["trajectory"], r["controller"]) == (mode, "eight", "rhc")
        }
        if None in iae.values() or len(iae) < 3:
            continue
        over = (iae["compensated"] / iae["fault-free"] - 1) * 100
        below = (1 - iae["compensated"] / iae["delayed"]) * 100
        out.append(
            f"{mode}, eight, rhc: compensated IAE {iae['compensated']:.3f} is {over:+.1f} % from fault-free "
            f"{iae['fault-free']:.3f} (target within {allowed:g} %: {'met' if abs(over) <= allowed else 'NOT met'}) "
            f"and {below:.1f} % below uncompensated {iae['delayed']:.3f} "
            f"(target at least 3 %: {'met' if below >= 3 else 'NOT met'})"
        )
    return out


LINKS = {  # issue 18's rows: mock-robot options (simulate takes the same latency and jitter)
    "fault-free": "",
    "30 ms + 5 ms": "--latency 30 --jitter 5",
    "30 ms + 5 ms, 3 busy": "--latency 30 --jitter 5",
    "30 ms + 5 ms, 3 busy, --no-realtime": "--latency 30 --jitter 5",  # the loop and the mock at normal priority
    "60 ms + 5 ms": "--latency 60 --jitter 5",
    "30 ms + 5 ms + stalls": "--latency 30 --jitter 5 --stall-rate 0.2 --stall-ms 100:300 --seed 7",
}
BUSY = 3  # `python -c "while True: pass"` processes beside the run


def link_run(mode: str, name: str, workdir: Path) -> dict[str, Any]:
    """One eight (rhc, compensated, the lag told) on the mock in real time or in simulate."""
    mock_args = LINKS[name]
    tag = name.replace(" ", "").replace(",", "-").replace("+", "p")
    log = workdir / f"link-{mode}-{tag}.csv"
    argv = [*KHEPERA, mode, "eight", "--robot", "paper", "--no-live", "--log", str(log), "--overwrite"]
    if name == "fault-free":  # no delay, no lag: the reference the others are measured against
        argv += ["--mock"] if mode == "track" else []
    elif mode == "track":
        argv += ["--config", str(workdir / "lag.toml")]
        argv += ["--mock", "--mock-args", f"{mock_args} --motor-lag {LINK['motor_lag']}"]
    elif "stall" in mock_args:
        # the ideal robot has no stalls: the mock's own link on its virtual clock
        argv += ["--config", str(workdir / "lag.toml")]
        words = dict(zip(mock_args.split()[::2], mock_args.split()[1::2]))
        query = {key.removeprefix("--").replace("-", "_"): value for key, value in words.items()}
        query |= {"clock": "virtual", "robot": "paper", "start": "0.6,0.0,3.141592653589793"}
        query |= {"motor_lag": str(LINK["motor_lag"]), "log": str(log.with_suffix(".mock.jsonl"))}
        argv[len(KHEPERA)] = "track"
        argv += ["--port", "kh4mock://?" + urllib.parse.urlencode(query)]
    else:
        argv += ["--config", str(workdir / "lag.toml")]
        words = mock_args.split()
        for flag in ("--latency", "--jitter"):
            if flag in words:
                argv += [flag, words[words.index(flag) + 1]]
        argv += ["--motor-lag", str(LINK["motor_lag"])]
    busy = []
    if name.endswith("--no-realtime"):
        argv.append("--no-realtime")
    if "busy" in name:
        busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(BUSY)]
    try:
        done = subprocess.run(argv, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=600)
    finally:
        for process in busy:
            process.kill()
            process.wait()
    result: dict[str, Any] = {"mode": mode, "link": name, "command": " ".join(argv[1:]), "returncode": done.returncode}
    if done.returncode != 0:
        result["error"] = done.stderr.strip()
        return result
    summary = json.loads(log.with_suffix(".json").read_text())
    rows = list(csv.DictReader(log.open()))
    lateness = [
        (float(r["t_command"]) - float(r["t"])) * 1000 for r in rows if r["t_command"] and int(r["k"]) > 0
    ]  # step 0 starts at its deadline: its R cannot leave earlier
    result |= {
        "IAE": summary["metrics"]["IAE"],
        "steps": summary["steps"],
        "failed_steps": summary["failed_steps"],
        "overruns": sum(r["status"] == "overrun" for r in rows),  # no command either: the PC was too late
        "priority": summary.get("priority"),
        "delay_ms": summary.get("delay"),
        "t_command_ms": {"p50": percentile(lateness, 50), "p99": percentile(lateness, 99)},
        "true_IAE": (summary.get("true_metrics") or {}).get("IAE"),
        "stall_steps": stall_steps(rows, log.with_suffix(".mock.jsonl")) if "stall" in mock_args else None,
    }
    return result


def percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


def stall_steps(rows: list[dict[str, str]], mock_log: Path) -> int:
    """Steps a stall held a request or a reply of (on the mock's clock: a delay past latency + jitter)."""
    entries = [json.loads(line) for line in mock_log.read_text().splitlines() if line.strip()]
    first = next(e["t_reply"] for e in entries if e["rx"] == "R")  # the loop's start, about
    held = set()
    for e in entries:
        up = e["t"] - e["t_write"]
        down = e["t_reply"] - e["t"] if e["t_reply"] is not None else 0.0
        if up > 0.036 or down > 0.036:
            held.add(int((e["t_write"] - first) // PRESETS["paper"].sample_time) + 1)
    return len([k for k in held if 0 <= k < len(rows)])


def watchdog_figures(workdir: Path, runs: int = 5) -> dict[str, Any]:
    """robot_side/kh4watchdog.py in front of the mock: SIGKILL of a tracker to the watchdog's D,0,0 (on
    the mock's clock, from the tracker's last request), and the round trip through it against without."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import test_watchdog as harness  # the test's Bluetooth-like link and set-up

    stops = []
    for run in range(runs):
        folder = workdir / f"watchdog-{run}"
        folder.mkdir(exist_ok=True)
        with harness.watchdog_and_mock(folder, (0.6, 0.0, 3.141592653589793)) as (link, mock_log, _):
            tracker = harness._track(link.pc_path, "eight", folder / "run.csv")
            until = time.monotonic() + 60
            while sum(e["rx"].startswith("D,") and e["rx"] != "D,0,0" for e in harness._entries(mock_log)) < 10:
                if time.monotonic() > until:
                    raise RuntimeError("the tracker did not start moving the robot")
                time.sleep(0.1)
            tracker.kill()
            tracker.wait()
            time.sleep(1.5)
            entries = harness._entries(mock_log)
            moving = next(i for i, e in enumerate(entries) if e["rx"].startswith("D,") and e["rx"] != "D,0,0")
            entries = entries[moving:]
            gap = next(b["t"] - a["t"] for a, b in zip(entries, entries[1:]) if b["t"] - a["t"] > 0.4)
            stops.append(gap * 1000)
    trips: dict[str, list[float]] = {}
    folder = workdir / "watchdog-trip"
    folder.mkdir(exist_ok=True)
    with harness.watchdog_and_mock(folder, (0.0, 0.0, 0.0)) as (link, _, _):
        trips["through the watchdog"] = round_trips(link.pc_path)
    with link_module().start_mock() as port:
        trips["mock alone"] = round_trips(port)
    return {"kill_to_stop_ms": stops, "round_trip_ms": {k: percentiles(v) for k, v in trips.items()}}


def link_module():
    from khepera_rhc import link

    return link


def round_trips(port: str, count: int = 300) -> list[float]:
    from drivers.device import Khepera4

    device = Khepera4.open(port)
    try:
        # Answered once before timing: a port opened while the watchdog is still reopening its end after
        # the previous connection's hang-up loses its first requests (retried here for up to 5 s).
        device.version(deadline=device.clock.monotonic() + 5.0)
        out = []
        for _ in range(count):
            began = time.monotonic()
            device.read_encoders()
            out.append((time.monotonic() - began) * 1000)
        return out
    finally:
        device.close(stop=False)


def percentiles(values: list[float]) -> dict[str, float | None]:
    return {"p50": percentile(values, 50), "p99": percentile(values, 99)}


def links_report(workdir: Path, mock: bool) -> tuple[str, list[dict[str, Any]]]:
    (workdir / "lag.toml").write_text(f"[robot]\nmotor_lag = {LINK['motor_lag']}\n")
    results = []
    for mode in ("track", "simulate") if mock else ("simulate",):
        for name in LINKS:
            if mode == "simulate" and "busy" in name:
                continue  # simulated time: a busy machine changes nothing
            results.append(link_run(mode, name, workdir))
            print(json.dumps(results[-1]), flush=True)
    lines = []
    for mode in ("track", "simulate"):
        rows = [r for r in results if r["mode"] == mode]
        if not rows:
            continue
        base = next((r.get("IAE") for r in rows if r["link"] == "fault-free"), None)
        title = "mock in real time" if mode == "track" else "simulate"
        lines += [f"{title} (eight, rhc, compensated, `--robot paper`, motor lag 0.05 s told):", ""]
        lines += ["| link | failed steps | IAE | against fault-free | t_command p50 / p99 (ms after the deadline) |"]
        lines += ["|---|---|---|---|---|"]
        for r in rows:
            if "IAE" not in r:
                lines.append(f"| {r['link']} | FAILED: {r.get('error')} | | | |")
                continue
            against = f"{(r['IAE'] / base - 1) * 100:+.1f} %" if base else "-"
            stall = f" (stalls held {r['stall_steps']} steps)" if r.get("stall_steps") is not None else ""
            stall += f", {r['overruns']} overrun" if r.get("overruns") else ""
            late = r["t_command_ms"]
            lines.append(
                f"| {r['link']} | {r['failed_steps']} of {r['steps']}{stall} | {r['IAE']:.3f} | {against} | "
                f"{late['p50']:.1f} / {late['p99']:.1f} |"
            )
        lines.append("")
    return "\n".join(lines), results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--no-mock", action="store_true", help="simulate only (no real-time runs)")
    parser.add_argument("--mock-controllers", default="rhc", help="controllers run on the mock, comma-separated")
    parser.add_argument("--controllers", default=",".join(CONTROLLERS), help="controllers simulated")
    parser.add_argument("--workers", type=int, default=2, help="simulations run at once")
    parser.add_argument("--markdown", type=Path, help="write the tables and verdicts to this file")
    parser.add_argument("--json", type=Path, help="write one object per run to this file")
    parser.add_argument("--keep", type=Path, help="keep every run's log and summary in this directory")
    parser.add_argument("--links", action="store_true", help="issue 18's link table (and the watchdog's figures)")
    parser.add_argument("--no-watchdog", action="store_true", help="with --links: leave the watchdog's figures out")
    parser.add_argument("--watchdog-only", action="store_true", help="with --links: the watchdog's figures alone")
    args = parser.parse_args()
    if args.links:
        with tempfile.TemporaryDirectory(prefix="khepera-links-") as tmp:
            workdir = args.keep or Path(tmp)
            workdir.mkdir(parents=True, exist_ok=True)
            text, results = ("", []) if args.watchdog_only else links_report(workdir, mock=not args.no_mock)
            if not args.no_watchdog:
                figures = watchdog_figures(workdir)
                results.append({"watchdog": figures})
                stops = figures["kill_to_stop_ms"]
                text += (
                    f"\nwatchdog (timeout 0.5 s): SIGKILL of the tracker to D,0,0 at the mock, from its last request: "
                    f"{', '.join(f'{v:.0f}' for v in stops)} ms ({len(stops)} kills)\n"
                )
                for where, trip in figures["round_trip_ms"].items():
                    text += f"round trip of R, {where}: p50 {trip['p50']:.2f} ms, p99 {trip['p99']:.2f} ms\n"
        print(text)
        if args.markdown:
            args.markdown.write_text(text + "\n")
        if args.json:
            args.json.write_text("".join(json.dumps(r) + "\n" for r in results))
        return
    with tempfile.TemporaryDirectory(prefix="khepera-delay-") as tmp:
        workdir = args.keep or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / "lag.toml").write_text(f"[robot]\nmotor_lag = {LINK['motor_lag']}\n")
        jobs = [
            ("simulate", t, c, cond) for c in args.controllers.split(",") for t in TRAJECTORIES for cond in CONDITIONS
        ]
        with ThreadPoolExecutor(max_workers=args.workers) as pool:
            results = list(pool.map(lambda job: run_one(*job, workdir), jobs))
        if not args.no_mock:  # one at a time: real time
            for c in args.mock_controllers.split(","):
                for t in TRAJECTORIES:
                    for cond in CONDITIONS:
                        results.append(run_one("track", t, c, cond, workdir))
    failed = [r for r in results if r["returncode"] != 0]
    parts = [
        f"Link: {LINK['latency']} ms one way each way, {LINK['jitter']} ms jitter per direction, motor lag "
        f"{LINK['motor_lag']} s told to the controller; IAE of the error at t_sample; `--robot paper`.",
        "",
        "simulate (IAE):",
        "",
        table(results, "simulate"),
    ]
    if not args.no_mock:
        parts += ["", "mock in real time (IAE of odometry):", "", table(results, "track")]
        parts += ["", "mock in real time (IAE of the mock's true pose):", "", table(results, "track", "true_IAE")]
        parts += [
            "",
            "mock runs: failed steps (sense-fail + actuate-fail), deadline misses, estimated delay p50/p99:",
            "",
        ]
        parts += [
            f"- {r['trajectory']} {r['controller']} {r['condition']}: {r['failed_steps']} failed, "
            f"{r['deadline_misses']} misses, delay {r['delay_ms']['p50']:.1f}/{r['delay_ms']['p99']:.1f} ms"
            for r in results
            if r["mode"] == "track" and "failed_steps" in r
        ]
    parts += ["", *verdicts(results)]
    parts += [f"FAILED: {r['command']}: {r.get('error')}" for r in failed]
    text = "\n".join(parts)
    print(text)
    if args.markdown:
        args.markdown.write_text(text + "\n")
    if args.json:
        args.json.write_text("".join(json.dumps(r) + "\n" for r in results))


if __name__ == "__main__":
    main()
