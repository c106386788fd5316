"""Receding-horizon trajectory tracking for the Khepera IV (Tiriolo, Franzè, Lucia, IEEE TCST).

The Python API (docs/api.md): `simulate(...)`, `track(...)` and `load_run(csv)` return a `Run`. They are
imported when first used, so that `import khepera_rhc` (and the CLI's `--help`) stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from khepera_rhc.api import Run, load_run, simulate, track

API = ("simulate", "track", "load_run", "Run")
__all__ = ["simulate", "track", "load_run", "Run", "__version__"]


def __getattr__(name: str) -> Any:
    # The version is declared once, in pyproject.toml; read from the installed metadata only when asked.
    if name == "__version__":
        from importlib.metadata import version

        return version("khepera-rhc")
    if name in API:
        from khepera_rhc import api

        return getattr(api, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
