"""Start-up (issues 5, 9 and 13): --help, report and ping never import cvxpy (nor Clarabel, SciPy) nor numba;
a default run never imports cvxpy."""

import subprocess
import sys

import pytest

HEAVY = ("cvxpy", "clarabel", "scipy", "numba", "llvmlite")


def heavy_imports(*args):
    run = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "khepera_rhc.cli", *args], capture_output=True, text=True
    )
    modules = {
        line.rsplit("|", 1)[1].strip().split(".")[0]
        for line in run.stderr.splitlines()
        if line.startswith("import time:")
    }
    return run.returncode, sorted(modules & set(HEAVY))


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    log = tmp_path_factory.mktemp("run") / "run.csv"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "khepera_rhc.cli",
            "simulate",
            "eight",
            "--duration",
            "0.5",
            "--no-live",
            "--log",
            str(log),
        ],
        check=True,
        capture_output=True,
    )
    return log


@pytest.mark.parametrize("args", [("--help",), ("ping", "--help"), ("ping", "--mock")])
def test_help_and_ping_do_not_import_the_solvers(args):
    code, heavy = heavy_imports(*args)
    assert code == 0 and heavy == []


def test_report_does_not_import_the_solvers(run_log):
    code, heavy = heavy_imports("report", str(run_log))
    assert code == 0 and heavy == []


def test_a_default_run_solves_without_cvxpy(tmp_path):
    """The offline problem (20) goes to Clarabel directly (lmi20): cvxpy's 1.2 s import is not paid."""
    code, heavy = heavy_imports(
        "simulate", "circle", "--duration", "0.3", "--no-live", "--log", str(tmp_path / "r.csv")
    )
    assert code == 0 and "cvxpy" not in heavy and "numba" in heavy and "clarabel" in heavy


def test_the_check_sees_cvxpy_where_it_is_used():
    code, heavy = heavy_imports("bench", "--steps", "1", "--json")
    assert code == 0 and "cvxpy" in heavy and "numba" in heavy


def test_the_solver_cache_is_prepared_ahead_of_the_first_run():
    """`python -m khepera_rhc.solver_cache` (the quick start's step after install) leaves numba's cache
    holding every compiled function the ipm path uses, so a run's offline stage only loads them."""
    run = subprocess.run([sys.executable, "-m", "khepera_rhc.solver_cache"], capture_output=True, text=True)
    assert run.returncode == 0 and "ipm solver ready" in run.stdout, run.stderr
    check = (
        "from khepera_rhc.controllers import ipm, lmi23; "
        "kernels = [getattr(ipm, n) for n in dir(ipm) if hasattr(getattr(ipm, n), 'py_func')]; "
        "print(len(kernels), lmi23.cache_is_warm(*kernels, *lmi23.compiled_functions()))"
    )
    count, warm = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True).stdout.split()
    assert int(count) >= 8 and warm == "True"
