"""`khepera-rhc bench`: the default controller's per-step computation against the plain cvxpy path.

Both controllers are the online RHC law with the same offline solution (problem (20) solved for the
eight's start, xi(0) = r(0) - p_c(0)); one uses the default solver path ("fast", fast_lmi.py), the
other the plain cvxpy `problem.solve()` ("cvxpy"). Each of N random admissible states (theta uniform
in [-pi, pi), xi uniform inside the offline ellipsoid E0) is given to both, in alternating order so
that both see the same machine, and the time of `controller.step()` (what the loop's solve_ms
measures: the online problem, the law (24) and the wheel speeds) is recorded.
"""

from __future__ import annotations

import json
import math
import resource
import time
from typing import Any

import numpy as np

from khepera_rhc.errors import UsageError
from khepera_rhc.metrics import percentiles

WARMUP_STEPS = 20


def admissible_states(Q0: np.ndarray, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """theta uniform in [-pi, pi) and xi uniform inside E0 = {xi : xi' Q0^-1 xi <= 1}."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-math.pi, math.pi, steps)
    angle = rng.uniform(0.0, 2 * math.pi, steps)
    radius = np.sqrt(rng.uniform(0.0, 1.0, steps))  # uniform over the disc's area
    disc = radius[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    values, vectors = np.linalg.eigh(Q0)
    root = vectors @ np.diag(np.sqrt(values)) @ vectors.T
    return theta, disc @ root.T


def resident_mb(pid: int | str = "self") -> float | None:
    """The resident set (VmRSS) of a process, this one by default, in MiB; None if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def measure(steps: int, seed: int = 0) -> dict[str, Any]:
    """Time both paths over the same `steps` states; returns the JSON object `bench --json` prints."""
    if steps < 1:
        raise UsageError(f"--steps must be at least 1, got {steps}")
    from khepera_rhc.controllers.rhc import RecedingHorizonController, RHCParams, make_online
    from khepera_rhc.params import robot_preset
    from khepera_rhc.reference import ReferenceSource
    from khepera_rhc.trajectories import EIGHT

    robot = robot_preset("khepera4")
    default_solver = RHCParams().solver
    window = ReferenceSource(EIGHT, robot.sample_time).window(0)
    start = np.asarray(EIGHT.start_pose, dtype=float)
    fast = make_online(robot, {})
    plain = RecedingHorizonController(robot, RHCParams(solver="cvxpy"))
    for controller in (fast, plain):
        controller.start(start.copy(), window)
    assert fast.offline is not None
    theta, xi = admissible_states(fast.offline.Q, steps, seed)
    warm_theta, warm_xi = admissible_states(fast.offline.Q, WARMUP_STEPS, seed + 1)

    def pose(k_theta: float, k_xi: np.ndarray) -> np.ndarray:
        return np.array([*(window.current - k_xi), k_theta])

    for k in range(WARMUP_STEPS):
        for controller in (fast, plain):
            controller.step(pose(warm_theta[k], warm_xi[k]), window)

    rss_before = resident_mb()
    times: dict[int, list[float]] = {id(fast): [], id(plain): []}
    fallbacks = {id(fast): 0, id(plain): 0}
    clarabel_ms: list[float] = []  # inside the default path's step: Clarabel's set-up and solve
    iterations: list[int] = []
    for k in range(steps):
        order = (fast, plain) if k % 2 == 0 else (plain, fast)
        for controller in order:
            p = pose(theta[k], xi[k])
            tick = time.perf_counter()
            command = controller.step(p, window)
            times[id(controller)].append((time.perf_counter() - tick) * 1000)
            fallbacks[id(controller)] += command.status == "fallback"
            if controller is fast and hasattr(fast._problem, "last_clarabel_s"):
                clarabel_ms.append(fast._problem.last_clarabel_s * 1000)
                iterations.append(fast._problem.last_iterations)

    # Untimed: the gains themselves, to show both paths return the same solution.
    gain_difference = 0.0
    for k in range(steps):
        fast_gain, _ = fast.gain(float(theta[k]), xi[k])
        plain_gain, _ = plain.gain(float(theta[k]), xi[k])
        gain_difference = max(gain_difference, float(np.max(np.abs(fast_gain - plain_gain))))

    rss_after = resident_mb()
    rss_growth = None if rss_after is None or rss_before is None else rss_after - rss_before
    median, p99, worst = percentiles(times[id(fast)], 50, 99, 100)
    base_median, base_p99, base_worst = percentiles(times[id(plain)], 50, 99, 100)
    return {
        "median_ms": median,
        "p99_ms": p99,
        "max_ms": worst,
        "steps": steps,
        "baseline_median_ms": base_median,
        "baseline_p99_ms": base_p99,
        "baseline_max_ms": base_worst,
        "speedup": None if base_median is None or not median else base_median / median,
        "max_abs_gain_difference": gain_difference,
        "clarabel_median_ms": percentiles(clarabel_ms, 50)[0],
        "clarabel_iterations_mean": float(np.mean(iterations)) if iterations else None,
        "solver": fast.params.solver,
        "default_solver": default_solver,
        "fallbacks": fallbacks[id(fast)],
        "baseline_fallbacks": fallbacks[id(plain)],
        "seed": seed,
        "robot": robot.name,
        # Memory: the process's peak resident set, and how much it grew over the timed and compared
        # steps (a leak per step would show here).
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_growth_mb": rss_growth,
    }


def run_bench(steps: int, as_json: bool, seed: int) -> dict[str, Any]:
    result = measure(steps, seed)
    if as_json:
        print(json.dumps(result))
        return result
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"RHC step time over {steps} random admissible states (seed {seed}, {result['robot']})")
    table.add_column("path")
    for column in ("median ms", "p99 ms", "max ms", "fallbacks"):
        table.add_column(column, justify="right")
    table.add_row(
        f"{result['solver']} (default)",
        f"{result['median_ms']:.3f}",
        f"{result['p99_ms']:.3f}",
        f"{result['max_ms']:.3f}",
        str(result["fallbacks"]),
    )
    table.add_row(
        "cvxpy (plain problem.solve)",
        f"{result['baseline_median_ms']:.3f}",
        f"{result['baseline_p99_ms']:.3f}",
        f"{result['baseline_max_ms']:.3f}",
        str(result["baseline_fallbacks"]),
    )
    console = Console()
    console.print(table)
    console.print(
        f"speedup (median) {result['speedup']:.2f}x · "
        f"p99 ratio {result['baseline_p99_ms'] / result['p99_ms']:.2f}x · "
        f"max |gain difference| {result['max_abs_gain_difference']:.1e}"
    )
    console.print(
        f"memory: peak RSS {result['peak_rss_mb']:.1f} MiB, growth over the steps {result['rss_growth_mb']:+.2f} MiB"
    )
    if result["clarabel_median_ms"] is not None:
        console.print(
            f"of the default step: Clarabel set-up + solve median {result['clarabel_median_ms']:.3f} ms "
            f"({result['clarabel_iterations_mean']:.1f} iterations on average)"
        )
    return result
