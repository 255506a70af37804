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
