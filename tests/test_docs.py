"""The repository's own docs hold the contract the code implements, and point nowhere outside it."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import typer.main

from khepera_rhc.cli import app
from khepera_rhc.results import RunExit, RunSummary, StepStatus
from khepera_rhc.runlog import COLUMNS

ROOT = Path(__file__).parents[1]
INTERFACE = (ROOT / "docs" / "interface.md").read_text(encoding="utf-8")


def documented(name: str) -> bool:
    # in a code span of its own or as a whole word in one (`--max-speed N`, `--live/--no-live`)
    return re.search(rf"`[^`]*(?<![\w-]){re.escape(name)}(?![\w-])[^`]*`", INTERFACE) is not None


def test_every_column_status_exit_and_summary_key_is_documented():
    missing = [c for c in COLUMNS if not documented(c)]
    missing += [s.value for s in StepStatus if not documented(s.value)]
    missing += [e.value for e in RunExit if not documented(e.value)]
    missing += [f.name for f in dataclasses.fields(RunSummary) if not documented(f.name)]
    assert not missing, f"not in docs/interface.md: {missing}"


def test_every_command_and_option_is_documented():
    group = typer.main.get_command(app)
    missing = []
    for name, command in group.commands.items():  # type: ignore[attr-defined]
        if f"khepera-rhc {name}" not in INTERFACE:
            missing.append(name)
        for param in command.params:
            missing += [opt for opt in param.opts if opt.startswith("--") and opt != "--help" and not documented(opt)]
    missing += [opt for p in group.params for opt in p.opts if opt.startswith("-") and not documented(opt)]
    assert not missing, f"not in docs/interface.md: {missing}"


def test_nothing_points_outside_the_repository():
    texts = [*ROOT.glob("*.md"), *ROOT.glob("docs/*.md"), *ROOT.glob("khepera_rhc/**/*.py")]
    texts += [*ROOT.glob("drivers/*.py"), *ROOT.glob("mock_robot/*.py")]
    offenders = [str(p.relative_to(ROOT)) for p in texts if re.search(r"\bshared/", p.read_text(encoding="utf-8"))]
    assert not offenders
