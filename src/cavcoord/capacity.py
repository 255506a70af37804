"""The capacity of the corridor's yield lines, measured in SUMO, against the Highway Capacity
Manual (HCM, 6th edition).

A capacity run saturates one minor approach of a place (a merge or a roundabout of the
corridor, by its zone name) and sends a given flow on the major one; every other road is empty:

- a roundabout (mcity's ``roundabout``): the test route, at `SATURATING_VPH`, enters it against
  its adjacent road's circulating flow;
- a merge (mcity's ``merge``): its on-ramp, saturated, joins the main road's flow.

The capacity is the minor approach's flow over its yield line (the vehicles that cross it in
the window after the warm-up, per hour), valid where a queue stood before the line for most of
the window (``queued_share``). A volume must be positive, so "no major flow" is
`NO_FLOW_VPH`. The HCM curves: the single-lane roundabout entry, c = 1380 exp(-1.02e-3 v_c)
pc/h (HCM 6th ed., eq. 22-1), and the gap-acceptance capacity of a yield-controlled minor
stream, c = v_c exp(-v_c t_c / 3600) / (1 - exp(-v_c t_f / 3600)) (Harders; the
HCM's two-way-stop potential capacity), here with the HCM's base critical headway and
follow-up time of a minor-street right turn (6.2 s, 3.3 s), the nearest the HCM has to a
single-lane on-ramp that yields. ``benchmarks/capacity.py`` sweeps both places and plots them
(docs/capacity.md).
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cavcoord.network import ROUTE_MAIN, build_network, load_corridor
from cavcoord.scenario import (
    IntersectionZone,
    MergeZone,
    RoundaboutZone,
    Scenario,
    scenario_from_dict,
)

Place = str  # the name of a merge or roundabout zone
PLACES: tuple[Place, ...] = ("roundabout", "merge")
"""The places of the built-in mcity corridor (`places` gives any corridor's)."""
SATURATING_VPH = 2400.0
NO_FLOW_VPH = 1e-3
CAPACITY_VOLUME = "capacity"
QUEUE_SPEED_MPS = 5.0  # a minor vehicle slower than this close to its line is queued
QUEUE_REACH_M = 100.0  # how far before the line a queue is looked for [m]
# HCM 6th ed.: single-lane roundabout entry, c = A exp(-B v_c) [pc/h]
HCM_ROUNDABOUT_A = 1380.0
HCM_ROUNDABOUT_B = 1.02e-3
# HCM 6th ed., two-way stop control, base critical headway and follow-up time of a minor-street
# right turn onto a two-lane major street [s]
HCM_RIGHT_TURN_TC_S = 6.2
HCM_RIGHT_TURN_TF_S = 3.3
# ... of a minor-street through movement and of a minor-street left turn (a side road that
# crosses the test route, a T's north road turning east) [s]
HCM_THROUGH_TC_S = 6.5
HCM_THROUGH_TF_S = 4.0
HCM_LEFT_TURN_TC_S = 7.1
HCM_LEFT_TURN_TF_S = 3.5


def places(scenario: Scenario) -> list[Place]:
    """The corridor's yield lines: its merges and roundabouts, in corridor order."""
    return [z.name for z in scenario.zones if isinstance(z, MergeZone | RoundaboutZone)]


def minor_route(scenario: Scenario, place: Place) -> str:
    """The route of a place's minor approach: a merge's ramp, a roundabout's entry (the test
    route)."""
    zone = scenario.zone(place)
    return zone.road_name if isinstance(zone, MergeZone) else ROUTE_MAIN


def hcm_roundabout_capacity_vph(circulating_vph: float) -> float:
    """HCM 6th ed. capacity of a single-lane roundabout entry [veh/h, pc = veh here]."""
    return HCM_ROUNDABOUT_A * math.exp(-HCM_ROUNDABOUT_B * circulating_vph)


def gap_acceptance_capacity_vph(
    major_vph: float, tc_s: float = HCM_RIGHT_TURN_TC_S, tf_s: float = HCM_RIGHT_TURN_TF_S
) -> float:
    """Potential capacity of a minor stream that needs a gap of tc_s and follows at tf_s
    (Harders; the HCM's two-way-stop formula) [veh/h]; 3600 / tf_s without major flow."""
    if major_vph <= 0:
        return 3600.0 / tf_s
    q = major_vph / 3600.0
    return major_vph * math.exp(-q * tc_s) / (1.0 - math.exp(-q * tf_s))


def capacity_scenario(scenario: Scenario, place: Place, major_vph: float) -> Scenario:
    """The scenario with a volume 'capacity' that saturates the minor approach of ``place``
    against ``major_vph`` on the major one."""
    if place not in places(scenario):
        raise ValueError(f"place must be one of {places(scenario)}, not {place!r}")
    data = scenario.model_dump(mode="json")
    major = max(float(major_vph), NO_FLOW_VPH)
    zone = scenario.zone(place)
    saturated = zone.road_name if isinstance(zone, MergeZone) else ROUTE_MAIN
    flowing = ROUTE_MAIN if isinstance(zone, MergeZone) else zone.road_name

    def rate(road: str) -> float:
        return SATURATING_VPH if road == saturated else major if road == flowing else 0.0

    data["demand"]["volumes"] = {CAPACITY_VOLUME: {"main_vph": rate(ROUTE_MAIN)}}
    for spec, entry in zip(scenario.zones, data["zones"], strict=True):
        for road, field in spec.road_fields():
            entry[field] = {CAPACITY_VOLUME: rate(road)}
    return scenario_from_dict(data, f"capacity run at the {place}")


def volume_capacity_table(scenario: Scenario, volumes: list[str]) -> list[dict]:
    """Per volume level, the demand and the HCM capacity of every yield line (in corridor
    order) and their ratio.

    A roundabout's entry carries the roads on the test route there (the test route, and the
    ramps' vehicles that have not left) against its road's circulating flow; a merge carries
    its ramp's against the roads on the test route there; at a priority intersection each side
    road (place ``<zone>:<road>``) yields to the roads on the test route there, by the HCM's
    two-way-stop capacity of a minor through movement (a crossing), a minor left turn (a T's
    north road, turning east) or a minor right turn (a T's south road). An all-way stop has no
    row (the HCM's all-way-stop method is not a gap-acceptance formula).
    """
    rows = []
    for name in volumes:
        rates = scenario.road_rates_vph(name)
        for zone in scenario.zones:
            if isinstance(zone, IntersectionZone) and zone.right_of_way == "main":
                through = sum(rates[road] for road in scenario.roads_on_route_at(zone.name))
                for arm in zone.arms:
                    road = zone.road_of(arm)
                    movement = getattr(zone, arm)
                    tc, tf = (HCM_THROUGH_TC_S, HCM_THROUGH_TF_S)
                    if movement == "turn":
                        tc, tf = (
                            (HCM_LEFT_TURN_TC_S, HCM_LEFT_TURN_TF_S)
                            if arm == "north"
                            else (HCM_RIGHT_TURN_TC_S, HCM_RIGHT_TURN_TF_S)
                        )
                    capacity = gap_acceptance_capacity_vph(through, tc, tf)
                    rows.append(
                        {
                            "volume": name,
                            "place": f"{zone.name}:{road}",
                            "demand_vph": rates[road],
                            "major_vph": through,
                            "hcm_capacity_vph": capacity,
                            "volume_to_capacity": rates[road] / capacity,
                        }
                    )
            if zone.name not in places(scenario):
                continue
            place = zone.name
            through = sum(rates[road] for road in scenario.roads_on_route_at(place))
            if isinstance(zone, RoundaboutZone):
                demand, major = through, rates[zone.road_name]
                capacity = hcm_roundabout_capacity_vph(major)
            else:
                demand, major = rates[zone.road_name], through
                capacity = gap_acceptance_capacity_vph(major)
            rows.append(
                {
                    "volume": name,
                    "place": place,
                    "demand_vph": demand,
                    "major_vph": major,
                    "hcm_capacity_vph": capacity,
                    "volume_to_capacity": demand / capacity,
                }
            )
    return rows


@dataclass(frozen=True)
class Capacity:
    """One capacity measurement."""

    place: str
    major_vph: float  # the major flow asked for [veh/h]
    penetration_pct: float
    seed: int
    flow_vph: float  # the minor approach's flow over its yield line [veh/h]
    queued_share: float  # share of the window with a queue before the line [-]
    collisions: int


def line_position_m(scenario: Scenario, place: Place) -> float:
    """Where the minor approach of ``place`` meets the major one, along the minor route [m]."""
    corridor = load_corridor(scenario, build_network(scenario))
    zone = next(z for z in corridor.route_zones[minor_route(scenario, place)] if z.name == place)
    return zone.merge_start_m


def measure_capacity(
    scenario: Scenario,
    place: Place,
    major_vph: float,
    penetration_pct: float = 0.0,
    seed: int = 1,
    duration_s: float = 1200.0,
    warmup_s: float = 300.0,
) -> Capacity:
    """Run SUMO with the minor approach of ``place`` saturated and measure its flow."""
    from cavcoord.simulation import RunConfig, simulate

    chosen = capacity_scenario(scenario, place, major_vph)
    config = RunConfig(chosen, CAPACITY_VOLUME, penetration_pct, seed, duration_s, 1.0)
    with tempfile.TemporaryDirectory(prefix="cavcoord-capacity-") as folder:
        result = simulate(config, Path(folder))
    samples = result.trajectories.to_pandas()
    minor = samples[samples["route"] == minor_route(chosen, place)]
    line = line_position_m(chosen, place)
    crossed = minor[minor["position_m"] >= line].groupby("vehicle_id")["time_s"].min()
    # a vehicle inserted past the line (none here) would count at its first sample
    window = duration_s - warmup_s
    flow = float(((crossed >= warmup_s) & (crossed < duration_s)).sum()) * 3600.0 / window
    near = minor[
        (minor["time_s"] >= warmup_s)
        & (minor["position_m"] < line)
        & (minor["position_m"] >= line - QUEUE_REACH_M)
        & (minor["speed_mps"] < QUEUE_SPEED_MPS)
    ]
    seconds = np.unique(np.floor(near["time_s"].to_numpy()))
    return Capacity(
        place=place,
        major_vph=float(major_vph),
        penetration_pct=float(penetration_pct),
        seed=int(seed),
        flow_vph=flow,
        queued_share=len(seconds) / window,
        collisions=result.collisions.num_rows,
    )


__all__ = [
    "Capacity",
    "PLACES",
    "capacity_scenario",
    "gap_acceptance_capacity_vph",
    "hcm_roundabout_capacity_vph",
    "line_position_m",
    "measure_capacity",
    "minor_route",
    "places",
    "volume_capacity_table",
]
