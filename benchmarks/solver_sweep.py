#!/usr/bin/env python3
"""Every solve path for (23) on thousands of instances, held to tests/test_solvers.py's standard.

Instances: the states of the paper's runs (tests/data/rhc_states.csv: eight and circle, experiments 1
and 2, `--robot paper`), and random states inside E0 for both presets (theta uniform, direction uniform,
|xi| / (the E0 radius in that direction) log-uniform from 1e-4 to 0.999). For each path: how many it
solved, how many of those passed the certificate, the largest relative gamma error against Clarabel at
tolerance 1e-10 (1e-9, then 1e-8, where 1e-10 stops short of `Solved`), and the solver's median and p99 time.

    python benchmarks/solver_sweep.py [--random 1000] [--seed 0] [--json]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from khepera_rhc.controllers import lmi23
from khepera_rhc.controllers.fast_lmi import FastOnlineProblem
from khepera_rhc.controllers.rhc import SOLVERS, RHCParams, input_constraint_rows, online_solver, solve_offline, weights
from khepera_rhc.metrics import percentiles
from khepera_rhc.params import PRESETS

STATES = Path(__file__).parent.parent / "tests" / "data" / "rhc_states.csv"
PARAMS = RHCParams()


def instances(random_count: int, seed: int) -> list[tuple[str, str, tuple[float, float], float, np.ndarray]]:
    """(set, robot, xi0 of the offline problem, theta, xi)."""
    found = []
    with STATES.open(newline="") as source:
        rows = list(csv.DictReader(source))
    starts = {(r["trajectory"], r["experiment"]): (float(r["xi_x"]), float(r["xi_y"])) for r in rows if r["k"] == "0"}
    for r in rows:
        xi = np.array([float(r["xi_x"]), float(r["xi_y"])])
        if np.hypot(*xi) > 0:
            found.append(("runs", "paper", starts[(r["trajectory"], r["experiment"])], float(r["theta"]), xi))
    rng = np.random.default_rng(seed)
    for robot_name in ("khepera4", "paper"):
        offline = solve_offline(PRESETS[robot_name], PARAMS, np.array([-0.6, 0.0]))
        values, vectors = np.linalg.eigh(offline.Q)
        root = vectors @ np.diag(np.sqrt(values)) @ vectors.T
        for _ in range(random_count):
            angle = rng.uniform(0, 2 * math.pi)
            fraction = 10.0 ** rng.uniform(-4, math.log10(0.999))
            xi = root @ (fraction * np.array([math.cos(angle), math.sin(angle)]))
            found.append(("random", robot_name, (-0.6, 0.0), float(rng.uniform(-math.pi, math.pi)), xi))
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", type=int, default=1000, help="random states per robot preset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    offline_cache: dict[tuple[str, tuple[float, float]], Any] = {}
    paths: dict[str, dict[str, Any]] = {}
    references: dict[str, tuple[FastOnlineProblem, ...]] = {}
    for robot_name in ("khepera4", "paper"):
        problem_weights = weights(PRESETS[robot_name], PARAMS)
        paths[robot_name] = {name: online_solver(name, problem_weights) for name in SOLVERS}
        references[robot_name] = tuple(FastOnlineProblem(problem_weights, tolerance=t) for t in (1e-10, 1e-9, 1e-8))
    stats = {
        name: {"solved": 0, "certified": 0, "gamma_rel_err_max": 0.0, "times_ms": [], "instances": 0}
        for name in SOLVERS
    }
    unreferenced = 0
    all_instances = instances(args.random, args.seed)
    for _set, robot_name, xi0, theta, xi in all_instances:
        robot = PRESETS[robot_name]
        problem_weights = weights(robot, PARAMS)
        key = (robot_name, xi0)
        if key not in offline_cache:
            offline_cache[key] = solve_offline(robot, PARAMS, np.array(xi0))
        offline = offline_cache[key]
        instance = lmi23.scaled_instance(xi, input_constraint_rows(robot, theta, PARAMS.b), offline.Q)
        interior = lmi23.strictly_feasible_point(instance, problem_weights)
        if interior is None:
            continue
        best = None
        for reference in references[robot_name]:
            best = reference.solve(instance, interior)
            if best is not None:
                break
        unreferenced += best is None
        for name in SOLVERS:
            entry = stats[name]
            entry["instances"] += 1
            tick = time.perf_counter()
            candidate = paths[robot_name][name].solve(instance, interior)
            entry["times_ms"].append((time.perf_counter() - tick) * 1000)
            if candidate is None:
                continue
            entry["solved"] += 1
            accepted = lmi23.certify(instance, problem_weights, candidate, interior)
            if accepted is None:
                continue
            entry["certified"] += 1
            if best is not None:
                error = abs(accepted.gamma - best.gamma) / abs(best.gamma)
                entry["gamma_rel_err_max"] = max(entry["gamma_rel_err_max"], error)
    result: dict[str, Any] = {"instances": len(all_instances), "without_reference": unreferenced}
    for name in SOLVERS:
        entry = stats[name]
        median, p99 = percentiles(entry.pop("times_ms"), 50, 99)
        result[name] = {**entry, "median_ms": median, "p99_ms": p99}
    if args.json:
        print(json.dumps(result))
        return
    print(f"{result['instances']} instances ({unreferenced} where Clarabel at 1e-10, 1e-9 and 1e-8 all stopped short)")
    for name in SOLVERS:
        entry = result[name]
        print(
            f"{name:9s} solved {entry['solved']}/{entry['instances']}, certified {entry['certified']}, "
            f"max rel gamma error {entry['gamma_rel_err_max']:.1e}, "
            f"solver median {entry['median_ms']:.3f} ms, p99 {entry['p99_ms']:.3f} ms"
        )


if __name__ == "__main__":
    main()
