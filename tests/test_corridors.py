"""Corridors as sequences of zones: the built-in `intersection` and `arterial` scenarios, a
generated corridor, the signal-free intersection's network and rules, and the refusals."""

from __future__ import annotations

import copy
from dataclasses import replace

import pandas as pd
import pytest
import sumolib
import tomli_w

from cavcoord.capacity import volume_capacity_table
from cavcoord.network import (
    ROUTE_MAIN,
    NetworkError,
    _check_connected,
    _layout,
    build_network,
    load_corridor,
)
from cavcoord.scenario import (
    IntersectionZone,
    ScenarioError,
    SpeedReduction,
    load_scenario,
    zone_entry_m,
    zone_exit_m,
)

NEW = ("intersection", "arterial")

# a generated corridor: every kind, in an order none of the built-in ones has, with a
# roundabout first, a T whose road ends at a later merge, and an all-way crossing last
GENERATED = {
    "name": "generated",
    "exit_length_m": 150.0,
    "zones": [
        {
            "kind": "roundabout",
            "name": "rb1",
            "entry_position_m": 200.0,
            "speed_limit_mps": 15.0,
            "adjacent_entry_arm": "north",
            "adjacent_exit_arm": "east",
            "adjacent_vph": {"high": 200.0},
        },
        {
            "kind": "intersection",
            "name": "tee",
            "position_m": 480.0,
            "speed_limit_mps": 15.0,
            "north": "none",
            "south": "turn",
            "south_vph": {"high": 150.0},
        },
        {
            "kind": "speed_reduction",
            "name": "slow",
            "start_position_m": 700.0,
            "length_m": 80.0,
            "speed_limit_mps": 8.0,
        },
        {
            "kind": "merge",
            "name": "m",
            "merge_position_m": 1000.0,
            "speed_limit_mps": 15.0,
            "ramp_speed_limit_mps": 15.0,
            "ramp_vph": {"high": 150.0},
        },
        {
            "kind": "intersection",
            "name": "stop",
            "position_m": 1300.0,
            "speed_limit_mps": 15.0,
            "right_of_way": "all_way",
            "north": "cross",
            "north_vph": {"high": 100.0},
        },
    ],
    "demand": {"volumes": {"high": {"main_vph": 400.0}}},
}


def _write(tmp_path, data: dict, name: str = "corridor.toml"):
    path = tmp_path / name
    path.write_text(tomli_w.dumps(data))
    return path


@pytest.fixture(scope="module", params=[*NEW, "generated"])
def built(request, tmp_path_factory, network_cache):
    if request.param == "generated":
        scenario = load_scenario(_write(tmp_path_factory.mktemp("gen"), GENERATED))
    else:
        scenario = load_scenario(request.param)
    files = build_network(scenario)
    return scenario, files, load_corridor(scenario, files)


@pytest.mark.sumo
def test_every_zone_sits_at_its_scenario_position(built):
    """The test route's road into each zone ends exactly where the scenario puts the zone's
    junction (the reduced limit of an SRZ starts there), the junction or the reduced limit
    follows, and the route is as long as the scenario says."""
    scenario, _, corridor = built
    assert abs(corridor.length_m - scenario.test_route_length_m) < 0.1
    for spec, zone in zip(scenario.zones, corridor.zones, strict=True):
        entry = zone_entry_m(spec)
        before, after = corridor.span_at(entry - 0.01), corridor.span_at(entry + 0.06)
        # (to the rounding of lane lengths in the net file, 0.005 m per lane)
        assert before.end_m == pytest.approx(entry, abs=0.05), spec.name
        if isinstance(spec, SpeedReduction):  # (past the 0.1 m junction lane at its start)
            reduced = corridor.span_at(entry + 0.5).speed_limit_mps
            assert reduced == pytest.approx(spec.speed_limit_mps)
            assert corridor.span_at(zone_exit_m(spec) - 0.01).speed_limit_mps == pytest.approx(
                spec.speed_limit_mps
            )
            assert corridor.span_at(zone_exit_m(spec) + 0.2).speed_limit_mps > spec.speed_limit_mps
        else:
            assert after.edge_id.startswith(":"), (spec.name, after.edge_id)
        assert zone.merge_start_m == pytest.approx(entry)
        assert corridor.zone_of(zone.control_start_m + 0.5) == (zone, "control")
        assert corridor.zone_of(zone.merge_start_m + 0.01) == (zone, "merging")


@pytest.mark.sumo
def test_every_road_reaches_its_zone_from_its_own_arm(built):
    """Each road's zones start where it enters the junction, its control zone lies on it, and
    a road is in a later zone only if it drives on that zone's test-route road."""
    scenario, files, corridor = built
    layout = _layout(scenario)
    for route, zones in corridor.route_zones.items():
        if route == ROUTE_MAIN:
            continue
        zone_name, edge = layout.joins[route]
        first = zones[0]
        assert first.name == zone_name
        spans = corridor.route_spans[route]
        entry = next(s.end_m for s in spans if s.edge_id == edge)
        assert first.merge_start_m == pytest.approx(entry)
        for later in zones[1:]:
            assert layout.entries[later.name] in files.routes[route]
        approaches = {corridor.approaches[(route, z.name)] for z in zones}
        assert all(isinstance(a, str) for a in approaches)


@pytest.mark.sumo
def test_the_intersection_network_obeys_the_rules(tmp_path):
    """A priority crossing: the test route's link through the junction is major ('M'), the
    side roads' are minor ('m') and pass each other; an all-way stop makes every link 'w' in
    SUMO's allway_stop junction. Side roads drive to the opposite arm; a T's road turns onto
    the test route and follows it to the end."""
    scenario = load_scenario("intersection")
    files = build_network(scenario)
    net = sumolib.net.readNet(str(files.net_file), withInternal=True)
    corridor = load_corridor(scenario, files)
    main = files.routes[ROUTE_MAIN]
    (into,) = [e for e in main if e.startswith("to_")]
    out = main[main.index(into) + 1]
    assert net.getEdge(into).getConnections(net.getEdge(out))[0].getState() == "M"
    for road in ("north_road", "south_road"):
        first, last = files.routes[road]
        assert net.getEdge(first).getConnections(net.getEdge(last))[0].getState() == "m"
        assert net.getEdge(first).getToNode().getID() == "crossing"
        assert net.getEdge(last).getFromNode().getID() == "crossing"
    assert net.getNode("crossing").getType() == "priority"
    north_end = net.getEdge(files.routes["north_road"][0]).getFromNode().getID()
    assert net.getEdge(files.routes["north_road"][1]).getToNode().getID() != north_end
    assert corridor.conflicts("crossing") == {
        frozenset({"main", "north_road"}),
        frozenset({"main", "south_road"}),
        frozenset({"north_road", "south_road"}),
    }
    assert corridor.compatible["crossing"] == {frozenset({"north_road", "south_road"})}
    assert corridor.right_of_way == {"crossing": "main"}
    assert corridor.joins_lane == {"crossing": False}
    assert all(v == 0.0 for v in corridor.join_offsets().values())

    data = copy.deepcopy(scenario.model_dump(mode="json", exclude_none=True))
    data["zones"][0]["right_of_way"] = "all_way"
    all_way = load_scenario(_write(tmp_path, data))
    files = build_network(all_way)
    net = sumolib.net.readNet(str(files.net_file), withInternal=True)
    assert net.getNode("crossing").getType() == "allway_stop"
    assert net.getEdge(into).getConnections(net.getEdge(out))[0].getState() == "w"
    assert load_corridor(all_way, files).right_of_way == {"crossing": None}

    data["zones"][0] |= {"north": "turn", "south": "none", "right_of_way": "main"}
    data["zones"][0].pop("south_vph")
    tee = load_scenario(_write(tmp_path, data, "tee.toml"))
    files = build_network(tee)
    corridor = load_corridor(tee, files)
    assert files.routes["north_road"][1:] == main[main.index(out) :]
    assert corridor.joins_lane == {"crossing": True}
    offsets = corridor.join_offsets()
    assert offsets[("north_road", "crossing")] > 0 and offsets[("main", "crossing")] > 0


BAD = [
    # (change to the generated corridor, words the sentence must carry)
    (lambda d: d["zones"][1].update(position_m=400.0), ["zone 'tee'", "overlap"]),
    (lambda d: d["zones"][3].update(ramp_length_m=120.0), ["zone 'm'", "longer than the road"]),
    (lambda d: d["zones"][4].update(side_length_m=100.0), ["zone 'stop'", "longer than the road"]),
    (
        lambda d: d.update(exit_length_m=5.0) or d["zones"][4].update(merging_zone_length_m=30.0),
        ["zone 'stop'", "past the end of the route"],
    ),
    (lambda d: d["zones"][2].update(name="tee"), ["two zones are named 'tee'"]),
    (lambda d: d["zones"][3].update(road="tee_south"), ["two roads are named 'tee_south'"]),
    (lambda d: d["zones"][3].update(ramp_leaves_after="tee"), ["zone 'm'", "later zone"]),
    (
        lambda d: d["zones"][3].update(ramp_leaves_after="stop"),
        ["zone 'm'", "names an intersection", "speed reduction zone or a roundabout"],
    ),
    (lambda d: d["zones"][2].update(name="2slow"), ["zones[2slow].name", "start with a letter"]),
    (lambda d: d.update(zones=[]), ["'zones' is empty", "at least one zone"]),
    (lambda d: d["zones"][4].update(speed_limit_mps=12.0), ["zone 'stop'", "must equal"]),
    (lambda d: d["zones"][3].pop("ramp_vph"), ["zone 'm'", "volumes"]),
    (lambda d: d["zones"][4].update(north="turn", south="cross"), ["zones[stop]", "a T"]),
    (lambda d: d["zones"][4].update(kind="crossroads"), ["zones[stop]", "kind"]),
]


@pytest.mark.parametrize(("change", "words"), BAD)
def test_a_bad_corridor_is_refused_in_one_sentence_naming_the_zone(tmp_path, change, words):
    data = copy.deepcopy(GENERATED)
    change(data)
    path = _write(tmp_path, data)
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    message = str(caught.value)
    assert "\n" not in message.strip() and str(path) in message
    for word in words:
        assert word in message, message


@pytest.mark.sumo
def test_roads_that_do_not_connect_are_refused_naming_the_zone(tmp_path):
    """netconvert connects what the layout asks for; a route whose edges the built network
    does not connect (here: the T's road sent straight to the test route's exit) is refused
    with the zone where it breaks."""
    scenario = load_scenario(_write(tmp_path, GENERATED))
    files = build_network(scenario)
    layout = _layout(scenario)
    road = layout.routes["tee_south"]
    broken = replace(layout, routes={**layout.routes, "tee_south": (road[0], road[-1])})
    with pytest.raises(NetworkError, match="zone 'tee': netconvert did not connect road"):
        _check_connected(files.net_file, broken)
    _check_connected(files.net_file, layout)  # the real layout passes


@pytest.mark.sumo
def test_a_merging_zone_that_does_not_cover_the_crossing_is_refused(tmp_path):
    """The coordinator lets a crossing vehicle in once its predecessor has left the merging
    zone, so S must hold the junction's internal lanes plus a vehicle on every road through
    it; the built network says how long they are."""
    data = copy.deepcopy(GENERATED)
    data["zones"][4].update(merging_zone_length_m=10.0)
    scenario = load_scenario(_write(tmp_path, data))
    with pytest.raises(NetworkError, match="zone 'stop': its merging zone \\(10 m\\) does not"):
        load_corridor(scenario, build_network(scenario))
    # the built-in S = 20 m covers the crossing (14.4 m on the test route plus 5 m)
    load_corridor(load_scenario("intersection"), build_network(load_scenario("intersection")))


def test_intersection_fields_are_checked_where_they_are():
    with pytest.raises(ValueError, match="needs a side road"):
        IntersectionZone(position_m=200.0, north="none", south="none")
    with pytest.raises(ValueError, match="north_vph is given"):
        IntersectionZone(position_m=200.0, north="none", south="cross", north_vph={"high": 1.0})
    zone = IntersectionZone(name="x", position_m=200.0, north="cross", south="cross")
    assert zone.arms == ["north", "south"] and not zone.turns
    assert [road for road, _ in zone.roads()] == ["x_north", "x_south"]


@pytest.mark.sumo
@pytest.mark.parametrize("name", [*NEW, "intersection:all_way"])
@pytest.mark.parametrize("penetration", [0, 50, 100])
def test_an_hour_at_the_high_volume_has_no_collision(tmp_path, name, penetration):
    """Zero collisions over an hour at the high volume; at 100 % CAVs (the optimal
    coordination case) at least 99.9 % of the CAV zone passages are coordinated; every
    road's vehicles are served. Also on the all-way stop, where SUMO's rule lets the human
    drivers who have stopped go while planned CAVs drive through without SUMO's checks."""
    from cavcoord.scenario import with_overrides_table
    from cavcoord.simulation import RunConfig, simulate

    name, _, rule = name.partition(":")
    scenario = load_scenario(name)
    if rule:
        scenario = with_overrides_table(scenario, {"crossing.right_of_way": rule}, "test")
        assert scenario.zone("crossing").right_of_way == rule
    result = simulate(RunConfig(scenario, "high", penetration, 1, 3600.0, 10.0), tmp_path)
    assert result.meta["collisions"] == 0
    routes = set(result.vehicles["route"])
    assert routes == {ROUTE_MAIN, *(road for z in scenario.zones for road, _ in z.roads())}
    if penetration == 100:
        coverage = result.meta["coverage"]
        assert coverage["coordinated_share"] >= 0.999, coverage
        assert set(coverage["zones"]) == {z.name for z in scenario.zones}


def test_side_roads_of_a_priority_intersection_have_hcm_capacity_rows(tmp_path):
    """Each side road yields to the roads on the test route there: the HCM's two-way-stop
    capacity of a minor through movement at a crossing, of a left turn for a T's north road;
    an all-way stop has no row."""
    from cavcoord.capacity import gap_acceptance_capacity_vph

    rows = {r["place"]: r for r in volume_capacity_table(load_scenario("arterial"), ["high"])}
    crossing = rows["first_street:first_street_north"]
    assert crossing["major_vph"] == 800.0  # the test route (500) and the first ramp (300)
    assert crossing["hcm_capacity_vph"] == pytest.approx(gap_acceptance_capacity_vph(800, 6.5, 4))
    tee = rows["side_street:side_street_north"]
    assert tee["hcm_capacity_vph"] == pytest.approx(gap_acceptance_capacity_vph(800, 7.1, 3.5))
    assert rows["second_ramp"]["major_vph"] == 950.0  # and the T's road that turned on
    assert list(rows) == [
        "onramp",
        "first_street:first_street_north",
        "first_street:first_street_south",
        "circle",
        "side_street:side_street_north",
        "second_ramp",
    ]
    data = load_scenario("intersection").model_dump(mode="json", exclude_none=True)
    data["zones"][0]["right_of_way"] = "all_way"
    assert volume_capacity_table(load_scenario(_write(tmp_path, data)), ["high"]) == []


@pytest.mark.sumo
@pytest.mark.parametrize("name", NEW)
def test_the_study_of_a_new_scenario_runs_and_reports(tmp_path, name):
    """The built-in study of each new scenario, shortened (high volume, 0 and 100 %, 5 min),
    runs and writes its report: F1 of its corridor, the coverage of every zone, the
    volume/capacity rows of its yield lines (none for an all-way stop: the table is empty)."""
    from cavcoord.report import write_report
    from cavcoord.study import execute_study, load_study, open_study, resolve_study

    grid = {"volumes": ["high"], "penetrations_pct": [0.0, 100.0], "seeds": 1}
    grid |= {"first_seed": 1, "duration_s": 300.0, "warmup_s": 60.0}
    out = tmp_path / name
    store, resolved = open_study(out, resolve_study(load_study(name, grid)), resume=False)
    manifest = execute_study(store, resolved, workers=1)
    assert (manifest["status"] == "ok").all()
    write_report(out)
    assert (out / "figures" / "F1.png").stat().st_size > 10_000
    coverage = pd.read_csv(out / "tables" / "coverage.csv")
    zones = {z.name for z in resolved.scenario.zones}
    assert set(coverage["zone"]) == zones | {"all"}
    ratios = pd.read_csv(out / "tables" / "volume_capacity.csv")
    expected = len(volume_capacity_table(resolved.scenario, ["high"]))
    assert len(ratios) == expected > 0
    assert all(place in (out / "report.html").read_text() for place in ratios["place"])
