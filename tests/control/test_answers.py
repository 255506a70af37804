"""The coordinator's answers under imperfect communication (issue 14, item 2), without SUMO:
a CAV hears its plan up to `answer_s` after it asked, so every plan begins with what the CAV
does until then (holding its speed, flying the trajectory it is committed to, or braking
where those would close in on the vehicle ahead) and is solved from where that leaves it.
The same plan without that stretch, flown as the CAV really can, misses its merging time and
its gap (the mutation check)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import GAMMA, LENGTH, PHI, U_MIN, control_layer, merge_spec

from cavcoord.control.coordinator import (
    OptimalCoordination,
    Plan,
    ZoneCoordinator,
    keeps_gap,
)
from cavcoord.control.layer import _braking_entry, _RouteZone, _wait_speed, build_control_layer
from cavcoord.control.trajectory import Arc, Limits, Trajectory, chain_arcs, segment
from cavcoord.demand import generate_demand
from cavcoord.scenario import with_settings

FAST = Limits(U_MIN, 1.5, 5.0, 40.0)
MERGE = merge_spec(through="main")
PZ = 400.0  # the main road's merging-zone entry [m]


def _coordinator(answer_s: float) -> ZoneCoordinator:
    return ZoneCoordinator(
        MERGE, OptimalCoordination(), GAMMA, PHI, through_crossing=True, answer_s=answer_s
    )


def _arcs(plan):
    return [(a.t_start, a.t_end, a.u0, a.jerk) for a in plan.trajectory.arcs]


def test_segment_follows_the_trajectory_moved_to_the_start_and_cruises_past_its_end():
    arcs = chain_arcs(0.0, 100.0, 20.0, [(2.0, -1.0, 0.0), (1.0, 0.0, 0.5)])
    trajectory = Trajectory(arcs, "test")
    head = Trajectory(segment(trajectory, 1.0, 120.5, 19.0, 5.0), "head")
    assert head.t0 == 1.0 and head.tm == 5.0
    shift = 120.5 - trajectory.position_at(1.0)
    for t in np.linspace(1.0, 5.0, 41):
        p, v, _ = trajectory.state(t)
        assert head.position_at(t) == pytest.approx(float(p) + shift, abs=1e-9)
        assert head.speed_at(t) == pytest.approx(float(v), abs=1e-12)
    cruise = segment(None, 1.0, 50.0, 12.0, 1.5)
    assert cruise == (Arc(1.0, 1.5, 50.0, 12.0, 0.0, 0.0),)


def test_the_entry_speeds_leave_room_for_the_wait():
    """Holding v for the lead and then braking at c / 2 over the rest of the zone ends at
    v_end exactly; without a lead the formula is the old one, bit for bit."""
    for v_end, c, length, lead in ((5.0, 6.0, 150.0, 1.0), (18.6, 3.0, 150.0, 0.5)):
        v = _braking_entry(v_end, c, length, lead)
        assert v * lead + (v * v - v_end**2) / c == pytest.approx(length)
        assert _braking_entry(v_end, c, length, 0.0) == math.sqrt(v_end**2 + c * length)
    assert _wait_speed(FAST, 3.0, 150.0) == math.sqrt(5.0**2 + 2.0 * 3.0 * 150.0)  # 30.4 m/s
    assert _wait_speed(FAST, 3.0, 150.0, 1.0) < _wait_speed(FAST, 3.0, 150.0)


def test_a_plan_begins_with_holding_the_speed_until_the_answer_can_have_arrived():
    now, p0, v0 = 10.0, 250.0, 30.0
    late = _coordinator(0.5).enter("a", "cav", "main", now, p0, v0, PZ, FAST).plan
    first = late.trajectory.arcs[0]
    assert (first.t_start, first.t_end, first.u0, first.jerk) == (now, now + 0.5, 0.0, 0.0)
    assert late.trajectory.position_at(now + 0.5) == pytest.approx(p0 + v0 * 0.5)
    # the rest is the plan of a CAV entering at that moment, from there
    there = _coordinator(0.0).enter("a", "cav", "main", now + 0.5, p0 + v0 * 0.5, v0, PZ, FAST)
    assert _arcs(late)[1:] == _arcs(there.plan) and late.tm == there.plan.tm


def test_where_holding_the_speed_would_close_in_the_cav_brakes_and_recovers_the_gap():
    """A CAV entering 40 m behind a slow planned CAV (its entry gap short of delta): the
    stretch before its answer brakes at u_min, the start of the recovery the plan would make
    at once; the merging time is the one without a delay."""
    plans = {}
    for lead in (0.0, 0.5):
        coordinator = _coordinator(lead)
        coordinator.enter("a", "cav", "main", 0.0, 300.0, 15.0, PZ, FAST)
        plans[lead] = coordinator.enter("b", "cav", "main", 0.0, 265.0, 25.0, PZ, FAST).plan
    exact, late = plans[0.0], plans[0.5]
    assert exact.case.startswith("recovery") and late.case == exact.case
    assert _arcs(late)[0] == (0.0, 0.5, U_MIN, 0.0)
    assert late.tm == pytest.approx(exact.tm, abs=1e-6)
    assert late.trajectory.recovery_end == pytest.approx(exact.trajectory.recovery_end)
    # holding its speed instead would have let the gap shrink below the entry gap
    leader = coordinator.queue[0].trajectory
    held = Trajectory(segment(None, 0.0, 265.0, 25.0, 0.5), "held")
    assert not keeps_gap(held, leader, 0.0, LENGTH, GAMMA, PHI, 0.0, 0.5)


def test_the_stretch_brakes_where_holding_leaves_no_plan_and_is_then_no_recovery():
    """FIFO behind a slow ramp CAV (no same-lane vehicle to close in on): holding 30 m/s for
    1 s leaves the main-road CAV no feasible plan, braking does; it merges when the plan heard
    at once would. Behind a slower CAV on its lane, where holding would close in, the braking
    stretch is the start of a recovery (`recovery_end`), also where the plan after it is none."""
    plans = {}
    for lead in (0.0, 1.0):  # (strict FIFO: no early insertion of the main road)
        coordinator = ZoneCoordinator(MERGE, OptimalCoordination(), GAMMA, PHI, answer_s=lead)
        coordinator.enter("r", "cav", "ramp", 0.0, 200.0, 8.0, 233.0, FAST)
        plans[lead] = coordinator.enter("m", "cav", "main", 0.0, 250.0, 30.0, PZ, FAST).plan
    held = ZoneCoordinator(MERGE, OptimalCoordination(), GAMMA, PHI)
    held.enter("r", "cav", "ramp", 0.0, 200.0, 8.0, 233.0, FAST)
    assert held.enter("m", "cav", "main", 1.0, 280.0, 30.0, PZ, FAST).plan is None
    assert _arcs(plans[1.0])[0] == (0.0, 1.0, U_MIN, 0.0)
    assert plans[1.0].tm == pytest.approx(plans[0.0].tm, abs=1e-6)
    assert plans[1.0].trajectory.recovery_end is None  # (nothing to recover)
    coordinator = _coordinator(1.0)
    coordinator.enter("a", "cav", "main", 0.0, 300.0, 15.0, PZ, FAST)
    closing = coordinator.enter("b", "cav", "main", 0.0, 257.0, 24.0, PZ, FAST).plan
    assert not closing.case.startswith("recovery") and _arcs(closing)[0] == (0.0, 1.0, U_MIN, 0.0)
    assert closing.trajectory.recovery_end == 1.0


def test_no_plan_where_the_stretch_reaches_the_merging_zone_or_comes_closer_than_gamma():
    assert _coordinator(0.0).enter("a", "cav", "main", 0.0, 380.0, 25.0, PZ, FAST).plan
    assert _coordinator(1.0).enter("a", "cav", "main", 0.0, 380.0, 25.0, PZ, FAST).plan is None
    coordinator = _coordinator(1.0)
    coordinator.enter("a", "cav", "main", 0.0, 300.0, 15.0, PZ, FAST)
    # 4 m behind it at 25 m/s: braking at u_min for the second still closes 8.5 m
    assert coordinator.enter("b", "cav", "main", 0.0, 291.0, 25.0, PZ, FAST).plan is None


def test_the_regain_check_reads_the_control_after_the_stretch():
    """A re-gained plan that must brake hard at once is refused (`_regain`); with a delay its
    first arc is the stretch before the answer, so the check reads the one after it."""
    main = _RouteZone("merge", "main", 250.0, PZ, PZ + 30.0, FAST, None)
    layer = control_layer(["cav"], ["main"], {"main": [main]}, [MERGE], answer_s=1.0)
    head = Arc(0.0, 1.0, 250.0, 30.0, 0.0, 0.0)
    braking = Arc(1.0, 3.0, 280.0, 30.0, -2.5, 0.0)
    plan = Plan("a", "merge", 3.0, Trajectory((head, braking), "test"), "test")
    assert layer._first_control(plan) == -2.5
    layer.answer_s = 0.0
    assert layer._first_control(plan) == 0.0


def test_a_re_planned_cav_flies_its_old_plan_until_it_can_hear_the_new_one():
    """A ramp CAV planned to merge first, then a main-road CAV that cannot wait behind it
    (the full policy puts it first, and re-plans the ramp CAV): the ramp CAV's new plan is its
    old one up to the lead, and the new one after."""
    ramp_pz = 233.0
    for lead in (0.0, 0.5):
        coordinator = _coordinator(lead)
        ramp = coordinator.enter("r", "cav", "ramp", 0.0, 140.0, 20.0, ramp_pz, FAST).plan
        admitted = coordinator.enter("m", "cav", "main", 1.0, 250.0, 38.0, PZ, FAST)
        assert admitted.plan.case.startswith("resequenced") and "r" in admitted.replans, lead
        new = admitted.replans["r"].trajectory
        assert new.tm > admitted.plan.tm > ramp.tm  # it goes second now
        if lead:
            for t in np.linspace(1.0, 1.5, 11):
                assert new.position_at(t) == pytest.approx(ramp.trajectory.position_at(t))
                assert new.speed_at(t) == pytest.approx(ramp.trajectory.speed_at(t))
            assert new.speed_at(1.7) != pytest.approx(ramp.trajectory.speed_at(1.7))


def test_planning_again_on_a_plan_flies_that_plan_until_the_new_one_can_be_heard():
    coordinator = _coordinator(0.5)
    old = coordinator.enter("a", "cav", "main", 0.0, 250.0, 30.0, PZ, FAST).plan.trajectory
    p, v, _ = old.state(1.0)
    new, moved = coordinator.replan("a", 1.0, float(p), float(v), before=old)
    assert moved == 0 and new.trajectory.t0 == 1.0
    for t in np.linspace(1.0, 1.5, 6):
        assert new.trajectory.position_at(t) == pytest.approx(old.position_at(t))
    held, _ = coordinator.replan("a", 1.0, float(p), float(v))  # (no plan to fly: it holds)
    assert _arcs(held)[0] == (1.0, 1.5, 0.0, 0.0)


def test_without_the_lead_a_plan_heard_late_has_the_cav_where_it_is_not():
    """The mutation check: a CAV entering 40 m behind a slow planned CAV, its answer 1 s on
    the way. Planned as if heard at once (no lead), the plan brakes at once; but the CAV holds
    its speed until it hears it, and is then 1.5 m further and 3 m/s faster than the plan has
    it, in a recovery that counted on every metre (it cannot brake harder than u_min). With
    the lead, the plan begins with what the CAV does while it waits (it brakes: it sees the
    gap closing), so the plan has it where it is when it hears it."""
    lead, p0, v0 = 1.0, 265.0, 25.0
    off = {}
    for answer_s in (0.0, lead):
        coordinator = _coordinator(answer_s)
        coordinator.enter("a", "cav", "main", 0.0, 300.0, 15.0, PZ, FAST)
        plan = coordinator.enter("b", "cav", "main", 0.0, p0, v0, PZ, FAST).plan
        assert plan.case.startswith("recovery"), answer_s
        if answer_s:
            assert _arcs(plan)[0] == (0.0, lead, U_MIN, 0.0)  # what it does until it hears
            there = plan.trajectory.arcs[0].end_state()
        else:
            there = (p0 + v0 * lead, v0, 0.0)  # it held its speed
        p, v, _ = plan.trajectory.state(lead)
        off[answer_s] = (there[0] - float(p), there[1] - float(v))
    assert off[lead] == pytest.approx((0.0, 0.0), abs=1e-9), off
    assert off[0.0] == pytest.approx((0.5 * -U_MIN * lead**2, -U_MIN * lead)), off


@pytest.mark.sumo  # (the corridor's network comes from netconvert)
def test_the_lead_is_the_declared_bound_and_only_with_coordinator_messages(scenario, corridor):
    faults = ["communication.delay_s=0.5", "communication.delay_jitter_s=0.25"]
    faults += ["communication.loss=0.1", "communication.max_losses_in_a_row=3"]
    cases = {
        (): 0.0,  # perfect
        ("communication.position_noise_m=3",): 0.0,  # noise does not reach the answers
        tuple(faults): 0.8 + 0.3,  # 8 steps of delay and jitter, 3 lost requests
        (*faults, "communication.coordinator_messages=false"): 0.0,
    }
    demand = generate_demand(scenario, "high", 100.0, 1, 60.0)
    for settings, expected in cases.items():
        chosen = with_settings(scenario, list(settings))
        layer = build_control_layer(chosen, corridor, demand, seed=1)
        assert layer.answer_s == pytest.approx(expected), settings
        assert {c.answer_s for c in layer.coordinators.values()} == {layer.answer_s}
