#!/usr/bin/env python3
"""A fleet of mock robots from one process at Ts = 0.15 s: every robot's period, and the fleet's CPU.

Runs `khepera-rhc fleet FLEET.toml --duration D --no-live` as a subprocess with N mock robots (each a
mock-robot process on its own pseudo-terminal, through the same serial stack as a real robot), the
paper's controller (rhc) on the eight and the circle in turn, and reports:

- per robot: the period p50/p99/max and deadline misses from its summary JSON;
- the steady-state CPU of the fleet process (all its robot threads) and of the mocks together, as %
  of one core, sampled from /proc/<pid>/stat between 3 s in and 1 s before the end (no start-up);
- a baseline in the same run, on the same machine under the same load: one `track eight --mock` run
  of the same length, its period p99 (the fleet's jitter is judged against what one robot gets).

Targets (issue 11): period p99 within 3 ms of 150 ms for every robot; the fleet's CPU under 25 % of
one core. With `--fleet-file examples/crossing.toml` the fleet is that file's (its mock robots, and its
safety filter: issue 22's target is the same p99 with the filter on), run twice: as it is, and with
`--no-safety` (the same robots without the filter, the baseline in the same run).

    python benchmarks/fleet.py [--robots 4] [--duration 30] [--controller rhc] [--json]
    python benchmarks/fleet.py --fleet-file examples/crossing.toml [--duration 30]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from loop_timing import children, cpu_seconds  # the same /proc readers as the loop's benchmark

TS_MS = 150.0
KHEPERA = [str(Path(sys.executable).with_name("khepera-rhc"))]


def rows(log: Path) -> int:
    try:
        return log.read_text().count("\n") - 1
    except OSError:
        return 0


def steady_cpu(
    process: subprocess.Popen[bytes], logs: list[Path], duration: float
) -> tuple[float | None, float | None]:
    """(process %, its mocks %) of one core, from 2 s after every log has rows (the start-up done:
    imports, offline SDPs, mocks started) to 1 s before the end."""
    until = time.monotonic() + 120
    while not all(rows(log) >= 1 for log in logs) and time.monotonic() < until and process.poll() is None:
        time.sleep(0.1)
    started = time.monotonic()
    time.sleep(2.0)
    mocks = children(process.pid)
    fleet0, mocks0, t0 = cpu_seconds(process.pid), [cpu_seconds(m) for m in mocks], time.monotonic()
    time.sleep(max(1.0, duration - 3.0 - (time.monotonic() - started)))
    fleet1, mocks1, t1 = cpu_seconds(process.pid), [cpu_seconds(m) for m in mocks], time.monotonic()
    if fleet0 is None or fleet1 is None:
        return None, None
    fleet = 100 * (fleet1 - fleet0) / (t1 - t0)
    pairs = [(a, b) for a, b in zip(mocks0, mocks1) if a is not None and b is not None]
    mock = 100 * sum(b - a for a, b in pairs) / (t1 - t0) if pairs else None
    return fleet, mock


def run_fleet(
    robots: int, duration: float, controller: str, workdir: Path, spec: Path | None = None, *extra: str
) -> dict:
    if spec is None:
        spec = workdir / "fleet.toml"
        trajectories = ("eight", "circle")
        spec.write_text(
            "".join(
                f'[[robot]]\nname = "k{i + 1}"\nmock = true\ntrajectory = "{trajectories[i % 2]}"\n'
                f'controller = "{controller}"\n\n'
                for i in range(robots)
            )
        )
    logs = workdir / ("fleet" + "".join(extra))
    argv = [*KHEPERA, "fleet", str(spec), "--duration", str(duration), "--log-dir", str(logs), "--no-live", *extra]
    process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    fleet_cpu, mock_cpu = steady_cpu(process, [logs / f"k{i + 1}.csv" for i in range(robots)], duration)
    _, err = process.communicate(timeout=duration + 120)
    if process.returncode != 0:
        raise SystemExit(f"fleet failed (exit {process.returncode}): {err.decode()[-2000:]}")
    per_robot = {}
    for i in range(robots):
        summary = json.loads((logs / f"k{i + 1}.json").read_text())
        per_robot[f"k{i + 1}"] = {
            "trajectory": summary["trajectory"],
            "exit": summary["exit"],
            "steps": summary["steps"],
            "period_ms": summary["period_ms"],
            "deadline_misses": summary["deadline_misses"],
            "solve_ms_median": summary["solve_ms"]["median"],
            "safety_solve_ms": summary.get("safety_solve_ms"),
            "min_distance_m": summary.get("min_distance_m"),
        }
    return {"robots": per_robot, "fleet_cpu_pct": fleet_cpu, "mocks_cpu_pct": mock_cpu}


def run_baseline(duration: float, controller: str, workdir: Path) -> dict:
    log = workdir / "single.csv"
    argv = [*KHEPERA, "track", "eight", "--mock", "--controller", controller, "--duration", str(duration)]
    process = subprocess.Popen([*argv, "--no-live", "--log", str(log)], stdout=subprocess.DEVNULL)
    cpu, _ = steady_cpu(process, [log], duration)
    process.wait(timeout=duration + 120)
    summary = json.loads(log.with_suffix(".json").read_text())
    return {"period_ms": summary["period_ms"], "deadline_misses": summary["deadline_misses"], "cpu_pct": cpu}


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f} %"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--controller", default="rhc")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--fleet-file", type=Path, help="a fleet file of mock robots (with [safety]: also --no-safety)")
    args = parser.parse_args()
    unfiltered = None
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        if args.fleet_file is not None:
            args.robots = args.fleet_file.read_text().count("[[robot]]")
            names = [f"k{i + 1}" for i in range(args.robots)]
            fleet = run_fleet(args.robots, args.duration, args.controller, workdir, args.fleet_file.resolve())
            unfiltered = run_fleet(
                args.robots, args.duration, args.controller, workdir, args.fleet_file.resolve(), "--no-safety"
            )
            assert sorted(fleet["robots"]) == names, "the fleet file's robots are named k1..kN"
        else:
            fleet = run_fleet(args.robots, args.duration, args.controller, workdir)
        baseline = run_baseline(args.duration, args.controller, workdir)
    worst_p99 = max(r["period_ms"]["p99"] for r in fleet["robots"].values())
    result = {
        "robots": args.robots,
        "duration_s": args.duration,
        "controller": args.controller,
        **fleet,
        "worst_p99_ms": worst_p99,
        "baseline_single_robot": baseline,
        "without_the_filter": unfiltered,
        "targets": {
            "p99_within_3ms": worst_p99 - TS_MS <= 3.0,
            "fleet_cpu_under_25pct": fleet["fleet_cpu_pct"] is not None and fleet["fleet_cpu_pct"] < 25.0,
        },
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"fleet of {args.robots} mock robots, {args.controller}, {args.duration:g} s at Ts = 150 ms")
    for name, r in fleet["robots"].items():
        p = r["period_ms"]
        print(
            f"  {name} ({r['trajectory']}): {r['exit']}, period p50 {p['p50']:.2f} p99 {p['p99']:.2f} "
            f"max {p['max']:.2f} ms, misses {r['deadline_misses']}, solve median {r['solve_ms_median']:.2f} ms"
        )
    print(
        f"  fleet process CPU {_pct(fleet['fleet_cpu_pct'])} of one core; its mocks together {_pct(fleet['mocks_cpu_pct'])}"
    )
    if unfiltered is not None:
        worst = max(r["period_ms"]["p99"] for r in unfiltered["robots"].values())
        solve = next(iter(fleet["robots"].values()))["safety_solve_ms"] or {}
        print(
            f"  the same fleet with --no-safety: worst period p99 {worst:.2f} ms, CPU {_pct(unfiltered['fleet_cpu_pct'])}; "
            f"with the filter {worst_p99:.2f} ms, the filter's time p50 {solve.get('p50') or 0:.2f} p99 {solve.get('p99') or 0:.2f} ms"
        )
    b = baseline["period_ms"]
    print(
        f"  baseline, one robot alone (track --mock): period p99 {b['p99']:.2f} max {b['max']:.2f} ms, "
        f"CPU {_pct(baseline['cpu_pct'])}"
    )
    print(
        f"  targets: p99 within 3 ms {result['targets']['p99_within_3ms']}, CPU < 25 % {result['targets']['fleet_cpu_under_25pct']}"
    )


if __name__ == "__main__":
    main()
