"""The controllers, and the public API a controller from outside the package is written against.

Stable (docs/controllers.md): `Controller`, `Command`, `ReferenceWindow`, `RobotParams`, `saturated_command`,
`wheels_from_unicycle`, `clip_wheels`, and the factory contract `make(robot, overrides) -> Controller`.

The built-ins' modules are imported on demand, so that `--help`, `ping` and `report` never pay for cvxpy;
the plugins (entry points, `module:factory`, `path/file.py:factory`) are looked for only when a command
names or lists a controller (`khepera_rhc.controllers.plugins`).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any  # Any: TOML overrides, checked by params.override

from khepera_rhc.controllers.base import Command, Controller, clip_wheels, saturated_command, wheels_from_unicycle
from khepera_rhc.params import RobotParams
from khepera_rhc.reference import ReferenceWindow

# name -> "module:factory"; a factory is make(robot: RobotParams, overrides: Mapping) -> Controller
REGISTRY: dict[str, str] = {
    "rhc": "khepera_rhc.controllers.rhc:make_online",
    "rhc-offline": "khepera_rhc.controllers.rhc:make_offline",
    "fl-pd": "khepera_rhc.controllers.fl_pd:make",
    "blazic": "khepera_rhc.controllers.blazic:make",
    "kuhne-mpc": "khepera_rhc.controllers.kuhne_mpc:make",
    "klancar-mpc": "khepera_rhc.controllers.klancar_mpc:make",
}

# name -> "module:params": overrides -> the controller's checked parameters (keys, types, ranges)
PARAMS: dict[str, str] = {
    "rhc": "khepera_rhc.controllers.rhc:online_params",
    "rhc-offline": "khepera_rhc.controllers.rhc:offline_params",
    "fl-pd": "khepera_rhc.controllers.fl_pd:params",
    "blazic": "khepera_rhc.controllers.blazic:params",
    "kuhne-mpc": "khepera_rhc.controllers.kuhne_mpc:params",
    "klancar-mpc": "khepera_rhc.controllers.klancar_mpc:params",
}

DESCRIPTIONS: dict[str, str] = {
    "rhc": "the paper's online receding-horizon law (23)-(24), offline gain as fallback",
    "rhc-offline": "the paper's offline law (21) alone (conservative, worst-case input ball)",
    "fl-pd": "[5] dynamic feedback linearization, PD plus feedforward, saturated",
    "blazic": "[9] Blazic's Lyapunov-based law, saturated",
    "kuhne-mpc": "[4] constrained linear time-varying MPC (QP every step)",
    "klancar-mpc": "[12] closed-form MPC with desired error decay Ar, saturated",
}

# name -> "module:Dataclass" of the [controller.NAME] keys, for `khepera-rhc controllers`
TUNABLES: dict[str, str] = {
    "rhc": "khepera_rhc.controllers.rhc:RHCParams",
    "rhc-offline": "khepera_rhc.controllers.rhc:RHCParams",
    "fl-pd": "khepera_rhc.controllers.fl_pd:Params",
    "blazic": "khepera_rhc.controllers.blazic:Params",
    "kuhne-mpc": "khepera_rhc.controllers.kuhne_mpc:Params",
    "klancar-mpc": "khepera_rhc.controllers.klancar_mpc:Params",
}


def available() -> list[str]:
    """The built-ins' names (`plugins.known()` adds the installed controllers)."""
    return list(REGISTRY)


def check_sections(sections: Mapping[str, Mapping[str, Any]]) -> None:
    """Every [controller.NAME] section of a config checked, the chosen controller's or not: a config is
    shared between runs, and a typo in one section must not wait for the run that uses it."""
    for name, overrides in sections.items():
        if name not in PARAMS:
            continue  # a plugin's section: checked against its declared tunables when it is built
        module_name, function = PARAMS[name].split(":")
        getattr(importlib.import_module(module_name), function)(dict(overrides))


def make_controller(name: str, robot: RobotParams, overrides: Mapping[str, Any] | None = None) -> Controller:
    """The controller NAME (a built-in, an installed entry point, `module:factory` or `path/file.py:factory`)."""
    from khepera_rhc.controllers.plugins import build

    return build(name, robot, overrides)


__all__ = [
    "Command",
    "Controller",
    "ReferenceWindow",
    "RobotParams",
    "clip_wheels",
    "saturated_command",
    "wheels_from_unicycle",
    "make_controller",
    "check_sections",
    "available",
    "REGISTRY",
    "DESCRIPTIONS",
    "TUNABLES",
]
