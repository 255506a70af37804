"""Shared fixtures: one network cache per test session and a few real SUMO runs reused."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

from cavcoord.network import build_network, load_corridor
from cavcoord.scenario import load_scenario

# Property tests draw the same examples on every run, so that CI is repeatable; set
# CAVCOORD_HYPOTHESIS=explore (with --hypothesis-seed=N for a given draw) to search afresh.
settings.register_profile("deterministic", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("CAVCOORD_HYPOTHESIS", "deterministic"))


@pytest.fixture(scope="session", autouse=True)
def network_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build networks into a fresh cache so tests never depend on the user's cache."""
    cache = tmp_path_factory.mktemp("cache")
    previous = os.environ.get("CAVCOORD_CACHE")
    os.environ["CAVCOORD_CACHE"] = str(cache)
    yield cache
    if previous is None:
        os.environ.pop("CAVCOORD_CACHE", None)
    else:
        os.environ["CAVCOORD_CACHE"] = previous


@pytest.fixture(scope="session")
def scenario():
    return load_scenario("mcity")


@pytest.fixture(scope="session")
def network(scenario, network_cache):
    return build_network(scenario)


@pytest.fixture(scope="session")
def corridor(scenario, network):
    return load_corridor(scenario, network)


def _run(scenario, volume: str, duration: float, out: Path, seed: int = 1, record=None):
    from cavcoord.simulation import RunConfig, run_to_directory

    config = RunConfig(scenario, volume, 0.0, seed, duration, record_interval_s=record)
    return run_to_directory(config, out)


@pytest.fixture(scope="session")
def high_run(scenario, tmp_path_factory):
    """A 1 h baseline at the high volume, recorded every step."""
    out = tmp_path_factory.mktemp("runs") / "high"
    return out, _run(scenario, "high", 3600.0, out)


@pytest.fixture(scope="session")
def plain_w99_run(scenario, tmp_path_factory):
    """The 1 h high-volume baseline of seed 2 without the HDV creep guard: SUMO's W99
    untouched, so that bare SUMO on the replay files reproduces it exactly; it has W99's
    standstill contacts, which the guard removes."""
    from helpers import with_vehicles

    out = tmp_path_factory.mktemp("runs") / "high-plain"
    return out, _run(with_vehicles(scenario, hdv_creep_guard=False), "high", 3600.0, out, seed=2)


@pytest.fixture(scope="session")
def low_run(scenario, tmp_path_factory):
    """A 1 h baseline at the low volume, recorded every second."""
    out = tmp_path_factory.mktemp("runs") / "low"
    return out, _run(scenario, "low", 3600.0, out, record=1.0)
