"""The controller registry. Modules are imported on demand so that `--help`, `ping` and `report`
never pay for cvxpy."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any  # Any: TOML overrides, checked by params.override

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


__all__ = ["Command", "Controller", "make_controller", "available", "REGISTRY", "DESCRIPTIONS"]
