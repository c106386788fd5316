"""The paper's claims, checked on our runs and, by the same criterion, on the paper's own tables."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any  # Any: results of any controller's run, read by key

from khepera_rhc.experiments.paper import EXPERIMENTS, INDICES, PAPER_ORDER, PRESET, TRAJECTORIES, Case, paper_results
from khepera_rhc.experiments.runner import RunResult
from khepera_rhc.params import robot_preset

# "Degrades" in Experiment 2: every index at least this factor worse than in Experiment 1, on both
# trajectories (the paper's own degradations are 2.5x and more).
DEGRADE_FACTOR = 1.05
DEGRADING = ("kuhne-mpc", "klancar-mpc", "fl-pd")  # the predictive and derivative-based competitors


@dataclass
class Claim:
    text: str
    verdict: str  # holds | does not hold | not evaluated
    detail: str
    paper: str  # the same check on the paper's own tables

    def line(self) -> str:
        return f"{self.verdict.upper()}: {self.text} — {self.detail} (paper's tables: {self.paper})"


RHC_CASES: list[Case] = [("rhc", t, e) for t in TRAJECTORIES for e in EXPERIMENTS]


def fmt(x: float) -> str:
    return f"{x:.3f}" if abs(x) < 1000 else f"{x:.0f}"


def _unavailable(results: Mapping[Case, Any], cases: Iterable[Case]) -> tuple[str, str] | None:
    """("not evaluated", why) when some of the cases have no completed run, else None."""
    missing = _missing(results, cases)
    return ("not evaluated", "no completed run for " + ", ".join(missing)) if missing else None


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


def beats(
    results: Mapping[Case, Mapping[str, float]], winner: str, losers: Iterable[str], experiments: Iterable[int]
) -> tuple[str, str]:
    """(verdict, detail): does `winner` have strictly smaller indices than each loser, case by case?"""
    losers = list(losers)
    cases = [(c, t, e) for c in [winner, *losers] for t in TRAJECTORIES for e in experiments]
    if (unavailable := _unavailable(results, cases)) is not None:
        return unavailable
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
                        lost.append(f"lost {t} exp{e} {i}: {winner} {fmt(ours)} vs {loser} {fmt(theirs)}")
    detail = "; ".join([f"{won}/{total} index comparisons won", *lost])
    return ("holds" if not lost else "does not hold"), detail


def claim_limit(runs: Mapping[Case, RunResult] | None, limit: int | None = None) -> tuple[str, str]:
    limit = robot_preset(PRESET).max_speed if limit is None else limit
    if runs is None:
        return "not evaluated", "no wheel data in the tables"
    if (unavailable := _unavailable(runs, RHC_CASES)) is not None:
        return unavailable
    parts, ok = [], True
    for case in RHC_CASES:
        r = runs[case]
        ok &= r.violations == 0 and r.max_abs_cmd is not None and r.max_abs_cmd <= limit
        parts.append(f"{case[1]} exp{case[2]}: asked beyond the limit {r.violations}, max |cmd| {r.max_abs_cmd}")
    return ("holds" if ok else "does not hold"), "; ".join([f"limit {limit}", *parts])


def claim_full_speed(runs: Mapping[Case, RunResult] | None, limit: int | None = None) -> tuple[str, str]:
    limit = robot_preset(PRESET).max_speed if limit is None else limit
    if runs is None:
        return "not evaluated", "no wheel data in the tables"
    if (unavailable := _unavailable(runs, RHC_CASES)) is not None:
        return unavailable
    reached = {c: runs[c].max_abs_cmd for c in RHC_CASES}
    ok = all(v is not None and v >= limit - 1 for v in reached.values())
    detail = "; ".join(f"{c[1]} exp{c[2]}: max |cmd| {v}" for c, v in reached.items())
    return ("holds" if ok else "does not hold"), f"limit {limit}; {detail}"


def claim_identical(results: Mapping[Case, Mapping[str, float]]) -> tuple[str, str]:
    if (unavailable := _unavailable(results, RHC_CASES)) is not None:
        return unavailable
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
    if (unavailable := _unavailable(results, cases)) is not None:
        return unavailable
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
    if (unavailable := _unavailable(results, cases)) is not None:
        return unavailable
    better = [
        f"{t} {i} rhc {fmt(results[('rhc', t, 2)][i])} vs blazic {fmt(results[('blazic', t, 2)][i])}"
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
        "rhc respects the wheel limit at every step (no step asked beyond it, max |cmd| <= limit)",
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
        beats(ours, "rhc", ["rhc-offline"], EXPERIMENTS),
        beats(paper, "rhc", ["rhc-offline"], EXPERIMENTS),
    )
    exp2_ours = beats(ours, "rhc", [c for c in others_exp2 if c in controllers], (2,))
    if any(c not in controllers for c in others_exp2):
        exp2_ours = ("not evaluated", "not run: " + ", ".join(c for c in others_exp2 if c not in controllers))
    add(
        "in Experiment 2 rhc beats every controller but blazic on every index",
        exp2_ours,
        beats(paper, "rhc", others_exp2, (2,)),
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
    # A controller the paper did not have (a plugin): the paper's main claim, rhc ahead, checked against it
    # in each experiment; the paper's tables have nothing to check.
    for other in (c for c in controllers if c not in PAPER_ORDER):
        for e in EXPERIMENTS:
            add(
                f"in Experiment {e} rhc beats {other} (not in the paper) on every index",
                beats(ours, "rhc", [other], (e,)),
                ("not evaluated", f"{other} is not in the paper"),
            )
    return claims
