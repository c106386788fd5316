"""The paper's Tables I-V as data, and what a case of the comparison is.

The figures are the paper's (the real Khepera IV; docs/method.md section 6), as printed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any  # Any: the paper's tables as JSON-like data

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

# The paper's Tables I-V (real Khepera IV; docs/method.md section 6): IAE, ISE, ITAE, ITSE per controller.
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
    known = [c for c in cases if c is not None]
    if len(known) < len(cases):
        return None
    return {i: sum(c[i] for c in known) / len(known) for i in INDICES}
