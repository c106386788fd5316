"""Receding-horizon trajectory tracking for the Khepera IV (Tiriolo, Franzè, Lucia, IEEE TCST)."""

from __future__ import annotations


def __getattr__(name: str) -> str:
    # The version is declared once, in pyproject.toml; read from the installed metadata only when asked.
    if name == "__version__":
        from importlib.metadata import version

        return version("khepera-rhc")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
