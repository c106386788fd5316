#!/usr/bin/env python3
"""Ways of calling Clarabel on problem (23), against the plain cvxpy path: time and solution.

The default fast path (fast_lmi.py) builds a solver per step with Clarabel's default settings, which is
exactly what cvxpy does. This script measures the alternatives that were considered, on the same
random admissible states (theta uniform, xi uniform in E0, khepera4 preset), interleaved so that all
see the same machine:

- "update": one solver, data overwritten in place with solver.update(A=, b=); needs chordal
  decomposition (and presolve) off;
- iterative refinement off; chordal merge method "none"; tolerances 1e-7.

For each: median and p99 of the Clarabel call plus the data map (ms), mean iterations, and the largest
difference from the plain path in the gain K = Y Q^-1, in u = -K xi (m/s) and in gamma (relative).

    python benchmarks/clarabel_variants.py [--steps 300] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
import warnings

import clarabel
import numpy as np

from khepera_rhc.bench import admissible_states
from khepera_rhc.controllers.fast_lmi import FastOnlineProblem
from khepera_rhc.controllers.rhc import OnlineProblem, RHCParams, input_constraint_rows, solve_offline
from khepera_rhc.params import robot_preset

VARIANTS = {
    "fresh solver, defaults (the fast path)": (False, {}),
    "fresh, iterative refinement off": (False, {"iterative_refinement_enable": False}),
    "fresh, chordal merge 'none'": (False, {"chordal_decomposition_merge_method": "none"}),
    "fresh, tolerances 1e-7": (False, {"tol_gap_abs": 1e-7, "tol_gap_rel": 1e-7, "tol_feas": 1e-7}),
    "update in place (chordal off)": (True, {}),
    "update in place, iter. refinement off": (True, {"iterative_refinement_enable": False}),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    warnings.simplefilter("ignore")

    robot = robot_preset("khepera4")
    params = RHCParams()
    offline = solve_offline(robot, params, np.array([-0.6, 0.0]))
    fast = FastOnlineProblem(robot, params, offline)
    plain = OnlineProblem(robot, params, offline)
    thetas, xis = admissible_states(offline.Q, args.steps, args.seed)

    state = {}
    for name, (update, options) in VARIANTS.items():
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        if update:
            settings.chordal_decomposition_enable = False
        for key, value in options.items():
            setattr(settings, key, value)
        state[name] = {
            "settings": settings,
            "update": update,
            "solver": None,
            "ms": [],
            "its": [],
            "dK": 0.0,
            "du": 0.0,
            "dg": 0.0,
        }
    plain_ms = []
    for theta, xi in zip(thetas, xis):
        rows = input_constraint_rows(robot, float(theta), params.b)
        tick = time.perf_counter()
        reference = plain.solve(xi, rows)
        plain_ms.append((time.perf_counter() - tick) * 1000)
        if reference is None:
            continue
        gamma = float(plain.gamma.value)
        for s in state.values():
            tick = time.perf_counter()
            a, b = fast.data(xi, rows)
            if s["update"] and s["solver"] is not None:
                s["solver"].update(A=a, b=b)
            else:
                fast._A.data[:] = a
                s["solver"] = clarabel.DefaultSolver(fast._P, fast._q, fast._A, b, fast._cones, s["settings"])
            solution = s["solver"].solve()
            s["ms"].append((time.perf_counter() - tick) * 1000)
            s["its"].append(solution.iterations)
            x = np.asarray(solution.x)
            gain = (fast._Jy @ x).reshape(2, 2) @ np.linalg.inv((fast._Jq @ x).reshape(2, 2))
            s["dK"] = max(s["dK"], float(np.max(np.abs(gain - reference))))
            s["du"] = max(s["du"], float(np.max(np.abs((gain - reference) @ xi))))
            s["dg"] = max(s["dg"], abs(float(fast._Jg @ x) - gamma) / gamma)

    print(f"{args.steps} states, seed {args.seed}; plain cvxpy path median {np.median(plain_ms):.3f} ms")
    print(f"{'variant':42s} {'median':>7s} {'p99':>7s} {'iters':>6s} {'max|dK|':>8s} {'max|du|':>8s} {'dgamma':>8s}")
    for name, s in state.items():
        ms = np.array(s["ms"])
        print(
            f"{name:42s} {np.median(ms):7.3f} {np.percentile(ms, 99):7.3f} {np.mean(s['its']):6.1f} "
            f"{s['dK']:8.1e} {s['du']:8.1e} {s['dg']:8.1e}"
        )


if __name__ == "__main__":
    main()
