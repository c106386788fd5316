"""The controller registry. Modules are imported on demand so that `--help`, `ping` and `report`
never pay for cvxpy."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from khepera_rhc.controllers.base import Command, Controller
from khepera_rhc.errors import UsageError
from khepera_rhc.params import RobotParams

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


def available() -> list[str]:
    return list(REGISTRY)


def check_sections(sections: Mapping[str, Mapping[str, Any]]) -> None:
    """Every [controller.NAME] section of a config checked, the chosen controller's or not: a config is
    shared between runs, and a typo in one section must not wait for the run that uses it."""
    for name, overrides in sections.items():
        module_name, function = PARAMS[name].split(":")
        getattr(importlib.import_module(module_name), function)(dict(overrides))


def make_controller(name: str, robot: RobotParams, overrides: Mapping[str, Any] | None = None) -> Controller:
    if name not in REGISTRY:
        raise UsageError(f"unknown controller {name!r}; choose one of: {', '.join(REGISTRY)}")
    module_name, factory = REGISTRY[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            raise UsageError(f"controller {name!r} is not implemented yet") from None
        raise
    controller: Controller = getattr(module, factory)(robot, dict(overrides or {}))
    return controller


__all__ = ["Command", "Controller", "make_controller", "check_sections", "available", "REGISTRY", "DESCRIPTIONS"]
