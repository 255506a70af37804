"""The full coordination policy without SUMO: the mode table, the switch rule that relies on
announced plans, the recovery of a short entry gap, the order by earliest arrival at the merge,
the slow-down before the merge and coordination regained after a yield. The behaviours the
full policy adds are also run with the legacy rule, which does not have them; what both
policies share (the delta rule behind a human driver) is run with both, and the coverage
measure is checked on a table."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pytest
from helpers import GAMMA, LENGTH, PHI, U_MIN, control_layer, merge_spec

from cavcoord.control.coordinator import OptimalCoordination, ZoneCoordinator, ZoneSpec
from cavcoord.control.layer import (
    MODE_APPROACH,
    MODE_MAX_SPEED,
    MODE_PLAN,
    MODE_RELEASE,
    TRANSITIONS,
    Mode,
    _Active,
    _RouteZone,
)
from cavcoord.control.schedule import delta, headway
from cavcoord.control.trajectory import Limits
from cavcoord.metrics import coverage

LIMITS = Limits(U_MIN, 1.5, 5.0, 40.0)
# as built for the corridor: the main road (40 m/s) is the merge's priority approach
MERGE = merge_spec(priority="main")
SRZ = ZoneSpec("speed_reduction", "speed_reduction", 120.0, vehicle_length_m=LENGTH)
MAIN = [
    _RouteZone("merge", "main", 250.0, 400.0, 430.0, LIMITS, None),
    _RouteZone("speed_reduction", "main", 550.0, 700.0, 820.0, LIMITS, 18.6),
]
RAMP = [_RouteZone("merge", "ramp", 83.0, 233.0, 263.0, LIMITS, None)]


def _layer(policy, kinds, routes, controller=None, zones=(MERGE, SRZ), **options):
    route_zones = {"main": MAIN, "ramp": RAMP}
    return control_layer(kinds, routes, route_zones, zones, policy, controller, **options)


def _step(layer, now, present, positions, speeds, leaders):
    """One step with the vehicles ``present`` (demand indices) at those positions [m] and
    speeds [m/s]; ``leaders`` maps a vehicle id to (leader id, gap)."""
    index = np.array(present)
    speeds = np.array(speeds, dtype=float)
    return layer.step(
        now, index, np.array(positions, dtype=float), speeds, leaders.get, speeds.copy()
    )


def _commands_of(commands, vid):
    return [c for c in commands if c[0] == vid]


# --------------------------------------------------------------------------- the mode table


def test_every_mode_has_its_transitions_and_other_changes_are_refused():
    assert set(TRANSITIONS) == {None, *Mode}
    for targets in TRANSITIONS.values():
        assert targets <= set(Mode)
    # entering a zone gives a plan or none; a crossing CAV never goes back to a plan
    assert TRANSITIONS[None] == {Mode.PLANNED, Mode.FREE}
    # only a CAV that left its plan plans again; one without a plan on entry keeps none
    assert TRANSITIONS[Mode.FREE] == frozenset()
    assert Mode.PLANNED in TRANSITIONS[Mode.FOLLOWING] & TRANSITIONS[Mode.YIELDING]
    assert Mode.PLANNED not in TRANSITIONS[Mode.MERGING] | TRANSITIONS[Mode.HOLDING]
    layer = _layer("full", ["cav"], ["main"])
    act = _Active(0, MAIN[0], {}, None, Mode.MERGING)
    with pytest.raises(ValueError, match="cannot go from mode merging to plan"):
        layer._move(act, Mode.PLANNED, 0.0)
    act = _Active(0, MAIN[0], {}, None, None)
    with pytest.raises(ValueError, match="cannot go from mode None to merging"):
        layer._move(act, Mode.MERGING, 0.0)


# ------------------------------------------------------------------------- the switch rule


def _behind_at_delta(policy):
    """CAV 1 enters the merge's control zone exactly delta behind CAV 0, both at 30 m/s on
    their plans; returns the layer and CAV 1's command in that step."""
    layer = _layer(policy, ["cav", "cav"], ["main", "main"])
    _step(layer, 0.0, [0], [251.0], [30.0], {})
    gap = delta(30.0, GAMMA, PHI)
    ahead = 251.0 + 30.0 * 1.4
    commands = _step(
        layer, 1.4, [0, 1], [ahead, ahead - LENGTH - gap], [30.0, 30.0], {"cav1": ("cav0", gap)}
    )
    return layer, _commands_of(commands, "cav1")


def test_a_cav_at_delta_behind_a_planned_cav_keeps_its_plan():
    layer, commands = _behind_at_delta("full")
    assert [mode for _, _, mode in commands] == [MODE_PLAN]
    event = next(e for e in layer.events if e["vehicle_id"] == "cav1")
    assert not event["switched"] and layer.active[1].mode is Mode.PLANNED
    # the legacy rule switches it: the gap is at delta
    layer, commands = _behind_at_delta("legacy")
    assert (("cav1", -1.0, MODE_RELEASE)) in commands
    event = next(e for e in layer.events if e["vehicle_id"] == "cav1")
    assert event["switched"] and event["lost_reason"] == "entered_short"


def test_a_cav_behind_a_cav_that_leaves_its_announced_plan_falls_back_to_delta():
    layer, _ = _behind_at_delta("full")
    # CAV 0 brakes hard (1 m behind where it announced it would be): when CAV 1 looks again
    # (0.45 s after it found the plan compatible) it no longer relies on that plan, and at
    # delta the rear-end constraint is active for it again
    ahead = 251.0 + 30.0 * 1.9 - 1.0
    gap = delta(30.0, GAMMA, PHI) - 1.0
    commands = _step(
        layer,
        1.9,
        [0, 1],
        [ahead, ahead - LENGTH - gap],
        [28.0, 30.0],
        {"cav1": ("cav0", gap)},
    )
    assert ("cav1", -1.0, MODE_RELEASE) in commands
    event = next(e for e in layer.events if e["vehicle_id"] == "cav1")
    assert event["lost_reason"] == "leader_off_plan"


@pytest.mark.parametrize("policy", ["full", "legacy"])
def test_a_cav_behind_a_human_driver_still_switches_at_delta(policy):
    layer = _layer(policy, ["cav", "hdv"], ["main", "main"])
    _step(layer, 0.0, [0], [251.0], [30.0], {})
    gap = delta(30.0, GAMMA, PHI)  # an HDV ahead at delta: the constraint is active
    commands = _step(
        layer, 0.1, [0, 1], [254.0, 254.0 + LENGTH + gap], [30.0, 30.0], {"cav0": ("hdv1", gap)}
    )
    assert ("cav0", -1.0, MODE_RELEASE) in commands
    event = layer.events[0]
    assert event["switch_reason"] == "rear_end" and event["lost_reason"] == "behind_hdv"
    assert not event["coordinated"]


# --------------------------------------------------------------- a short entry recovers


def _short_entry(through_crossing):
    """CAV b enters 5 m behind CAV a, both at 20 m/s (delta is 25.5 m)."""
    spec = ZoneSpec("z", "merge", 30.0, frozenset(), True, LENGTH)
    coordinator = ZoneCoordinator(
        spec, OptimalCoordination(), GAMMA, PHI, through_crossing=through_crossing
    )
    a = coordinator.enter("a", "cav", "main", 0.0, 255.0, 20.0, 400.0, LIMITS)
    b = coordinator.enter("b", "cav", "main", 0.5, 255.0, 20.0, 400.0, LIMITS)
    return a.plan.trajectory, b.plan


def test_a_cav_entering_short_of_delta_recovers_its_gap_as_soon_as_its_limits_allow():
    ahead, plan = _short_entry(True)
    assert plan.case.startswith("recovery:")
    own = plan.trajectory
    t = np.arange(own.t0, plan.tm, 0.01)
    gap = ahead.state(t)[0] - LENGTH - own.state(t)[0]
    required = delta(own.state(t)[1], GAMMA, PHI)
    assert gap.min() >= GAMMA  # never closer than gamma on the way
    recovered = t >= own.recovery_end
    assert (gap[recovered] >= required[recovered] - 1e-6).all()
    # as soon as braking at u_min allows: with the leader at 20 m/s, the deficit of 20.5 m
    # closes when 1.5 tau^2 + 3.6 tau = 20.5, tau = 2.69 s (on a 0.1 s grid)
    tau = (-3.6 + np.sqrt(3.6**2 + 4 * 1.5 * 20.5)) / 3.0
    assert own.recovery_end - own.t0 == pytest.approx(tau, abs=0.1)
    assert own.state(own.t0 + 1.0)[2] == pytest.approx(U_MIN)
    # the legacy rule's plan only keeps the gap from shrinking: it reaches delta much later
    _, legacy = _short_entry(False)
    assert not legacy.case.startswith("recovery")
    t = np.arange(legacy.trajectory.t0, legacy.tm, 0.01)
    gap = ahead.state(t)[0] - LENGTH - legacy.trajectory.state(t)[0]
    short = gap < delta(legacy.trajectory.state(t)[1], GAMMA, PHI) - 1e-6
    assert short.any() and t[short].max() > own.recovery_end + 2.0


# ------------------------------------------------------- the order by earliest arrival


def test_a_main_road_cav_that_must_go_first_is_ordered_first_with_the_headways_kept():
    """A ramp CAV at 20 m/s, then main-road CAVs at 30 and 40 m/s: the recursion's FIFO order
    would make the second wait longer than it can within 150 m; the coordinator orders the
    zone by earliest arrival, and the ramp CAV goes last."""
    spec = ZoneSpec(
        "merge", "merge", 30.0, frozenset({frozenset(("main", "ramp"))}), True, LENGTH, "main"
    )
    coordinator = ZoneCoordinator(spec, OptimalCoordination(), GAMMA, PHI, through_crossing=True)
    coordinator.enter("R", "cav", "ramp", 0.0, 83.0, 20.0, 233.0, LIMITS)
    coordinator.enter("M1", "cav", "main", 0.5, 250.0, 30.0, 400.0, LIMITS)
    fast = coordinator.enter("M2", "cav", "main", 3.5, 250.0, 40.0, 400.0, LIMITS)
    assert fast.plan is not None
    assert fast.plan.tm - 3.5 <= 150.0 / 40.0 + 0.8  # within what 40 m/s allows
    assert [c.vehicle_id for c in coordinator.queue] == ["M1", "M2", "R"]
    for first, then in zip(coordinator.queue, coordinator.queue[1:], strict=False):
        conflicting = MERGE.conflicting(first.approach, then.approach)
        h = headway(first, conflicting, then.v_m, 30.0, GAMMA, PHI, 5.0, LENGTH, True)
        assert then.tm >= first.tm + h - 1e-6  # the recursion's headways hold


def _behind_a_slow_ramp_driver(policy):
    """A human driver enters the ramp's control zone at 8 m/s (FIFO estimate: 18.75 s to the
    merge); a main-road CAV at 40 m/s enters its control zone a second later."""
    layer = _layer(policy, ["hdv", "cav"], ["ramp", "main"])
    _step(layer, 0.0, [0], [83.5], [8.0], {})
    _step(layer, 1.0, [0, 1], [91.5, 251.0], [8.0, 40.0], {})
    return next(e for e in layer.events if e["vehicle_id"] == "cav1")


def test_a_fast_main_road_cav_behind_a_slow_ramp_vehicle_gets_a_feasible_plan():
    event = _behind_a_slow_ramp_driver("full")
    # the driver can still stop before the merge and gives way by the rules: the CAV does
    # not wait for it
    assert event["plan"] == "unconstrained"
    assert event["planned_tm_s"] == pytest.approx(1.0 + 149.0 / 40.0)
    # FIFO with the legacy rule: it cannot wait 18 s within 150 m, and a human driver's
    # estimate cannot be moved
    event = _behind_a_slow_ramp_driver("legacy")
    assert event["plan"] == "infeasible" and event["lost_reason"] == "infeasible"


# ------------------------------------------------------------ the slow-down before the merge


@dataclass
class _NoPlanFor(OptimalCoordination):
    """The study's controller, except that it leaves one CAV without a plan."""

    refused: str = ""

    def plan(self, entry):
        return None if entry.vehicle_id == self.refused else super().plan(entry)


def _main_road_cav_behind_a_ramp_cav(controller=None):
    """A ramp CAV plans at 20 m/s; 0.5 s later a main-road CAV 150 m before its control zone
    at 40 m/s would arrive too close behind it (it merges first): it slows before the zone."""
    layer = _layer("full", ["cav", "cav"], ["ramp", "main"], controller)
    _step(layer, 0.0, [0], [83.5], [20.0], {})
    commands = _step(layer, 0.5, [0, 1], [93.5, 100.0], [20.0, 40.0], {})
    return layer, _commands_of(commands, "cav1")


def test_a_cav_slowed_before_the_merge_is_let_go_when_it_enters_without_a_plan():
    layer, commands = _main_road_cav_behind_a_ramp_cav(_NoPlanFor(refused="cav1"))
    [(_, speed, mode)] = commands
    target = layer._approaching[1][0]
    assert mode == MODE_APPROACH and target < 40.0 - 1.0
    assert speed == pytest.approx(40.0 - 1.5 * 0.1)  # braking at 1.5 m/s^2 towards it
    # between two evaluations it goes on braking towards the same target
    commands = _step(layer, 0.6, [0, 1], [95.5, 103.99], [20.0, 39.85], {})
    assert _commands_of(commands, "cav1") == [("cav1", pytest.approx(39.7), MODE_APPROACH)]
    # it enters the control zone and gets no plan: back to W99, not held at its target
    commands = _step(layer, 4.0, [0, 1], [163.5, 251.0], [20.0, 37.0], {})
    assert _commands_of(commands, "cav1") == [("cav1", -1.0, MODE_RELEASE)]
    assert layer.active[1].mode is Mode.FREE and 1 not in layer._approaching


def test_a_cav_slowed_before_the_merge_is_taken_over_by_its_plan_on_entry():
    layer, _ = _main_road_cav_behind_a_ramp_cav()
    target = layer._approaching[1][0]  # it enters at the speed it was slowed to
    commands = _step(layer, 4.0, [0, 1], [163.5, 251.0], [20.0, target], {})
    assert [mode for _, _, mode in _commands_of(commands, "cav1")] == [MODE_PLAN]
    assert layer.active[1].mode is Mode.PLANNED and 1 not in layer._approaching


def test_a_cav_before_the_merge_slows_down_behind_a_slow_planned_cav_of_its_own_lane():
    # CAV 0 entered the main road's control zone at 20 m/s; CAV 1, 150 m behind at 40 m/s,
    # could not keep delta behind it within the zone even braking at u_min: it slows before
    layer = _layer("full", ["cav", "cav"], ["main", "main"])
    _step(layer, 0.0, [0], [251.0], [20.0], {})
    commands = _step(layer, 0.5, [0, 1], [261.0, 110.0], [20.0, 40.0], {"cav1": ("cav0", 146.0)})
    [(_, speed, mode)] = _commands_of(commands, "cav1")
    target = layer._approaching[1][0]
    assert mode == MODE_APPROACH and target < 40.0 - 1.0
    assert speed == pytest.approx(40.0 - 1.5 * 0.1)
    # alone on its lane, at 40 m/s, it is left alone
    layer = _layer("full", ["cav"], ["main"])
    assert _commands_of(_step(layer, 0.5, [0], [110.0], [40.0], {}), "cav0") == []


def test_the_slow_down_before_the_merge_leaves_a_cav_under_emergency_braking_alone():
    layer = _layer("full", ["cav", "cav"], ["ramp", "main"])
    _step(layer, 0.0, [0], [83.5], [20.0], {})
    _step(layer, 0.4, [0, 1], [91.5, 100.0], [20.0, 40.0], {})  # (no evaluation yet)
    layer._emergency.add(1)  # the braking guard holds it
    layer._next_approach = 0.0
    assert _commands_of(layer._approach(0.4), "cav1") == []
    assert 1 not in layer._approaching
    # once the guard lets it go, it is slowed like any other
    layer._emergency.discard(1)
    layer._next_approach = 0.0
    [(_, _, mode)] = _commands_of(layer._approach(0.4), "cav1")
    assert mode == MODE_APPROACH and 1 in layer._approaching


# ------------------------------------------ arriving able to wait (priority_slow_down)

# as built for the corridor with coordination.priority_slow_down: no priority approach, FIFO
MERGE_FIFO = merge_spec()
CAN_WAIT = (LIMITS.v_min**2 - 2.0 * U_MIN * 150.0) ** 0.5  # 30.41 m/s


def _waiting_layer(kinds, routes, policy="full"):
    return _layer(policy, kinds, routes, zones=(MERGE_FIFO, SRZ), priority_slow_down=True)


def _drive(layer, present, positions, speeds, until, leaders=None):
    """Step the vehicles at their commanded speeds (the others at theirs) from t = 0 to
    ``until``; returns each step's speed commands before its zone of vehicle 'cav<last>', and
    keeps all of its commands in ``layer.test_commands``."""
    positions, speeds = list(positions), list(speeds)
    seen, every = [], []
    vid = f"cav{present[-1]}"
    for n in range(int(round(until / 0.1))):
        commands = _step(layer, n * 0.1, present, positions, speeds, leaders or {})
        every += _commands_of(commands, vid)
        own = [c for c in _commands_of(commands, vid) if c[2] == MODE_APPROACH]
        seen.append(own)
        if own:
            speeds[-1] = own[0][1]
        positions = [p + v * 0.1 for p, v in zip(positions, speeds, strict=True)]
    layer.test_commands = every
    return seen, positions[-1], speeds[-1]


def test_a_lone_main_road_cav_is_not_slowed_before_the_merge():
    layer = _waiting_layer(["cav"], ["main"])
    seen, position, speed = _drive(layer, [0], [0.0], [40.0], 6.0)
    assert not any(seen) and speed == 40.0 and position > 239.0
    assert layer._decided[0]  # it passed the last point from which it could have slowed
    assert layer.entry_caps == {"ramp": pytest.approx(27.2947, abs=1e-3)}  # no cap on it


@pytest.mark.parametrize("reason", ["ramp_vehicle", "slower_ahead"])
def test_a_main_road_cav_that_may_have_to_wait_slows_to_where_it_can(reason):
    """A ramp vehicle upstream of its merging zone, or a slower vehicle ahead on the main
    road: the CAV at 40 m/s brakes at |u_min| to 30.4 m/s (from where it can slow to v_min
    within the 150 m of its control zone) and keeps that speed to the zone."""
    if reason == "ramp_vehicle":
        layer = _waiting_layer(["hdv", "cav"], ["ramp", "main"])
        start, speeds = [0.0, 0.0], [5.0, 40.0]  # (still before its control zone at 6 s)
    else:
        layer = _waiting_layer(["hdv", "cav"], ["main", "main"])
        start, speeds = [150.0, 0.0], [38.0, 40.0]
    seen, position, speed = _drive(layer, [0, 1], start, speeds, 6.0)
    commanded = [c[0][1] for c in seen if c]
    assert commanded[0] == pytest.approx(40.0 + U_MIN * 0.1)  # at |u_min| from the first step
    assert min(commanded) == pytest.approx(CAN_WAIT) and position < 250.0
    assert speed == pytest.approx(CAN_WAIT)
    # there W99 takes over, with that speed as its maximum (a speed command would push it
    # into a queue ahead of it)
    after = [c for c in layer.test_commands if c[2] != MODE_APPROACH]
    assert after == [
        ("cav1", pytest.approx(CAN_WAIT), MODE_MAX_SPEED),
        ("cav1", -1.0, MODE_RELEASE),
    ]
    # at its control zone the maximum speed is lifted and its plan takes over
    ahead = start[0] + 6.1 * speeds[0]
    commands = _step(layer, 6.1, [0, 1], [ahead, 250.5], [speeds[0], CAN_WAIT], {})
    assert [c[2] for c in _commands_of(commands, "cav1")] == [MODE_MAX_SPEED, MODE_PLAN]
    assert _commands_of(commands, "cav1")[0][1] == layer.cav_max_speed
    assert 1 not in layer._approaching and 1 not in layer._waiting_capped


def test_a_main_road_cav_past_its_decision_point_keeps_its_speed():
    """From 40 m/s, braking at |u_min| to 30.4 m/s takes 113 m: a ramp vehicle that appears
    when the CAV is closer to its control zone than that no longer slows it (it entered the
    ramp later, and reaches its own control zone after the CAV reaches its own)."""
    layer = _waiting_layer(["cav", "hdv"], ["main", "ramp"])
    _step(layer, 0.0, [0], [130.0], [40.0], {})
    assert layer._decided[0]
    commands = _step(layer, 0.1, [0, 1], [134.0, 0.0], [40.0, 27.0], {})
    assert _commands_of(commands, "cav0") == [] and 0 not in layer._approaching


def test_the_decision_is_open_until_the_last_point_from_which_the_braking_still_fits():
    """125 m before its control zone at 40 m/s (braking to 30.4 m/s takes 113 m, plus two
    steps' travel) a CAV is still open: a ramp vehicle appearing then slows it."""
    layer = _waiting_layer(["cav", "hdv"], ["main", "ramp"])
    _step(layer, 0.0, [0], [125.0], [40.0], {})
    assert not layer._decided[0]
    commands = _step(layer, 0.1, [0, 1], [129.0, 0.0], [40.0, 27.0], {})
    assert _commands_of(commands, "cav0") == [("cav0", pytest.approx(39.7), MODE_APPROACH)]


@pytest.mark.parametrize("other", ["slower_behind", "ramp_vehicle_past_its_merging_zone"])
def test_no_reason_to_wait_no_slow_down(other):
    """A slower vehicle behind it, or a ramp vehicle already in its merging zone, does not
    make a main-road CAV wait."""
    if other == "slower_behind":
        layer = _waiting_layer(["hdv", "cav"], ["main", "main"])
        start, speeds = [-50.0, 0.0], [30.0, 40.0]
    else:
        layer = _waiting_layer(["hdv", "cav"], ["ramp", "main"])
        start, speeds = [240.0, 0.0], [25.0, 40.0]
    seen, _, speed = _drive(layer, [0, 1], start, speeds, 4.0)
    assert not any(seen) and speed == 40.0


def test_a_cav_held_by_the_braking_guard_is_left_to_it_and_decides_after():
    layer = _waiting_layer(["hdv", "cav"], ["ramp", "main"])
    index, positions, speeds = np.array([0, 1]), np.array([0.0, 0.0]), np.array([5.0, 40.0])
    layer._emergency.add(1)  # the braking guard holds it
    layer._slow_down(index, positions, speeds)
    assert 1 not in layer._approaching and not layer._decided[1]
    layer._emergency.discard(1)  # let go: now it is slowed
    layer._slow_down(index, positions, speeds)
    assert layer._approaching[1][0] == pytest.approx(CAN_WAIT) and layer._decided[1]


def test_the_slow_down_is_the_full_policys_and_replaces_the_order_by_earliest_arrival():
    legacy = _waiting_layer(["hdv", "cav"], ["ramp", "main"], policy="legacy")
    seen, _, speed = _drive(legacy, [0, 1], [10.0, 0.0], [20.0, 40.0], 3.0)
    assert not any(seen) and speed == 40.0
    # a layer whose merge still names the main road its priority approach keeps the old rule
    old = _layer("full", ["hdv", "cav"], ["ramp", "main"], priority_slow_down=True)
    assert old._waits == []


def test_the_corridor_built_with_the_slow_down_schedules_its_merge_fifo():
    from cavcoord.control.layer import build_control_layer
    from cavcoord.demand import generate_demand
    from cavcoord.network import build_network
    from cavcoord.scenario import load_scenario, with_settings
    from cavcoord.simulation import load_corridor

    for settings, priority in (([], None), (["coordination.priority_slow_down=false"], "main")):
        scenario = with_settings(load_scenario("mcity"), settings)
        corridor = load_corridor(scenario, build_network(scenario))
        demand = generate_demand(scenario, "high", 100.0, 1, 60.0)
        layer = build_control_layer(scenario, corridor, demand)
        assert {z.name: z.priority for z in layer.zones}["merge"] == priority
        assert set(layer.entry_caps) == {"ramp"}
        assert len(layer._waits) == (1 if priority is None else 0)
        if priority is None:
            assert layer._waits[0][2] == pytest.approx(CAN_WAIT)


# ------------------------------------------------- arriving coordinable without a plan


def _unplanned_cav_towards_the_srz(policy):
    """A CAV without a plan at the merge (the controller refuses it) drives W99 on to the
    SRZ at 35 m/s; returns the layer and its commands at 450 m (on the stretch) and at
    551 m (in the SRZ's control zone)."""
    layer = _layer(policy, ["cav"], ["main"], _NoPlanFor(refused="cav0"))
    _step(layer, 0.0, [0], [251.0], [35.0], {})
    _step(layer, 5.5, [0], [440.0], [35.0], {})  # past the merging zone: between zones
    on_stretch = _commands_of(_step(layer, 6.0, [0], [450.0], [35.0], {}), "cav0")
    in_zone = _commands_of(_step(layer, 8.8, [0], [551.0], [28.0], {}), "cav0")
    return layer, on_stretch, in_zone


def test_a_cav_driving_w99_towards_the_srz_is_capped_at_the_exit_rules_braking_profile():
    layer, on_stretch, in_zone = _unplanned_cav_towards_the_srz("full")
    # the arrival speed from which 18.6 m/s is reachable at |u_min| / 2 over the SRZ's 150 m
    arrival = np.sqrt(18.6**2 + 3.0 * 150.0)
    assert arrival == pytest.approx(28.21, abs=0.01)
    # at 450 m: the profile at 2.4 m/s^2 down to that speed at 550 m, one step ahead
    ceiling = np.sqrt(arrival**2 + 2.0 * 2.4 * (550.0 - 450.0 - 35.0 * 0.1))
    assert ceiling < 35.0 + 0.5
    assert on_stretch == [("cav0", pytest.approx(ceiling), MODE_MAX_SPEED)]
    # in the SRZ's control zone its maximum speed is given back (its plan takes over)
    assert ("cav0", layer.cav_max_speed, MODE_MAX_SPEED) in in_zone
    assert 0 not in layer._capped
    # the legacy rule has no ceiling
    _, on_stretch, in_zone = _unplanned_cav_towards_the_srz("legacy")
    assert not [c for c in on_stretch + in_zone if c[2] == MODE_MAX_SPEED]


def test_a_cav_slower_than_the_profile_or_on_its_plan_gets_no_ceiling():
    layer = _layer("full", ["cav"], ["main"], _NoPlanFor(refused="cav0"))
    _step(layer, 0.0, [0], [251.0], [35.0], {})
    _step(layer, 5.5, [0], [440.0], [30.0], {})
    # 30 m/s at 450 m is well below the profile there (35.5 m/s): W99 alone
    assert _commands_of(_step(layer, 6.0, [0], [450.0], [30.0], {}), "cav0") == []
    assert layer._capped == {}


def test_a_driver_waiting_at_its_yield_line_gives_way_to_the_priority_approach():
    layer = _layer("full", ["cav", "cav"], ["main", "ramp"])
    ramp = RAMP[0]
    # stopped 0.5 m before its merging zone: it waits for SUMO's gap acceptance
    assert layer._gives_way(1, ramp, ramp.merge_start - 0.5, 0.0)
    # rolling there it cannot stop any more at |u_min| with the margin, and may go
    assert not layer._gives_way(1, ramp, ramp.merge_start - 0.5, 2.0)
    # inside its merging zone it is going, stopped or not
    assert not layer._gives_way(1, ramp, ramp.merge_start + 0.5, 0.0)


def test_the_crossing_speed_applies_where_no_speed_cap_ends_the_zone_and_0_turns_it_off():
    layer = _layer("full", ["cav"], ["main"], crossing_speed=20.0)
    assert layer.coordinators["merge"].crossing_speed_mps == {"main": 20.0, "ramp": 20.0}
    assert layer.coordinators["speed_reduction"].crossing_speed_mps == {}
    for off in (0.0, None):
        layer = _layer("full", ["cav"], ["main"], crossing_speed=off)
        assert layer.coordinators["merge"].crossing_speed_mps == {}
    layer = _layer("legacy", ["cav"], ["main"], crossing_speed=20.0)
    assert layer.coordinators["merge"].crossing_speed_mps == {}


def _ramp_cav_behind_a_slow_one(crossing_speed, v_ahead=15.0):
    """Ramp CAV 'a' enters at 15 m/s and crosses at that speed; 'r' enters 3 s later at
    24 m/s and must wait for it. Returns r's plan."""
    coordinator = ZoneCoordinator(MERGE, OptimalCoordination(), GAMMA, PHI, through_crossing=True)
    if crossing_speed is not None:
        coordinator.crossing_speed_mps["ramp"] = crossing_speed
    coordinator.enter("a", "cav", "ramp", 0.0, 84.0, v_ahead, 234.0, LIMITS)
    _, plan, _, _ = coordinator.enter("r", "cav", "ramp", 3.0, 84.0, 24.0, 234.0, LIMITS)
    return plan


def test_a_delayed_crossing_keeps_the_crossing_speed_where_the_limits_allow():
    free = _ramp_cav_behind_a_slow_one(None)
    kept = _ramp_cav_behind_a_slow_one(16.0)
    # the free terminal speed falls with the wait: (3 D / T - v0) / 2
    assert free.v_m == pytest.approx((3.0 * 150.0 / (free.tm - 3.0) - 24.0) / 2.0)
    assert free.v_m < 13.0
    # with the crossing speed: the optimal trajectory with v(tm) fixed at 16 m/s, which also
    # keeps delta to 'a' a little sooner
    assert kept.case == "delayed:crossing_speed" and kept.v_m == pytest.approx(16.0)
    assert kept.tm <= free.tm
    assert kept.trajectory.position_at(kept.tm) == pytest.approx(234.0)
    assert not kept.trajectory.violations(LIMITS)
    # 'a' itself is not asked to speed up to it (it crosses at its entry speed), and where
    # the limits do not allow it (18 m/s would need more than u_max at the end) the plan
    # crosses at the fastest speed they allow: at least the 16 m/s that they do, below 18
    fastest = _ramp_cav_behind_a_slow_one(18.0)
    assert fastest.case.endswith("crossing_speed")
    assert 16.0 - 0.1 <= fastest.v_m < 18.0
    assert not fastest.trajectory.violations(LIMITS)
    assert fastest.trajectory.position_at(fastest.tm) == pytest.approx(234.0)
    # an unhurried CAV is not touched
    assert _ramp_cav_behind_a_slow_one(16.0, v_ahead=20.0).trajectory == (
        _ramp_cav_behind_a_slow_one(None, v_ahead=20.0).trajectory
    )


# ---------------------------------------------------- coordination regained after a yield


def _yield_then_regain(policy):
    """A main-road CAV yields to a human driver on the ramp whose crossing overlaps its own,
    slows down to 10 m/s under W99, and plans again once the driver has crossed."""
    layer = _layer(policy, ["cav", "hdv"], ["main", "ramp"])
    cav, hdv = (251.0, 20.0), (120.0, 16.0)
    leaders = {}
    events = {}
    for step in range(0, 200):
        now = round(step * 0.1, 1)
        if step:
            p, v = cav
            v = max(10.0, v - 3.0 * 0.1) if layer.active[0].mode is not Mode.PLANNED else v
            cav = (p + v * 0.1, v)
            hdv = (hdv[0] + hdv[1] * 0.1, hdv[1])
        act = layer.active.get(0)
        if act is not None and act.mode is Mode.PLANNED:  # fly the plan exactly
            trajectory = act.plan.trajectory
            cav = (trajectory.position_at(now), trajectory.speed_at(now))
        _step(layer, now, [0, 1], [cav[0], hdv[0]], [cav[1], hdv[1]], leaders)
        if cav[0] >= 430.0:
            break
    for e in layer.events:
        events[e["vehicle_id"]] = e
    return events["cav0"]


def test_a_cav_that_yielded_to_a_human_driver_plans_again_and_keeps_its_new_tm():
    event = _yield_then_regain("full")
    assert event["switch_reason"] == "yield" and event["switches"] == 1
    assert event["regained"] == 1
    assert event["coordinated"] and event["lost_reason"] == ""
    assert event["plan_t0_s"] > event["switch_time_s"]
    assert abs(event["realised_tm_s"] - event["planned_tm_s"]) < 0.2
    # with the legacy rule it drives W99 for the rest of the zone
    event = _yield_then_regain("legacy")
    assert event["switch_reason"] == "yield" and event["regained"] == 0
    assert not event["coordinated"] and event["lost_reason"] == "yield_to_hdv"


# -------------------------------------------------------------------------- the measure


def test_coverage_counts_cav_passages_that_crossed_and_gives_the_causes_of_the_others():
    events = pd.DataFrame(
        {
            "kind": ["cav", "cav", "cav", "cav", "hdv"],
            "zone": ["merge", "merge", "roundabout", "roundabout", "merge"],
            "coordinated": [True, False, True, False, False],
            "lost_reason": ["", "infeasible", "", "unfinished", "hdv"],
        }
    )
    table = coverage(events).set_index("zone")
    assert table.loc["merge", "passages"] == 2 and table.loc["merge", "coordinated_share"] == 0.5
    assert table.loc["roundabout", "passages"] == 1  # the unfinished one does not count
    assert table.loc["all", "coordinated"] == 2 and table.loc["all", "lost_infeasible"] == 1
    assert "lost_unfinished" not in table.columns


def test_a_slowed_cav_caught_in_a_queue_is_not_pushed_to_its_target_speed():
    """Slowing down behind a queue, a CAV falls below 30.4 m/s before the slow-down has
    brought it there: it is handed to W99 with 30.4 m/s as its maximum speed at once (a speed
    command of 30.4 m/s would push it into the queue: contacts at 50 % with IDM drivers)."""
    layer = _waiting_layer(["hdv", "cav"], ["ramp", "main"])
    commands = _step(layer, 0.0, [0, 1], [0.0, 0.0], [5.0, 40.0], {})
    assert _commands_of(commands, "cav1") == [("cav1", pytest.approx(39.7), MODE_APPROACH)]
    commands = _step(layer, 0.1, [0, 1], [0.5, 4.0], [5.0, 12.0], {})  # braking behind a queue
    assert _commands_of(commands, "cav1") == [
        ("cav1", pytest.approx(CAN_WAIT), MODE_MAX_SPEED),
        ("cav1", -1.0, MODE_RELEASE),
    ]
    commands = _step(layer, 0.2, [0, 1], [1.0, 5.0], [5.0, 11.0], {})
    assert _commands_of(commands, "cav1") == []  # W99 drives it, under that maximum
