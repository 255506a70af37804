"""cavcoord: decentralized optimal coordination of CAVs in mixed traffic, on Eclipse SUMO."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cavcoord")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0"


def sumo_version() -> str:
    """Version of the installed eclipse-sumo wheel (e.g. '1.28.0')."""
    try:
        return version("eclipse-sumo")
    except PackageNotFoundError:
        return "unknown"


def open_run(folder):
    """A run directory as a `cavcoord.api.Run` (its tables as pandas DataFrames)."""
    from cavcoord.api import open_run as _open

    return _open(folder)


def open_study(folder):
    """A study directory as a `cavcoord.api.Study` (manifest, runs, figures, changes)."""
    from cavcoord.api import open_study as _open

    return _open(folder)
