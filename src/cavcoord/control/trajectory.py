"""Energy-optimal trajectories, min 1/2 * integral of u^2 dt with p' = v, v' = u (pure, no SUMO).

Notation follows `models.md` section 4: t0, p0, v0 at control-zone entry, the merging time tm
and the merging-zone entry position pz; T = tm - t0 and D = pz - p0.

A trajectory is a sequence of arcs on each of which u is linear in time (a constant-u arc and a
cruise arc are special cases). `plan` returns the optimal trajectory that respects every limit:

1. the unconstrained solution (u linear on [t0, tm], u(tm) = 0, or v(tm) fixed), if feasible;
2. otherwise the constrained arcs of `models.md` 4.4: a bound on u active from t0 followed by a
   linear ramp to u = 0, a speed bound reached with u = 0 and then held, or both;
3. otherwise the earliest later merging time for which one of these is feasible ("delayed").

It never returns a trajectory that breaks a limit: every candidate is checked analytically
(u is linear and v quadratic per arc, so their extremes are at arc ends or where u = 0), and a
problem with no feasible candidate raises `InfeasibleError`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

TOL = 1e-7  # slack on limits for round-off [m/s, m/s^2]


class InfeasibleError(ValueError):
    """No trajectory meets the boundary conditions within the limits."""


@dataclass(frozen=True)
class Limits:
    """Control and state bounds of a vehicle in one control zone."""

    u_min: float  # [m/s^2], negative
    u_max: float  # [m/s^2], positive
    v_min: float  # [m/s]
    v_max: float  # [m/s]

    def __post_init__(self) -> None:
        if not (self.u_min < 0 < self.u_max and 0 <= self.v_min < self.v_max):
            raise ValueError(f"inconsistent limits {self}")


@dataclass(frozen=True)
class Arc:
    """u(t) = u0 + jerk * (t - t_start) on [t_start, t_end], starting at (p0, v0)."""

    t_start: float
    t_end: float
    p0: float
    v0: float
    u0: float
    jerk: float

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start

    def at(self, tau: float) -> tuple[float, float, float]:
        """Position, speed and control ``tau`` after the arc's start."""
        u = self.u0 + self.jerk * tau
        v = self.v0 + self.u0 * tau + 0.5 * self.jerk * tau**2
        p = self.p0 + self.v0 * tau + 0.5 * self.u0 * tau**2 + self.jerk * tau**3 / 6.0
        return p, v, u

    def end_state(self) -> tuple[float, float, float]:
        return self.at(self.duration)

    def cost(self) -> float:
        """1/2 * integral of u^2 over the arc [m^2/s^3]."""
        tau, a, j = self.duration, self.u0, self.jerk
        return 0.5 * (a * a * tau + a * j * tau**2 + j * j * tau**3 / 3.0)

    def speed_extremes(self) -> tuple[float, float]:
        """Minimum and maximum speed on the arc."""
        candidates = [self.v0, self.end_state()[1]]
        if self.jerk != 0.0:
            tau = -self.u0 / self.jerk
            if 0.0 < tau < self.duration:
                candidates.append(self.v0 + self.u0 * tau + 0.5 * self.jerk * tau**2)
        return min(candidates), max(candidates)

    def control_extremes(self) -> tuple[float, float]:
        end = self.u0 + self.jerk * self.duration
        return min(self.u0, end), max(self.u0, end)


@dataclass(frozen=True)
class Trajectory:
    """A piecewise trajectory from t0 to tm; after tm it cruises at its terminal speed."""

    arcs: tuple[Arc, ...]
    case: str  # which solution: 'unconstrained', 'u_min', 'v_min', 'u_min+v_min', ...
    # the end of a recovery at u_min that opens a short entry gap to delta first [s], if any
    recovery_end: float | None = None

    @property
    def t0(self) -> float:
        return self.arcs[0].t_start

    @property
    def tm(self) -> float:
        return self.arcs[-1].t_end

    def terminal_state(self) -> tuple[float, float, float]:
        """Position, speed and control at tm (computed once: the loop asks for the crossing
        speed every step)."""
        return self._terminal

    @cached_property
    def _terminal(self) -> tuple[float, float, float]:
        return self.arcs[-1].end_state()

    def cost(self) -> float:
        """1/2 * integral of u^2 from t0 to tm [m^2/s^3]."""
        return sum(arc.cost() for arc in self.arcs)

    def cost_until(self, t: float) -> float:
        """1/2 * integral of u^2 from t0 to t (at most tm) [m^2/s^3]."""
        total = 0.0
        for arc in self.arcs:
            if t <= arc.t_start:
                break
            end = min(t, arc.t_end)
            total += Arc(arc.t_start, end, arc.p0, arc.v0, arc.u0, arc.jerk).cost()
        return total

    def speed_at(self, t: float) -> float:
        """Speed at one time [m/s]: the scalar fast path of `state` (the same arithmetic, so
        the same bits), for the per-step loop."""
        if t > self.arcs[-1].t_end:  # past tm
            return self._terminal[1]
        arc = self._arc_at(t)
        tau = min(max(t - arc.t_start, 0.0), arc.t_end - arc.t_start)
        return arc.v0 + arc.u0 * tau + 0.5 * arc.jerk * tau**2

    def position_at(self, t: float) -> float:
        """Position at one time [m]: the scalar fast path of `state` (before t0 the entry
        position, after tm cruising at the terminal speed)."""
        if t >= self.tm:
            pm, vm, _ = self.terminal_state()
            return pm + vm * (t - self.tm)
        arc = self._arc_at(t)
        tau = max(t - arc.t_start, 0.0)
        return arc.p0 + arc.v0 * tau + 0.5 * arc.u0 * tau**2 + arc.jerk * tau**3 / 6.0

    def time_at(self, position: float, start: float, end: float) -> float:
        """When the trajectory (moving forward) reaches a position, at or after ``start``, at
        most ``end`` (``end`` if it has not reached it by then) [s]: on the arc that holds the
        position, exactly for a constant-control arc, to 1e-6 s otherwise."""
        if self.position_at(end) < position:
            return end
        if self.position_at(start) >= position:
            return start
        for arc in self.arcs:
            if arc.t_end <= start:
                continue
            p_end = arc.end_state()[0]
            if p_end < position:
                continue
            if arc.jerk == 0.0:
                roots = [r for r in _quadratic_roots(0.5 * arc.u0, arc.v0, arc.p0 - position)]
                roots = [r for r in roots if -1e-9 <= r <= arc.duration + 1e-9]
                if roots:
                    return min(max(arc.t_start + min(roots), start), end)
            low, high = max(arc.t_start, start), arc.t_end
            while high - low > 1e-6:
                middle = 0.5 * (low + high)
                if self.position_at(middle) < position:
                    low = middle
                else:
                    high = middle
            return min(high, end)
        pm, vm, _ = self.terminal_state()  # past the last arc: cruising
        return min(max(self.tm + (position - pm) / max(vm, 1e-9), start), end)

    def state(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position [m], speed [m/s] and control [m/s^2] at times t (vectorised).

        Before t0 the entry state holds; after tm the vehicle keeps its terminal speed (it
        crosses the merging zone at constant speed, study.md 4.4).
        """
        t = np.asarray(t, dtype=float)
        starts, table = self._arc_table
        index = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(self.arcs) - 1)
        p0, v0, u0, jerk, ends = table[:, index]
        tau = np.clip(t - starts[index], 0.0, ends - starts[index])
        u = u0 + jerk * tau
        v = v0 + u0 * tau + 0.5 * jerk * tau**2
        p = p0 + v0 * tau + 0.5 * u0 * tau**2 + jerk * tau**3 / 6.0
        after = t > self.tm
        if np.any(after):
            pm, vm, _ = self.terminal_state()
            p = np.where(after, pm + vm * (t - self.tm), p)
            v = np.where(after, vm, v)
            u = np.where(after, 0.0, u)
        before = t < self.t0
        if np.any(before):
            u = np.where(before, 0.0, u)
        return p, v, u

    @cached_property
    def breakpoints(self) -> tuple[float, ...]:
        """The times where the motion changes its polynomial: arc starts, and tm [s]."""
        return (*(a.t_start for a in self.arcs), self.tm)

    def taylor(self, t: float, within: float) -> tuple[float, float, float, float]:
        """Position, speed, control and jerk at ``t`` of the piece that holds on [t, within]
        (no breakpoint may lie strictly between the two): the motion there is exactly
        p(t + x) = p + v x + u x^2 / 2 + jerk x^3 / 6. Before t0 the vehicle stands at its
        entry position (the position `state` gives there; its speed there is v0, this
        gives 0), after tm it keeps its terminal speed."""
        middle = 0.5 * (t + within)
        if middle >= self.tm:
            pm, vm, _ = self.terminal_state()
            return pm + vm * (t - self.tm), vm, 0.0, 0.0
        if middle < self.t0:
            return self.arcs[0].p0, 0.0, 0.0, 0.0
        arc = self._arc_at(middle)
        return (*arc.at(t - arc.t_start), arc.jerk)

    def _arc_at(self, t: float) -> Arc:
        """The last arc starting at or before t (the first one before t0)."""
        for arc in reversed(self.arcs):
            if arc.t_start <= t:
                return arc
        return self.arcs[0]

    def times_at_speed(self, v: float, start: float, end: float) -> list[float]:
        """The times strictly inside (start, end), up to tm, at which the speed is v (exact:
        the speed is quadratic on each arc) [s]."""
        found = []
        for arc in self.arcs:
            low, high = max(arc.t_start, start), min(arc.t_end, end)
            if low >= high:
                continue
            for tau in _quadratic_roots(0.5 * arc.jerk, arc.u0, arc.v0 - v):
                if low < arc.t_start + tau < high:
                    found.append(arc.t_start + tau)
        return sorted(found)

    @cached_property
    def _arc_table(self) -> tuple[np.ndarray, np.ndarray]:
        """The arcs' start times, and their p0, v0, u0, jerk and end times as rows (built once
        per trajectory: `state` is called many times on the same plan)."""
        starts = np.array([a.t_start for a in self.arcs])
        table = np.array([[a.p0, a.v0, a.u0, a.jerk, a.t_end] for a in self.arcs]).T
        return starts, table

    def violations(self, limits: Limits, v_terminal_max: float | None = None) -> list[str]:
        """Which limits the trajectory breaks (exact, per arc), empty if it is feasible."""
        found = []
        v_low = u_low = math.inf
        v_high = u_high = -math.inf
        for arc in self.arcs:  # each arc's extremes once: the planner asks this very often
            low, high = arc.speed_extremes()
            v_low, v_high = min(v_low, low), max(v_high, high)
            low, high = arc.control_extremes()
            u_low, u_high = min(u_low, low), max(u_high, high)
        if v_low < limits.v_min - TOL:
            found.append("v_min")
        if v_high > limits.v_max + TOL:
            found.append("v_max")
        if u_low < limits.u_min - TOL:
            found.append("u_min")
        if u_high > limits.u_max + TOL:
            found.append("u_max")
        if v_terminal_max is not None and self.terminal_state()[1] > v_terminal_max + TOL:
            found.append("terminal_speed")
        return found


def min_headway_slack(
    follower: Trajectory,
    leader: Trajectory,
    start: float,
    end: float,
    distance: float,
    phi: float,
) -> float:
    """The least of p_l(t) - p_f(t) - distance - phi * v_f(t) over t in [start, end] (at
    ``end`` alone if end <= start), exactly; the window starts at the follower's t0 or later.

    With distance = (the leader's reference point - the follower's, each in its own route
    coordinates: `rear_end_safe`) + l + gamma this is the leader's bumper gap minus
    delta(v_f). Between consecutive breakpoints of the two trajectories the expression is a
    cubic in t, so its least value is at a piece's end or where its derivative vanishes
    (`models.md` 4: u is linear per arc).
    """
    if min(start, end) < follower.t0:
        raise ValueError("the window starts before the follower's entry")
    if end <= start:
        start = end
    cuts = sorted({start, end, *follower.breakpoints, *leader.breakpoints})
    cuts = [c for c in cuts if start <= c <= end]
    best = math.inf
    for a, b in list(zip(cuts, cuts[1:], strict=False)) or [(end, end)]:
        pf, vf, uf, jf = follower.taylor(a, b)
        pl, vl, ul, jl = leader.taylor(a, b)
        c0 = pl - pf - distance - phi * vf
        c1 = vl - vf - phi * uf
        c2 = 0.5 * (ul - uf - phi * jf)
        c3 = (jl - jf) / 6.0
        length = b - a
        best = min(best, c0, c0 + length * (c1 + length * (c2 + length * c3)))
        for x in _quadratic_roots(3.0 * c3, 2.0 * c2, c1):
            if 0.0 < x < length:
                best = min(best, c0 + x * (c1 + x * (c2 + x * c3)))
    return best


def _quadratic_roots(a: float, b: float, c: float) -> tuple[float, ...]:
    """Real roots of a x^2 + b x + c (numerically stable; a linear equation if a = 0)."""
    if a == 0.0:
        return (-c / b,) if b != 0.0 else ()
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return ()
    q = -0.5 * (b + math.copysign(math.sqrt(disc), b))
    return (q / a, c / q) if q != 0.0 else (0.0,)


def chain_arcs(t0: float, p0: float, v0: float, pieces: list[tuple[float, float, float]]) -> tuple:
    """Arcs from (duration, u at start, jerk) pieces; zero-length pieces are dropped."""
    arcs = []
    t, p, v = t0, p0, v0
    for duration, u0, jerk in pieces:
        if duration <= 0:
            continue
        arc = Arc(t, t + duration, p, v, u0, jerk)
        arcs.append(arc)
        p, v, _ = arc.end_state()
        t += duration
    return tuple(arcs)


def segment(trajectory: Trajectory | None, t0: float, p0: float, v0: float, t1: float) -> tuple:
    """The arcs of ``trajectory`` between t0 and t1 (past its tm it cruises at its terminal
    speed), moved to start at p0, at its own speeds (a vehicle tracks it to within a small
    error: they are its speed commands); without a trajectory, a cruise at v0 from p0
    [s, m, m/s]."""
    if trajectory is None:
        return (Arc(t0, t1, p0, v0, 0.0, 0.0),)
    shift = p0 - trajectory.position_at(t0)
    arcs = []
    for arc in trajectory.arcs:
        start, end = max(arc.t_start, t0), min(arc.t_end, t1)
        if end <= start:
            continue
        p, v, u = arc.at(start - arc.t_start)
        arcs.append(Arc(start, end, p + shift, v, u, arc.jerk))
    if t1 > trajectory.tm:
        start = max(trajectory.tm, t0)
        p, v, _ = trajectory.state(start)
        arcs.append(Arc(start, t1, float(p) + shift, float(v), 0.0, 0.0))
    return tuple(arcs)


# ----------------------------------------------------------------- unconstrained solutions


def unconstrained_free(t0: float, p0: float, v0: float, tm: float, pz: float) -> Trajectory:
    """Free terminal speed (u(tm) = 0): u(tau) = u0 (1 - tau / T), u0 = 3 (D - v0 T) / T^2."""
    T, D = tm - t0, pz - p0
    if T <= 0:
        raise InfeasibleError("the merging time must be after the entry time")
    u0 = 3.0 * (D - v0 * T) / T**2
    return Trajectory(chain_arcs(t0, p0, v0, [(T, u0, -u0 / T)]), "unconstrained")


def unconstrained_fixed(
    t0: float, p0: float, v0: float, tm: float, pz: float, vm: float
) -> Trajectory:
    """Fixed terminal speed v(tm) = vm (`models.md` 4.2)."""
    T, D = tm - t0, pz - p0
    if T <= 0:
        raise InfeasibleError("the merging time must be after the entry time")
    u_start = 2.0 * (3.0 * D - T * (2.0 * v0 + vm)) / T**2
    jerk = 6.0 * ((v0 + vm) * T - 2.0 * D) / T**3
    return Trajectory(chain_arcs(t0, p0, v0, [(T, u_start, jerk)]), "unconstrained_fixed")


def free_cost(T: float, D: float, v0: float) -> float:
    """Cost of the unconstrained free-terminal-speed trajectory, 3 (D - v0 T)^2 / (2 T^3)."""
    return 3.0 * (D - v0 * T) ** 2 / (2.0 * T**3)


def free_feasible(T: float, D: float, v0: float, limits: Limits) -> bool:
    """Analytic feasibility of the free-terminal-speed trajectory (`models.md` 4.3)."""
    if T <= 0:
        return False
    excess = D - v0 * T
    if excess > 0:  # accelerating: speed and control peak at the ends
        if 3.0 * D / (2.0 * limits.v_max + v0) - TOL > T:
            return False
        if limits.u_max * T**2 + 3.0 * v0 * T - 3.0 * D < -TOL:
            return False
    elif excess < 0:  # decelerating
        if 3.0 * D / (2.0 * limits.v_min + v0) + TOL < T:
            return False
        if -limits.u_min * T**2 - 3.0 * v0 * T + 3.0 * D < -TOL:
            return False
    return True


# -------------------------------------------------------------------- constrained arcs


def _bound_then_ramp(t0, p0, v0, T, D, bound) -> Trajectory | None:
    """u = bound on [0, T - r], then a linear ramp to u = 0 at T; r^2 = 3T^2 - 6(D - v0 T)/bound."""
    r2 = 3.0 * T**2 - 6.0 * (D - v0 * T) / bound
    if r2 < 0:
        return None
    r = math.sqrt(r2)
    if r > T + 1e-12:
        return None
    r = min(r, T)
    if r <= 0.0:  # the bound holds to the end: u(tm) = bound, not 0; not this family
        return None
    return Trajectory(chain_arcs(t0, p0, v0, [(T - r, bound, 0.0), (r, bound, -bound / r)]), "")


def _ramp_then_cruise(t0, p0, v0, T, D, v_cruise) -> Trajectory | None:
    """Linear u reaching v_cruise with u = 0 at tau1, then cruise: tau1 = 3(D - vc T)/(v0 - vc)."""
    if abs(v0 - v_cruise) < 1e-12:
        return None
    tau1 = 3.0 * (D - v_cruise * T) / (v0 - v_cruise)
    if not 0 < tau1 <= T + 1e-12:
        return None
    tau1 = min(tau1, T)
    u0 = 2.0 * (v_cruise - v0) / tau1
    return Trajectory(chain_arcs(t0, p0, v0, [(tau1, u0, -u0 / tau1), (T - tau1, 0.0, 0.0)]), "")


def _bound_ramp_cruise(t0, p0, v0, T, D, bound, v_cruise) -> Trajectory | None:
    """u = bound, a ramp to u = 0 reaching v_cruise, then cruise [derived].

    With k = (vc - v0)/bound, the ramp length r solves D = vc T - bound k^2 / 2 - bound r^2 / 24.
    """
    k = (v_cruise - v0) / bound
    if k <= 0:
        return None
    r2 = 24.0 * (v_cruise * T - bound * k * k / 2.0 - D) / bound
    if r2 < 0:
        return None
    r = math.sqrt(r2)
    tau1 = k - r / 2.0
    cruise = T - tau1 - r
    if tau1 < -1e-12 or cruise < -1e-12 or r <= 0:
        return None
    tau1, cruise = max(tau1, 0.0), max(cruise, 0.0)
    pieces = [(tau1, bound, 0.0), (r, bound, -bound / r), (cruise, 0.0, 0.0)]
    return Trajectory(chain_arcs(t0, p0, v0, pieces), "")


def _candidates(t0, p0, v0, tm, pz, limits: Limits):
    """Free-terminal-speed solution structures, from the least to the most constrained."""
    T, D = tm - t0, pz - p0
    yield "unconstrained", unconstrained_free(t0, p0, v0, tm, pz)
    yield "u_min", _bound_then_ramp(t0, p0, v0, T, D, limits.u_min)
    yield "u_max", _bound_then_ramp(t0, p0, v0, T, D, limits.u_max)
    yield "v_min", _ramp_then_cruise(t0, p0, v0, T, D, limits.v_min)
    yield "v_max", _ramp_then_cruise(t0, p0, v0, T, D, limits.v_max)
    yield "u_min+v_min", _bound_ramp_cruise(t0, p0, v0, T, D, limits.u_min, limits.v_min)
    yield "u_max+v_max", _bound_ramp_cruise(t0, p0, v0, T, D, limits.u_max, limits.v_max)


def _terminal_candidates(t0, p0, v0, tm, pz, limits: Limits, v_cap: float):
    """Solutions that end at most at v_cap (the SRZ): fixed terminal speed v(tm) = v_cap."""
    T, D = tm - t0, pz - p0
    yield "terminal_speed", unconstrained_fixed(t0, p0, v0, tm, pz, v_cap)
    # Braking hard first: u_min, then the fixed-terminal-speed cubic from where u is continuous.
    yield from _capped_braking(t0, p0, v0, T, D, limits, v_cap)


def _capped_braking(t0, p0, v0, T, D, limits, v_cap):
    """u = u_min for s, then the fixed-terminal-speed cubic from there to (pz, v_cap), with u
    continuous at s [derived].

    The cubic over the rest R = T - s from (p1, v1) = (v0 s + u s^2 / 2, v0 + u s) starts at
    u_start = 2 (3 (D - p1) - R (2 v1 + v_cap)) / R^2 (`models.md` 4.2); u_start = u_min is
    linear in s: s = (6 D - 2 (2 v0 + v_cap) T - u T^2) / (2 (v0 - v_cap) + 2 u T), which must
    lie within the time it takes to brake from v0 to v_cap at u_min.
    """
    u = limits.u_min
    if v0 <= v_cap:
        return
    denominator = 2.0 * (v0 - v_cap) + 2.0 * u * T
    if denominator == 0.0:
        return
    s = (6.0 * D - 2.0 * (2.0 * v0 + v_cap) * T - u * T * T) / denominator
    if not 0.0 <= s < T or s > (v0 - v_cap) / -u:
        return
    first = chain_arcs(t0, p0, v0, [(s, u, 0.0)])
    p1, v1, _ = first[-1].end_state() if first else (p0, v0, 0.0)
    rest = unconstrained_fixed(t0 + s, p1, v1, t0 + T, p0 + D, v_cap)
    yield "u_min+terminal_speed", Trajectory(first + rest.arcs, "")


def with_exit(
    trajectory: Trajectory,
    exit_m: float,
    next_start_m: float | None,
    v_next: float,
    decel: float,
    decel_max: float,
    accel: float,
    accelerate_through: bool = False,
) -> Trajectory:
    """The trajectory continued past its merging time, as a CAV announces it to the CAVs
    behind it: it crosses the merging zone (to ``exit_m``) at its terminal speed v_m (with
    ``accelerate_through``, if that is below v_next, it accelerates from its merging time
    on); then,
    if v_m is below ``v_next``, it accelerates at ``accel`` to v_next and cruises; if above,
    it cruises and brakes at ``decel`` so that it reaches the next control zone
    (``next_start_m``) at no more than v_next (from the exit at up to ``decel_max`` if the
    stretch is too short for ``decel``) [m, m/s, m/s^2]. ``next_start_m`` None: there is no
    next zone, v_next is the limit of the road after.

    The result's last arc ends where its speed settles (its ``tm`` is not the merging time).
    """
    pz, v_m, _ = trajectory.terminal_state()
    crossing = exit_m - pz
    if v_m < v_next - 1e-9:
        pieces = [(crossing / v_m, 0.0, 0.0), ((v_next - v_m) / accel, accel, 0.0)]
        if accelerate_through:
            pieces = pieces[1:]
        extra = chain_arcs(trajectory.tm, pz, v_m, pieces)
        return Trajectory(trajectory.arcs + extra, trajectory.case, trajectory.recovery_end)
    if next_start_m is None or v_m <= v_next + 1e-9 or next_start_m <= exit_m:
        return trajectory
    room = next_start_m - exit_m
    needed = (v_m * v_m - v_next * v_next) / (2.0 * decel)
    if needed > room:
        decel = min((v_m * v_m - v_next * v_next) / (2.0 * room), decel_max)
    cruise_m = max(room - needed, 0.0) + crossing
    v_end = math.sqrt(max(v_m * v_m - 2.0 * decel * (next_start_m - pz - cruise_m), 0.0))
    pieces = [(cruise_m / v_m, 0.0, 0.0), ((v_m - v_end) / decel, -decel, 0.0)]
    extra = chain_arcs(trajectory.tm, pz, v_m, pieces)
    return Trajectory(trajectory.arcs + extra, trajectory.case, trajectory.recovery_end)


def solve(
    t0: float,
    p0: float,
    v0: float,
    tm: float,
    pz: float,
    limits: Limits,
    v_terminal_max: float | None = None,
    v_terminal_min: float | None = None,
    speed_up: bool = False,
) -> Trajectory | None:
    """The optimal feasible trajectory reaching pz exactly at tm, or None if there is none.

    ``v_terminal_min``: a crossing speed to keep if the limits allow, up to the entry speed
    v0 (a CAV is not asked to speed up for it; with ``speed_up`` it is, where its limits
    allow: a CAV that entered slowly behind a queue crosses fast). Where the optimum would
    cross slower, the optimal trajectory with v(tm) fixed at that speed is returned instead
    if one is feasible; if none is (a delayed CAV), the one fixed at the highest speed
    between the optimum's terminal speed and the crossing speed that is
    (`_fastest_crossing`), and the optimum only if none is: feasibility does not change,
    only the shape."""
    if tm - t0 <= 0:
        return None
    best: Trajectory | None = None
    for name, candidate in _candidates(t0, p0, v0, tm, pz, limits):
        if candidate is None or candidate.violations(limits, v_terminal_max):
            continue
        if best is None or candidate.cost() < best.cost() - 1e-12:
            best = Trajectory(candidate.arcs, name)
        if name == "unconstrained":
            break  # the unconstrained optimum is the optimum when it is feasible
    floor = None
    if v_terminal_min is not None:  # (with ``speed_up`` also above the entry speed)
        floor = (
            min(v_terminal_min, limits.v_max) if speed_up else min(v_terminal_min, v0, limits.v_max)
        )
    if best is not None and floor is not None and best.terminal_state()[1] < floor - TOL:

        def crossing_at(v_end: float) -> Trajectory | None:
            return _fixed_terminal(t0, p0, v0, tm, pz, limits, v_end, v_terminal_max)

        kept = crossing_at(floor)
        if kept is None:
            kept = _fastest_crossing(crossing_at, best.terminal_state()[1], floor)
        return kept or best
    if best is not None and best.case == "unconstrained":
        return best
    if best is None and v_terminal_max is not None:
        best = _fixed_terminal(
            t0, p0, v0, tm, pz, limits, v_terminal_max, v_terminal_max, label="terminal_speed"
        )
    return best


CROSSING_SPEED_RESOLUTION_MPS = 0.1
"""How close to the highest feasible crossing speed `_fastest_crossing` ends [m/s]."""


def _fixed_terminal(
    t0, p0, v0, tm, pz, limits, v_end, v_terminal_max, label: str = "crossing_speed"
) -> Trajectory | None:
    """The cheapest feasible trajectory of the fixed-terminal-speed families ending at v_end,
    its case named with ``label`` for the terminal speed (``...crossing_speed`` for a crossing
    speed, ``...terminal_speed`` for the SRZ's cap); None if none is feasible."""
    kept = None
    for name, candidate in _terminal_candidates(t0, p0, v0, tm, pz, limits, v_end):
        if candidate is None or candidate.violations(limits, v_terminal_max):
            continue
        if kept is None or candidate.cost() < kept.cost() - 1e-12:
            kept = Trajectory(candidate.arcs, name.replace("terminal_speed", label))
    return kept


def _fastest_crossing(
    crossing_at: Callable[[float], Trajectory | None], v_low: float, v_high: float
) -> Trajectory | None:
    """The feasible trajectory crossing at the highest speed in (v_low, v_high), found by
    bisection to `CROSSING_SPEED_RESOLUTION_MPS`, or None.

    A CAV that the schedule delays cannot always cross at the crossing speed: braking and
    then speeding up again within its control zone may not take long enough. The free
    optimum then crosses slowly, at v_min for a long delay, and a slow crossing holds every
    vehicle after it back by max(S, delta + l) / v (3 s at 5 m/s instead of 1.5 s at 20 m/s
    in the roundabout): delays beget slower crossings and a queue.

    The bisection assumes that the two fixed-terminal-speed families (`_terminal_candidates`)
    are feasible from v_low up to some speed and not above it. The speeds reachable at
    (tm, pz) within the limits do form an interval (the reachable set of the double
    integrator under box constraints is convex), but these two shapes reach only a band of
    it, which need not extend down to v_low: when no midpoint falls into the band, the result
    is None and the CAV keeps the free optimum (3 of 1,226 random delayed cases in a review;
    where a midpoint falls in, the result was within 0.1 m/s of the band's top). The result
    is always feasible; it is the fastest of these shapes, not of every shape (one braking to
    v_min, cruising and speeding up again reaches faster ones after long delays; tried and
    not kept, docs/coordination.md).
    """
    found = None
    while v_high - v_low > CROSSING_SPEED_RESOLUTION_MPS:
        middle = 0.5 * (v_low + v_high)
        candidate = crossing_at(middle)
        if candidate is not None:
            found, v_low = candidate, middle
        else:
            v_high = middle
    return found


PROBES = (1.02, 1.1, 1.25, 1.5, 2.0, 3.0, 5.0)
"""Multiples of the requested time to merge that `earliest_feasible` tries before bisecting."""
DENSE_PROBES = (1.02, 1.05, 1.1, 1.15, 1.2, 1.25, 1.3, 1.4, 1.5, 1.65, 1.8, 2.0, 2.5, 3.0, 4.0, 5.0)
"""Finer probes: where feasible merging times form a narrow window (braking from a high speed
to a speed cap, a slot between reserved crossings), coarse probes can miss it."""
DENSE_RESOLUTION_S = 0.01
"""How close to the earliest accepted merging time the full policy's search ends [s]: each
halving costs a trajectory and its rear-end checks, and coverage allows 0.2 s."""
WINDOW_RESOLUTION_S = 1e-3
"""How close to the upper end of the merging times feasible within the limits the dense
search looks for a window of accepted ones [s]. Such windows can be a few milliseconds wide
(braking at u_min through the whole zone behind a slow CAV): at 10 ms, the search missed them
and the CAV drove without a plan (docs/coordination.md: at 100 % CAVs, seeds 1-5, the high
volume's coordinated share 78.7 % with 10 ms, 90.9 % with 1 ms, 88.2 % with 0.1 ms, which
finds every window 1 ms finds: near capacity a few changed plans move a whole hour, so part
of the difference between those two is that variation, not the resolution)."""


def earliest_feasible(
    t0: float,
    p0: float,
    v0: float,
    tm_request: float,
    pz: float,
    limits: Limits,
    v_terminal_max: float | None = None,
    accept: Callable[[Trajectory], bool] | None = None,
    resolution_s: float = 1e-3,
    probes: tuple[float, ...] = PROBES,
    v_terminal_min: float | None = None,
    speed_up: bool = False,
) -> Trajectory | None:
    """The feasible trajectory with the earliest merging time at or after ``tm_request``.

    ``accept`` adds a condition (e.g. rear-end safety against the vehicle ahead). Feasible
    merging times form an interval: probes at growing multiples of the requested time find a
    feasible one, then bisection finds the interval's lower end to ``resolution_s``. With
    probes other than the default (`DENSE_PROBES`), when none is accepted, the upper end of
    the merging times feasible within the limits is found too (to `WINDOW_RESOLUTION_S`) and
    tried: a window of accepted times can lie between two probes there.
    """
    D = pz - p0
    probes_are_dense = probes is not PROBES

    within = []  # probes feasible within the limits alone (only for the dense search)
    accepted: dict[float, Trajectory] = {}  # by merging time (attempts are pure: kept)

    def attempt(tm: float) -> Trajectory | None:
        found = solve(t0, p0, v0, tm, pz, limits, v_terminal_max, v_terminal_min, speed_up)
        if found is None:
            return None
        if accept is None or accept(found):
            accepted[tm] = found
            return found
        if found.case.endswith("crossing_speed"):
            # the crossing speed is a preference: where it is refused (a slower vehicle
            # just ahead), the free terminal speed may still be accepted at this time
            free = solve(t0, p0, v0, tm, pz, limits, v_terminal_max)
            if free is not None and accept(free):
                accepted[tm] = free
                return free
        within.append(tm - t0)
        return None

    direct = attempt(tm_request)
    if direct is not None:
        return direct
    # braking to a terminal cap within D needs (v0^2 - cap^2) / (2 D), whatever the time
    capped = v_terminal_max is not None and v0 > v_terminal_max
    if capped and (v0**2 - v_terminal_max**2) / (2.0 * D) > -limits.u_min + TOL:
        return None
    T_request = tm_request - t0
    T_last = D / limits.v_min if limits.v_min > 0 else math.inf
    probes = [T_request * f for f in probes]
    probes = [T for T in probes if T_last > T]
    if T_last < math.inf and 0.999 * T_last > T_request:
        probes.append(0.999 * T_last)
    low, high = T_request, None
    within.clear()
    for T in probes:
        if attempt(t0 + T) is not None:
            high = T
            break
        low = T
    if high is None and within and probes_are_dense:
        # The merging times feasible within the limits form an interval, and later ones keep
        # larger gaps: the accepted ones may be a narrow window just below the interval's
        # upper end, between two probes. Find that end, and bisect down from there.
        # (within holds tm - t0, which differs from its probe by round-off at a large t0:
        # without the margin that probe itself counted as above, and the search ended there)
        above = [T for T in (*probes, T_last) if within[-1] + resolution_s < T < math.inf]
        ok, bad = within[-1], (above[0] if above else within[-1])
        while bad - ok > WINDOW_RESOLUTION_S:
            mid = 0.5 * (ok + bad)
            if solve(t0, p0, v0, t0 + mid, pz, limits, v_terminal_max) is not None:
                ok = mid
            else:
                bad = mid
        if attempt(t0 + ok) is not None:
            high = ok
            low = max([T_request, *(T for T in probes if ok > T)])
    if high is None:
        return None
    while high - low > resolution_s:
        mid = 0.5 * (low + high)
        if attempt(t0 + mid) is not None:
            high = mid
        else:
            low = mid
    found = accepted[t0 + high]  # (the attempt that set high; attempts are pure)
    return Trajectory(found.arcs, f"delayed:{found.case}")


def plan(
    t0: float,
    p0: float,
    v0: float,
    tm_request: float,
    pz: float,
    limits: Limits,
    v_terminal_max: float | None = None,
    accept: Callable[[Trajectory], bool] | None = None,
    probes: tuple[float, ...] = PROBES,
    v_terminal_min: float | None = None,
    resolution_s: float = 1e-3,
    speed_up: bool = False,
) -> Trajectory:
    """The trajectory a CAV drives: optimal for tm_request if feasible, else the earliest later.

    Raises `InfeasibleError` when no later merging time admits a feasible trajectory either
    (for instance a zone too short to brake to the SRZ limit at u_min, or a request so late
    that even v_min arrives too early).
    """
    found = earliest_feasible(
        t0,
        p0,
        v0,
        tm_request,
        pz,
        limits,
        v_terminal_max,
        accept,
        probes=probes,
        v_terminal_min=v_terminal_min,
        resolution_s=resolution_s,
        speed_up=speed_up,
    )
    if found is None:
        raise InfeasibleError(
            f"no feasible trajectory from v0={v0:.2f} m/s over {pz - p0:.1f} m "
            f"at or after T={tm_request - t0:.2f} s"
        )
    return found
