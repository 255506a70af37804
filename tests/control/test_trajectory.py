"""Closed-form trajectories against theory and against a numerical optimum (scipy)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from cavcoord.control.trajectory import (
    DENSE_PROBES,
    InfeasibleError,
    Limits,
    _capped_braking,
    _fixed_terminal,
    earliest_feasible,
    free_cost,
    free_feasible,
    min_headway_slack,
    plan,
    solve,
    unconstrained_fixed,
    unconstrained_free,
)

LIMITS = Limits(u_min=-3.0, u_max=1.5, v_min=2.0, v_max=25.0)


def test_models_md_example():
    # T = 10, D = 150, v0 = 13 gives u0 = 0.6 and v(tm) = 16 (models.md 4.1)
    tr = unconstrained_free(0.0, 0.0, 13.0, 10.0, 150.0)
    p, v, u = tr.state(np.array([0.0, 10.0]))
    assert u[0] == pytest.approx(0.6) and u[1] == pytest.approx(0.0, abs=1e-12)
    assert v[1] == pytest.approx(16.0) and p[1] == pytest.approx(150.0)
    assert tr.cost() == pytest.approx(free_cost(10.0, 150.0, 13.0))


def numerical_optimum(T, D, v0, limits, vm=None, steps=60):
    """Discretised problem: piecewise-constant u, exact integration, SLSQP."""
    dt = T / steps
    k = np.arange(steps)
    # p(T) = v0 T + sum_k u_k dt (T - (k + 1/2) dt), v_j = v0 + dt * sum_{k<j} u_k
    weights = dt * (T - (k + 0.5) * dt)
    lower = np.tril(np.ones((steps, steps))) * dt
    cons = [{"type": "eq", "fun": lambda u: v0 * T + weights @ u - D, "jac": lambda u: weights}]
    if vm is not None:
        cons.append(
            {
                "type": "eq",
                "fun": lambda u: v0 + dt * u.sum() - vm,
                "jac": lambda u: np.full(steps, dt),
            }
        )
    cons.append(
        {"type": "ineq", "fun": lambda u: v0 + lower @ u - limits.v_min, "jac": lambda u: lower}
    )
    cons.append(
        {"type": "ineq", "fun": lambda u: limits.v_max - v0 - lower @ u, "jac": lambda u: -lower}
    )
    start = np.full(steps, 2 * (D - v0 * T) / T**2)
    start = np.clip(start, limits.u_min, limits.u_max)
    result = minimize(
        lambda u: 0.5 * dt * u @ u,
        start,
        jac=lambda u: dt * u,
        method="SLSQP",
        bounds=[(limits.u_min, limits.u_max)] * steps,
        constraints=cons,
        options={"maxiter": 500, "ftol": 1e-12},
    )
    return result


boundary = st.tuples(
    st.floats(3.0, 24.0),  # v0
    st.floats(40.0, 200.0),  # D
    st.floats(0.3, 3.0),  # T as a multiple of D / v0
)


@settings(max_examples=25, deadline=None)
@given(boundary)
def test_closed_form_matches_numerical_optimum(case):
    v0, D, stretch = case
    T = stretch * D / v0
    trajectory = solve(0.0, 0.0, v0, T, D, LIMITS)
    result = numerical_optimum(T, D, v0, LIMITS)
    if trajectory is None:
        # then the discretised problem (a restriction of ours) must be infeasible too
        assert not result.success or _violates(result, T, D, v0)
        return
    assume(result.success)
    p, v, _ = trajectory.state(np.array([T]))
    assert p[0] == pytest.approx(D, abs=1e-6)
    # the continuous optimum lies below the discretised one, by a discretisation error only;
    # short constrained arcs need a finer grid to show it
    ours, theirs = trajectory.cost(), result.fun
    assert ours <= theirs * (1 + 1e-3) + 1e-6
    if ours < theirs * (1 - 2e-2) - 1e-4:
        finer = numerical_optimum(T, D, v0, LIMITS, steps=300)
        assert finer.success
        assert ours <= finer.fun * (1 + 1e-3) + 1e-6
        assert ours >= finer.fun * (1 - 2e-2) - 1e-4


def _violates(result, T, D, v0) -> bool:
    u = result.x
    dt = T / len(u)
    k = np.arange(len(u))
    reach = v0 * T + dt * (T - (k + 0.5) * dt) @ u
    speeds = v0 + np.cumsum(u) * dt
    return (
        abs(reach - D) > 1e-3
        or speeds.min() < LIMITS.v_min - 1e-3
        or speeds.max() > LIMITS.v_max + 1e-3
    )


@settings(max_examples=15, deadline=None)
@given(st.floats(5.0, 20.0), st.floats(60.0, 200.0), st.floats(0.8, 2.0), st.floats(3.0, 20.0))
def test_fixed_terminal_speed_meets_both_ends_and_the_optimum(v0, D, stretch, vm):
    T = stretch * D / v0
    tr = unconstrained_fixed(0.0, 0.0, v0, T, D, vm)
    p, v, _ = tr.state(np.array([0.0, T]))
    assert p[1] == pytest.approx(D, abs=1e-8) and v[1] == pytest.approx(vm, abs=1e-9)
    assume(not tr.violations(LIMITS))
    result = numerical_optimum(T, D, v0, LIMITS, vm=vm)
    assume(result.success)
    assert tr.cost() <= result.fun * (1 + 1e-3) + 1e-6
    assert tr.cost() >= result.fun * (1 - 2e-2) - 1e-4
    # the closed form of models.md 4.2
    J = 2 * (3 * D**2 - 3 * D * T * (v0 + vm) + T**2 * (v0**2 + v0 * vm + vm**2)) / T**3
    assert tr.cost() == pytest.approx(J, rel=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.5, 30.0), st.floats(10.0, 300.0), st.floats(0.2, 6.0))
def test_every_returned_trajectory_respects_every_limit_on_a_fine_grid(v0, D, stretch):
    limits = Limits(u_min=-3.0, u_max=1.5, v_min=1.0, v_max=30.0)
    T = stretch * D / v0
    trajectory = solve(0.0, 0.0, v0, T, D, limits)
    if trajectory is None:
        return
    t = np.linspace(0.0, T, 4001)
    p, v, u = trajectory.state(t)
    assert v.min() >= limits.v_min - 1e-6 and v.max() <= limits.v_max + 1e-6
    assert u.min() >= limits.u_min - 1e-6 and u.max() <= limits.u_max + 1e-6
    assert p[-1] == pytest.approx(D, abs=1e-6)
    assert p[0] == 0.0 and v[0] == pytest.approx(v0)
    # position, speed and control are continuous across arcs
    assert np.abs(np.diff(p)).max() <= v.max() * (t[1] - t[0]) * 1.01 + 1e-9
    assert np.abs(np.diff(v)).max() <= 3.0 * (t[1] - t[0]) * 1.01 + 1e-9


@settings(max_examples=200, deadline=None)
@given(st.floats(1.0, 30.0), st.floats(10.0, 300.0), st.floats(0.2, 6.0))
def test_analytic_free_feasibility_agrees_with_the_grid(v0, D, stretch):
    limits = Limits(u_min=-3.0, u_max=1.5, v_min=1.0, v_max=30.0)
    assume(v0 <= limits.v_max)
    T = stretch * D / v0
    t = np.linspace(0.0, T, 2001)
    _, v, u = unconstrained_free(0.0, 0.0, v0, T, D).state(t)
    on_grid = (
        v.min() >= limits.v_min - 1e-6
        and v.max() <= limits.v_max + 1e-6
        and u.min() >= limits.u_min - 1e-6
        and u.max() <= limits.u_max + 1e-6
    )
    margin = min(
        abs(v.min() - limits.v_min),
        abs(v.max() - limits.v_max),
        abs(u.min() - limits.u_min),
        abs(u.max() - limits.u_max),
    )
    assume(margin > 1e-4)
    assert free_feasible(T, D, v0, limits) == on_grid


def test_known_infeasible_conditions_are_reported():
    # 40 -> 18.6 m/s over 50 m needs 12.5 m/s^2 of braking: no merging time helps
    with pytest.raises(InfeasibleError):
        plan(0.0, 0.0, 40.0, 5.0, 50.0, Limits(-3.0, 1.5, 2.0, 40.0), v_terminal_max=18.6)
    # a merging time so late that even crawling at v_min arrives early
    assert solve(0.0, 0.0, 10.0, 500.0, 100.0, LIMITS) is None
    with pytest.raises(InfeasibleError):
        plan(0.0, 0.0, 10.0, 500.0, 100.0, LIMITS)


def test_u_min_active_arc():
    # a long wait from a high speed: unconstrained u0 = 3 (D - v0 T) / T^2 is below u_min
    v0, D = 24.0, 100.0
    T = 2 * D / v0  # where the unconstrained u0 is most negative: -3 v0^2 / (4 D)
    assert 3 * (D - v0 * T) / T**2 < LIMITS.u_min
    trajectory = solve(0.0, 0.0, v0, T, D, LIMITS)
    assert trajectory is not None and trajectory.case.startswith("u_min")
    _, v, u = trajectory.state(np.linspace(0, T, 1001))
    assert u.min() == pytest.approx(LIMITS.u_min)
    assert u[-1] == pytest.approx(0.0, abs=1e-9)


def test_v_min_active_arc():
    v0, D = 10.0, 150.0
    T = 0.9 * D / LIMITS.v_min  # nearly crawling: the speed must stop at v_min
    trajectory = solve(0.0, 0.0, v0, T, D, LIMITS)
    assert trajectory is not None and "v_min" in trajectory.case
    _, v, _ = trajectory.state(np.linspace(0, T, 1001))
    assert v.min() == pytest.approx(LIMITS.v_min, abs=1e-6)


def test_terminal_speed_cap_for_the_speed_reduction_zone():
    limits = Limits(-3.0, 1.5, 2.0, 40.0)
    v0, D = 30.0, 150.0
    trajectory = plan(0.0, 0.0, v0, D / v0, D, limits, v_terminal_max=18.6)
    _, v, u = trajectory.state(np.linspace(0, trajectory.tm, 2001))
    assert v[-1] <= 18.6 + 1e-6
    assert u.min() >= limits.u_min - 1e-6
    assert trajectory.tm > D / v0  # it had to slow down, so it arrives later


@settings(max_examples=300, deadline=None)
@given(st.floats(5.0, 40.0), st.floats(20.0, 200.0), st.floats(0.3, 3.0), st.floats(5.0, 25.0))
def test_braking_to_the_cap_joins_its_cubic_with_a_continuous_control(v0, D, stretch, cap):
    """The closed-form length of the u_min arc: u is continuous where the fixed-speed cubic
    takes over, and the trajectory ends at (D, cap); where no such length exists, no sampled
    split of the braking time gives a continuous control either."""
    limits = Limits(-3.0, 1.5, 2.0, 40.0)
    T = stretch * D / v0
    found = list(_capped_braking(0.0, 0.0, v0, T, D, limits, cap))
    if found:
        trajectory = found[0][1]
        first, cubic = trajectory.arcs[0], trajectory.arcs[-1]
        assert first.u0 == limits.u_min and first.jerk == 0.0
        assert cubic.u0 == pytest.approx(limits.u_min, abs=1e-8)
        p, v, _ = trajectory.terminal_state()
        assert p == pytest.approx(D, abs=1e-8) and v == pytest.approx(cap, abs=1e-8)
        return
    # the cubic's start control minus u_min, on a grid of u_min arc lengths: no sign change
    high = min(T, (v0 - cap) / 3.0) if v0 > cap else 0.0
    s = np.linspace(0.0, high, 401)[:-1]
    p1, v1, rest = v0 * s - 1.5 * s * s, v0 - 3.0 * s, T - s
    mismatch = 2.0 * (3.0 * (D - p1) - rest * (2.0 * v1 + cap)) / rest**2 + 3.0
    assert len(s) == 0 or np.all(mismatch > -1e-9) or np.all(mismatch < 1e-9)


def test_delayed_when_the_requested_time_is_too_early():
    # the recursion never asks for less than D / v0; with a terminal cap it can be too early
    limits = Limits(-3.0, 1.5, 2.0, 40.0)
    trajectory = plan(0.0, 0.0, 25.0, 6.0, 150.0, limits, v_terminal_max=18.6)
    assert trajectory.tm > 6.0 and trajectory.case.startswith("delayed")
    assert not trajectory.violations(limits, 18.6)


@pytest.mark.parametrize("t0", [0.0, 1158.0, 3599.9])
def test_the_dense_search_finds_a_window_below_the_latest_feasible_time_at_any_clock(t0):
    # A 40 m/s main-road CAV 146.9 m before the merge (seed 1, medium volume, t = 1158 s):
    # merging times up to 4.398 s away are feasible within the limits, and the rear-end check
    # behind a slow ramp CAV accepts only those past 4.3 s, between the probes 4.22 and 4.41 s.
    # At t0 = 1158 s the round-off of tm - t0 once ended the search at the 4.22 s probe.
    limits = Limits(-3.0, 1.5, 5.0, 40.0)
    p0 = 253.1
    pz = p0 + 146.9

    def accept(candidate):
        return candidate.tm - t0 > 4.3

    found = earliest_feasible(
        t0, p0, 40.0, t0 + 3.6725, pz, limits, None, accept, probes=DENSE_PROBES
    )
    assert found is not None
    assert 4.3 < found.tm - t0 < 4.302
    assert not found.violations(limits)


def test_the_dense_search_finds_a_window_a_few_milliseconds_wide(monkeypatch):
    # A 38 m/s CAV 156 m before its merging zone (seed 1, medium volume, main.353 at 3,136.8 s)
    # behind a slow ramp CAV: only merging times in the last 4 ms before the latest one
    # feasible within the limits (braking at u_min all the way) keep delta to it.
    from cavcoord.control import trajectory

    limits = Limits(-3.0, 1.5, 5.0, 40.0)
    t0, p0, v0, pz = 3136.8, 250.0, 38.0, 406.0
    ok, bad = (pz - p0) / v0, 20.0  # the latest feasible time, to 1e-7 s
    while bad - ok > 1e-7:
        mid = 0.5 * (ok + bad)
        ok, bad = (mid, bad) if solve(t0, p0, v0, t0 + mid, pz, limits) else (ok, mid)

    def accept(candidate):
        return candidate.tm - t0 > ok - 0.004

    found = earliest_feasible(t0, p0, v0, t0 + 3.0, pz, limits, None, accept, probes=DENSE_PROBES)
    assert found is not None and ok - 0.004 < found.tm - t0 <= ok
    assert not found.violations(limits)
    # searched to 10 ms, as before, the window is missed and the CAV would get no plan
    monkeypatch.setattr(trajectory, "WINDOW_RESOLUTION_S", 0.01)
    missed = earliest_feasible(t0, p0, v0, t0 + 3.0, pz, limits, None, accept, probes=DENSE_PROBES)
    assert missed is None


@settings(max_examples=50, deadline=None)
@given(st.floats(1.0, 30.0), st.floats(10.0, 300.0), st.floats(0.2, 6.0), st.floats(-0.5, 1.5))
def test_scalar_speed_agrees_with_the_vectorised_state(v0, D, stretch, where):
    trajectory = solve(0.0, 0.0, v0, stretch * D / v0, D, LIMITS)
    assume(trajectory is not None)
    t = where * trajectory.tm
    assert trajectory.speed_at(t) == float(trajectory.state(t)[1])


@settings(max_examples=100, deadline=None)
@given(st.floats(1.0, 30.0), st.floats(10.0, 300.0), st.floats(0.2, 1.2))
def test_earliest_feasible_is_never_earlier_than_requested(v0, D, fraction):
    limits = Limits(-3.0, 1.5, 2.0, 40.0)
    tm = fraction * D / limits.v_min  # up to past the slowest feasible arrival
    found = earliest_feasible(0.0, 0.0, v0, tm, D, limits)
    assert found is None or found.tm >= tm - 1e-9


def test_reported_edge_cases():
    limits = Limits(-3.0, 1.5, 2.0, 40.0)
    # a request right at D / v_min: nothing later exists, and nothing earlier may be returned
    assert earliest_feasible(0, 0, 2.1, 75.0, 150.0, limits) is None
    # the u-bound arc holding exactly to the end (ramp of length 0) must not divide by zero
    assert solve(0, 0, 10, 4, 16, limits) is None


@settings(max_examples=150, deadline=None)
@given(
    st.tuples(st.floats(3.0, 30.0), st.floats(40.0, 200.0), st.floats(0.4, 4.0)),
    st.tuples(st.floats(3.0, 30.0), st.floats(40.0, 200.0), st.floats(0.4, 4.0)),
    st.floats(-3.0, 3.0),  # the follower's entry after the leader's [s]
    st.floats(-60.0, 60.0),  # distance [m]
    st.floats(0.0, 2.0),  # phi [s]
    st.floats(0.0, 1.3),
    st.floats(0.0, 1.5),  # the window from the follower's entry on, in units of its T
)
def test_the_exact_headway_slack_is_the_least_of_a_dense_sampling(
    lead, follow, offset, distance, phi, a, b
):
    """Piecewise cubic in closed form: never above any sample (it is a true minimum), and
    within one sample step's change of the least sample (it is not below it)."""
    limits = Limits(-3.0, 1.5, 2.0, 40.0)
    v0, D, stretch = lead
    leader = solve(0.0, 0.0, v0, stretch * D / v0, D, limits)
    v0, D, stretch = follow
    follower = solve(offset, -10.0, v0, offset + stretch * D / v0, D - 10.0, limits)
    assume(leader is not None and follower is not None)
    T = follower.tm - follower.t0
    start, end = follower.t0 + a * T, follower.t0 + b * T
    slack = min_headway_slack(follower, leader, start, end, distance, phi)
    t = np.linspace(start, end, 20001) if end > start else np.array([end])
    p_f, v_f, _ = follower.state(t)
    sampled = leader.state(t)[0] - p_f - distance - phi * v_f
    assert slack <= sampled.min() + 1e-9
    # between two samples the slack cannot fall below them by more than one step's change
    step = float(np.abs(np.diff(sampled)).max()) if len(sampled) > 1 else 0.0
    assert slack >= sampled.min() - step - 1e-9


@settings(max_examples=100, deadline=None)
@given(st.floats(8.0, 30.0), st.floats(60.0, 300.0), st.floats(1.0, 3.0), st.floats(5.0, 30.0))
def test_a_crossing_speed_changes_the_shape_never_the_feasibility(v0, D, stretch, floor):
    limits = Limits(-3.0, 1.5, 5.0, 40.0)
    tm = stretch * D / v0
    free = solve(0.0, 0.0, v0, tm, D, limits)
    kept = solve(0.0, 0.0, v0, tm, D, limits, v_terminal_min=floor)
    assert (free is None) == (kept is None)
    assume(free is not None)
    target = min(floor, v0)  # never faster than it entered
    if free.terminal_state()[1] >= target - 1e-9:
        assert kept.arcs == free.arcs
    elif kept.case.endswith("crossing_speed"):
        # a fixed-terminal-speed trajectory: both ends met, within the limits, at least the
        # free optimum's cost, and crossing faster than it; at the crossing speed itself
        # where that is feasible, else (a delayed CAV) at the fastest speed found below it
        v_end = kept.terminal_state()[1]
        assert kept.position_at(tm) == pytest.approx(D)
        assert not kept.violations(limits)
        assert kept.cost() >= free.cost() - 1e-9
        assert free.terminal_state()[1] < v_end <= target + 1e-9
        if kept.case == "crossing_speed" and v_end == pytest.approx(target):
            fixed = unconstrained_fixed(0.0, 0.0, v0, tm, D, target)
            assert kept.cost() == pytest.approx(fixed.cost())
    else:
        assert kept.arcs == free.arcs  # not feasible faster: the free optimum


@pytest.mark.parametrize("T", [10.0, 12.0, 14.0, 16.0])
def test_a_delayed_cav_crosses_at_the_highest_speed_its_limits_reach(T):
    # 150 m from 21 m/s, delayed so that no trajectory of the fixed-terminal families
    # reaches the crossing speed of 20 m/s: it crosses faster than the free optimum, at the
    # fastest speed those families reach (their next 0.2 m/s up is infeasible)
    limits = Limits(-3.0, 1.5, 5.0, 25.0)
    free = solve(0.0, 0.0, 21.0, T, 150.0, limits)
    kept = solve(0.0, 0.0, 21.0, T, 150.0, limits, v_terminal_min=20.0)
    assert _fixed_terminal(0.0, 0.0, 21.0, T, 150.0, limits, 20.0, None) is None
    v_end = kept.terminal_state()[1]
    assert v_end > free.terminal_state()[1] + 3.0  # (3.8-5.2 m/s faster here)
    assert _fixed_terminal(0.0, 0.0, 21.0, T, 150.0, limits, v_end + 0.2, None) is None
    assert kept.position_at(T) == pytest.approx(150.0) and not kept.violations(limits)
    p, v, u = kept.state(np.linspace(0.0, T, 20001))  # on a fine grid too
    assert v.min() >= limits.v_min - 1e-9 and u.min() >= -3.0 - 1e-9 and u.max() <= 1.5 + 1e-9
