"""The two SUMO backends give the same run, and the layer's mode listener only listens."""

from __future__ import annotations

import pandas as pd
import pytest

from cavcoord.backend import LibsumoBackend, TraciBackend
from cavcoord.control.layer import Mode
from cavcoord.simulation import RunConfig, simulate

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def libsumo_run(scenario, tmp_path_factory):
    """Ten minutes at the high volume, 50 % CAVs, through libsumo (the default backend)."""
    config = RunConfig(scenario, "high", 50, seed=1, duration_s=600)
    return simulate(config, tmp_path_factory.mktemp("libsumo"))


def test_traci_backend_gives_the_libsumo_run_exactly(scenario, libsumo_run, tmp_path):
    config = RunConfig(scenario, "high", 50, seed=1, duration_s=600)
    traci = simulate(config, tmp_path, backend=TraciBackend())
    assert (libsumo_run.meta["backend"], traci.meta["backend"]) == ("libsumo", "traci")
    # a run with coordination, switches and regained plans, not an idle corridor
    events = libsumo_run.events.to_pandas()
    assert (events["kind"] == "cav").sum() > 100 and events["switched"].any()
    assert (libsumo_run.vehicles["status"] == "arrived").sum() > 100
    # the doubles cross TraCI's socket as 8-byte IEEE values: nothing is rounded, so the
    # tables are equal to the last bit (compared exactly, NaNs in the same places)
    pd.testing.assert_frame_equal(traci.vehicles, libsumo_run.vehicles, check_exact=True)
    for table in ("events", "trajectories", "collisions", "fuel_segments"):
        _same(getattr(traci, table), getattr(libsumo_run, table))
    for key in ("vehicle_steps", "commanded_vehicle_steps", "controlled_vehicle_steps"):
        assert traci.meta[key] == libsumo_run.meta[key]


def _same(one, other) -> None:
    """Two Arrow tables are equal value for value (NaN equal to NaN, unlike Table.equals)."""
    assert one.schema == other.schema
    pd.testing.assert_frame_equal(one.to_pandas(), other.to_pandas(), check_exact=True)


class _Recorder:
    """A view that records what the layer tells it (no GUI): vehicle, mode, per step."""

    def __init__(self) -> None:
        self.changes: list[tuple[int, Mode | None]] = []
        self.steps = 0

    def open(self, backend, network, corridor, demand, duration_s, step_s) -> None:
        assert isinstance(backend, LibsumoBackend)
        self.ids = demand["vehicle_id"].to_numpy()

    def mode_changed(self, k: int, mode: Mode | None) -> None:
        self.changes.append((k, mode))

    def step(self, now, departed, arrived) -> None:
        self.steps += 1


def test_the_mode_listener_hears_every_change_and_changes_nothing(scenario, libsumo_run, tmp_path):
    recorder = _Recorder()
    config = RunConfig(scenario, "high", 50, seed=1, duration_s=600)
    watched = simulate(config, tmp_path, gui=recorder)
    pd.testing.assert_frame_equal(watched.vehicles, libsumo_run.vehicles, check_exact=True)
    _same(watched.events, libsumo_run.events)
    assert recorder.steps == 6000
    events = libsumo_run.events.to_pandas()
    heard: dict[str, list] = {}
    for k, mode in recorder.changes:
        heard.setdefault(recorder.ids[k], []).append(mode)
    # every zone entered is a first mode (plan or free) and, except at the end of the run or
    # when the next zone is entered first, one exit (None)
    entries = sum(1 for modes in heard.values() for m in modes if m in (Mode.PLANNED, Mode.FREE))
    assert entries >= len(events)
    exits = sum(modes.count(None) for modes in heard.values())
    assert 0.9 * len(events) <= exits <= len(events)
    # every CAV passage that switched off its plan was heard going to following or yield
    for vid in events.loc[events["switched"] & (events["kind"] == "cav"), "vehicle_id"]:
        assert {Mode.FOLLOWING, Mode.YIELDING} & set(heard[vid]), vid
    # every coordinated passage was heard planned and then merging
    for vid in events.loc[events["coordinated"], "vehicle_id"]:
        assert Mode.PLANNED in heard[vid] and Mode.MERGING in heard[vid], vid
