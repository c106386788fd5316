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
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--no-mock", action="store_true", help="simulate only (no real-time runs)")
    parser.add_argument("--mock-controllers", default="rhc", help="controllers run on the mock, comma-separated")
    parser.add_argument("--controllers", default=",".join(CONTROLLERS), help="controllers simulated")
    parser.add_argument("--workers", type=int, default=2, help="simulations run at once")
    parser.add_argument("--markdown", type=Path, help="write the tables and verdicts to this file")
    parser.add_argument("--json", type=Path, help="write one object per run to this file")
    parser.add_argument("--keep", type=Path, help="keep every run's log and summary in this directory")
    args = parser.parse_args()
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
