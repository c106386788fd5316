"""`khepera-rhc report LOG.csv [--plot PATH.png]`: the indices and the figure of any logged run.

Light on purpose: csv, numpy and the run log; no controller, no cvxpy. matplotlib only with --plot, the
Foxglove SDK only with --mcap.
"""

from __future__ import annotations

import csv
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any  # Any: the report and the summary beside the log as JSON-like data

import numpy as np
import numpy.typing as npt

from khepera_rhc.errors import UsageError
from khepera_rhc.metrics import percentiles, referenced_steps, run_indices
from khepera_rhc.plots import DEFAULT_LIMIT, PLOT_COLUMNS, speed_limit, summary_beside, to_columns
from khepera_rhc.results import StepStatus

NEEDED = ("t", "error")  # what the indices need; the figure needs PLOT_COLUMNS
OPTIONAL = (
    "cmd_left",
    "cmd_right",
    "demand_left",
    "demand_right",
    "clamped",
    "solve_ms",
    "period_ms",
    "t_sample",
    "delay_ms",
)


@dataclass
class LoggedRun:
    path: Path
    rows: list[dict[str, str]]
    columns: dict[str, np.ndarray]  # numeric columns present in the log
    statuses: Counter[str]
    summary: dict[str, Any] | None
    notes: list[str]


def load_run(path: Path, needed: tuple[str, ...] = NEEDED) -> LoggedRun:
    """Read and check a run log; UsageError with one line for whatever makes it unusable.

    Whatever the loop can leave is read: a run cut off mid-row (the partial last line is left out), a
    run that ended before its first step (no rows), `invalid` rows with empty or non-finite fields
    (left out of the indices). A log that cannot be one run (t or k going backwards: two logs joined)
    is refused."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            text = f.read()
    except FileNotFoundError:
        raise UsageError(f"run log {path} does not exist") from None
    except IsADirectoryError:
        raise UsageError(f"run log {path} is a directory, not a CSV file") from None
    except OSError as exc:
        raise UsageError(f"cannot read the run log {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise UsageError(f"run log {path} is not a readable CSV file: {exc}") from None
    notes = []
    lines = text.splitlines(keepends=True)
    if len(lines) > 1 and not lines[-1].endswith(("\n", "\r")):  # a run cut off mid-write
        lines = lines[:-1]
        notes.append("the last row was incomplete and is left out")
    try:
        reader = csv.DictReader(lines)
        header = reader.fieldnames
        rows = list(reader)
    except csv.Error as exc:
        raise UsageError(f"run log {path} is not a readable CSV file: {exc}") from None
    if not header:
        raise UsageError(f"run log {path} is empty: no header line")
    missing = [c for c in needed if c not in header]
    if missing:
        raise UsageError(
            f"run log {path} lacks the column(s) {', '.join(missing)} (header: {','.join(h or '' for h in header)})"
        )
    ragged = next((i for i, r in enumerate(rows) if _ragged(r)), None)
    if ragged is not None:
        raise UsageError(f"run log {path}: row {ragged + 1} does not have as many fields as the header")
    names = [c for c in (*needed, *PLOT_COLUMNS, *OPTIONAL, "k") if c in header]
    try:
        columns = to_columns(rows, dict.fromkeys(names))
    except ValueError as exc:
        raise UsageError(f"run log {path}: {exc}") from None
    held = ~_tracked(rows)  # no-reference rows: a robot held for want of a streamed point
    # Rows the loop writes without a usable error: a step that blew up, a robot held stopped.
    invalid = np.array([r.get("status") == StepStatus.invalid for r in rows], dtype=bool) | held
    for c in ("t", "k"):
        if c not in columns:
            continue
        values = columns[c]
        if not np.all(np.isfinite(values)):
            bad = int(np.argmin(np.isfinite(values)))
            raise UsageError(f"run log {path}: row {bad + 1}: column {c} is empty or not finite")
        back = np.nonzero(np.diff(values) <= 0)[0]
        if back.size:
            i = int(back[0]) + 1
            raise UsageError(
                f"run log {path}: row {i + 1}: {c} = {values[i]:g} after {values[i - 1]:g} does not increase "
                "(several runs in one file?); a run log is one run"
            )
    error = columns["error"]
    with np.errstate(invalid="ignore"):
        bad_error = ~(np.isfinite(error) & (error >= 0))
    unusable = np.nonzero(bad_error & ~invalid)[0]
    if unusable.size:
        i = int(unusable[0])
        raise UsageError(f"run log {path}: row {i + 1}: column error is empty, negative or not finite")
    blown = int(np.sum(bad_error & ~held))
    if blown:
        notes.append(f"{blown} invalid row(s) without a finite error are left out of the indices")
    if rows and held.all():
        notes.append("no step had a streamed reference point: the indices are zero")
    elif held.any():
        notes.append(f"{int(np.sum(held))} steps held for want of a streamed reference are left out of the indices")
    statuses = Counter(r.get("status") or "?" for r in rows) if "status" in header else Counter()
    return LoggedRun(path, rows, columns, statuses, summary_beside(path), notes)


def _tracked(rows: list[dict[str, str]]) -> npt.NDArray[np.bool_]:
    """Rows with a reference: a robot held for want of a streamed point (no-reference) tracks nothing,
    and the indices leave it out, as the run's summary does."""
    return referenced_steps(r.get("status") for r in rows)


def _ragged(row: dict[str | None, str | list[str] | None]) -> bool:
    return None in row or any(v is None for v in row.values())


def describe(run: LoggedRun) -> dict[str, Any]:
    """Everything the report prints, as data (used by tests and scripts)."""
    cols = run.columns
    t = cols["t"]
    limit = speed_limit(run.summary)
    out: dict[str, Any] = {
        "log": str(run.path),
        "steps": len(t),
        "t_start": float(t[0]) if len(t) else None,
        "t_end": float(t[-1]) if len(t) else None,
        "metrics": _indices(run),
        "limit": limit,
        "statuses": dict(run.statuses),
        "fallbacks": run.statuses.get("fallback", 0),
        "notes": list(run.notes),
    }
    if "cmd_left" in cols and "cmd_right" in cols:
        cmds = np.concatenate([cols["cmd_left"], cols["cmd_right"]])
        cmds = cmds[np.isfinite(cmds)]
        out["max_abs_cmd"] = int(np.max(np.abs(cmds))) if cmds.size else None
    if "demand_left" in cols and "demand_right" in cols:
        demand = np.column_stack([cols["demand_left"], cols["demand_right"]])
        over = np.any(np.isfinite(demand) & (np.abs(demand) > limit + 0.5), axis=1)  # as the loop counts
        out["violations"] = int(np.sum(over))
    if "clamped" in cols:
        out["clamped"] = int(np.nansum(cols["clamped"]))
    for name in ("period_ms", "solve_ms"):
        if name in cols:
            p50, p99, pmax = percentiles([v for v in cols[name] if np.isfinite(v)], 50, 99, 100)
            if p50 is not None:
                out[name] = {"p50": p50, "p99": p99, "max": pmax}
    for name in ("delay_ms",):
        if name in cols:
            p50, p99 = percentiles([v for v in cols[name] if np.isfinite(v)], 50, 99)
            if p50 is not None:
                out["delay"] = {"p50": p50, "p99": p99}
    truth, _, problem = _truth(run)
    if truth is not None:
        out["true_metrics"] = truth
    if problem:
        out["notes"].append(problem)
    if run.summary:
        s = run.summary
        out["run"] = {k: s.get(k) for k in ("trajectory", "controller", "experiment", "mode", "exit", "error")}
        out["deadline_misses"] = s.get("deadline_misses")
    return out


def _indices(run: LoggedRun) -> dict[str, float]:
    """By the run's one rule (metrics.run_indices), as the loop's summary; invalid rows (a step that
    blew up) are left out."""
    cols = run.columns
    return run_indices(cols["t"], cols["error"], cols.get("t_sample"), _tracked(run.rows))


def _truth(run: LoggedRun) -> tuple[dict[str, Any] | None, np.ndarray | None, str | None]:
    """true_metrics and the true path when the mock's log is beside the run; else why not (or None)."""
    from khepera_rhc.truth import mock_log_beside, read_mock_log, true_metrics, true_path

    mock_log = mock_log_beside(run.path)
    if not mock_log.exists():
        return None, None, None
    try:
        return true_metrics(run.path, mock_log), true_path(read_mock_log(mock_log)), None
    except (OSError, ValueError) as exc:
        return None, None, f"the mock's log beside the run is not usable: {exc}"


def format_report(info: dict[str, Any]) -> str:
    m = info["metrics"]
    lines = [f"log: {info['log']}"]
    run = info.get("run")
    if run:
        what = [str(run.get("trajectory")), str(run.get("controller"))]
        if run.get("experiment") is not None:
            what.append(f"experiment {run['experiment']}")
        if run.get("mode"):
            what.append(str(run["mode"]))
        exit_ = f"exit {run.get('exit')}" + (f" ({run['error']})" if run.get("error") else "")
        lines.append(f"run: {' · '.join(what)} · {exit_}")
    else:
        lines.append(f"run: no summary beside the log (limit assumed {DEFAULT_LIMIT} speed units)")
    if not info["steps"]:
        lines.append("steps: 0 (the run ended before its first step)")
        lines.extend(f"note: {n}" for n in info.get("notes", []))
        return "\n".join(lines)
    lines.append(f"steps: {info['steps']} (t {info['t_start']:.2f} to {info['t_end']:.2f} s)")
    lines.append(f"IAE {m['IAE']:.3f}  ISE {m['ISE']:.3f}  ITAE {m['ITAE']:.3f}  ITSE {m['ITSE']:.3f}")
    truth = info.get("true_metrics")
    if truth:
        lines.append(
            f"true pose (mock): IAE {truth['IAE']:.3f}  ISE {truth['ISE']:.3f}  ITAE {truth['ITAE']:.3f}  "
            f"ITSE {truth['ITSE']:.3f}; final odometry error {truth['final_odometry_error_m'] * 1000:.1f} mm"
        )
    wheels = []
    if info.get("max_abs_cmd") is not None:
        wheels.append(f"max |cmd| {info['max_abs_cmd']} of limit {info['limit']} speed units")
    if "violations" in info:
        wheels.append(f"steps requested beyond the limit {info['violations']}")
    if "clamped" in info:
        wheels.append(f"clamped steps {info['clamped']}")
    if wheels:
        lines.append("wheels: " + ", ".join(wheels))
    if info["statuses"]:
        counts = ", ".join(f"{k} {v}" for k, v in sorted(info["statuses"].items(), key=lambda kv: -kv[1]))
        lines.append(f"statuses: {counts}; fallbacks {info['fallbacks']}")
    timing = []
    if "period_ms" in info:
        p = info["period_ms"]
        timing.append(f"period p50 {p['p50']:.1f} ms, p99 {p['p99']:.1f} ms, max {p['max']:.1f} ms")
    if "solve_ms" in info:
        p = info["solve_ms"]
        timing.append(f"solve p50 {p['p50']:.2f} ms, p99 {p['p99']:.2f} ms")
    if "delay" in info:
        timing.append(f"sense-to-actuate delay p50 {info['delay']['p50']:.1f} ms, p99 {info['delay']['p99']:.1f} ms")
    if info.get("deadline_misses") is not None:
        timing.append(f"deadline misses {info['deadline_misses']}")
    if timing:
        lines.append("timing: " + "; ".join(timing))
    lines.extend(f"note: {n}" for n in info.get("notes", []))
    return "\n".join(lines)


def report_files(log: Path, plot: Path | None = None) -> list[tuple[str, Path]]:
    """What `report` reads (the log, its summary, the mock's log beside it) and draws (--plot): an MCAP
    written from them may be none of them."""
    from khepera_rhc.runlog import summary_path_of
    from khepera_rhc.truth import mock_log_beside

    files = [("the run log", Path(log)), ("its summary", summary_path_of(log)), ("its mock log", mock_log_beside(log))]
    return files + ([("the --plot figure", Path(plot))] if plot is not None else [])


def run_report(log: Path, plot: Path | None, mcap: Path | None = None, overwrite: bool = False) -> dict[str, Any]:
    from khepera_rhc.ros2.bag import is_bag  # light: rosbags only when it is one

    if is_bag(Path(log)):
        if plot is not None or mcap is not None:
            raise UsageError(f"{log} is a ROS 2 bag: report prints its indices; --plot and --mcap take a run's CSV")
        return report_bag(Path(log))
    if mcap is not None:
        from khepera_rhc.observers.recording import check_mcap_path

        # Refused before anything is printed or written: an existing file, or one the report reads.
        check_mcap_path(Path(mcap), overwrite, report_files(log, plot))
    if plot is not None:
        for own in (Path(log), Path(log).with_suffix(".json")):
            if Path(plot).resolve() == own.resolve():
                raise UsageError(f"--plot {plot} would overwrite {own}; give a .png path of its own")
    run = load_run(Path(log), NEEDED + (PLOT_COLUMNS if plot is not None else ()))
    info = describe(run)
    print(format_report(info))
    if plot is not None:
        from khepera_rhc.plots import draw_run

        draw_run({**run.columns, "referenced": _tracked(run.rows)}, Path(plot), run.summary, true_path=_truth(run)[1])
        info["plot"] = str(plot)
        print(f"figure: {plot}")
    if mcap is not None:
        steps = convert_log(Path(log), Path(mcap), overwrite)
        info["mcap"] = str(mcap)
        print(f"mcap: {mcap} ({steps} steps on the Foxglove channels)")
    return info


def report_bag(path: Path) -> dict[str, Any]:
    """`report DIR` of a ROS 2 bag (--rosbag): each robot's indices, as its CSV's."""
    from khepera_rhc.ros2.bag import read_bag

    described = {}
    for name, recorded in sorted(read_bag(path).items()):
        statuses = recorded["statuses"]
        run = LoggedRun(
            Path(path),
            [{"status": s} for s in statuses],
            recorded["columns"],
            Counter(statuses),
            recorded["summary"],
            [],
        )
        info = describe(run)
        info["log"] = f"{path} (ROS 2 bag, /{name})"
        info["messages"] = recorded["counts"]
        print(format_report(info))
        described[name] = info
    return {"robots": described}


def convert_log(log: Path, out: Path, overwrite: bool = False, name: str | None = None) -> int:
    """`report LOG.csv --mcap OUT.mcap`: a finished run to the live channels; returns the steps written."""
    from khepera_rhc.observers import DEFAULT_NAME, RunInfo
    from khepera_rhc.observers.recording import Sink, check_mcap_path, log_times_ns, record_rows, rows_from_log
    from khepera_rhc.params import DEFAULT_ROBOT

    check_mcap_path(out, overwrite, report_files(log))
    run = load_run(Path(log), ("t", "error", "x", "y", "theta", "x_ref", "y_ref"))
    try:
        rows = rows_from_log(run.rows)
    except UsageError as exc:
        raise UsageError(f"run log {log}: {exc}") from None
    summary = run.summary or {}
    reference = np.column_stack([run.columns["x_ref"], run.columns["y_ref"]])
    reference = reference[np.all(np.isfinite(reference), axis=1)]
    info = RunInfo(
        name=name or str(summary.get("name") or DEFAULT_NAME),
        trajectory=str(summary.get("trajectory", Path(log).stem)),
        controller=str(summary.get("controller", "?")),
        sample_time=float((summary.get("robot") or {}).get("sample_time", DEFAULT_ROBOT.sample_time)),
        max_speed=int((summary.get("robot") or {}).get("max_speed", DEFAULT_ROBOT.max_speed)),
        total_steps=len(rows),
        reference_path=reference,  # a finished run's whole reference is known: sent once, as live
    )
    with Sink(out, None, overwrite, report_files(log)) as sink:
        return record_rows(sink, info.name, rows, log_times_ns(rows, run.summary, log), info, run.summary)
