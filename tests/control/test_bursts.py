"""The three rules of the full policy against the roundabout's collapses after a burst of
arrivals (docs/coordination.md, "The seventh session"), without SUMO: the SRZ meters CAVs for
the roundabout's predicted order, a minor-approach CAV without a plan is held short of its
merging zone instead of making the priority approach yield to it, and a CAV that entered
slowly may speed up to cross fast, and a slow CAV accelerates through the merging zone.
Each is also run with its field off, where the old behaviour must show."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import GAMMA, LENGTH, PHI, U_MIN, control_layer, merge_spec, roundabout_spec

from cavcoord.control.coordinator import OptimalCoordination, ZoneCoordinator, ZoneSpec
from cavcoord.control.layer import (
    GIVE_WAY_MARGIN_M,
    MODE_MAX_SPEED,
    Mode,
    _RouteZone,
)
from cavcoord.control.schedule import Crossing, headway, quickest
from cavcoord.control.trajectory import Limits, with_exit

FAST = Limits(U_MIN, 1.5, 5.0, 40.0)
RING = Limits(U_MIN, 1.5, 5.0, 25.0)
SRZ = ZoneSpec("speed_reduction", "speed_reduction", 120.0, vehicle_length_m=LENGTH)
ROUNDABOUT = roundabout_spec()
MERGE = merge_spec(through="main")
# the corridor as the test route sees it (a route starts at a merge or a roundabout), and
# the adjacent road
MAIN = [
    _RouteZone("merge", "main", 250.0, 400.0, 430.0, FAST, None),
    _RouteZone("speed_reduction", "main", 550.0, 700.0, 820.0, FAST, 18.6),
    _RouteZone("roundabout", "entry", 850.0, 1000.0, 1015.0, RING, None),
]
CIRCULATING = [_RouteZone("roundabout", "circulating", 50.0, 200.0, 215.0, RING, None)]


def _layer(kinds, routes, route_zones, zones, **options):
    return control_layer(kinds, routes, route_zones, zones, crossing_speed=20.0, **options)


def _step(layer, now, present, positions, speeds):
    speeds = np.array(speeds, dtype=float)
    index = np.array(present)
    return layer.step(now, index, np.array(positions, dtype=float), speeds, {}.get, speeds.copy())


# ------------------------------------------------------------------------ speeding up


def test_quickest_is_the_time_of_accelerating_at_the_limit_then_cruising():
    # against a numerical integration of the same motion
    for distance, v0, top in [(150.0, 8.0, 20.0), (40.0, 8.0, 20.0), (150.0, 22.0, 20.0)]:
        t, p, v, dt = 0.0, 0.0, v0, 1e-4
        while p < distance:
            a = 1.5 if v < top else 0.0
            p += v * dt + 0.5 * a * dt * dt
            v = min(v + a * dt, top) if v < top else v
            t += dt
        assert quickest(distance, v0, top, 1.5) == pytest.approx(t, abs=2e-3)


def _slow_entry(speed_up):
    """A lone ramp CAV enters the merge's control zone at 8 m/s (it was held in a queue)."""
    coordinator = ZoneCoordinator(MERGE, OptimalCoordination(), GAMMA, PHI, through_crossing=True)
    coordinator.crossing_speed_mps["ramp"] = 20.0
    coordinator.speed_up = speed_up
    _, plan, _, _ = coordinator.enter("r", "cav", "ramp", 0.0, 84.0, 8.0, 234.0, FAST)
    return plan


def test_a_cav_that_entered_slowly_may_speed_up_to_cross_at_the_crossing_speed():
    plan = _slow_entry(True)
    assert plan.v_m >= 20.0 - 1e-6  # (at the earliest time the shape ends a bit above it)
    assert not plan.trajectory.violations(FAST)
    assert plan.trajectory.position_at(plan.tm) == pytest.approx(234.0)
    # scheduled from the earliest arrival that allows it, not from t0 + L / v0 (18.75 s)
    assert plan.tm_requested == pytest.approx(quickest(150.0, 8.0, 20.0, 1.5))
    assert plan.tm < 150.0 / 8.0
    # the rule before: it crosses at most at its entry speed, no earlier than L / v0
    before = _slow_entry(False)
    assert before.v_m <= 8.0 + 1e-9
    assert before.tm >= 150.0 / 8.0 - 1e-9


# ---------------------------------------------------------------------------- metering


def _metered(meter, circulating=4):
    """``circulating`` CAVs enter the roundabout's control zone at 6 m/s, 2.5 s apart (a
    queue whose crossings end near 32 s); then a CAV enters the SRZ's control zone at
    28 m/s. Returns the layer and that CAV's plan."""
    kinds = ["cav"] * (circulating + 1)
    routes = ["roundabout"] * circulating + ["main"]
    layer = _layer(
        kinds,
        routes,
        {"main": MAIN, "roundabout": CIRCULATING},
        (MERGE, SRZ, ROUNDABOUT),
        meter_next_zone=meter,
    )

    def ring(now, count):
        return [51.0 + 6.0 * (now - 2.5 * j) for j in range(count)]

    for i in range(circulating):
        _step(layer, 2.5 * i, list(range(i + 1)), ring(2.5 * i, i + 1), [6.0] * (i + 1))
    now = 2.5 * circulating + 0.1
    present = list(range(circulating + 1))
    _step(layer, now, present, [*ring(now, circulating), 551.0], [6.0] * circulating + [28.0])
    return layer, layer.active[circulating].plan


def test_a_cav_entering_the_srz_is_metered_to_reach_the_roundabout_when_its_turn_comes():
    layer, plan = _metered(True)
    free_layer, free = _metered(False)
    rz, nxt = MAIN[1:]
    queue = layer.coordinators["roundabout"].queue
    last = max(c.tm for c in queue)
    assert last > 30.0  # the circulating queue crosses slowly
    assert plan.case.startswith("metered:")
    assert plan.tm > free.tm + 0.5  # it takes its wait in the SRZ's control zone
    assert not plan.trajectory.violations(FAST, 18.6)
    # it reaches the roundabout's merging zone, undelayed there, one slack before its slot:
    # after the whole queue, a headway apart
    assert [e["plan"] for e in layer.events if e["zone"] == "roundabout"] == ["unconstrained"] * 4
    arrival = layer._arrival_model(plan.trajectory.t0, rz, nxt, 551.0, 28.0)
    entry_s, reach_s = arrival(plan.tm)
    slot = layer._predicted_slot(plan.trajectory.t0, nxt, entry_s)
    assert slot >= last + layer._headway_at(nxt) - 1e-9
    assert reach_s == pytest.approx(slot - layer.meter_slack_s, abs=0.01)
    # the unmetered plan would have reached it earlier than that, and waited there
    assert arrival(free.tm)[1] < reach_s - 0.5
    # it is in the roundabout's predicted order until it enters that control zone
    k = len(queue)
    assert k in layer._expected["roundabout"]
    assert free_layer._expected == {} and free.case.startswith("metered:") is False


def test_the_arrival_model_matches_the_announced_trajectory_past_the_srz():
    # the announced trajectory (exit rule: through the SRZ at its cap, then u_max towards
    # 25 m/s) reaches the roundabout's control zone when the model says
    layer, plan = _metered(True)
    rz, nxt = MAIN[1:]
    act = layer.active[4]
    entry_s, reach_s = layer._arrival_model(plan.trajectory.t0, rz, nxt, 551.0, 28.0)(plan.tm)
    announced = act.announced.time_at(nxt.control_start, plan.tm, plan.tm + 60.0)
    assert entry_s == pytest.approx(announced, abs=0.05)


def test_no_queue_ahead_no_metering():
    layer, plan = _metered(True, circulating=0)
    assert not plan.case.startswith("metered:")


# ------------------------------------------------------------------ minor approach held


def _ramp_cav_without_plan(hold):
    """A planned main-road CAV merges at ~5 s; a ramp CAV without a plan (it drives W99) is
    38 m before its merging zone at 12 m/s, on course to cross at about the same time."""
    main = [_RouteZone("merge", "main", 250.0, 400.0, 430.0, FAST, None)]
    ramp = [_RouteZone("merge", "ramp", 83.0, 233.0, 263.0, FAST, None)]
    layer = _layer(
        ["cav", "cav"],
        ["main", "ramp"],
        {"main": main, "ramp": ramp},
        (MERGE,),
        minor_gives_way=hold,
    )
    _step(layer, 0.0, [0], [251.0], [30.0])
    ramp_act = None
    commands = []
    for i in range(1, 6):
        now = 0.1 * i
        p_main = layer.active[0].plan.trajectory.position_at(now)
        commands = _step(layer, now, [0, 1], [p_main, 195.0 + 12.0 * 0.1 * i], [30.0, 12.0])
        ramp_act = layer.active.get(1)
        if ramp_act is not None and ramp_act.mode is Mode.PLANNED:
            layer._move(ramp_act, Mode.YIELDING, now)  # as if a human driver had forced it
    return layer, commands, ramp_act


def test_a_minor_approach_cav_without_a_plan_is_held_short_of_the_merging_zone():
    layer, commands, act = _ramp_cav_without_plan(True)
    assert act is not None and act.mode in (Mode.FREE, Mode.YIELDING)
    caps = [c for c in commands if c[0] == "cav1" and c[2] == MODE_MAX_SPEED]
    assert caps, "no hold for the ramp CAV"
    position = 195.0 + 12.0 * 0.5
    room = 233.0 - position - 12.0 * 0.1 - GIVE_WAY_MARGIN_M
    assert caps[-1][1] == pytest.approx((-2.0 * U_MIN * room) ** 0.5)
    assert 1 in layer._held_minor
    # so the planned main-road CAV does not yield to it
    main = layer.active[0]
    positions = {0: main.plan.trajectory.position_at(0.5), 1: position}
    speeds = {0: 30.0, 1: 12.0}
    assert layer._yield_foe(0.5, main, main.plan, positions, speeds) is None
    # the rule before: no hold, and the main-road CAV yields to it
    layer, commands, act = _ramp_cav_without_plan(False)
    assert not [c for c in commands if c[0] == "cav1" and c[2] == MODE_MAX_SPEED]
    main = layer.active[0]
    assert layer._yield_foe(0.5, main, main.plan, positions, speeds) == 1


def test_a_held_cav_gets_its_speed_back_once_the_priority_crossing_is_past():
    layer, _, act = _ramp_cav_without_plan(True)
    main = layer.active[0]
    after = main.plan.tm + 3.0  # the main-road CAV is through; the ramp CAV waited near 2 m
    commands = _step(layer, after, [0, 1], [440.0, 225.0], [30.0, 0.5])
    assert ("cav1", layer.cav_max_speed, MODE_MAX_SPEED) in commands
    assert 1 not in layer._held_minor


# ------------------------------------------------------- accelerating through the zone


def _slow_crossing(accelerate_through):
    """A ramp CAV crossing the merge's merging zone (30 m) at 5 m/s, as it announces it: with
    ``accelerate_through`` it accelerates at u_max from its merging time towards 28.2 m/s."""
    plan = _slow_entry(False)  # crosses at its entry speed, 8 m/s
    trajectory = with_exit(plan.trajectory, 264.0, None, 28.2, 2.4, 3.0, 1.5, accelerate_through)
    return plan, trajectory


def test_a_cav_that_accelerates_through_the_zone_announces_it_from_its_merging_time():
    plan, through = _slow_crossing(True)
    _, before = _slow_crossing(False)
    tm, v_m = plan.tm, plan.v_m
    assert through.speed_at(tm + 2.0) == pytest.approx(v_m + 3.0)
    assert before.speed_at(tm + 2.0) == pytest.approx(v_m)  # study.md 4.4: at v_m through it
    # both reach 28.2 m/s and keep it; the accelerating one clears the 30 m zone sooner
    assert through.speed_at(tm + 30.0) == pytest.approx(28.2)
    clear = (-v_m + (v_m**2 + 2 * 1.5 * 30.0) ** 0.5) / 1.5
    assert through.time_at(264.0, tm, tm + 60.0) == pytest.approx(tm + clear, abs=1e-6)
    assert before.time_at(264.0, tm, tm + 60.0) == pytest.approx(tm + 30.0 / v_m, abs=1e-6)


def test_headways_after_an_accelerating_crossing_are_its_clearing_times():
    plan, through = _slow_crossing(True)
    crossing = Crossing("r", "cav", "ramp", plan.tm, plan.v_m, through, 234.0)
    v_m = plan.v_m
    constant = headway(crossing, True, 20.0, 30.0, GAMMA, PHI, 5.0, LENGTH, True)
    exact = headway(crossing, True, 20.0, 30.0, GAMMA, PHI, 5.0, LENGTH, True, exact=True)
    # max(S, delta + l) = 30 m: at 8 m/s 3.75 s; accelerating at 1.5 m/s^2 about 2.6 s
    assert constant == pytest.approx(30.0 / v_m)
    assert exact == pytest.approx((-v_m + (v_m**2 + 2 * 1.5 * 30.0) ** 0.5) / 1.5, abs=1e-6)
    # an HDV (no announced trajectory) keeps the constant-speed estimate
    hdv = Crossing("h", "hdv", "ramp", plan.tm, v_m)
    assert headway(hdv, True, 20.0, 30.0, GAMMA, PHI, 5.0, LENGTH, True, exact=True) == constant


def _main_behind_slow_ramp(accelerate_through):
    """A slow ramp CAV (8 m/s, merging at 18.75 s) is planned first; a main-road CAV enters
    10 s later at 20 m/s, early enough to wait for it."""
    coordinator = ZoneCoordinator(MERGE, OptimalCoordination(), GAMMA, PHI, through_crossing=True)
    coordinator.accelerate_through = accelerate_through

    def announce(trajectory):
        return with_exit(trajectory, 264.0, None, 28.2, 2.4, 3.0, 1.5, accelerate_through)

    def announce_main(trajectory):
        return with_exit(trajectory, 430.0, None, 28.2, 2.4, 3.0, 1.5, accelerate_through)

    coordinator.enter("r", "cav", "ramp", 0.0, 84.0, 8.0, 234.0, FAST, join_m=30.0,
                      announce=announce)  # fmt: skip
    _, plan, _, _ = coordinator.enter(
        "m", "cav", "main", 10.0, 251.0, 20.0, 400.0, FAST, announce=announce_main
    )
    return coordinator, plan


def test_a_cav_behind_an_accelerating_crossing_merges_sooner_and_never_inside_it():
    coordinator, plan = _main_behind_slow_ramp(True)
    _, before = _main_behind_slow_ramp(False)
    ramp = coordinator.queue[0]
    assert plan is not None and before is not None
    assert not plan.case.startswith("resequenced")
    assert ramp.vehicle_id == "r" and ramp.tm == pytest.approx(18.75)
    assert plan.tm < before.tm - 0.5
    # the ramp CAV has left the merging zone (30 m past its entry) when the main-road CAV
    # enters it, on the trajectory it announced and flies
    assert ramp.trajectory.position_at(plan.tm) >= ramp.pz + 30.0 - 1e-6
    assert not plan.trajectory.violations(FAST)
