"""The built SUMO network: lengths, priorities and zone positions where the scenario puts them."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import sumolib

from cavcoord.network import ROUTE_MAIN, build_network, load_corridor
from cavcoord.scenario import with_settings

# mcity's roads and test-route edges (its ids as before the zone sequence)
ROUTE_RAMP = "ramp"
ROUTE_ROUNDABOUT = "roundabout"
MAIN_EDGES = ("main_in", "main_mid", "srz", "approach", "rb_w_s", "rb_s_e", "exit")


@pytest.fixture(scope="module")
def net(network):
    return sumolib.net.readNet(str(network.net_file), withInternal=True)


def _state(net, from_edge: str, to_edge: str) -> str:
    connections = net.getEdge(from_edge).getConnections(net.getEdge(to_edge))
    assert connections, f"no connection {from_edge} -> {to_edge}"
    return connections[0].getState()


def test_test_route_length_matches_scenario(scenario, corridor):
    assert corridor.length_m == pytest.approx(scenario.test_route_length_m, rel=0.01)
    # the two-pass build makes it exact to the rounding of lane lengths in the net file
    assert abs(corridor.length_m - scenario.test_route_length_m) < 0.1


def test_roundabout_is_a_real_roundabout_with_circulating_priority(net, scenario):
    roundabouts = net.getRoundabouts()
    assert len(roundabouts) == 1
    assert set(roundabouts[0].getEdges()) == {"rb_w_s", "rb_s_e", "rb_e_n", "rb_n_w"}
    # circulating traffic passing the test route's entry has priority (M) ...
    assert _state(net, "rb_n_w", "rb_w_s") == "M"
    # ... and the test route's entry yields (m)
    assert _state(net, "approach", "rb_w_s") == "m"
    # the adjacent road's own entry yields too
    assert _state(net, "adj_in", "rb_n_w") == "m"


def test_ramp_is_minor_and_main_road_has_priority(net, scenario):
    assert _state(net, "ramp", "main_mid") == "m"
    assert _state(net, "main_in", "main_mid") == "M"


def test_ramp_visibility_is_written(network, scenario):
    text = network.net_file.read_text()
    assert f'visibility="{scenario.zone("merge").ramp_visibility_m:.2f}"' in text


def test_adjacent_flow_circulates_past_the_test_route_entry(network):
    route = network.routes[ROUTE_ROUNDABOUT]
    assert route[0] == "adj_in"
    # it drives on the ring through the west node, where the test route enters
    assert "rb_n_w" in route and "rb_w_s" in route
    assert network.routes[ROUTE_MAIN] == MAIN_EDGES
    assert network.routes[ROUTE_RAMP][1:] == MAIN_EDGES[1:]


def test_zone_intervals_sit_where_the_scenario_puts_them(scenario, corridor):
    merge, srz, roundabout = scenario.intervals()
    # the merge junction begins at the merge position, the reduced limit at the SRZ start,
    # the roundabout junction at the entry position
    assert corridor.lane_offset(":merge_1") == pytest.approx(merge.merge_start_m, abs=0.01)
    assert corridor.span_at(srz.merge_start_m + 0.5).speed_limit_mps == pytest.approx(18.6)
    assert corridor.span_at(srz.merge_start_m - 1.0).speed_limit_mps == pytest.approx(40.0)
    assert corridor.span_at(srz.merge_end_m + 1.0).speed_limit_mps == pytest.approx(25.0)
    assert corridor.span_at(roundabout.merge_start_m + 0.5).edge_id.startswith(":rb_w")
    assert corridor.span_at(roundabout.merge_start_m - 0.5).edge_id == "approach"
    for zone in (merge, srz, roundabout):
        assert corridor.zone_of(zone.control_start_m + 1)[1] == "control"
        assert corridor.zone_of(zone.merge_start_m + 0.01) == (zone, "merging")
    assert corridor.zone_of(100.0) is None


def test_ramp_zones_end_at_the_merge_junction(corridor, net):
    ramp_merge = corridor.route_zones[ROUTE_RAMP][0]
    ramp_length = net.getEdge("ramp").getLane(0).getLength()
    assert ramp_merge.merge_start_m == pytest.approx(ramp_length)
    assert ramp_merge.control_length_m == pytest.approx(150.0)


def test_join_offsets_are_the_junction_lanes_into_the_shared_edge(corridor, network, net):
    """Where the approaches of a zone share a lane after it: at the roundabout the entry and
    the circulating road reach rb_w_s through junction lanes of different lengths (read
    from SUMO's connections); at the merge both reach main_mid alike; the SRZ is one lane."""
    offsets = corridor.join_offsets()
    for route, edges in network.routes.items():
        if "rb_w_s" not in edges:
            continue
        before = net.getEdge(edges[edges.index("rb_w_s") - 1])
        (connection,) = before.getConnections(net.getEdge("rb_w_s"))
        via = net.getLane(connection.getViaLaneID()).getLength()
        assert offsets[(route, "roundabout")] == pytest.approx(via)
    assert offsets[("roundabout", "roundabout")] - offsets[("main", "roundabout")] > 1.0
    assert offsets[("main", "merge")] == pytest.approx(offsets[("ramp", "merge")])
    assert offsets[("main", "speed_reduction")] == offsets[("ramp", "speed_reduction")] == 0.0


def test_join_offsets_refuse_approaches_that_never_share_a_lane(corridor):
    """The joined-lane check needs a lane the approaches share after the zone; a geometry
    without one is an error, not an offset of 0."""
    spans = corridor.route_spans[ROUTE_ROUNDABOUT]
    apart = [replace(span, edge_id=f"elsewhere_{span.edge_id}") for span in spans]
    broken = replace(corridor, route_spans={**corridor.route_spans, ROUTE_ROUNDABOUT: apart})
    with pytest.raises(ValueError, match="roundabout never share a lane"):
        broken.join_offsets()


def test_corridor_position_mapping(corridor):
    assert corridor.position("main_in_0", 12.5) == 12.5
    assert corridor.position("srz", 0.0) == pytest.approx(700.1, abs=0.01)
    with pytest.raises(KeyError):
        corridor.position("ramp_0", 1.0)
    edges = corridor.edges_at(ROUTE_MAIN, [0.0, 399.9, 400.1, 1182.0])
    assert list(edges) == ["main_in", "main_in", ":merge_1", "exit"]


def test_network_is_cached_by_content(scenario, network):
    again = build_network(scenario)
    assert again.key == network.key
    assert again.net_file.stat().st_mtime == network.net_file.stat().st_mtime


def test_curvature_cap_option_limits_circulating_speed(scenario):
    capped = with_settings(scenario, ["roundabout.curvature_caps_speed=true"])
    files = build_network(capped)
    corridor = load_corridor(capped, files)
    ring = [s for s in corridor.spans if s.edge_id == "rb_w_s"][0]
    assert ring.speed_limit_mps == pytest.approx(math.sqrt(5.5 * 20.0), abs=0.01)
    free = [
        s for s in load_corridor(scenario, build_network(scenario)).spans if s.edge_id == "rb_w_s"
    ][0]
    assert free.speed_limit_mps == pytest.approx(25.0)


def test_ramp_traffic_that_leaves_before_the_roundabout_ends_with_the_srz(scenario, corridor):
    from cavcoord.scenario import with_overrides_table

    leaving = with_overrides_table(scenario, {"demand.ramp_leaves_before_roundabout": True}, "t")
    files = build_network(leaving)
    assert files.key == build_network(scenario).key  # the same network, other routes
    assert files.routes[ROUTE_RAMP] == ("ramp", "main_mid", "srz")
    other = load_corridor(leaving, files)
    assert [z.name for z in other.route_zones[ROUTE_RAMP]] == ["merge", "speed_reduction"]
    assert [z.name for z in corridor.route_zones[ROUTE_RAMP]] == [
        "merge", "speed_reduction", "roundabout",
    ]  # fmt: skip
    ramp_end = other.route_lengths_m[ROUTE_RAMP]
    srz = other.route_zones[ROUTE_RAMP][1]
    assert ramp_end == pytest.approx(srz.merge_end_m, abs=0.5)  # it ends with the SRZ
    assert other.route_zones["main"] == corridor.route_zones["main"]


@pytest.mark.sumo
def test_the_corridor_says_who_meets_whom_in_each_zone(corridor):
    """The approaches, the right of way and the conflicting pairs come from the corridor, per
    (route, zone): the names the events carry, as the layer had them by kind of zone."""
    assert corridor.approaches == {
        ("main", "merge"): "main",
        ("ramp", "merge"): "ramp",
        ("main", "speed_reduction"): "main",
        ("ramp", "speed_reduction"): "main",
        ("main", "roundabout"): "entry",
        ("ramp", "roundabout"): "entry",
        ("roundabout", "roundabout"): "circulating",
    }
    assert corridor.right_of_way == {
        "merge": "main",
        "speed_reduction": None,
        "roundabout": "circulating",
    }
    assert corridor.conflicts("merge") == {frozenset({"main", "ramp"})}
    assert corridor.conflicts("speed_reduction") == frozenset()
    assert corridor.conflicts("roundabout") == {frozenset({"entry", "circulating"})}
