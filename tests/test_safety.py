"""Surrogate safety measures (issue 14, item 1): leaders from positions against SUMO's own,
the measures' formulas on a hand-made pair, and the PET against the trajectories of a run."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from cavcoord.demand import generate_demand
from cavcoord.network import ROUTE_MAIN
from cavcoord.safety import LOOKAHEAD_M, LaneLeaders, SafetyMeter
from cavcoord.simulation import (
    RunConfig,
    run_to_directory,
    summary_lines,
    sumo_arguments,
    write_sumo_files,
)


def _meter(corridor, scenario, routes, kinds=None):
    v = scenario.vehicles
    kinds = np.array(kinds or ["hdv"] * len(routes))
    return SafetyMeter(
        corridor,
        np.array(routes),
        kinds,
        v.length_m,
        v.gamma_m,
        v.phi_s,
        v.u_min_mps2,
        scenario.simulation.step_s,
    )


def test_a_closing_pair_gives_the_gap_ratio_ttc_and_braking_by_hand(corridor, scenario):
    """Two vehicles on the main road before any zone: the follower at 20 m/s closes in on a
    leader at 10 m/s 29 m ahead (net gap 24 m with 5 m vehicles) for 2 s, down to 3.5 m."""
    v = scenario.vehicles
    meter = _meter(corridor, scenario, [ROUTE_MAIN, ROUTE_MAIN])
    index = np.array([0, 1])
    dt = scenario.simulation.step_s
    gaps = []
    position = np.array([50.0, 79.0])  # follower, leader (front bumpers)
    speed = np.array([20.0, 10.0])
    for step in range(20):
        before = speed.copy()
        if step == 10:
            speed = speed - np.array([0.0, 0.5])  # the leader brakes at 5 m/s^2 for a step
        position = position + speed * dt
        meter.step(step * dt, index, position, speed, before)
        gaps.append(position[1] - v.length_m - position[0])
    table = meter.table(meter.encroachments(np.array(["f", "l"]))).to_pandas()
    row = table.set_index(["kind", "zone"]).loc[("hdv", "all")]
    ratios = np.array(gaps) / (v.gamma_m + v.phi_s * 20.0)
    assert row["min_gap_ratio"] == pytest.approx(ratios.min())
    assert row["below_delta_s"] == pytest.approx(dt * (ratios < 1).sum())
    ttc = np.array(gaps) / np.array([10.0] * 10 + [10.5] * 10)
    assert row["min_ttc_s"] == pytest.approx(ttc.min())
    assert row["ttc_below_3_s"] == pytest.approx(dt * (ttc < 3.0).sum())
    assert row["ttc_below_1_5_s"] == pytest.approx(dt * (ttc < 1.5).sum())
    assert row["hardest_braking_mps2"] == pytest.approx(-5.0)
    assert row["braking_beyond_u_min_s"] == pytest.approx(dt)
    assert row["vehicle_time_s"] == pytest.approx(2 * 20 * dt)
    assert row["following_time_s"] == pytest.approx(20 * dt)  # the leader has none
    per_vehicle = meter.per_vehicle()
    assert per_vehicle["min_gap_ratio"][0] == pytest.approx(ratios.min())
    assert math.isnan(per_vehicle["min_gap_ratio"][1])
    assert (ratios < 1).any() and (ttc < 3.0).any() and not (ttc < 1.5).all()  # not vacuous


def test_the_leader_is_found_across_lanes_of_the_route(corridor, scenario):
    """A vehicle on the ramp's last lane sees, as its leader, a main-road vehicle already on
    the shared lane after the merge; one far behind sees nothing within the look-ahead."""
    names = sorted(corridor.route_lengths_m)
    leaders = LaneLeaders(corridor, names, LOOKAHEAD_M)
    ramp = corridor.route_spans["ramp"]
    shared = next(s for s in ramp if s.edge_id == "main_mid")
    main_shared = next(s for s in corridor.route_spans[ROUTE_MAIN] if s.edge_id == "main_mid")
    codes = np.array([names.index("ramp"), names.index(ROUTE_MAIN), names.index(ROUTE_MAIN)])
    positions = np.array([shared.start_m - 3.0, main_shared.start_m + 20.0, 10.0])
    leader, gap = leaders.find(codes, positions, np.full(3, 5.0))
    assert leader[0] == 1 and gap[0] == pytest.approx(3.0 + 20.0 - 5.0)
    assert leader[1] == -1 and leader[2] == -1 and np.isinf(gap[2])


@pytest.mark.sumo
def test_leaders_from_positions_agree_with_sumos_get_leader(scenario, network, corridor, tmp_path):
    """Ten minutes of the high volume in SUMO: at every step every vehicle's leader from the
    sorted positions against libsumo's getLeader. Where both name one it is the same vehicle,
    at SUMO's gap plus the follower's minGap (SUMO leaves it out), to 1 cm on 99 % of the
    vehicle-steps, to 1 m on the others (junction lanes meet) except where SUMO reports a gap
    of 0 for a follower closer than its minGap; SUMO also names leaders
    that this does not: vehicles of another route that approach the same merge through a
    foe link (PET measures those), and leaders just beyond the look-ahead."""
    import libsumo

    duration = 600.0
    config = RunConfig(scenario, "high", 0.0, 3, duration)
    demand = generate_demand(scenario, "high", 0.0, 3, duration)
    files = write_sumo_files(config, network, demand, tmp_path)
    names = sorted(corridor.route_lengths_m)
    leaders = LaneLeaders(corridor, names, LOOKAHEAD_M)
    route_of = dict(zip(demand.vehicle_id, demand.route, strict=True))
    min_gap = scenario.vehicles.hdv_min_gap_m
    libsumo.start(
        ["sumo", "-n", str(files["net"]), "-r", str(files["run_routes"])]
        + sumo_arguments(scenario, 3, duration)
    )
    offset: dict[str, float] = {}
    seen = Counter()
    try:
        for _ in range(int(duration / scenario.simulation.step_s)):
            libsumo.simulationStep()
            for vid in libsumo.simulation.getDepartedIDList():
                offset[vid] = libsumo.vehicle.getLanePosition(vid)
            ids = libsumo.vehicle.getIDList()
            if not ids:
                continue
            position = np.array([libsumo.vehicle.getDistance(v) + offset[v] for v in ids])
            codes = np.array([names.index(route_of[v]) for v in ids])
            leader, gap = leaders.find(codes, position, np.full(len(ids), 5.0))
            for j, vid in enumerate(ids):
                found = libsumo.vehicle.getLeader(vid, LOOKAHEAD_M)
                theirs = found[0] if found and found[0] else None
                mine = ids[leader[j]] if leader[j] >= 0 else None
                if theirs == mine:
                    if mine is not None:
                        error = abs(gap[j] - found[1] - min_gap)
                        seen["same"] += 1
                        seen["within 1 cm"] += error < 0.01
                        seen["within 1 m"] += error < 1.0
                        # SUMO reports 0 for a follower within its minGap of a leader that
                        # has just entered a junction (a W99 queue at a yield line)
                        seen["clamped by SUMO"] += (
                            error >= 1.0 and found[1] == 0 and gap[j] < min_gap
                        )
                elif mine is None:
                    seen["sumo only, explained"] += (
                        route_of[theirs] != route_of[vid]  # a foe link's
                        or found[1] + min_gap > LOOKAHEAD_M - 5.0  # SUMO looks a little further
                    )
                    seen["sumo only"] += 1
                else:
                    seen["different"] += 1
    finally:
        libsumo.close()
    assert seen["same"] > 10_000
    assert seen["within 1 cm"] >= 0.99 * seen["same"]
    assert seen["within 1 m"] + seen["clamped by SUMO"] == seen["same"], seen
    assert seen["different"] + seen["sumo only"] < 0.06 * seen["same"], seen
    assert seen["sumo only, explained"] == seen["sumo only"], seen


@pytest.fixture(scope="module")
def mixed_run(scenario, tmp_path_factory):
    """15 minutes at the high volume, 50 % CAVs, recorded every step."""
    out = tmp_path_factory.mktemp("safety") / "p50"
    config = RunConfig(scenario, "high", 50.0, 1, 900.0)
    return out, run_to_directory(config, out)


def _crossings(trajectories: pd.DataFrame, corridor, zone: str) -> pd.DataFrame:
    """Entry and exit of every vehicle at a zone's merging zone, interpolated between the
    recorded steps, and its approach."""
    rows = []
    for route, zones in corridor.route_zones.items():
        for z in (z for z in zones if z.name == zone):
            mine = trajectories[trajectories.route == route].sort_values(["vehicle_id", "time_s"])
            for vid, t in mine.groupby("vehicle_id"):
                p, s = t.position_m.to_numpy(), t.time_s.to_numpy()
                times = []
                for mark in (z.merge_start_m, z.merge_end_m):
                    j = np.flatnonzero((p[:-1] < mark) & (p[1:] >= mark))
                    k = j[0] if len(j) else None
                    times.append(
                        np.nan
                        if k is None
                        else s[k] + (s[k + 1] - s[k]) * (mark - p[k]) / (p[k + 1] - p[k])
                    )
                if not np.isnan(times[0]):
                    rows.append((vid, corridor.approaches[(route, z.name)], times[0], times[1]))
    return pd.DataFrame(rows, columns=["vehicle_id", "approach", "entry_s", "exit_s"])


@pytest.mark.sumo
def test_post_encroachment_times_match_the_trajectories(mixed_run, corridor):
    out, result = mixed_run
    trajectories = result.trajectories.to_pandas()
    for column in ("vehicle_id", "route"):
        trajectories[column] = trajectories[column].astype(str)
    encroachments = pq.read_table(out / "encroachments.parquet").to_pandas()
    assert set(encroachments.zone) == {"merge", "roundabout"}  # the SRZ has one approach
    for zone in ("merge", "roundabout"):
        visits = _crossings(trajectories, corridor, zone).sort_values("entry_s")
        expected = {}
        for row in visits.itertuples():
            before = visits[(visits.entry_s < row.entry_s) & (visits.approach != row.approach)]
            before = before.dropna(subset=["exit_s"])
            if len(before):
                expected[row.vehicle_id] = row.entry_s - before.exit_s.max()
        mine = encroachments[encroachments.zone == zone].set_index("vehicle_id")["pet_s"]
        assert len(mine) > 100
        assert set(mine.index) == set(expected)
        got = mine.loc[list(expected)].to_numpy()
        assert np.allclose(got, list(expected.values()), atol=1e-6)


@pytest.mark.sumo
def test_no_pair_of_coordinated_cavs_encroaches_and_the_measures_reach_every_output(mixed_run):
    """A negative PET (both inside the merging zone at once) never joins two CAVs that both
    crossed on their plans; the tables, run.json and the summary agree."""
    out, result = mixed_run
    encroachments = pq.read_table(out / "encroachments.parquet").to_pandas()
    events = result.events.to_pandas()
    on_plan = set(
        zip(events.vehicle_id[events.coordinated], events.zone[events.coordinated], strict=True)
    )
    overlap = encroachments[encroachments.pet_s < 0]
    assert len(overlap) > 0  # human drivers do take such gaps at 50 %
    both = [
        (r.vehicle_id, r.zone) in on_plan and (r.other_id, r.zone) in on_plan
        for r in overlap.itertuples()
    ]
    assert not any(both), overlap[both]
    table = pq.read_table(out / "safety.parquet").to_pandas().set_index(["kind", "zone"])
    vehicles = pq.read_table(out / "vehicles.parquet").to_pandas()
    for kind in ("hdv", "cav"):
        mine = vehicles[vehicles.kind == kind]
        assert table.loc[(kind, "all"), "min_gap_ratio"] == pytest.approx(mine.min_gap_ratio.min())
        assert table.loc[(kind, "all"), "hardest_braking_mps2"] == pytest.approx(
            mine.hardest_braking_mps2.min()
        )
        zones = table.loc[kind].drop(index="all")
        assert zones.vehicle_time_s.sum() == pytest.approx(
            table.loc[(kind, "all"), "vehicle_time_s"]
        )
    measured = result.meta["safety"]["cav"]["merge"]
    assert measured["pet_pairs"] == int(table.loc[("cav", "merge"), "pet_pairs"])
    assert measured["min_gap_ratio"] == pytest.approx(
        table.loc[("cav", "merge"), "min_gap_ratio"], abs=1e-4
    )
    assert any(line.startswith("safety:") for line in summary_lines(result))
