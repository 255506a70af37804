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
    rear_end_safe,
)
from cavcoord.control.schedule import Crossing, delta, hdv_estimate, merging_time
from cavcoord.control.trajectory import Limits, solve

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


def test_the_rear_end_check_reuses_the_leader_samples_without_changing_an_answer():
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
    # the first horizon (2 x 7 s) is too short for 17 s: the samples are extended on the way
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
