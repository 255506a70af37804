"""CAV coordination in real SUMO runs: safety, plan tracking, switches, the controller interface."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from helpers import deterministic_drivers, lone_vehicle, with_vehicles

from cavcoord.control.layer import LOST_REASONS
from cavcoord.network import build_network, load_corridor
from cavcoord.scenario import POLICIES, with_policy, with_settings
from cavcoord.simulation import RunConfig, run_to_directory, simulate

pytestmark = pytest.mark.sumo


def _run(scenario, penetration, out, duration=3600.0, record=0.1, seed=1, volume="high"):
    config = RunConfig(scenario, volume, penetration, seed, duration, record_interval_s=record)
    return run_to_directory(config, out)


@pytest.fixture(scope="module")
def full_cav(scenario, tmp_path_factory):
    """100 % CAVs at the high volume for a simulated hour."""
    out = tmp_path_factory.mktemp("cav") / "p100"
    return out, _run(scenario, 100, out)


@pytest.fixture(scope="module")
def medium_cav(scenario, tmp_path_factory):
    """100 % CAVs at the medium volume for a simulated hour, on another seed (2)."""
    out = tmp_path_factory.mktemp("cav") / "medium-p100-s2"
    return out, _run(scenario, 100, out, seed=2, volume="medium")


@pytest.fixture(scope="module")
def mixed(scenario, tmp_path_factory):
    runs = {}
    for p in (20, 50):
        out = tmp_path_factory.mktemp("cav") / f"p{p}"
        runs[p] = (out, _run(scenario, p, out, record=0.1))
    return runs


def _events(result) -> pd.DataFrame:
    return result.events.to_pandas()


def _coordinated(events: pd.DataFrame) -> pd.DataFrame:
    """CAV zone passages that crossed their merging zone on a plan (the event column)."""
    return events[(events.kind == "cav") & events.coordinated]


def _trajectories(result) -> pd.DataFrame:
    t = result.trajectories.to_pandas()
    for column in ("vehicle_id", "route", "kind", "edge"):
        t[column] = t[column].astype(str)
    return t


def test_no_collisions_at_full_penetration(full_cav):
    _, result = full_cav
    assert result.meta["collisions"] == 0
    assert len(result.collisions) == 0


def test_unswitched_cavs_reach_the_merging_zone_on_time(full_cav):
    _, result = full_cav
    events = _events(result)
    cav = events[events.kind == "cav"]
    # the scheduler's request is recorded, and a plan never merges before it
    assert cav.requested_tm_s.notna().all()
    # plans made once, on entry, in the FIFO order
    planned = cav[
        (cav.plan != "infeasible")
        & (cav.replanned == 0)
        & (cav.regained == 0)
        & (cav.order_changes == 0)
    ]
    assert (planned.planned_tm_s >= planned.requested_tm_s - 1e-6).all()
    # every CAV that kept its plan (never switched) reached its merging zone on time
    kept = cav[(cav.plan != "infeasible") & ~cav.switched & cav.realised_tm_s.notna()]
    assert len(kept) > 300
    assert kept["tm_error_s"].abs().max() < 0.2
    ok = _coordinated(events)
    # and those that crossed on their plan (the README: "to within about 1 ms") did so to the
    # millisecond: the ballistic update reaches the commanded speed exactly at each step
    flown = (ok.realised_tm_s - ok.planned_tm_s).abs()
    assert len(ok) > 1000 and flown.quantile(0.99) < 0.001 and flown.max() < 0.002
    # every CAV of the run had a zone event in every zone it reached
    assert set(ok["zone"]) == {"merge", "speed_reduction", "roundabout"}


def test_the_controlled_vehicle_steps_cover_every_plan(full_cav):
    """The benchmark's denominator: vehicles under our speed commands, step by step. Every
    coordinated CAV is among them from its zone entry to its merging zone at least."""
    _, result = full_cav
    ok = _coordinated(_events(result))
    planned_steps = np.floor((ok["realised_tm_s"] - ok["t0_s"]) / 0.1).sum()
    meta = result.meta
    assert planned_steps > 0
    assert planned_steps <= meta["controlled_vehicle_steps"] < meta["vehicle_steps"]


def test_the_controlled_vehicle_steps_count_the_planned_and_the_held(
    scenario, tmp_path, monkeypatch
):
    """The loop's count equals the layer's own sets, step by step: the CAVs under a plan
    (through their merging zones) and the vehicles the creep guard holds."""
    from cavcoord.control.layer import ControlLayer

    counted = {"planned": 0, "held": 0}
    step = ControlLayer.step

    def counting_step(self, *args, **kwargs):
        commands = step(self, *args, **kwargs)
        counted["planned"] += len(self._controlled) + len(self._approaching)
        counted["held"] += len(self._guarded) + len(self._emergency)
        return commands

    monkeypatch.setattr(ControlLayer, "step", counting_step)
    result = simulate(RunConfig(scenario, "high", 50, 2, 900, record_interval_s=1.0), tmp_path)
    assert counted["planned"] > 0 and counted["held"] > 0
    assert result.meta["controlled_vehicle_steps"] == counted["planned"] + counted["held"]


def test_realised_control_effort_matches_the_plan(full_cav):
    _, result = full_cav
    ok = _coordinated(_events(result))
    error = (ok["realised_cost"] - ok["planned_cost"]).abs()
    assert (error <= 0.05 * ok["planned_cost"] + 0.02).all(), ok.loc[error.idxmax()]


TRACKING_M = 0.08
"""How far a CAV may be from its plan's position at a step (realised merging times are within
2 ms of the plan's, `test_unswitched_cavs_reach_the_merging_zone_on_time`: 8 cm at 40 m/s;
the outer 8 cm of each merging zone are not checked): the recursion spaces conflicting
crossings with no margin, so a vehicle leaving the zone exactly as the next one enters may be
seen a few millimetres inside it at that step (seed 1, 100 %, 1771.9 s: 6 mm, 0.2 ms)."""


def _merging_zone_occupancy(trajectories, corridor, zone):
    rows = []
    for route, zones in corridor.route_zones.items():
        for z in zones:
            if z.name != zone:
                continue
            inside = trajectories[
                (trajectories.route == route)
                & (trajectories.position_m >= z.merge_start_m + TRACKING_M)
                & (trajectories.position_m < z.merge_end_m - TRACKING_M)
            ]
            approach = corridor.approaches[(route, zone)]
            rows.append(inside.assign(approach=approach)[["time_s", "vehicle_id", "approach"]])
    return pd.concat(rows)


def test_at_the_medium_volume_on_another_seed_every_zone_is_coordinated_and_safe(medium_cav):
    """Issue 11's target at the medium volume (95 % of the CAV passages of every zone on a
    plan), zero collisions, and no passage without a plan for want of one, on seed 2."""
    _, result = medium_cav
    assert result.meta["collisions"] == 0
    zones = result.meta["coverage"]["zones"]
    assert set(zones) == {"merge", "speed_reduction", "roundabout"}
    for zone, figures in zones.items():
        assert figures["coordinated_share"] >= 0.95, (zone, figures)


@pytest.mark.parametrize("penetration", [100, 50, "medium"])
def test_no_two_coordinated_cavs_from_conflicting_approaches_share_a_merging_zone(
    full_cav, mixed, medium_cav, scenario, penetration
):
    runs = {100: full_cav, "medium": medium_cav}
    _, result = runs[penetration] if penetration in runs else mixed[penetration]
    corridor = load_corridor(scenario, build_network(scenario))
    events = _events(result)
    trajectories = _trajectories(result)
    for zone in ("merge", "roundabout"):
        inside = _merging_zone_occupancy(trajectories, corridor, zone)
        # the passages that crossed on their plan (after a regain, on the later plan)
        crossed = _coordinated(events)
        crossed = crossed[crossed.zone == zone]
        coordinated = inside[inside.vehicle_id.isin(crossed.vehicle_id)]
        assert len(coordinated) > (100 if penetration == 50 else 200)  # not vacuous
        approaches = coordinated.groupby("time_s")["approach"].nunique()
        assert (approaches <= 1).all(), approaches[approaches > 1].head()


def test_coordinated_cavs_keep_delta_in_control_zones(full_cav, scenario):
    """Gaps measured on the trajectories, bumper to bumper, along each lane of the corridor.

    A ramp vehicle joins the main road's lane where its junction lane ends (the start of
    main_mid), not where the merging zone starts: inside the merging zone the two approaches
    still run on separate junction lanes, and there the lateral constraint keeps them apart
    (tested above).
    """
    _, result = full_cav
    corridor = load_corridor(scenario, build_network(scenario))
    v = scenario.vehicles
    t = _trajectories(result)
    ramp_merge = corridor.route_zones["ramp"][0].merge_start_m
    shift = ramp_merge - scenario.zone("merge").merge_position_m
    joint = next(sp.start_m for sp in corridor.route_spans["ramp"] if sp.edge_id == "main_mid")
    assert ramp_merge < joint < ramp_merge + scenario.zone("merge").merging_zone_length_m
    on_ramp = (t.route == "ramp") & (t.position_m < joint)
    t["lane"] = np.where(t.route == "roundabout", "adjacent", np.where(on_ramp, "ramp", "main"))
    t["lane_m"] = np.where((t.route == "ramp") & ~on_ramp, t.position_m - shift, t.position_m)
    t = t[t.lane != "adjacent"].sort_values(["time_s", "lane", "lane_m"])
    t["gap"] = t.groupby(["time_s", "lane"])["lane_m"].shift(-1) - v.length_m - t["lane_m"]
    t["slack"] = t["gap"] - (v.gamma_m + v.phi_s * t["speed_mps"])
    events = _coordinated(_events(result))
    events = events[events.approach != "circulating"]
    # from the start of the plan it crossed on (a CAV may plan again after a switch), and
    # after the recovery of a short entry gap at u_min
    start = np.fmax(events["plan_t0_s"], events["recovery_end_s"].fillna(-np.inf))
    windows = events.assign(start_s=start)[["vehicle_id", "zone", "start_s", "realised_tm_s"]]
    joined = t.merge(windows, on="vehicle_id")
    in_zone = joined[(joined.time_s >= joined.start_s) & (joined.time_s < joined.realised_tm_s)]
    in_zone = in_zone[in_zone.gap.notna()]
    assert len(in_zone) > 10_000
    assert in_zone["slack"].min() >= -0.05, in_zone.nsmallest(3, "slack")


def test_mixed_traffic_has_no_collision_and_logs_switches(mixed):
    """Zero collisions with a CAV in them (and none at all) at 20 and 50 %, high volume.

    Two mechanisms used to produce contacts here: SUMO's W99 lets a driver within CC0 of a
    stopped leader creep into it (now held by the creep guard), and a switched CAV yielding
    late at a junction was stopped within one step by SUMO and rear-ended (switched CAVs now
    drive W99, whose braking SUMO bounds by the emergency deceleration, as for HDVs)."""
    for _p, (_, result) in mixed.items():
        collisions = result.collisions.to_pandas()
        assert len(collisions) == 0, collisions
        events = _events(result)
        switched = events[events.switched]
        assert len(switched) > 0
        assert switched["switch_time_s"].notna().all()
        assert set(switched["switch_reason"]) <= {"rear_end", "yield"}
        assert (switched["switch_time_s"] >= switched["t0_s"]).all()


def test_hdv_estimates_are_recorded_with_their_error(mixed):
    _, result = mixed[50]
    events = _events(result)
    hdv = events[events.kind == "hdv"]
    assert len(hdv) > 100 and (hdv.plan == "estimate").all()
    measured = hdv[hdv.realised_tm_s.notna()]
    np.testing.assert_allclose(measured.tm_error_s, measured.realised_tm_s - measured.planned_tm_s)
    # at the speed reduction zone an HDV's constant-speed estimate is optimistic: it brakes
    srz = measured[measured.zone == "speed_reduction"]
    assert srz.tm_error_s.median() > 0


def test_lone_cav_drives_at_the_limits_and_is_never_delayed(scenario, tmp_path):
    scenario = deterministic_drivers(scenario)
    config = RunConfig(scenario, "low", 100, 1, 200)
    cav = simulate(config, tmp_path / "cav", demand=lone_vehicle("cav"))
    hdv = simulate(config, tmp_path / "hdv", demand=lone_vehicle("hdv"))
    events = _events(cav).set_index("zone")
    assert not events.switched.any()
    for zone in ("merge", "roundabout"):
        row = events.loc[zone]
        own = row.t0_s + ({"merge": 400.0, "roundabout": 1000.0}[zone] - row.p0_m) / row.v0_mps
        assert row.planned_tm_s == pytest.approx(own, abs=1e-6)  # no one to wait for
        assert row.plan == "unconstrained"
        assert abs(row.tm_error_s) < 0.2
    # at the SRZ the reduced limit, not traffic, sets the merging time
    assert "terminal_speed" in events.loc["speed_reduction"].plan
    t = _trajectories(cav)
    inside = t[(t.position_m > 700.2) & (t.position_m < 819.9)]
    assert inside.speed_mps.max() <= scenario.zone("speed_reduction").speed_limit_mps + 1e-6
    corridor = load_corridor(scenario, build_network(scenario))
    limits = np.array([corridor.span_at(p).speed_limit_mps for p in t.position_m])
    assert (t.speed_mps <= limits + 1e-6).all()
    # it anticipates the SRZ more gently than the human driver (cav_decel_mps2, then the
    # energy-optimal braking profile instead of braking at the last moment): a little slower
    assert cav.vehicles.travel_time_s[0] == pytest.approx(hdv.vehicles.travel_time_s[0], rel=0.05)
    assert cav.vehicles.travel_time_s[0] >= hdv.vehicles.travel_time_s[0] - 0.1


class ConstantSpeed:
    """A minimal controller written against the interface alone (no inheritance): every CAV
    keeps its entry speed to the merging zone, ignoring the queue."""

    name = "constant_speed"

    def __init__(self):
        self.entries = []

    def plan(self, entry):
        from cavcoord.control.coordinator import Plan
        from cavcoord.control.trajectory import InfeasibleError, plan

        self.entries.append(entry)
        tm = entry.t0 + (entry.pz - entry.p0) / max(entry.v0, entry.limits.v_min)
        try:
            trajectory = plan(
                entry.t0, entry.p0, entry.v0, tm, entry.pz, entry.limits, entry.v_terminal_max
            )
        except InfeasibleError:
            return None
        return Plan(entry.vehicle_id, entry.zone.name, tm, trajectory, "constant_speed")

    def speed_command(self, plan, t_next):
        return float(plan.trajectory.state(t_next)[1])


def test_a_custom_controller_plugs_in_without_touching_the_loop(scenario, tmp_path):
    controller = ConstantSpeed()
    result = simulate(RunConfig(scenario, "low", 100, 2, 300), tmp_path, controller=controller)
    assert result.meta["controller"] == "constant_speed"
    events = _events(result)
    cav = events[events.kind == "cav"]
    # the controller plans every entry, and again for CAVs that plan again (full policy)
    firsts = {}
    for e in controller.entries:
        firsts.setdefault((e.zone.name, e.vehicle_id), e.t0)
    assert len(firsts) == len(cav) > 10
    # every plan taken after entry came from the controller too
    later = (cav.replanned + cav.regained).sum()
    assert len(controller.entries) - len(firsts) >= later
    for row in cav.itertuples():
        assert firsts[(row.zone, row.vehicle_id)] == row.t0_s
    # (the coordinator may change the order it plans in: "resequenced")
    assert set(cav.plan) <= {"constant_speed", "resequenced:constant_speed", "infeasible"}
    # what the controller received: the zone, the CAV's state and the queue ahead
    entry = controller.entries[-1]
    assert entry.zone.name in {"merge", "speed_reduction", "roundabout"}
    assert entry.pz > entry.p0 and entry.v0 > 0
    # the queue ahead holds other vehicles of the same zone that entered earlier
    with_queue = [e for e in controller.entries if e.queue]
    assert with_queue
    for e in with_queue:
        ids = [c.vehicle_id for c in e.queue]
        assert e.vehicle_id not in ids and len(set(ids)) == len(ids)
        for c in e.queue:
            t_in = firsts.get((e.zone.name, c.vehicle_id))
            assert t_in is None or t_in <= e.t0  # CAVs among them entered no later
    kept = cav[
        cav.plan.str.endswith("constant_speed") & (cav.zone != "speed_reduction") & ~cav.switched
    ]
    kept = kept[kept.realised_tm_s.notna()]
    assert len(kept) > 10
    np.testing.assert_allclose(kept.realised_tm_s, kept.planned_tm_s, atol=0.2)


def _cav_speeds_inside_the_srz(result, scenario):
    corridor = load_corridor(scenario, build_network(scenario))
    t = _trajectories(result)
    t = t[t.kind == "cav"]
    parts = []
    for route, zones in corridor.route_zones.items():
        for zone in zones:
            if zone.kind == "speed_reduction":
                on = t[
                    (t.route == route)
                    & (t.position_m > zone.merge_start_m + 0.2)
                    & (t.position_m < zone.merge_end_m - 0.1)
                ]
                parts.append(on.speed_mps)
    return pd.concat(parts)


def test_cavs_enter_the_speed_reduction_zone_at_most_at_its_limit(full_cav, scenario):
    _, result = full_cav
    limit = scenario.zone("speed_reduction").speed_limit_mps
    events = _events(result)
    srz = events[(events.zone == "speed_reduction") & (events.kind == "cav")]
    planned = srz[srz.plan != "infeasible"]
    assert len(planned) > 300
    assert (planned.planned_vm_mps <= limit + 1e-6).all()
    speeds = _cav_speeds_inside_the_srz(result, scenario)
    assert len(speeds) > 1000 and speeds.max() <= limit + 1e-6


def test_no_vehicle_brakes_harder_than_its_emergency_deceleration(mixed, full_cav, scenario):
    """Every step's speed change stays within the emergency deceleration (9 m/s^2).

    A switched CAV used to be stopped from 16 m/s within one step by SUMO's junction logic
    when it had to yield late; recorded every step, the bound is exact."""
    bound = scenario.vehicles.emergency_decel_mps2 + 1e-6
    for _, result in [*mixed.values(), full_cav]:
        accel = result.trajectories.column("accel_mps2").to_numpy()
        assert len(accel) > 100_000
        assert accel.min() >= -bound, accel.min()


def test_switched_cavs_keep_the_speed_reduction_limit_too(mixed, scenario):
    """In mixed traffic many CAVs follow an HDV into the SRZ; they must not enter it fast."""
    limit = scenario.zone("speed_reduction").speed_limit_mps
    for _p, (_, result) in mixed.items():
        events = _events(result)
        switched = events[(events.zone == "speed_reduction") & events.switched]
        assert len(switched) > 10
        speeds = _cav_speeds_inside_the_srz(result, scenario)
        assert len(speeds) > 100 and speeds.max() <= limit + 1e-6


def test_switch_gaps_are_bumper_to_bumper_also_when_gamma_is_not_cc0(scenario, tmp_path):
    """SUMO's leader gap leaves out the follower's minGap, which for a CAV is gamma: the gap a
    switch records must equal the bumper gap on the trajectories (gamma 2.5 m, CC0 1.5 m)."""
    rows = []
    for policy in POLICIES:  # (the full policy switches less often: both are pooled)
        apart = with_policy(with_vehicles(scenario, gamma_m=2.5), policy)
        # (at 100 % the full policy hardly switches on the main road: behind human drivers)
        penetration = 100 if policy == "legacy" else 50
        config = RunConfig(apart, "high", penetration, 1, 600.0, record_interval_s=0.1)
        result = simulate(config, tmp_path / policy)
        events = _events(result)
        t = _trajectories(result).set_index(["vehicle_id", "time_s"])
        rear_end = events.switch_reason == "rear_end"
        switched = events[rear_end & events.switch_leader.str.len().gt(0)]
        for e in switched.itertuples():
            own = t.loc[(e.vehicle_id, e.switch_time_s)]
            key = (e.switch_leader, e.switch_time_s)
            if key in t.index and t.loc[key, "route"] == own.route == "main":
                measured = t.loc[key, "position_m"] - apart.vehicles.length_m - own.position_m
                rows.append((policy, e.switch_gap_m, measured))
    assert len(rows) > 20 and {r[0] for r in rows} == set(POLICIES)
    recorded, measured = np.array([r[1:] for r in rows]).T
    np.testing.assert_allclose(recorded, measured, atol=1e-6)


def test_the_full_policy_coordinates_more_than_the_legacy_one_and_both_stay_safe(
    scenario, tmp_path
):
    """The old policy stays selectable: on the same seed (high volume, 100 %, 20 minutes)
    both run without a collision and the full one coordinates more passages. run.json and
    the events agree on the coverage."""
    results = {}
    for policy in ("full", "legacy"):
        config = RunConfig(
            with_policy(scenario, policy), "high", 100, 3, 1200, record_interval_s=1.0
        )
        results[policy] = simulate(config, tmp_path / policy)
    for policy, result in results.items():
        assert result.meta["collisions"] == 0, policy
        assert result.meta["coordination_policy"] == policy
        events = _events(result)
        counted = events[(events.kind == "cav") & (events.lost_reason != "unfinished")]
        covered = result.meta["coverage"]
        assert covered["passages"] == len(counted) > 300
        assert covered["coordinated_share"] == pytest.approx(counted.coordinated.mean(), abs=1e-6)
        assert set(counted.lost_reason) <= set(LOST_REASONS)  # every cause is documented
    full, legacy = (results[p].meta["coverage"] for p in ("full", "legacy"))
    assert full["coordinated_share"] > legacy["coordinated_share"] + 0.1
    # no human driver forces a CAV off its plan at 100 %: none plans again
    assert _events(results["full"]).regained.sum() == 0


def test_in_mixed_traffic_cavs_forced_off_their_plan_by_a_human_driver_plan_again(mixed, corridor):
    """50 %, high volume: CAVs that switched behind or yielded to a human driver plan again
    once the driver is out of the way (full policy), and then keep their new t^m: measured
    on the trajectories (the first record past the merging-zone entry, 0.1 s apart)."""
    _, result = mixed[50]
    events = _events(result)
    regained = events[(events.kind == "cav") & (events.regained > 0)]
    assert len(regained) > 10
    assert (regained.plan_t0_s > regained.switch_time_s).all()
    crossed = regained[regained.coordinated]
    assert len(crossed) > 5
    t = _trajectories(result).set_index("vehicle_id")
    starts = {
        (route, z.name): z.merge_start_m
        for route, zones in corridor.route_zones.items()
        for z in zones
    }
    for row in crossed.itertuples():
        own = t.loc[row.vehicle_id]
        pz = starts[(own.route.iloc[0], row.zone)]
        measured = own.time_s[own.position_m >= pz].min()
        assert row.planned_tm_s - 0.2 <= measured <= row.planned_tm_s + 0.2 + 0.1, row


@pytest.mark.parametrize("penetration", [100, 50])
def test_yields_and_order_changes_happen_and_stay_safe(full_cav, mixed, penetration):
    """The yield rule and the re-sequencing are exercised by the hour-long runs (not only by
    the hand-placed vehicles of tests/control), and every yield names its foe."""
    _, result = full_cav if penetration == 100 else mixed[penetration]
    events = _events(result)
    cav = events[events.kind == "cav"]
    yields = cav[cav.switch_reason == "yield"]
    assert len(yields) >= 10
    # a passage lost by its yield says so, unless the CAV planned again after it (full policy:
    # after yielding to a human driver) and crossed on the new plan, or lost that one too
    kept_lost = yields[yields.regained == 0]
    assert kept_lost.lost_reason.isin(["yield_to_cav", "yield_to_hdv"]).all()
    if penetration == 50:
        assert (yields.regained > 0).any()
    assert (yields.switch_leader != "").all()  # the foe it gave way to
    if penetration == 50:
        assert (yields.lost_reason == "yield_to_hdv").any()
    # re-sequencing: CAVs placed before others they could not wait for, and those displaced
    # (at 100 %; with main-road CAVs slowed where they may have to wait, the merge is FIFO and
    # re-sequencing is rare: 9 in this hour, none at 50 %; coordination.priority_slow_down)
    resequenced = cav[cav.plan.str.startswith("resequenced")]
    if penetration == 100:
        assert len(resequenced) >= 5
        assert (cav.order_changes > 0).sum() > len(resequenced)  # the displaced ones count too
    assert result.meta["collisions"] == 0


def test_main_road_cavs_slowed_before_the_merge_get_feasible_plans(scenario, tmp_path):
    """Arrive able to wait (coordination.priority_slow_down): at 100 %, the high volume, seed 2,
    20 minutes, main-road CAVs that may have to wait enter the merge's control zone at 30.4 m/s
    and get feasible plans; with the rule before (40 m/s, the order by earliest arrival) some
    cannot wait for a slow ramp CAV ahead and drive without a plan, and the merge's coordinated
    share is lower. A lone CAV is not slowed (test_lone_cav_drives_at_the_limits_...)."""
    found = {}
    for slow in ("true", "false"):
        variant = with_settings(scenario, [f"coordination.priority_slow_down={slow}"])
        config = RunConfig(variant, "high", 100, 2, 1200.0, record_interval_s=10.0)
        result = simulate(config, tmp_path / slow)
        assert result.meta["collisions"] == 0
        events = _events(result)
        merge = events[(events.zone == "merge") & (events.kind == "cav")]
        merge = merge[merge.lost_reason != "unfinished"]
        main = merge[merge.approach == "main"]
        found[slow] = (
            merge.coordinated.mean(),
            (main.lost_reason == "infeasible").sum(),
            (main.v0_mps <= 30.45).mean(),
        )
    share, infeasible, slowed = found["true"]
    assert share >= 0.95 and share > found["false"][0] + 0.1
    assert infeasible <= 1 < found["false"][1]
    assert slowed > 0.5 and found["false"][2] < 0.2  # most entries slowed, with the rule before few
