"""The merging-time recursion on hand-worked examples, and the coordinator's queue."""

from __future__ import annotations

import numpy as np
import pytest

from cavcoord.control.coordinator import (
    OptimalCoordination,
    RearEndCheck,
    ZoneCoordinator,
    ZoneEntry,
    ZoneSpec,
    gap_slack,
    joined_lane_from,
    rear_end_safe,
)
from cavcoord.control.schedule import Crossing, delta, hdv_estimate, merging_time
from cavcoord.control.trajectory import Arc, Limits, Trajectory, chain_arcs, solve

L, S, GAMMA, PHI, V_MIN, V_MAX = 150.0, 30.0, 1.5, 1.2, 2.0, 25.0


def tm(t0, v0, predecessor=None, conflicting=False):
    return merging_time(t0, v0, L, V_MIN, V_MAX, predecessor, conflicting, S, GAMMA, PHI)


def test_first_vehicle_keeps_its_speed():
    assert tm(10.0, 15.0) == pytest.approx(20.0)  # t0 + L / v0


def test_same_lane_predecessor_adds_the_rear_end_headway():
    ahead = Crossing("a", "cav", "a", 20.0, 15.0)
    # slow follower: its own time dominates (t0 + L/v0 = 22 > 20 + (1.5 + 18) / 15 = 21.3)
    assert tm(12.0, 15.0, ahead) == pytest.approx(22.0)
    # fast follower: held back to 20 + delta / 15, delta at the speed it can cross with
    # (min(v0, v_{i-1}) = 15): 20 + (1.5 + 1.2 * 15) / 15
    assert tm(12.0, 20.0, ahead) == pytest.approx(20.0 + 19.5 / 15.0)
    assert delta(20.0, GAMMA, PHI) == pytest.approx(25.5)


def test_conflict_lane_predecessor_adds_the_zone_crossing_time():
    ahead = Crossing("a", "cav", "b", 20.0, 15.0)
    assert tm(12.0, 20.0, ahead, conflicting=True) == pytest.approx(20.0 + S / 15.0)


def test_hdv_predecessor_is_estimated_from_its_entry_state():
    hdv = hdv_estimate("h", "a", t0=8.0, v0=12.5, distance=L, v_min=V_MIN)
    assert hdv.tm == pytest.approx(20.0) and hdv.v_m == 12.5 and hdv.kind == "hdv"
    assert tm(11.0, 20.0, hdv) == pytest.approx(20.0 + (1.5 + 1.2 * 12.5) / 12.5)
    # a stopped HDV is floored at v_min instead of giving an infinite time
    stopped = hdv_estimate("h", "a", t0=8.0, v0=0.0, distance=L, v_min=V_MIN)
    assert stopped.tm == pytest.approx(8.0 + L / V_MIN)


def test_the_v_min_cap_can_override_the_headway():
    far = Crossing("a", "cav", "a", 1000.0, 15.0)
    assert tm(12.0, 20.0, far) == pytest.approx(12.0 + L / V_MIN)


def test_never_earlier_than_the_own_or_the_fastest_time():
    ahead = Crossing("a", "cav", "a", 0.0, 25.0)  # long gone
    assert tm(12.0, 10.0, ahead) == pytest.approx(12.0 + L / 10.0)


def _coordinator():
    spec = ZoneSpec("merge", "merge", S, frozenset({frozenset(("main", "ramp"))}))
    return ZoneCoordinator(spec, OptimalCoordination(), GAMMA, PHI)


def test_joined_lanes_and_vehicle_length_in_the_headway():
    ahead = Crossing("a", "cav", "b", 20.0, 15.0)
    joined = merging_time(12.0, 20.0, L, V_MIN, V_MAX, ahead, True, S, GAMMA, PHI, 5.0, True)
    # after a merge i follows i-1 on one lane: max(S, delta + l) = max(30, 19.5 + 5)
    assert joined == pytest.approx(20.0 + 30.0 / 15.0)
    short = merging_time(12.0, 20.0, L, V_MIN, V_MAX, ahead, True, 10.0, GAMMA, PHI, 5.0, True)
    assert short == pytest.approx(20.0 + 24.5 / 15.0)
    same = Crossing("a", "cav", "a", 20.0, 15.0)
    with_length = merging_time(12.0, 20.0, L, V_MIN, V_MAX, same, False, S, GAMMA, PHI, 5.0)
    assert with_length == pytest.approx(20.0 + 24.5 / 15.0)


def test_coordinator_queue_plans_and_sets():
    coordinator = _coordinator()
    limits = Limits(-3.0, 1.5, V_MIN, V_MAX)
    h, _, _, _ = coordinator.enter("h1", "hdv", "main", 0.0, 250.0, 20.0, 400.0, limits)
    assert h.tm == pytest.approx(7.5)
    c1, plan1, _, _ = coordinator.enter("c1", "cav", "ramp", 1.0, 83.0, 20.0, 233.0, limits)
    # conflicting HDV ahead: c1 enters after h1 has crossed S at its entry speed
    assert plan1 is not None and c1.tm == pytest.approx(7.5 + S / 20.0)
    assert plan1.tm == pytest.approx(c1.tm)
    assert plan1.trajectory.terminal_state()[0] == pytest.approx(233.0)
    c2, plan2, _, _ = coordinator.enter("c2", "cav", "main", 1.5, 250.0, 22.0, 400.0, limits)
    assert c2.tm == pytest.approx(c1.tm + S / c1.v_m)
    assert [c.vehicle_id for c in coordinator.queue] == ["h1", "c1", "c2"]
    coordinator.leave("h1")
    assert [c.vehicle_id for c in coordinator.queue] == ["c1", "c2"]


def test_zone_entry_sets():
    coordinator = _coordinator()
    limits = Limits(-3.0, 1.5, V_MIN, V_MAX)
    coordinator.enter("a", "hdv", "main", 0.0, 250.0, 20.0, 400.0, limits)
    coordinator.enter("b", "hdv", "ramp", 0.5, 83.0, 20.0, 233.0, limits)
    seen = {}

    class Recording(OptimalCoordination):
        def plan(self, entry):
            seen["same"] = [c.vehicle_id for c in entry.same_lane]
            seen["conflict"] = [c.vehicle_id for c in entry.conflict_lane]
            return super().plan(entry)

    coordinator.controller = Recording()
    coordinator.enter("c", "cav", "main", 1.0, 250.0, 20.0, 400.0, limits)
    assert seen == {"same": ["a"], "conflict": ["b"]}


def test_infeasible_cav_is_left_uncontrolled_and_estimated():
    coordinator = _coordinator()
    limits = Limits(-3.0, 1.5, V_MIN, 40.0)
    # 40 -> 5 m/s over 20 m is impossible at u_min = -3
    crossing, plan, _, requested = coordinator.enter(
        "c", "cav", "main", 0.0, 380.0, 40.0, 400.0, limits, 5.0
    )
    assert plan is None and crossing.kind == "cav"
    assert crossing.tm == pytest.approx(0.5)
    assert requested == pytest.approx(0.5)  # what the recursion asked, recorded even so


def test_resequencing_never_moves_a_same_lane_vehicle_back():
    """A fast CAV that cannot wait goes before conflicting CAVs only, never before the CAV
    physically ahead of it on its own lane."""
    coordinator = _coordinator()
    main = Limits(-3.0, 1.5, V_MIN, 40.0)
    ramp = Limits(-3.0, 1.5, V_MIN, 40.0)
    _, slow, _, _ = coordinator.enter("r1", "cav", "ramp", 0.0, 83.0, 15.0, 233.0, ramp)
    _, ahead, _, _ = coordinator.enter("m1", "cav", "main", 0.5, 250.0, 40.0, 400.0, main)
    assert slow is not None and ahead is not None
    # m2 right behind m1 at 40 m/s: it can be held back far less than FIFO behind r1 asks
    _, plan, replans, _ = coordinator.enter("m2", "cav", "main", 1.0, 250.0, 40.0, 400.0, main)
    order = [c.vehicle_id for c in coordinator.queue]
    assert plan is not None and plan.case.startswith("resequenced")
    assert order == ["m1", "m2", "r1"]  # before the ramp CAV, behind the CAV on its lane
    assert list(replans) == ["r1"]
    times = [c.tm for c in coordinator.queue]
    assert times == sorted(times)


def test_a_released_cav_is_scheduled_from_its_measured_state():
    coordinator = _coordinator()
    limits = Limits(-3.0, 1.5, V_MIN, V_MAX)
    crossing, plan, _, _ = coordinator.enter("c1", "cav", "main", 0.0, 250.0, 20.0, 400.0, limits)
    assert plan is not None and coordinator.queue[0].trajectory is not None
    # it switched at t = 3 s, 100 m before its merging zone, slowed to 5 m/s
    coordinator.release("c1", 3.0, 300.0, 5.0, V_MIN)
    replaced = coordinator.queue[0]
    assert replaced.trajectory is None
    assert replaced.tm == pytest.approx(3.0 + 100.0 / 5.0)
    assert coordinator.last.tm == pytest.approx(replaced.tm)


def test_a_cav_released_inside_the_merging_zone_keeps_its_crossing():
    coordinator = _coordinator()
    limits = Limits(-3.0, 1.5, V_MIN, V_MAX)
    crossing, plan, _, _ = coordinator.enter("c1", "cav", "main", 0.0, 250.0, 20.0, 400.0, limits)
    # it switched 5 m into the merging zone: it entered the zone at its planned time
    coordinator.release("c1", plan.tm + 0.25, 405.0, 20.0, V_MIN)
    kept = coordinator.queue[0]
    assert kept.trajectory is None and kept.tm == pytest.approx(crossing.tm)
    assert kept.v_m == pytest.approx(crossing.v_m)


def test_a_rear_end_check_reused_across_candidates_answers_as_a_fresh_one():
    """The planner asks one entry's check about many merging times, in any order; a check
    reused across them must answer each exactly as a fresh one (and some must fail)."""
    coordinator = _coordinator()
    limits = Limits(-3.0, 1.5, V_MIN, V_MAX)
    coordinator.enter("c1", "cav", "main", 0.0, 250.0, 20.0, 400.0, limits)
    seen = {}

    class Recording(OptimalCoordination):
        def plan(self, entry):
            seen["entry"] = entry
            return super().plan(entry)

    coordinator.controller = Recording()
    coordinator.enter("c2", "cav", "main", 2.0, 250.0, 20.0, 400.0, limits)
    entry = seen["entry"]
    assert [c.vehicle_id for c in entry.same_lane] == ["c1"]
    reused = RearEndCheck(entry)
    answers = []
    for tm_ in (9.0, 14.0, 11.5, 17.0, 10.2, 8.6, 12.4):
        candidate = solve(entry.t0, entry.p0, entry.v0, tm_, entry.pz, limits)
        assert candidate is not None
        answer = reused(candidate)
        assert answer == rear_end_safe(entry, candidate)
        answers.append(answer)
    # c1 reaches pz at 7.5 s and cruises on at 20 m/s: arriving at 8.6 s, 1.1 s behind it,
    # breaks delta; 9 s and later keep it
    assert answers == [True, True, True, True, True, False, True]


def test_the_joined_lane_gap_holds_from_the_predecessors_crossing_to_ours():
    """A main-road CAV braking at u_min towards t^m = 8.55 s behind a ramp CAV that crossed at
    7.5 s: the gap at t^m is enough, but before it, on the joined lane, it was below delta."""
    spec = ZoneSpec(
        "merge",
        "merge",
        S,
        frozenset({frozenset(("main", "ramp"))}),
        joins_lane=True,
        vehicle_length_m=5.0,
    )
    limits = Limits(-3.0, 1.5, 5.0, 40.0)
    candidate = solve(1.0, 250.0, 31.0, 8.55, 400.0, limits)
    assert candidate is not None and candidate.case == "u_min"

    def case(ramp_tm):
        """The entry behind a ramp CAV crossing at ramp_tm at 20 m/s, and the slack of the
        candidate's gap to it (gap - delta) from ramp_tm to 8.55 s."""
        ramp = solve(ramp_tm - 7.5, 83.0, 20.0, ramp_tm, 233.0, limits)
        crossed = Crossing("r1", "cav", "ramp", ramp.tm, 20.0, ramp, 233.0)
        entry = ZoneEntry(
            "m1", spec, "main", 1.0, 250.0, 31.0, 400.0, limits, None, GAMMA, PHI, (crossed,)
        )
        t = np.append(np.arange(ramp_tm, 8.55, 0.1), 8.55)
        p_own, v_own, _ = candidate.state(t)
        gap = (ramp.state(t)[0] - 233.0) - (p_own - 400.0) - 5.0
        return entry, gap - delta(v_own, GAMMA, PHI)

    entry, slack = case(7.5)
    assert slack[-1] > 0  # a check at t^m alone would accept it
    assert slack.min() < -0.1
    assert not rear_end_safe(entry, candidate)
    entry, slack = case(6.5)  # a second earlier, the gap holds throughout
    assert slack.min() > 0 and rear_end_safe(entry, candidate)


SHORT_LIMITS = Limits(-3.0, 1.5, 5.0, 40.0)


def _behind(lead_p0: float, lead_tm: float):
    """c2 entering at 250 m and 15 m/s behind c1, planned from lead_p0 at 15 m/s to reach
    400 m at lead_tm: c1's trajectory, c2's entry and the entry gap (5 m vehicles)."""
    spec = ZoneSpec("z", "merge", S, frozenset(), joins_lane=True, vehicle_length_m=5.0)
    lead = solve(0.0, lead_p0, 15.0, lead_tm, 400.0, SHORT_LIMITS)
    if lead is None:
        return None, None, None
    ahead = Crossing("c1", "cav", "main", lead.tm, lead.terminal_state()[1], lead, 400.0)
    entry = ZoneEntry(
        "c2", spec, "main", 0.0, 250.0, 15.0, 400.0, SHORT_LIMITS, None, GAMMA, PHI, (ahead,)
    )
    return lead, entry, lead_p0 - 255.0


def _sampled(lead, candidate):
    """c2's gap to c1 and its delta on a fine grid over its control zone."""
    t = np.linspace(0.0, candidate.tm, 20001)
    p_own, v_own, _ = candidate.state(t)
    return lead.state(t)[0] - p_own - 5.0, delta(v_own, GAMMA, PHI)


def test_an_entry_gap_short_of_delta_may_not_shrink_where_delta_is_above_it():
    """c2 enters 7 m behind c1 at 15 m/s (delta = 19.5 m), and c1 brakes towards 17 s. A
    candidate to 17.5 s brakes less than c1 and closes the gap to below zero; a margin rule
    (gap - delta never below its entry value) would accept it, the check refuses it."""
    lead, entry, g0 = _behind(262.0, 17.0)
    assert g0 < delta(15.0, GAMMA, PHI)
    candidate = solve(0.0, 250.0, 15.0, 17.5, 400.0, SHORT_LIMITS)
    gap, delta_own = _sampled(lead, candidate)
    assert (gap - delta_own - (g0 - delta(15.0, GAMMA, PHI))).min() >= -1e-9
    assert gap.min() < -2.0
    assert not rear_end_safe(entry, candidate)


def test_the_short_entry_rule_holds_where_delta_falls_below_the_entry_gap_on_the_way():
    """Entry gaps of 7-19 m behind leaders braking to various merging times: wherever a
    candidate's delta(v(t)) crosses the entry gap the check changes the bound it applies,
    and its answers agree with a fine grid of gap - min(delta(v), g0) (to the grid's
    resolution); every accepted candidate keeps a positive gap."""
    crossing_cases = 0
    answers = set()
    for lead_p0 in (262.0, 266.0, 270.0, 274.0):
        for lead_tm in (11.0, 14.0, 17.0, 20.0):
            lead, entry, g0 = _behind(lead_p0, lead_tm)
            if lead is None:
                continue
            for tm_ in np.arange(9.5, 28.0, 0.5):
                candidate = solve(0.0, 250.0, 15.0, tm_, 400.0, SHORT_LIMITS)
                if candidate is None:
                    continue
                gap, delta_own = _sampled(lead, candidate)
                shortfall = (gap - np.minimum(delta_own, g0)).min()
                safe = rear_end_safe(entry, candidate)
                answers.add(safe)
                if safe:
                    assert shortfall >= -1e-6 and gap.min() > 0
                else:
                    assert shortfall < 1e-3
                v_at_g0 = (g0 - GAMMA) / PHI
                crossing_cases += bool(candidate.times_at_speed(v_at_g0, 0.0, candidate.tm))
    assert crossing_cases > 10 and answers == {True, False}


def test_times_at_speed_are_where_the_sampled_speed_crosses():
    limits = Limits(-3.0, 1.5, 5.0, 40.0)
    for tm_ in (7.5, 9.0, 14.0, 25.0):  # u_max, accelerating, braking, v_min cruise
        trajectory = solve(0.0, 0.0, 15.0, tm_, 150.0, limits)
        t = np.linspace(0.0, trajectory.tm, 200001)
        v = trajectory.state(t)[1]
        for target in (6.0, 10.0, 14.9, 20.0):
            found = trajectory.times_at_speed(target, 0.0, trajectory.tm)
            changes = t[1:][np.diff(np.sign(v - target)) != 0]
            assert len(found) == len(changes)
            assert np.allclose(found, changes, atol=2 * trajectory.tm / 200000)
            for at in found:
                assert trajectory.speed_at(at) == pytest.approx(target, abs=1e-9)


@pytest.mark.parametrize(("dip_s", "safe"), [(0.5, True), (0.8, False)])
def test_below_the_entry_gap_the_bound_is_delta_once_delta_is_below_it(dip_s, safe):
    """c2 enters 12 m behind c1, both at 15 m/s (delta 19.5 m): they brake alike to 7.5 m/s
    (delta 10.5 m, so the bound becomes delta at 8.75 m/s), then c1 dips and recovers.
    A dip of 0.5 s costs 0.75 m: below the entry gap but above delta, allowed; 0.8 s costs
    1.92 m: below delta, refused."""
    spec = ZoneSpec("z", "merge", S, frozenset(), joins_lane=True, vehicle_length_m=5.0)
    limits = Limits(-3.0, 1.5, 5.0, 40.0)
    dip = [(2.5, -3.0, 0.0), (dip_s, -3.0, 0.0), (dip_s, 3.0, 0.0), (12.0, 0.0, 0.0)]
    lead = Trajectory(chain_arcs(0.0, 267.0, 15.0, dip), "hand")
    own = Trajectory(chain_arcs(0.0, 250.0, 15.0, [(2.5, -3.0, 0.0), (12.0, 0.0, 0.0)]), "hand")
    ahead = Crossing("c1", "cav", "main", lead.tm, 7.5, lead, 400.0)
    entry = ZoneEntry(
        "c2", spec, "main", 0.0, 250.0, 15.0, 400.0, limits, None, GAMMA, PHI, (ahead,)
    )
    t = np.linspace(0.0, own.tm, 30001)
    p_own, v_own, _ = own.state(t)
    gap = lead.state(t)[0] - p_own - 5.0
    assert gap.min() < 12.0 - 0.5  # the gap does fall below the entry gap
    assert rear_end_safe(entry, own) is safe
    assert bool((gap - np.minimum(delta(v_own, GAMMA, PHI), 12.0)).min() >= -1e-9) is safe


def test_gaps_across_approaches_are_measured_past_the_point_where_the_lanes_join():
    """At the roundabout the circulating lane reaches the shared lane 10.78 m past its
    merging-zone entry, the entry lane 8.88 m past its own: an entering CAV behind a
    circulating CAV that crossed first is 1.9 m closer to it than the two merging-zone
    entries say. A candidate with 1 m to spare in those coordinates is refused."""
    spec = ZoneSpec(
        "roundabout",
        "roundabout",
        15.0,
        frozenset({frozenset(("entry", "circulating"))}),
        joins_lane=True,
        vehicle_length_m=5.0,
    )
    limits = Limits(-3.0, 1.5, 5.0, 25.0)
    circulating = solve(0.0, 75.0, 12.0, 12.5, 225.0, limits)
    candidate = solve(1.0, 850.0, 12.0, 14.4, 1000.0, limits)
    t = np.linspace(circulating.tm, candidate.tm, 20001)
    p_own, v_own, _ = candidate.state(t)

    def check(join_circulating, join_entry):
        crossed = Crossing(
            "c", "cav", "circulating", circulating.tm, 12.0, circulating, 225.0, join_circulating
        )
        entry = ZoneEntry(
            "e",
            spec,
            "entry",
            1.0,
            850.0,
            12.0,
            1000.0,
            limits,
            None,
            GAMMA,
            PHI,
            (crossed,),
            join_entry,
        )
        past_join = (circulating.state(t)[0] - 225.0 - join_circulating) - (
            p_own - 1000.0 - join_entry
        )
        slack = (past_join - 5.0 - delta(v_own, GAMMA, PHI)).min()
        return rear_end_safe(entry, candidate), slack

    naive, naive_slack = check(0.0, 0.0)
    joined, joined_slack = check(10.78, 8.88)
    assert naive and 0.5 < naive_slack < 1.9
    assert not joined and joined_slack == pytest.approx(naive_slack - 1.9)


def test_with_the_full_policy_a_main_road_cavs_gap_counts_from_where_the_ramp_cav_joins():
    """Full policy, a pair seen at 100 %, the high volume, seed 1 (903 s): a main-road CAV
    entered its control zone at 30.4 m/s behind a ramp CAV that crossed 1.4 s before it and
    joined the main road's lane (18.39 m past its merging-zone entry) while the main-road CAV
    was still 23 m before its own merging zone. From then on the main-road CAV is behind it on
    its own lane: its plan was 10 cm short of delta there, and only from its own arrival at
    that point, where the check began until 2026-12-21, did the gap hold. The main road's lane
    continues (``ZoneSpec.through``): its gap counts from the ramp CAV's join; the ramp's side
    counts from its own (`joined_lane_from`)."""
    own_arcs = (
        Arc(903.0, 908.2557689289175, 251.0183177431658, 30.4138126514911,
            -1.1801303821486486, 0.22454000510857866),
        Arc(908.2557689289175, 909.3541644297628, 400.0, 27.312566354206886, 0.0, 0.0),
        Arc(909.3541644297628, 909.9542955731056, 430.0, 27.312566354206886, 1.5, 0.0),
    )  # fmt: skip
    lead = Trajectory(
        (
            Arc(900.5, 902.1, 85.05834397955394, 24.98698249361062, -3.0, 0.0),
            Arc(902.1, 906.7821975992466, 121.19751596933094, 20.18698249361055, 1.5, 0.0),
            Arc(906.7821975992466, 906.8171183205529, 232.15918770574015, 27.21027889248044,
                1.5, -42.95443919506721),
            Arc(906.8171183205529, 907.9185826668512, 233.11, 27.236469433460176, 0.0, 0.0),
            Arc(907.9185826668512, 908.5694450906917, 263.11, 27.236469433460176, 1.5, 0.0),
        ),
        "crossing_speed",
    )  # fmt: skip
    candidate = Trajectory(own_arcs[:1], "unconstrained")
    own = Trajectory(own_arcs, "unconstrained")
    join = 18.39
    crossed = Crossing("ramp.103", "cav", "ramp", 906.8171183205529, 27.236469433460176,
                       lead, 233.11, join)  # fmt: skip
    offset = (400.0 + join) - (233.11 + join)
    lead_join = crossed.tm + join / crossed.v_m
    own_join = candidate.tm + join / 27.312566354206886
    assert lead_join < own_join
    before = gap_slack(own, lead, offset, 5.0, GAMMA, PHI, lead_join, own_join)
    after = gap_slack(own, lead, offset, 5.0, GAMMA, PHI, own_join, own.tm)
    assert -0.2 < before < -0.05 and after > 0  # short of delta only before our own join

    def safe(through):
        spec = ZoneSpec(
            "merge", "merge", S, frozenset({frozenset(("main", "ramp"))}), joins_lane=True,
            vehicle_length_m=5.0, through=through,
        )  # fmt: skip
        entry = ZoneEntry(
            "main.118", spec, "main", 903.0, 251.0183177431658, 30.4138126514911, 400.0,
            Limits(-3.0, 1.5, 5.0, 40.0), None, GAMMA, PHI, (crossed,), join,
            through_crossing=True, exit_rule=lambda _: own, commit_end_m=430.0,
        )  # fmt: skip
        assert joined_lane_from(entry, candidate, crossed) == pytest.approx(
            lead_join if through == "main" else own_join
        )
        return rear_end_safe(entry, candidate)

    assert not safe("main")  # the main road's lane continues: refused
    assert safe(None)  # counted from our own join (the rule before): accepted
