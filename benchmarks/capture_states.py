#!/usr/bin/env python3
"""Capture the states the online problem (23) sees along the paper's runs, for the solver tests.

Runs `khepera-rhc simulate` for the eight and the circle, experiments 1 and 2, `--robot paper`, and
writes every step's (theta, xi = r(k) - p_c(k)) to tests/data/rhc_states.csv. Step 0 of each run is the
state its offline problem (20) was solved for.

    python benchmarks/capture_states.py [--out tests/data/rhc_states.csv]
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
from pathlib import Path

RUNS = [("eight", 1), ("eight", 2), ("circle", 1), ("circle", 2)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent.parent / "tests" / "data" / "rhc_states.csv")
    args = parser.parse_args()
    rows: list[list[object]] = []
    with tempfile.TemporaryDirectory() as folder:
        for trajectory, experiment in RUNS:
            log = Path(folder) / f"{trajectory}-{experiment}.csv"
            command = [sys.executable, "-m", "khepera_rhc.cli", "simulate", trajectory, "--robot", "paper"]
            subprocess.run([*command, "--experiment", str(experiment), "--log", str(log)], check=True)
            with log.open(newline="") as source:
                for row in csv.DictReader(source):
                    xi_x = float(row["x_ref"]) - float(row["x"])
                    xi_y = float(row["y_ref"]) - float(row["y"])
                    rows.append([trajectory, experiment, row["k"], row["theta"], repr(xi_x), repr(xi_y)])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="") as sink:
        writer = csv.writer(sink)
        writer.writerow(["trajectory", "experiment", "k", "theta", "xi_x", "xi_y"])
        writer.writerows(rows)
    print(f"{len(rows)} states -> {args.out}")


if __name__ == "__main__":
    main()
