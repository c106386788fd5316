"""`khepera-rhc compare`: every controller on the paper's eight and circle in Experiments 1 and 2,
simulated with the `paper` preset, printed beside the paper's Tables I-V, and the paper's claims checked.

Logs: with --plots DIR each run's CSV log and JSON summary are kept in DIR/logs/ (named
`<trajectory>-exp<experiment>-<controller>.csv`) and its figure is DIR/<same stem>.png, so any run can be
looked at again with `khepera-rhc report`; without --plots the logs go to a temporary directory that is
deleted at the end.

Output: the tables and the claims go to stdout; the progress bar and per-run problems go to stderr.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from khepera_rhc.errors import RunFailed, UsageError
from khepera_rhc.params import robot_preset

INDICES = ("IAE", "ISE", "ITAE", "ITSE")
TRAJECTORIES = ("eight", "circle")
EXPERIMENTS = (1, 2)
PAPER_ORDER = ("rhc", "kuhne-mpc", "fl-pd", "blazic", "klancar-mpc", "rhc-offline")
PRESET = "paper"

# The paper's tag of each of our controllers.
PAPER_TAG = {
    "rhc": "proposed",
    "kuhne-mpc": "[4]",
    "fl-pd": "[5]",
    "blazic": "[9]",
    "klancar-mpc": "[12]",
    "rhc-offline": "[31]",
}

# The paper's Tables I-V (real Khepera IV; method.md section 6): IAE, ISE, ITAE, ITSE per controller.
# Table V is the paper's own average of Tables I-IV, as printed.
PAPER_TABLES: dict[str, dict[str, Any]] = {
    "I": {
        "trajectory": "eight",
        "experiment": 1,
        "rows": {
            "rhc": (2.502, 0.390, 38.026, 2.248),
            "kuhne-mpc": (3.084, 0.761, 36.805, 3.436),
            "fl-pd": (2.002, 0.394, 16.952, 1.042),
            "blazic": (2.163, 0.454, 17.454, 1.145),
            "klancar-mpc": (3.467, 0.467, 63.512, 4.711),
            "rhc-offline": (13.505, 4.765, 317.567, 113.990),
        },
    },
    "II": {
        "trajectory": "circle",
        "experiment": 1,
        "rows": {
            "rhc": (2.160, 0.390, 15.913, 1.305),
            "kuhne-mpc": (2.298, 0.462, 14.397, 1.330),
            "fl-pd": (2.121, 0.408, 13.831, 1.269),
            "blazic": (3.692, 0.781, 30.919, 4.149),
            "klancar-mpc": (2.634, 0.542, 21.046, 1.855),
            "rhc-offline": (8.989, 3.625, 123.516, 53.107),
        },
    },
    "III": {
        "trajectory": "eight",
        "experiment": 2,
        "rows": {
            "rhc": (2.502, 0.390, 38.026, 2.248),
            "kuhne-mpc": (9.452, 2.458, 162.222, 31.162),
            "fl-pd": (6.631, 1.247, 122.173, 17.206),
            "blazic": (2.163, 0.454, 17.454, 1.145),
            "klancar-mpc": (27.730, 26.152, 707.647, 707.830),
            "rhc-offline": (13.505, 4.765, 317.567, 113.990),
        },
    },
    "IV": {
        "trajectory": "circle",
        "experiment": 2,
        "rows": {
            "rhc": (2.160, 0.390, 15.913, 1.305),
            "kuhne-mpc": (6.298, 1.768, 72.313, 19.100),
            "fl-pd": (6.220, 1.691, 73.415, 18.607),
            "blazic": (3.692, 0.781, 30.919, 4.149),
            "klancar-mpc": (29.949, 50.840, 486.219, 933.627),
            "rhc-offline": (8.989, 3.625, 123.516, 53.107),
        },
    },
    "V": {
        "trajectory": None,
        "experiment": None,
        "rows": {
            "rhc": (2.331, 0.390, 26.970, 1.776),
            "kuhne-mpc": (5.283, 1.362, 71.434, 13.757),
            "fl-pd": (4.243, 0.935, 56.593, 9.531),
            "blazic": (2.927, 0.617, 24.186, 2.647),
            "klancar-mpc": (15.945, 19.500, 319.606, 412.006),
            "rhc-offline": (11.247, 4.195, 220.541, 83.549),
        },
    },
}
CASE_TABLES = ("I", "II", "III", "IV")

# "Degrades" in Experiment 2: every index at least this factor worse than in Experiment 1, on both
# trajectories (the paper's own degradations are 2.5x and more).
DEGRADE_FACTOR = 1.05
DEGRADING = ("kuhne-mpc", "klancar-mpc", "fl-pd")  # the predictive and derivative-based competitors

Case = tuple[str, str, int]  # controller, trajectory, experiment


def paper_results() -> dict[Case, dict[str, float]]:
    """Tables I-IV as {(controller, trajectory, experiment): {index: value}}."""
    out: dict[Case, dict[str, float]] = {}
    for name in CASE_TABLES:
        table = PAPER_TABLES[name]
        for controller, values in table["rows"].items():
            out[(controller, table["trajectory"], table["experiment"])] = dict(zip(INDICES, values))
    return out


def average(results: Mapping[Case, Mapping[str, float]], controller: str) -> dict[str, float] | None:
    """Table V: the mean of the four cases, or None when a case is missing."""
    cases = [results.get((controller, tr, ex)) for tr in TRAJECTORIES for ex in EXPERIMENTS]
    if any(c is None for c in cases):
        return None
    return {i: sum(c[i] for c in cases) / len(cases) for i in INDICES}  # type: ignore[index]


# ---------------------------------------------------------------------------------------------- runs


@dataclass
class RunResult:
    controller: str
    trajectory: str
    experiment: int
    status: str  # completed | failed | not-available
    metrics: dict[str, float] | None = None
    max_abs_cmd: int | None = None
    violations: int | None = None
    reason: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    log: Path | None = None
    plot: Path | None = None
    wall_s: float = 0.0

    @property
    def case(self) -> Case:
        return (self.controller, self.trajectory, self.experiment)

    def as_json(self, keep_log: bool) -> dict[str, Any]:
        m = self.metrics or {}
        s = self.summary
        return {
            "controller": self.controller,
            "trajectory": self.trajectory,
            "experiment": self.experiment,
            **{i: m.get(i) for i in INDICES},
            "max_abs_cmd": self.max_abs_cmd,
            "violations": self.violations,
            "status": self.status,
            "reason": self.reason,
            "steps": s.get("steps"),
            "fallbacks": s.get("fallbacks"),
            "clamps": s.get("clamps"),
            "limit": (s.get("robot") or {}).get("max_speed"),
            "solve_ms_median": (s.get("solve_ms") or {}).get("median"),
            "wall_s": round(self.wall_s, 3),
            "log": str(self.log) if keep_log and self.log else None,
            "plot": str(self.plot) if self.plot else None,
        }


def parse_controllers(spec: str | None) -> list[str]:
    from khepera_rhc.controllers import REGISTRY

    if spec is None:
        return list(PAPER_ORDER)
    names = [n.strip() for n in spec.split(",") if n.strip()]
    if not names:
        raise UsageError("--controllers needs at least one name, e.g. --controllers rhc,rhc-offline")
    unknown = [n for n in names if n not in REGISTRY]
    if unknown:
        raise UsageError(f"unknown controller(s) {', '.join(unknown)}; choose from: {', '.join(REGISTRY)}")
    return list(dict.fromkeys(names))


def check_available(name: str) -> str | None:
    """None when the controller can be built with the paper preset, else why not."""
    from khepera_rhc.controllers import REGISTRY, make_controller
    from khepera_rhc.params import load_config

    config = load_config(PRESET, None, known_controllers=REGISTRY)
    try:
        make_controller(name, config.robot, config.controllers.get(name, {}))
    except UsageError as exc:
        return str(exc)
    except Exception as exc:  # noqa: BLE001 - a module being written may fail in any way on import
        return f"controller {name!r} cannot be built: {type(exc).__name__}: {exc}"
    return None


def simulate_case(controller: str, trajectory: str, experiment: int, log_path: Path) -> RunResult:
    from khepera_rhc.run import RunOptions, execute, prepare

    result = RunResult(controller, trajectory, experiment, "failed", log=log_path)
    tick = time.perf_counter()
    try:
        prepared = prepare(
            RunOptions(trajectory=trajectory, controller=controller, robot=PRESET, experiment=experiment, log=log_path)
        )
        summary = execute(prepared)
    except RunFailed as exc:
        result.reason = str(exc)
        from khepera_rhc.plots import summary_beside

        result.summary = summary_beside(log_path) or {}
    except (KeyboardInterrupt, UsageError):
        raise
    except Exception as exc:  # noqa: BLE001 - a competitor's bug must not stop the comparison
        result.reason = f"{type(exc).__name__}: {exc}"
    else:
        result.status = "completed"
        result.summary = summary.as_dict()
        result.metrics = dict(summary.metrics)
        result.max_abs_cmd = summary.max_abs_cmd
        result.violations = summary.violations
    result.wall_s = time.perf_counter() - tick
    return result


def run_all(
    controllers: list[str],
    log_dir: Path,
    plots_dir: Path | None,
    on_start: Callable[[str], None] | None = None,
    on_done: Callable[[RunResult], None] | None = None,
) -> list[RunResult]:
    results: list[RunResult] = []
    unavailable = {name: check_available(name) for name in controllers}
    for controller in controllers:
        for trajectory in TRAJECTORIES:
            for experiment in EXPERIMENTS:
                stem = f"{trajectory}-exp{experiment}-{controller}"
                if on_start:
                    on_start(f"{trajectory} · exp {experiment} · {controller}")
                if unavailable[controller]:
                    result = RunResult(
                        controller, trajectory, experiment, "not-available", reason=unavailable[controller]
                    )
                else:
                    result = simulate_case(controller, trajectory, experiment, log_dir / f"{stem}.csv")
                    if plots_dir is not None and result.status == "completed":
                        from khepera_rhc.plots import draw_log

                        result.plot = draw_log(result.log, plots_dir / f"{stem}.png")
                results.append(result)
                if on_done:
                    on_done(result)
    return results


# -------------------------------------------------------------------------------------------- claims


@dataclass
class Claim:
    text: str
    verdict: str  # holds | does not hold | not evaluated
    detail: str
    paper: str  # the same check on the paper's own tables

    def line(self) -> str:
        return f"{self.verdict.upper()}: {self.text} — {self.detail} (paper's tables: {self.paper})"


def _fmt(x: float) -> str:
    return f"{x:.3f}" if abs(x) < 1000 else f"{x:.0f}"


def _missing(results: Mapping[Case, Any], cases: Iterable[Case]) -> list[str]:
    """The cases without a result, a controller missing all of its cases named once."""
    cases = list(cases)
    gone = [case for case in cases if case not in results]
    out = []
    for c in dict.fromkeys(case[0] for case in gone):
        mine = [case for case in gone if case[0] == c]
        if len(mine) == sum(case[0] == c for case in cases):
            out.append(c)
        else:
            out += [f"{c} {t} exp{e}" for _, t, e in mine]
    return out


def _beats(
    results: Mapping[Case, Mapping[str, float]], winner: str, losers: Iterable[str], experiments: Iterable[int]
) -> tuple[str, str]:
    """(verdict, detail): does `winner` have strictly smaller indices than each loser, case by case?"""
    losers = list(losers)
    cases = [(c, t, e) for c in [winner, *losers] for t in TRAJECTORIES for e in experiments]
    missing = _missing(results, cases)
    if missing:
        return "not evaluated", "no completed run for " + ", ".join(missing)
    won, total, lost = 0, 0, []
    for loser in losers:
        for t in TRAJECTORIES:
            for e in experiments:
                for i in INDICES:
                    ours, theirs = results[(winner, t, e)][i], results[(loser, t, e)][i]
                    total += 1
                    if ours < theirs:
                        won += 1
                    else:
                        lost.append(f"lost {t} exp{e} {i}: {winner} {_fmt(ours)} vs {loser} {_fmt(theirs)}")
    detail = "; ".join([f"{won}/{total} index comparisons won", *lost])
    return ("holds" if not lost else "does not hold"), detail


def claim_limit(runs: Mapping[Case, RunResult] | None, limit: int | None = None) -> tuple[str, str]:
    limit = robot_preset(PRESET).max_speed if limit is None else limit
    if runs is None:
        return "not evaluated", "no wheel data in the tables"
    cases = [("rhc", t, e) for t in TRAJECTORIES for e in EXPERIMENTS]
    missing = _missing(runs, cases)
    if missing:
        return "not evaluated", "no completed run for " + ", ".join(missing)
    parts, ok = [], True
    for case in cases:
        r = runs[case]
        ok &= r.violations == 0 and r.max_abs_cmd is not None and r.max_abs_cmd <= limit
        parts.append(f"{case[1]} exp{case[2]}: violations {r.violations}, max |cmd| {r.max_abs_cmd}")
    return ("holds" if ok else "does not hold"), "; ".join([f"limit {limit}", *parts])


def claim_full_speed(runs: Mapping[Case, RunResult] | None, limit: int | None = None) -> tuple[str, str]:
    limit = robot_preset(PRESET).max_speed if limit is None else limit
    if runs is None:
        return "not evaluated", "no wheel data in the tables"
    cases = [("rhc", t, e) for t in TRAJECTORIES for e in EXPERIMENTS]
    missing = _missing(runs, cases)
    if missing:
        return "not evaluated", "no completed run for " + ", ".join(missing)
    reached = {c: runs[c].max_abs_cmd for c in cases}
    ok = all(v is not None and v >= limit - 1 for v in reached.values())
    detail = "; ".join(f"{c[1]} exp{c[2]}: max |cmd| {v}" for c, v in reached.items())
    return ("holds" if ok else "does not hold"), f"limit {limit}; {detail}"


def claim_identical(results: Mapping[Case, Mapping[str, float]]) -> tuple[str, str]:
    cases = [("rhc", t, e) for t in TRAJECTORIES for e in EXPERIMENTS]
    missing = _missing(results, cases)
    if missing:
        return "not evaluated", "no completed run for " + ", ".join(missing)
    worst = 0.0
    for t in TRAJECTORIES:
        for i in INDICES:
            a, b = results[("rhc", t, 1)][i], results[("rhc", t, 2)][i]
            worst = max(worst, abs(a - b) / max(abs(a), abs(b), 1e-12))
    detail = f"largest relative difference between the experiments {worst:.1e}"
    return ("holds" if worst <= 1e-9 else "does not hold"), detail


def claim_degrade(results: Mapping[Case, Mapping[str, float]], available: Iterable[str]) -> tuple[str, str]:
    controllers = [c for c in DEGRADING if c in set(available)]
    if len(controllers) < len(DEGRADING):
        absent = [c for c in DEGRADING if c not in controllers]
        return "not evaluated", "not run: " + ", ".join(absent)
    cases = [(c, t, e) for c in controllers for t in TRAJECTORIES for e in EXPERIMENTS]
    missing = _missing(results, cases)
    if missing:
        return "not evaluated", "no completed run for " + ", ".join(missing)
    parts, ok = [], True
    for c in controllers:
        ratios = [results[(c, t, 2)][i] / results[(c, t, 1)][i] for t in TRAJECTORIES for i in INDICES]
        degrades = min(ratios) >= DEGRADE_FACTOR
        ok &= degrades
        parts.append(
            f"{c} Exp2/Exp1 {min(ratios):.2f}x to {max(ratios):.2f}x" + ("" if degrades else " (not degraded)")
        )
    criterion = f"degraded = every index at least {DEGRADE_FACTOR}x its Experiment 1 value on both trajectories"
    return ("holds" if ok else "does not hold"), "; ".join([criterion, *parts])


def claim_blazic(results: Mapping[Case, Mapping[str, float]]) -> tuple[str, str]:
    cases = [(c, t, 2) for c in ("rhc", "blazic") for t in TRAJECTORIES]
    missing = _missing(results, cases)
    if missing:
        return "not evaluated", "no completed run for " + ", ".join(missing)
    better = [
        f"{t} {i} rhc {_fmt(results[('rhc', t, 2)][i])} vs blazic {_fmt(results[('blazic', t, 2)][i])}"
        for t in TRAJECTORIES
        for i in INDICES
        if results[("blazic", t, 2)][i] < results[("rhc", t, 2)][i]
    ]
    if not better:
        return "does not hold", "rhc is better on every index"
    return "holds", f"blazic better on {len(better)}/{2 * len(INDICES)}: " + "; ".join(better)


def evaluate_claims(runs: Mapping[Case, RunResult], controllers: list[str]) -> list[Claim]:
    ours = {case: r.metrics for case, r in runs.items() if r.status == "completed" and r.metrics}
    completed = {case: r for case, r in runs.items() if r.status == "completed"}
    paper = paper_results()
    limit = next(
        (int(r.summary["robot"]["max_speed"]) for r in completed.values() if r.summary.get("robot")),
        robot_preset(PRESET).max_speed,
    )
    others_exp2 = [c for c in PAPER_ORDER if c not in ("rhc", "blazic")]
    claims = []

    def add(text: str, ours_check: tuple[str, str], paper_check: tuple[str, str]) -> None:
        verdict, detail = paper_check
        if verdict == "not evaluated":
            paper_text = f"n/a, {detail}"
        else:  # the criterion is the same as ours: leave it out
            paper_text = f"{verdict} ({'; '.join(d for d in detail.split('; ') if not d.startswith('degraded ='))})"
        claims.append(Claim(text, ours_check[0], ours_check[1], paper_text))

    add(
        "rhc respects the wheel limit at every step (violations 0, max |cmd| <= limit)",
        claim_limit(completed, limit),
        claim_limit(None),
    )
    add(
        "rhc uses the full speed the limit allows (max |cmd| reaches the limit)",
        claim_full_speed(completed, limit),
        claim_full_speed(None),
    )
    add(
        "rhc beats rhc-offline (the [31] analogue) on every index",
        _beats(ours, "rhc", ["rhc-offline"], EXPERIMENTS),
        _beats(paper, "rhc", ["rhc-offline"], EXPERIMENTS),
    )
    exp2_ours = _beats(ours, "rhc", [c for c in others_exp2 if c in controllers], (2,))
    if any(c not in controllers for c in others_exp2):
        exp2_ours = ("not evaluated", "not run: " + ", ".join(c for c in others_exp2 if c not in controllers))
    add(
        "in Experiment 2 rhc beats every controller but blazic on every index",
        exp2_ours,
        _beats(paper, "rhc", others_exp2, (2,)),
    )
    add(
        "the predictive and derivative-based competitors (kuhne-mpc, klancar-mpc, fl-pd) degrade in Experiment 2",
        claim_degrade(ours, controllers),
        claim_degrade(paper, DEGRADING),
    )
    add(
        "rhc gives identical results in both experiments (it uses only r(k))",
        claim_identical(ours),
        claim_identical(paper),
    )
    add("(for information) in Experiment 2 blazic beats rhc on some index", claim_blazic(ours), claim_blazic(paper))
    return claims


# ------------------------------------------------------------------------------------------- tables


def _label(controller: str) -> str:
    tag = PAPER_TAG.get(controller)
    return f"{controller} {tag}" if tag else controller


def table_rows(table: str, runs: Mapping[Case, RunResult], controllers: list[str]) -> list[dict[str, Any]]:
    """One row per controller: ours and the paper's figures side by side, plus the wheel data."""
    spec = PAPER_TABLES[table]
    ours_all = {case: r.metrics for case, r in runs.items() if r.status == "completed" and r.metrics}
    rows = []
    for c in controllers:
        paper = spec["rows"].get(c)
        if table == "V":
            ours = average(ours_all, c)
            cases = [runs.get((c, t, e)) for t in TRAJECTORIES for e in EXPERIMENTS]
        else:
            run = runs.get((c, spec["trajectory"], spec["experiment"]))
            ours = run.metrics if run and run.status == "completed" else None
            cases = [run]
        done = [r for r in cases if r is not None and r.status == "completed"]
        bad = [r for r in cases if r is not None and r.status != "completed"]
        rows.append(
            {
                "controller": c,
                "label": _label(c),
                "ours": ours,
                "paper": dict(zip(INDICES, paper)) if paper else None,
                "max_abs_cmd": max((r.max_abs_cmd for r in done), default=None) if done else None,
                "violations": sum(r.violations for r in done) if done else None,
                "status": bad[0].status if bad else "completed",
            }
        )
    return rows


def _table_title(table: str) -> str:
    spec = PAPER_TABLES[table]
    if table == "V":
        return "Table V — average of Tables I-IV"
    return f"Table {table} — {spec['trajectory']}, Experiment {spec['experiment']}"


def _cell(values: Mapping[str, float] | None, index: str) -> str:
    return "—" if values is None else _fmt(values[index])


def _status_note(row: Mapping[str, Any]) -> str:
    if row["status"] == "completed":
        return ""
    return "n/a" if row["status"] == "not-available" else "failed"


def rich_table(table: str, rows: list[dict[str, Any]]):
    from rich.table import Table

    out = Table(title=_table_title(table), title_justify="left", header_style="bold")
    out.add_column("controller", no_wrap=True)
    for i in INDICES:
        out.add_column(f"{i}\nours", justify="right")
        out.add_column(f"{i}\npaper", justify="right", style="dim")
    out.add_column("max\n|cmd|", justify="right")
    out.add_column("viol.", justify="right")
    notes = any(_status_note(row) for row in rows)
    if notes:
        out.add_column("", no_wrap=True)
    for row in rows:
        cells = [row["label"]]
        for i in INDICES:
            cells += [_cell(row["ours"], i), _cell(row["paper"], i)]
        cells += [
            "—" if row["max_abs_cmd"] is None else str(row["max_abs_cmd"]),
            "—" if row["violations"] is None else str(row["violations"]),
        ]
        out.add_row(*cells, *([_status_note(row)] if notes else []))
    return out


def markdown_table(table: str, rows: list[dict[str, Any]]) -> str:
    header = (
        ["controller"]
        + [f"{i} {w}" for i in INDICES for w in ("ours", "paper")]
        + ["max \\|cmd\\|", "violations", "note"]
    )
    lines = [
        f"### {_table_title(table)}",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(header) - 2) + ["---"]) + "|",
    ]
    for row in rows:
        cells = [f"`{row['controller']}` {PAPER_TAG.get(row['controller'], '')}".strip()]
        for i in INDICES:
            cells += [_cell(row["ours"], i), _cell(row["paper"], i)]
        cells += [
            "—" if row["max_abs_cmd"] is None else str(row["max_abs_cmd"]),
            "—" if row["violations"] is None else str(row["violations"]),
            _status_note(row),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_report(
    runs: Mapping[Case, RunResult],
    controllers: list[str],
    claims: list[Claim],
    problems: list[RunResult],
    elapsed: float,
    plots_dir: Path | None,
) -> str:
    robot = robot_preset(PRESET)
    parts = [
        "# khepera-rhc compare: simulation against the paper's Tables I-V",
        "",
        f"Simulated with the `{PRESET}` preset (R = {robot.wheel_radius:g} m, D = {robot.wheel_distance:g} m, "
        f"Ts = {robot.sample_time:g} s, limit {robot.max_speed} speed units) "
        "on the ideal kinematic robot; the paper's figures are from the real Khepera IV. "
        f"{len(runs)} runs in {elapsed:.1f} s.",
        "",
    ]
    for table in (*CASE_TABLES, "V"):
        parts += [markdown_table(table, table_rows(table, runs, controllers)), ""]
    parts += ["## The paper's claims in simulation", ""]
    parts += [f"- **{c.verdict}**: {c.text}. {c.detail}. Paper's tables: {c.paper}." for c in claims]
    if problems:
        parts += ["", "## Runs not completed", ""]
        parts += [f"- `{r.controller}` {r.trajectory} exp{r.experiment}: {r.status}: {r.reason}" for r in problems]
    if plots_dir is not None:
        parts += [
            "",
            f"Figures: `{plots_dir}/<trajectory>-exp<experiment>-<controller>.png`; logs: `{plots_dir}/logs/`.",
        ]
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------------------------- main


def _console(stderr: bool = False):
    from rich.console import Console

    console = Console(stderr=stderr)
    if not console.is_terminal and not stderr:
        console = Console(width=140)  # a file or a pipe: wide enough for the tables, no colour codes
    return console


def run_compare(
    json_path: Path | None, markdown_path: Path | None, plots_dir: Path | None, controllers: str | None
) -> list[dict[str, Any]]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    names = parse_controllers(controllers)
    out = _console()
    err = _console(stderr=True)
    for path in (json_path, markdown_path):  # fail before the runs, not after
        if path is not None:
            _check_writable(Path(path))
    if plots_dir is not None:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            from khepera_rhc.plots import MATPLOTLIB_MISSING

            raise UsageError(MATPLOTLIB_MISSING) from None
    total = len(names) * len(TRAJECTORIES) * len(EXPERIMENTS)
    tick = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="khepera-compare-") as tmp:
        log_dir = Path(plots_dir) / "logs" if plots_dir is not None else Path(tmp)
        with Progress(
            TextColumn("[bold]compare"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.description}"),
            TimeElapsedColumn(),
            console=err,
        ) as progress:
            task = progress.add_task("", total=total)

            def done(result: RunResult) -> None:
                progress.advance(task)
                if result.status == "failed":
                    progress.console.print(
                        f"[red]failed[/]: {result.controller} {result.trajectory} "
                        f"exp{result.experiment}: {result.reason}",
                        markup=True,
                        highlight=False,
                    )

            results = run_all(
                names,
                log_dir,
                Path(plots_dir) if plots_dir is not None else None,
                on_start=lambda d: progress.update(task, description=d),
                on_done=done,
            )
            progress.update(task, description="done")
    elapsed = time.perf_counter() - tick
    runs = {r.case: r for r in results}
    claims = evaluate_claims(runs, names)
    problems = [r for r in results if r.status != "completed"]

    for table in (*CASE_TABLES, "V"):
        out.print(rich_table(table, table_rows(table, runs, names)))
        out.print()
    out.print("[bold]The paper's claims in simulation[/]")
    for c in claims:
        colour = {"holds": "green", "does not hold": "red"}.get(c.verdict, "yellow")
        out.print(f"[bold {colour}]{c.verdict}[/]: {c.text}", highlight=False)
        for part in c.detail.split("; ") if len(c.detail) > 100 else [c.detail]:
            out.print(f"    {part}", highlight=False)
        out.print(f"    [dim]the same check on the paper's tables: {c.paper}[/]", highlight=False)
    seen = set()
    for r in problems:
        key = (r.controller, r.status, r.reason) if r.status == "not-available" else r.case
        if key in seen:
            continue
        seen.add(key)
        where = "" if r.status == "not-available" else f" {r.trajectory} exp{r.experiment}"
        out.print(f"[yellow]{r.status}[/]: {r.controller}{where}: {r.reason}", highlight=False)
    completed = len(results) - len(problems)
    out.print(
        f"{completed}/{len(results)} runs completed in {elapsed:.1f} s"
        + (f"; figures and logs in {plots_dir}" if plots_dir is not None else ""),
        highlight=False,
    )

    records = [r.as_json(keep_log=plots_dir is not None) for r in results]
    if json_path is not None:
        _write(Path(json_path), json.dumps(records, indent=2, default=_json_default) + "\n")
    if markdown_path is not None:
        _write(
            Path(markdown_path),
            markdown_report(runs, names, claims, problems, elapsed, Path(plots_dir) if plots_dir is not None else None),
        )
    return records


def _json_default(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


def _check_writable(path: Path) -> None:
    if path.is_dir():
        raise UsageError(f"{path} is a directory; give a file path")
    if not path.parent.exists() and path.parent != Path(""):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"cannot create {path.parent}: {exc.strerror or exc}") from None


def _write(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None
