"""The comparison's output: the tables (ours beside the paper's) for the terminal and as Markdown."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any  # Any: table rows as JSON-like data

from khepera_rhc.experiments.claims import Claim, fmt
from khepera_rhc.experiments.paper import (
    CASE_TABLES,
    EXPERIMENTS,
    INDICES,
    PAPER_TABLES,
    PAPER_TAG,
    PRESET,
    TRAJECTORIES,
    Case,
    average,
)
from khepera_rhc.experiments.runner import RunResult
from khepera_rhc.params import robot_preset

if TYPE_CHECKING:
    from rich.console import Console
    from rich.table import Table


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
                "max_abs_cmd": max((r.max_abs_cmd or 0 for r in done), default=None) if done else None,
                "violations": sum(r.violations or 0 for r in done) if done else None,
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
    return "—" if values is None else fmt(values[index])


def _status_note(row: Mapping[str, Any]) -> str:
    if row["status"] == "completed":
        return ""
    return "n/a" if row["status"] == "not-available" else "failed"


def rich_table(table: str, rows: list[dict[str, Any]]) -> Table:
    from rich.table import Table

    out = Table(title=_table_title(table), title_justify="left", header_style="bold")
    out.add_column("controller", no_wrap=True)
    for i in INDICES:
        out.add_column(f"{i}\nours", justify="right")
        out.add_column(f"{i}\npaper", justify="right", style="dim")
    out.add_column("max\n|cmd|", justify="right")
    out.add_column("asked\n>limit", justify="right")  # steps whose demand exceeded the limit (then clamped)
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
        + ["max \\|cmd\\|", "steps asked beyond the limit", "note"]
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
    config: Path | None = None,
) -> str:
    robot = robot_preset(PRESET)
    parts = [
        "# khepera-rhc compare: simulation against the paper's Tables I-V",
        "",
        f"Simulated with the `{PRESET}` preset (R = {robot.wheel_radius:g} m, D = {robot.wheel_distance:g} m, "
        f"Ts = {robot.sample_time:g} s, limit {robot.max_speed} speed units) "
        "on the ideal kinematic robot; the paper's figures are from the real Khepera IV. "
        + (f"Controller settings from `{config}`. " if config is not None else "")
        + f'{len(runs)} runs in {elapsed:.1f} s{_load()}. "max |cmd|" is the largest wheel command sent; '
        '"steps asked beyond the limit" counts the steps whose law asked a wheel for more than the limit '
        "(the command sent was clamped to it), not commands beyond it.",
        "",
        "This file is written whole by `khepera-rhc compare --markdown FILE`: edits are lost when it is run again.",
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


def _load() -> str:
    """The machine's load while the runs took their time, when it can be read: the time means little
    without it."""
    import os

    try:
        load = os.getloadavg()[0]
    except OSError:
        return ""
    return f" (load average {load:.1f} on {os.cpu_count()} cores)"


def console(stderr: bool = False) -> Console:
    from rich.console import Console

    console = Console(stderr=stderr)
    if not console.is_terminal and not stderr:
        console = Console(width=140)  # a file or a pipe: wide enough for the tables, no colour codes
    return console


def json_default(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)
