"""Zone coordinators and the controller interface (pure, no SUMO).

A `ZoneCoordinator` is the roadside unit of one scenario zone: it keeps the first-in-first-out
queue of every vehicle in its control zone (HDVs included, as measured at entry, since they do
not communicate) and hands each CAV, once, on entry, the plan its controller computes.

The controller interface is what a researcher replaces to try another scheduler or trajectory
planner without touching the simulation loop:

- on zone entry a controller receives a `ZoneEntry` (the CAV's state, the zone, its limits and
  the queue ahead with the same-lane and conflicting-lane vehicles) and returns a `Plan` (or
  None to leave the vehicle to the human-driver model in this zone);
- each step the loop asks ``controller.speed_command(plan, t_next)`` for the speed the CAV must
  have at the end of the step [m/s]; it crosses the merging zone at the plan's terminal speed.

`OptimalCoordination` is the study's controller: the merging-time recursion of
`cavcoord.control.schedule` and the energy-optimal trajectory of `cavcoord.control.trajectory`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from cavcoord.control.schedule import (
    Crossing,
    Reservation,
    Spacing,
    clear_of_reservations,
    clearing_time,
    delta,
    hdv_estimate,
    headway,
    leaves_slot,
    merging_time,
    quickest,
)
from cavcoord.control.trajectory import (
    DENSE_PROBES,
    DENSE_RESOLUTION_S,
    PROBES,
    Arc,
    InfeasibleError,
    Limits,
    Trajectory,
    chain_arcs,
    min_headway_slack,
    plan,
    segment,
)


@dataclass(frozen=True)
class ZoneSpec:
    """What a coordinator knows of its zone."""

    name: str
    kind: str  # 'merge', 'speed_reduction' or 'roundabout'
    merging_length_m: float  # S_z
    conflicts: frozenset[frozenset[str]] = frozenset()  # pairs of approaches that conflict
    joins_lane: bool = False  # conflicting approaches continue on one lane after the zone
    vehicle_length_m: float = 0.0  # l, for bumper-to-bumper gaps [m]
    priority: str | None = None  # the approach with the right of way (the main road, the ring)
    # the approach whose lane continues past the merging zone (the main road, the ring; the
    # other approach joins it): the rear-end gap of its CAVs to a conflicting CAV that crossed
    # ahead counts from where that one joins their lane
    through: str | None = None
    # the approach with the right of way by the rules (SUMO's junction gives it too: the main
    # road, the ring; None without conflicts); the layer's full-policy rules read it. In the
    # built-in layout it is also the ``through`` approach; a signal-free crossing will part them
    right_of_way: str | None = None

    def conflicting(self, a: str, b: str) -> bool:
        """Whether vehicles from approaches a and b conflict laterally in the merging zone."""
        return a != b and frozenset((a, b)) in self.conflicts


class Leader(NamedTuple):
    """A vehicle physically ahead whose announced motion a plan must respect, besides the
    queue: its trajectory in its own route coordinates and the offset that puts it into ours
    (its front in our coordinates = its position + ``offset_m``) [m]."""

    trajectory: Trajectory
    offset_m: float


@dataclass(frozen=True)
class ZoneEntry:
    """What a controller receives when a CAV enters a control zone (or plans again in it)."""

    vehicle_id: str
    zone: ZoneSpec
    approach: str
    t0: float  # entry time [s]
    p0: float  # entry position along the vehicle's route [m]
    v0: float  # entry speed [m/s]
    pz: float  # merging-zone entry position along the vehicle's route [m]
    limits: Limits  # u and v bounds in this control zone
    v_terminal_max: float | None  # speed cap at the merging zone (the SRZ limit) [m/s]
    gamma: float  # standstill distance of delta [m]
    phi: float  # time headway of delta [s]
    queue: tuple[Crossing, ...]  # vehicles ahead in the zone's FIFO queue, oldest first
    join_m: float = 0.0  # how far past pz the approach joins the lane it shares [m]
    # vehicles ahead that are not in the queue but whose announced motion the plan must respect
    leaders: tuple[Leader, ...] = ()
    # whether the rear-end checks also hold while the CAV crosses the merging zone at its
    # terminal speed (the 'full' policy), not only up to tm
    through_crossing: bool = False
    # vehicles of the priority approach still upstream of the control zone, whose arrival the
    # merging time must leave room for (the 'full' policy)
    reserved: tuple[Reservation, ...] = ()
    # how the CAV's trajectory continues past its merging time (what it announces and flies),
    # and up to where it is committed to that [m]: the rear-end checks hold that far
    exit_rule: Callable[[Trajectory], Trajectory] | None = None
    commit_end_m: float | None = None
    # the speed to cross the merging zone with at least, where the limits allow (the 'full'
    # policy, `ZoneCoordinator.crossing_speed_mps`) [m/s]
    v_terminal_min: float | None = None
    # whether a CAV that entered slower than v_terminal_min may speed up to cross at it, and
    # is scheduled from the earliest arrival that allows (`ZoneCoordinator.speed_up`)
    speed_up: bool = False
    # the earliest merging time the queue of the next zone on the route asks for (metering,
    # `coordination.meter_next_zone`): where the scheduler's time is earlier, the plan merges
    # at this time instead if one is feasible there (else at the scheduler's) [s]
    not_before: float | None = None
    # whether CAVs accelerate through the merging zone (`ZoneCoordinator.accelerate_through`):
    # headways are then the announced trajectories' clearing times
    accelerate_through: bool = False

    @property
    def predecessor(self) -> Crossing | None:
        """The vehicle just ahead in the queue (i - 1), if any."""
        return self.queue[-1] if self.queue else None

    @property
    def same_lane(self) -> tuple[Crossing, ...]:
        return tuple(c for c in self.queue if not self.zone.conflicting(c.approach, self.approach))

    @property
    def conflict_lane(self) -> tuple[Crossing, ...]:
        return tuple(c for c in self.queue if self.zone.conflicting(c.approach, self.approach))


@dataclass(frozen=True)
class Plan:
    """A CAV's plan in one zone: the merging time and the trajectory to it."""

    vehicle_id: str
    zone: str
    tm_requested: float  # what the scheduler asked for [s]
    trajectory: Trajectory
    case: str  # how it was solved: 'unconstrained', 'u_min', ..., 'delayed:...'

    @property
    def tm(self) -> float:
        return self.trajectory.tm

    @property
    def v_m(self) -> float:
        return self.trajectory.terminal_state()[1]

    def cost(self) -> float:
        return self.trajectory.cost()


@runtime_checkable
class Controller(Protocol):
    """The interface between the simulation loop and a CAV control strategy."""

    name: str

    def plan(self, entry: ZoneEntry) -> Plan | None:
        """The plan of a CAV entering a control zone, or None to leave it uncontrolled."""

    def speed_command(self, plan: Plan, t_next: float) -> float:
        """The speed the CAV must reach by ``t_next`` [m/s]."""


COMMIT_S = 1.0  # a CAV this close to its merging time keeps its place in the order [s]
RESERVATION_MARGIN_M = 1.0  # a reserved follower's gap kept beyond delta, for prediction errors
# the longest a CAV flies its announced trajectory past its merging time (a hold), and so the
# longest the rear-end checks of a commitment look ahead [s]
COMMIT_HORIZON_S = 30.0

Scheduler = Callable[[ZoneEntry], float]
Planner = Callable[[ZoneEntry, float], Trajectory]


def fifo_recursion(entry: ZoneEntry) -> float:
    """The study's merging time: the recursion of study.md 4.2 on the zone's FIFO queue."""
    predecessor = entry.predecessor
    conflicting = predecessor is not None and entry.zone.conflicting(
        predecessor.approach, entry.approach
    )
    own = None
    v_c = entry.v_terminal_min
    if entry.speed_up and v_c is not None and entry.v0 < v_c:
        own = entry.t0 + quickest(entry.pz - entry.p0, entry.v0, min(v_c, entry.limits.v_max),
                                  entry.limits.u_max)  # fmt: skip
    tm = merging_time(
        own=own,
        t0=entry.t0,
        v0=entry.v0,
        distance=entry.pz - entry.p0,
        v_min=entry.limits.v_min,
        v_max=entry.limits.v_max,
        predecessor=predecessor,
        conflicting=conflicting,
        merging_length=entry.zone.merging_length_m,
        gamma=entry.gamma,
        phi=entry.phi,
        vehicle_length=entry.zone.vehicle_length_m,
        joins_lane=entry.zone.joins_lane,
        exact=entry.accelerate_through,
    )
    if entry.reserved:
        tm = clear_of_reservations(
            tm, entry.t0, entry.v0, entry.pz - entry.p0, entry.reserved, _spacing(entry)
        )
    if entry.not_before is not None and entry.not_before > tm:
        return entry.not_before
    return tm


def _spacing(entry: ZoneEntry) -> Spacing:
    """The zone constants of an entry's headways."""
    zone = entry.zone
    return Spacing(
        zone.merging_length_m,
        entry.gamma,
        entry.phi,
        entry.limits.v_min,
        zone.vehicle_length_m,
        zone.joins_lane,
        entry.accelerate_through,
    )


def rear_end_safe(entry: ZoneEntry, candidate: Trajectory) -> bool:
    """Whether a candidate keeps the bumper gap to the planned CAVs ahead at delta or more.

    Gaps are compared in coordinates of the distance past the point where the zone's lanes
    join (`Crossing.join_m` past the merging-zone entry), so vehicles from different routes
    compare correctly, and in continuous time (`min_headway_slack`, exact
    for the piecewise-cubic positions). Against the same-lane CAV ahead the gap must hold
    throughout the control zone; where the approaches join one lane, the conflicting CAV
    that crossed last is the one ahead after the merge, so the gap to it must hold from its
    merging time (when it may reach the joined lane ahead of us) to ours: checked at t^m
    only, a CAV still decelerating to its t^m was briefly closer than delta behind it.
    If the entry gap g0 is already short of delta, the plan must not let the gap shrink
    where delta is above g0: gap(t) >= min(delta(v(t)), g0).
    """
    return RearEndCheck(entry)(candidate)


class RearEndCheck:
    """`rear_end_safe` for the candidates of one entry (the planner tries several merging
    times): the vehicles ahead are looked up once."""

    def __init__(self, entry: ZoneEntry) -> None:
        self.entry = entry
        self.spacing = _spacing(entry)
        self.ahead = next((c for c in reversed(entry.same_lane) if c.trajectory is not None), None)
        self.crossed = None
        if entry.zone.joins_lane:
            self.crossed = next(
                (c for c in reversed(entry.conflict_lane) if c.trajectory is not None), None
            )
        # full policy: every planned conflicting CAV ahead in the queue, not only the one just
        # ahead, keeps its slot (after re-plans and estimates the queue's order is not always
        # the order of the merging times)
        self.conflicting = ()
        if entry.through_crossing:
            self.conflicting = tuple(c for c in entry.conflict_lane if c.trajectory is not None)
        # the earliest merging time each of them leaves us (the same for every candidate)
        self.conflict_after = tuple(
            c.tm + self.spacing.conflict_headway(c, entry.v0) for c in self.conflicting
        )

    def end(self, candidate: Trajectory, own: Trajectory) -> float:
        """Until when the gaps must hold [s]: tm; with ``through_crossing`` the exit from the
        merging zone, or, where the CAV is committed further (``commit_end_m``), when its
        announced trajectory ``own`` reaches that point."""
        entry = self.entry
        if not entry.through_crossing:
            return candidate.tm
        v_m = candidate.terminal_state()[1]
        exit_time = candidate.tm + entry.zone.merging_length_m / max(v_m, 0.1)
        if entry.commit_end_m is None:
            return exit_time
        reached = own.time_at(entry.commit_end_m, candidate.tm, candidate.tm + COMMIT_HORIZON_S)
        return max(exit_time, reached)

    def __call__(self, candidate: Trajectory) -> bool:
        entry, t0 = self.entry, candidate.t0
        own = candidate if entry.exit_rule is None else entry.exit_rule(candidate)
        end = self.end(candidate, own)
        length = entry.zone.vehicle_length_m
        gamma, phi = entry.gamma, entry.phi
        if self.ahead is not None and not keeps_gap(
            own, self.ahead.trajectory, self._offset(self.ahead), length, gamma, phi, t0, end
        ):
            return False
        if self.crossed is not None:
            start = max(self.crossed.tm, candidate.t0)
            if entry.through_crossing:
                start = max(start, joined_lane_from(entry, candidate, self.crossed))
            slack = gap_slack(
                own, self.crossed.trajectory, self._offset(self.crossed), length,
                gamma, phi, start, end,
            )  # fmt: skip
            if slack < -1e-6:
                return False
        for after in self.conflict_after:
            if candidate.tm < after - 1e-6:
                return False
        if entry.reserved:
            tm, v_m = candidate.tm, candidate.terminal_state()[1]
            for reservation in entry.reserved:
                if not leaves_slot(tm, v_m, reservation, self.spacing):
                    return False
                if reservation.trajectory is not None and tm < reservation.early:
                    # it will follow us on the shared lane: its gap to us from where it joins
                    follower = reservation.trajectory
                    offset = (reservation.pz + reservation.join_m) - (entry.pz + entry.join_m)
                    start = reservation.arrival + reservation.join_m / max(reservation.v, 0.1)
                    slack = gap_slack(
                        follower, own, offset, length, gamma, phi, start,
                        max(start, reservation.commit_end),
                    )  # fmt: skip
                    if slack < RESERVATION_MARGIN_M:
                        return False
        return all(
            keeps_gap(own, lead.trajectory, lead.offset_m, length, gamma, phi, t0, end)
            for lead in entry.leaders
        )

    def leaders(self) -> list[tuple[Trajectory, float]]:
        """The planned vehicles physically ahead, each with the offset that puts it into the
        entering CAV's coordinates: the same-lane CAV ahead and the entry's leaders."""
        found = [(c.trajectory, self._offset(c)) for c in (self.ahead,) if c is not None]
        return found + [(lead.trajectory, lead.offset_m) for lead in self.entry.leaders]

    def head_keeps(self, head: Trajectory, braking: bool) -> bool:
        """Whether the stretch a CAV drives before it can hear its plan keeps its gap to the
        planned vehicles ahead (`ZoneCoordinator._plan`): to `leaders`, and to the
        conflicting CAV that crossed last from its merging time (the planner's check takes
        that one from where the lanes join, later: this is stricter); as any plan must
        (`keeps_gap`), or braking, gamma at least (as a recovery, `recovery`)."""
        entry = self.entry
        ahead = [(trajectory, offset, head.t0) for trajectory, offset in self.leaders()]
        if self.crossed is not None and self.crossed.tm < head.tm:  # ahead on the joined lane
            crossed = self.crossed
            ahead.append((crossed.trajectory, self._offset(crossed), max(crossed.tm, head.t0)))
        length, gamma, phi = entry.zone.vehicle_length_m, entry.gamma, entry.phi
        for trajectory, offset, start in ahead:
            if braking:
                slack = gap_slack(head, trajectory, offset, length, gamma, 0.0, start, head.tm)
                if slack < -1e-6:
                    return False
            elif not keeps_gap(head, trajectory, offset, length, gamma, phi, start, head.tm):
                return False
        return True

    def _offset(self, other: Crossing) -> float:
        """What puts ``other``'s positions into the entering CAV's coordinates [m]: positions
        compare past the point where the two lanes join (the same for vehicles of one
        approach; at the roundabout the circulating lane reaches it 1.9 m later)."""
        return (self.entry.pz + self.entry.join_m) - (other.pz + other.join_m)


def joined_lane_from(entry: ZoneEntry, candidate: Trajectory, crossed: Crossing) -> float:
    """When the gap to the conflicting CAV that crossed just ahead becomes a same-lane gap (full
    policy) [s]. On the joining approach (the ramp, the roundabout's entry), once we reach the
    point where the lanes join; on the approach whose lane continues (``ZoneSpec.through``: the
    main road, the ring), once it reaches that point: from then on we are behind it on our
    own lane, even before our merging zone. (Until 2026-12-21 both counted from our own
    arrival there, and a main-road CAV was seen 10 cm short of delta behind a ramp CAV that
    had joined its lane just before it. Counting from the other's arrival on the joining
    approach too would hold a ramp CAV behind a faster main-road one to up to 6.6 m more
    than the recursion's headway, while it is still on its own lane: measured at 100 %, the
    high volume, seed 1, the first 30 min, 39 of 632 accepted merge plans.)"""
    if entry.accelerate_through:  # (crossings are not at constant speed then)
        if entry.approach == entry.zone.through:
            return crossed.tm + clearing_time(crossed, crossed.join_m)
        own = candidate if entry.exit_rule is None else entry.exit_rule(candidate)
        mine = Crossing("", "cav", entry.approach, candidate.tm, 0.0, own, entry.pz)
        return candidate.tm + clearing_time(mine, entry.join_m)
    if entry.approach == entry.zone.through:
        return join_time(crossed.tm, crossed.join_m, crossed.v_m)
    return join_time(candidate.tm, entry.join_m, candidate.terminal_state()[1])


def join_time(tm: float, join_m: float, v_m: float) -> float:
    """When a CAV merging at tm with speed v_m reaches the point ``join_m`` past its
    merging-zone entry where the lanes join [s]."""
    return tm + join_m / max(v_m, 0.1)


def gap_slack(
    follower: Trajectory,
    leader: Trajectory,
    offset: float,
    length: float,
    standstill: float,
    phi: float,
    start: float,
    end: float,
) -> float:
    """The least of gap(t) - (standstill + phi v_f(t)) over [start, end], exactly, with gap the
    bumper gap from the follower to the leader placed at its position + ``offset`` [m]."""
    return min_headway_slack(follower, leader, start, end, length + standstill - offset, phi)


def keeps_gap(
    candidate: Trajectory,
    leader: Trajectory,
    offset: float,
    length: float,
    gamma: float,
    phi: float,
    start: float,
    end: float,
    tolerance: float = 1e-6,
) -> bool:
    """gap(t) >= min(delta(v(t)), g0) on [start, end], g0 the gap at ``start`` (delta alone
    when g0 >= delta there): exact, on the pieces between the times where delta(v(t)) = g0.

    A CAV that enters (or plans again) closer than delta to the vehicle ahead may not let the
    gap shrink while delta is above it; where it has slowed so that delta is below g0, delta
    is the bound. ``tolerance`` is the slack allowed for round-off [m].
    """
    g0 = gap_slack(candidate, leader, offset, length, 0.0, 0.0, start, start)
    if g0 >= delta(candidate.speed_at(start), gamma, phi):
        return gap_slack(candidate, leader, offset, length, gamma, phi, start, end) >= -tolerance
    v_at_g0 = (g0 - gamma) / phi  # phi > 0 (scenario): delta = g0 there
    cuts = [start, *candidate.times_at_speed(v_at_g0, start, end), end]
    for a, b in zip(cuts, cuts[1:], strict=False):
        below = delta(candidate.speed_at(0.5 * (a + b)), gamma, phi) <= g0
        standstill, headway_s = (gamma, phi) if below else (g0, 0.0)
        slack = gap_slack(candidate, leader, offset, length, standstill, headway_s, a, b)
        if slack < -tolerance:
            return False
    return True


def energy_optimal(entry: ZoneEntry, tm: float) -> Trajectory:
    """The energy-optimal trajectory to tm, or the earliest feasible later merging time that
    also keeps the rear-end constraint to the planned CAV ahead.

    With the full policy (``entry.through_crossing``) a CAV that enters closer than delta to
    the vehicle ahead first recovers its gap as fast as its limits allow (`recovery`), and the
    energy-optimal trajectory starts from there.
    """
    check = RearEndCheck(entry)
    if entry.through_crossing:
        found = recovery(entry, check)
        if found is not None:
            arcs, t1, p1, v1 = found
            later = replace(entry, t0=t1, p0=p1, v0=v1)
            earliest = t1 + (entry.pz - p1) / entry.limits.v_max
            rest = plan(
                t1, p1, v1, max(tm, earliest), entry.pz, entry.limits, entry.v_terminal_max,
                accept=RearEndCheck(later), probes=DENSE_PROBES,
                v_terminal_min=entry.v_terminal_min, resolution_s=DENSE_RESOLUTION_S,
                speed_up=entry.speed_up,
            )  # fmt: skip
            return Trajectory(arcs + rest.arcs, f"recovery:{rest.case}", recovery_end=t1)
    return plan(
        entry.t0,
        entry.p0,
        entry.v0,
        tm,
        entry.pz,
        entry.limits,
        entry.v_terminal_max,
        accept=check,
        probes=DENSE_PROBES if entry.through_crossing else PROBES,
        v_terminal_min=entry.v_terminal_min,
        resolution_s=DENSE_RESOLUTION_S if entry.through_crossing else 1e-3,
        speed_up=entry.speed_up,
    )


RECOVERY_STEP_S = 0.1  # time resolution of the recovery's end [s]


def recovery(
    entry: ZoneEntry, check: RearEndCheck
) -> tuple[tuple[Arc, ...], float, float, float] | None:
    """The recovery of a short entry gap: braking at u_min (then holding v_min) from the entry
    until the gap to every vehicle ahead (the same-lane CAV ahead and ``entry.leaders``) is at
    least delta again, as soon as the limits allow. Returns its arcs and its end (t1, p1, v1),
    or None if the entry gap is not short.

    Raises `InfeasibleError` if the recovery would bring the gap below gamma, or would not end
    before the merging zone: such a CAV is left to car following.
    """
    leaders = check.leaders()
    t0, p0, v0 = entry.t0, entry.p0, entry.v0
    length, gamma, phi = entry.zone.vehicle_length_m, entry.gamma, entry.phi
    gaps = [float(t.position_at(t0)) + off - length - p0 for t, off in leaders]
    if all(g >= delta(v0, gamma, phi) for g in gaps):
        return None
    b, v_min = -entry.limits.u_min, entry.limits.v_min
    braking = max(v0 - v_min, 0.0) / b
    reach = p0 + v0 * braking - 0.5 * b * braking**2
    horizon = braking + max(entry.pz - reach, 0.0) / max(v_min, 0.1)
    tau = np.arange(0.0, horizon + RECOVERY_STEP_S, RECOVERY_STEP_S)
    braked = np.minimum(tau, braking)
    v = v0 - b * braked
    p = p0 + v0 * braked - 0.5 * b * braked**2 + v_min * (tau - braked)
    inside = p < entry.pz
    ok = np.ones(len(tau), dtype=bool)
    least = np.inf
    for trajectory, offset in leaders:
        gap = trajectory.state(t0 + tau)[0] + offset - length - p
        ok &= gap >= delta(v, gamma, phi)
        least = np.minimum(least, gap)
    ok &= inside
    if not ok.any():
        raise InfeasibleError("the short entry gap cannot be recovered before the merging zone")
    first = int(np.argmax(ok))
    if np.min(least[: first + 1]) < gamma:
        raise InfeasibleError("recovering the short entry gap would come closer than gamma")
    t1 = t0 + float(tau[first])
    pieces = [(min(float(tau[first]), braking), -b, 0.0), (float(tau[first]) - braking, 0.0, 0.0)]
    arcs = chain_arcs(t0, p0, v0, pieces)
    _, v1, _ = arcs[-1].end_state()
    return arcs, t1, float(p[first]), float(v1)


@dataclass
class OptimalCoordination:
    """The study's controller: FIFO recursion for t^m, energy-optimal trajectory to it."""

    scheduler: Scheduler = fifo_recursion
    planner: Planner = energy_optimal
    name: str = "optimal_fifo"

    def plan(self, entry: ZoneEntry) -> Plan | None:
        tm = self.scheduler(entry)
        try:
            trajectory = self.planner(entry, tm)
        except InfeasibleError:
            return None
        return Plan(entry.vehicle_id, entry.zone.name, tm, trajectory, trajectory.case)

    def speed_command(self, plan: Plan, t_next: float) -> float:
        return plan.trajectory.speed_at(t_next)


Announce = Callable[[Trajectory], Trajectory]
"""How a CAV's trajectory continues past its merging time, as announced to those behind."""


class Admission(NamedTuple):
    """What `ZoneCoordinator.enter` decided for an entering vehicle."""

    crossing: Crossing
    plan: Plan | None
    replans: dict[str, Plan]
    requested_tm: float  # the merging time the scheduler asked for [s]; NaN for HDVs


def _braking(entry: ZoneEntry, lead: float) -> tuple[Arc, ...]:
    """``lead`` seconds of braking at u_min from an entry's state, down to v_min at most."""
    limits = entry.limits
    to_floor = max(entry.v0 - limits.v_min, 0.0) / -limits.u_min
    braking = min(lead, to_floor)
    return chain_arcs(
        entry.t0, entry.p0, entry.v0, [(braking, limits.u_min, 0.0), (lead - braking, 0.0, 0.0)]
    )


@dataclass
class ZoneCoordinator:
    """The roadside unit of one zone: its FIFO queue and the plans it hands out."""

    spec: ZoneSpec
    controller: Controller
    gamma: float
    phi: float
    queue: list[Crossing] = field(default_factory=list)
    last: Crossing | None = None  # the most recent vehicle to enter (i - 1 for the next one)
    # rear-end checks hold through the crossing of the merging zone too (the 'full' policy)
    through_crossing: bool = False
    # the vehicles of the priority approach still upstream that a CAV of the given approach
    # must leave room for at the given time (`ZoneEntry.reserved`; the 'full' policy)
    reservations: Callable[[str, float], tuple[Reservation, ...]] | None = None
    # per approach, the speed its CAVs cross the merging zone with at least where the limits
    # allow (the 'full' policy; absent: free terminal speed) [m/s]
    crossing_speed_mps: dict[str, float] = field(default_factory=dict)
    # CAVs that entered slower than the crossing speed may speed up to it (`ZoneEntry.speed_up`)
    speed_up: bool = False
    # CAVs accelerate through the merging zone (`ZoneEntry.accelerate_through`)
    accelerate_through: bool = False
    # the longest a CAV may wait for the coordinator's answer (imperfect communication: the
    # channel's declared bound): every plan starts with this long of what the CAV does until
    # then, and is solved from where that leaves it (`_plan`) [s]
    answer_s: float = 0.0
    # per CAV in the zone: how its trajectory continues past its merging time in what it
    # announces (the queue's crossings carry that); absent: it cruises at v_m
    _exits: dict[str, Announce] = field(default_factory=dict)
    # planned CAVs that may still be re-planned: their plan and the entry it was made from
    _records: dict[str, tuple[Plan, ZoneEntry]] = field(default_factory=dict)
    # every CAV in the zone: the entry it was admitted with (for planning again)
    _templates: dict[str, ZoneEntry] = field(default_factory=dict)

    def enter(
        self,
        vehicle_id: str,
        kind: str,
        approach: str,
        t0: float,
        p0: float,
        v0: float,
        pz: float,
        limits: Limits,
        v_terminal_max: float | None = None,
        join_m: float = 0.0,
        announce: Announce | None = None,
        skip: frozenset[str] = frozenset(),
        commit_end_m: float | None = None,
        not_before: float | None = None,
        before: Trajectory | None = None,
    ) -> Admission:
        """Register a vehicle entering the control zone; a CAV gets its plan (once).

        Returns the vehicle's crossing, its plan (None for HDVs and for CAVs without a
        feasible plan), the plans of CAVs that were re-planned because of it, and the merging
        time the scheduler asked for (NaN for HDVs). ``announce`` continues a plan past its
        merging time in what the queue holds of it (the CAVs behind plan against that), and
        it is committed to that up to ``commit_end_m`` (its checks hold that far);
        ``skip`` are queued vehicles the plan need not wait for (uncoordinated ones that give
        way to it by the rules). Every plan leaves room for the `reservations` of its time.
        ``not_before`` is the earliest merging time the next zone's queue asks for
        (`ZoneEntry.not_before`); where no plan is feasible at it, the plan ignores it.
        ``before`` is what the CAV flies until it can have heard its plan, where it is not
        holding its speed (`_plan`; with an answer time only).

        With the full policy (``through_crossing``) a CAV of the zone's priority approach
        first tries to go before the queued CAVs of the other approach that it can merge
        ahead of (the order by earliest arrival: on the main road at 40 m/s it can lose less
        than a second within 150 m, the ramp's CAVs can wait); those are re-planned.

        If a CAV cannot wait as long as the FIFO order asks (its requested merging time is
        later than any it can reach without breaking a limit, as for a 40 m/s main-road
        vehicle behind a slower ramp vehicle that entered first), it is placed before the
        queued CAVs it cannot wait for, provided they have not yet reached their merging
        zone; those are re-planned from their current planned state, in order. With the
        legacy policy this is the only event that changes a plan after entry.
        """
        replans: dict[str, Plan] = {}
        plan_ = None
        requested = float("nan")
        if announce is not None:
            self._exits[vehicle_id] = announce
        resequenced: tuple[int, list[Crossing], list[Crossing]] | None = None
        if kind == "cav":
            queue = [c for c in self.queue if c.vehicle_id not in skip] if skip else self.queue
            last = self.last if self.last is not None and self.last.vehicle_id not in skip else None
            ahead = tuple(queue) if queue else ((last,) if last else ())
            entry = self._entry(
                vehicle_id, approach, t0, p0, v0, pz, limits, v_terminal_max, ahead, join_m
            )
            if self.through_crossing:
                entry = replace(entry, exit_rule=announce, commit_end_m=commit_end_m)
            metered = entry
            if not_before is not None:
                metered = replace(entry, not_before=not_before)
            early = self.through_crossing and approach == self.spec.priority
            if early:
                plan_, replans, resequenced = self._insert_earlier(entry, before)
            if plan_ is None and metered is not entry:
                plan_ = self._plan(metered, before)
                if plan_ is not None:
                    entry = metered  # (re-plans start from it: they keep the bound)
                    if plan_.tm_requested == not_before:  # the bound, not the FIFO time
                        plan_ = replace(plan_, case=f"metered:{plan_.case}")
            if plan_ is None:
                plan_ = self._plan(entry, before)
            if plan_ is not None and resequenced is None:
                requested = plan_.tm_requested
            else:
                requested = self._requested(entry)  # what was asked, for the record
                if plan_ is None and not early:
                    plan_, replans, resequenced = self._insert_earlier(entry, before)
                if plan_ is not None:
                    plan_ = replace(plan_, case=f"resequenced:{plan_.case}")
        if kind == "cav":
            # what a later re-plan starts from (reservations are taken afresh then)
            self._templates[vehicle_id] = replace(entry, queue=(), reserved=())
        if plan_ is not None:
            crossing = self._crossing(plan_, approach, pz, join_m)
            self._records[vehicle_id] = (plan_, self._templates[vehicle_id])
        else:
            # HDVs, and CAVs left to car following, are estimated from their entry state.
            crossing = hdv_estimate(
                vehicle_id, approach, t0, v0, pz - p0, limits.v_min, kind=kind, pz=pz
            )
        if resequenced is None:
            self.queue.append(crossing)
        else:
            position, before, after = resequenced
            self.queue = self.queue[:position] + before + [crossing] + after
            for vid, new in replans.items():
                self._records[vid] = (new, self._records[vid][1])
        self.last = self.queue[-1]
        return Admission(crossing, plan_, replans, requested)

    def _plan(self, entry: ZoneEntry, before: Trajectory | None = None) -> Plan | None:
        """The controller's plan for an entry. With an answer time (`answer_s`) the CAV hears
        its plan only up to that long after it asked: until then it goes on as it did, on
        ``before`` (the trajectory it is committed to), or without one holding its speed; where
        that would close in on the planned vehicle ahead (the gap below min(delta, the entry
        gap), `keeps_gap`), or would leave it no feasible plan, it brakes at u_min (down to
        v_min) instead, keeping gamma at least, as a recovery does. The plan is solved from
        where that stretch leaves it (the planner checks the rest) and begins with it. None
        also where what it does until then (holding or flying its committed trajectory, the
        first choice, else braking) would bring it to its merging zone before its answer can
        arrive.

        The CAV chooses between the two on board, from its own state and the announced plans
        of the vehicles ahead, which it hears from the coordinator's broadcasts up to the same
        bound late; the choice is made here on the plans as they are at its request (an
        idealisation: they differ only where a vehicle ahead entered or was re-planned within
        the last bound). Where it brakes it leaves what it may have announced, as a new plan
        that brakes at once does without delays: the CAVs behind see that (`_verdict`)."""
        lead = self.answer_s
        if lead <= 0.0:
            return self.controller.plan(entry)
        check = RearEndCheck(entry)  # (the vehicles ahead, looked up once)
        flown = segment(before, entry.t0, entry.p0, entry.v0, entry.t0 + lead)
        closing = not check.head_keeps(Trajectory(flown, "head"), False)
        heads = [] if closing else [flown]
        heads.append(_braking(entry, lead))
        for head in heads:
            braking = head is not flown
            if braking and not check.head_keeps(Trajectory(head, "head"), True):
                return None
            p, v, _ = head[-1].end_state()
            if p >= entry.pz:
                return None  # it would reach its merging zone before it hears its plan
            later = self.controller.plan(replace(entry, t0=entry.t0 + lead, p0=p, v0=v))
            if later is None:
                continue
            solved = later.trajectory
            recovered = solved.recovery_end
            if recovered is None and closing:  # (its braking recovered the gap)
                recovered = solved.t0
            trajectory = Trajectory(head + solved.arcs, solved.case, recovered)
            return replace(later, trajectory=trajectory)
        return None

    def _requested(self, entry: ZoneEntry) -> float:
        """The merging time the scheduler asks for in the FIFO order, for the record (NaN for
        a controller without a scheduler)."""
        scheduler = getattr(self.controller, "scheduler", None)
        return scheduler(entry) if scheduler is not None else float("nan")

    def announced(self, plan_: Plan) -> Trajectory:
        """The trajectory a planned CAV announces: its plan, continued past its merging time
        as given on its entry (``announce``)."""
        extend = self._exits.get(plan_.vehicle_id)
        return plan_.trajectory if extend is None else extend(plan_.trajectory)

    def _crossing(self, plan_: Plan, approach: str, pz: float, join_m: float) -> Crossing:
        """A planned CAV's place in the queue, with the trajectory it announces."""
        trajectory = self.announced(plan_)
        return Crossing(
            plan_.vehicle_id, "cav", approach, plan_.tm, plan_.v_m, trajectory, pz, join_m
        )

    def _reserved(
        self, approach: str, t: float, vehicle_id: str | None = None
    ) -> tuple[Reservation, ...]:
        """The reservations a plan of ``approach`` made at t must respect; for a CAV being
        re-planned (``vehicle_id``) not those its present plan already leaves no room (they
        appeared after it was made, and it cannot wait so long: the reserved vehicle slows
        down on its approach instead)."""
        if self.reservations is None:
            return ()
        found = self.reservations(approach, t)
        if vehicle_id is None:
            return found
        return tuple(r for r in found if not self.conflicts_with(vehicle_id, r))

    def _entry(self, vehicle_id, approach, t0, p0, v0, pz, limits, v_terminal_max, ahead, join_m):
        return ZoneEntry(
            vehicle_id,
            self.spec,
            approach,
            t0,
            p0,
            v0,
            pz,
            limits,
            v_terminal_max,
            self.gamma,
            self.phi,
            tuple(ahead),
            join_m,
            through_crossing=self.through_crossing,
            reserved=self._reserved(approach, t0),
            v_terminal_min=self.crossing_speed_mps.get(approach),
            speed_up=self.speed_up,
            accelerate_through=self.accelerate_through,
        )

    def _insert_earlier(self, entry: ZoneEntry, flown: Trajectory | None = None):
        """The plan of a CAV placed before the queued CAVs it cannot wait for, the re-plans of
        those, and where the queue changes (position, the re-planned crossings that now go
        before it, those that go after it).

        HDVs, switched and committed CAVs keep their place. With the full policy
        (``through_crossing``) the CAVs of the entrant's own lane in the moved part of the
        queue move up with it, since they are physically ahead of it: they are re-planned
        first, in their order. Otherwise a vehicle on its own lane ends the search.
        """
        for k in range(len(self.queue) - 1, -1, -1):
            displaced = self.queue[k:]
            if any(
                c.vehicle_id not in self._records or c.tm <= entry.t0 + COMMIT_S for c in displaced
            ):
                break
            same = [c for c in displaced if not self.spec.conflicting(c.approach, entry.approach)]
            if same and not self.through_crossing:
                break
            if len(same) == len(displaced):
                continue  # nothing to go before yet
            others = [c for c in displaced if self.spec.conflicting(c.approach, entry.approach)]
            order = list(self.queue[:k])
            replans: dict[str, Plan] = {}
            if not self._replan_in_order(same, order, replans, entry.t0):
                continue
            own = self._plan(replace(entry, queue=tuple(order)), flown)
            if own is None:
                continue
            before = order[k:]
            order.append(self._crossing(own, entry.approach, entry.pz, entry.join_m))
            if self._replan_in_order(others, order, replans, entry.t0):
                return own, replans, (k, before, order[k + len(before) + 1 :])
        return None, {}, None

    def _replan_in_order(
        self, crossings: list[Crossing], order: list[Crossing], replans: dict[str, Plan], t: float
    ) -> bool:
        """Re-plan queued CAVs one after another behind ``order`` (which grows), each from
        where its plan has it at time t; False as soon as one has no feasible plan."""
        for c in crossings:
            old, template = self._records[c.vehicle_id]
            p, v, _ = old.trajectory.state(t)
            new = self._plan(
                replace(
                    template,
                    t0=t,
                    p0=float(p),
                    v0=float(v),
                    queue=tuple(order),
                    reserved=self._reserved(c.approach, t, c.vehicle_id),
                ),  # fmt: skip
                before=old.trajectory,  # (it flies that until it hears the new one)
            )
            if new is None:
                return False
            replans[c.vehicle_id] = new
            order.append(self._crossing(new, c.approach, c.pz, c.join_m))
        return True

    def release(self, vehicle_id: str, t: float, p: float, v: float, v_min: float) -> None:
        """A CAV stopped following its plan (it switched or yields).

        It can no longer be re-planned, and its abandoned plan must not schedule the vehicles
        behind it: its place in the queue now holds an estimate from its measured state, as
        for an HDV (t + remaining distance / speed), without a trajectory.
        """
        self._records.pop(vehicle_id, None)
        for i, c in enumerate(self.queue):
            if c.vehicle_id == vehicle_id:
                self.queue[i] = (
                    # in the merging zone already: it entered it at its planned time
                    replace(c, trajectory=None)
                    if p >= c.pz
                    else hdv_estimate(
                        vehicle_id, c.approach, t, v, c.pz - p, v_min, kind="cav", pz=c.pz
                    )
                )
                if self.last is not None and self.last.vehicle_id == vehicle_id:
                    self.last = self.queue[i]
                break

    def replan(
        self,
        vehicle_id: str,
        t: float,
        p: float,
        v: float,
        leaders: tuple[Leader, ...] = (),
        accept: Callable[[Plan], bool] | None = None,
        before: Trajectory | None = None,
    ) -> tuple[Plan | None, int]:
        """Plan again for a queued CAV from its state now (t, p, v) [s, m, m/s]; ``before`` is
        the plan it flies until it can hear the new one (`_plan`; None: it holds its speed):
        from p, at that plan's speeds, which are its speed commands.

        The plan goes after the queue ahead of the CAV and must leave every planned CAV
        behind it its merging time (the recursion's headway after the new one); ``leaders``
        are vehicles ahead outside the queue whose announced motion it must respect. If it
        does not fit before the planned conflicting CAV behind it, the CAV is moved behind
        the conflicting CAVs that follow it, one at a time, up to its first same-lane
        successor (which is physically behind it). ``accept`` may refuse a plan (the layer's
        check for uncoordinated foes). Returns the plan (None if none fits; the queue is then
        unchanged) and how many places it moved back.
        """
        template = self._templates.get(vehicle_id)
        index = next((i for i, c in enumerate(self.queue) if c.vehicle_id == vehicle_id), None)
        if template is None or index is None:
            return None, 0
        own = self.queue[index]
        others = self.queue[:index] + self.queue[index + 1 :]
        reserved = self._reserved(own.approach, t, vehicle_id)
        last_place = len(others)
        for j in range(index, len(others)):
            if not self.spec.conflicting(others[j].approach, own.approach):
                last_place = j  # the first same-lane successor: it stays behind us
                break
        for place in range(index, last_place + 1):
            ahead, behind = others[:place], others[place:]
            entry = replace(
                template, t0=t, p0=p, v0=v, queue=tuple(ahead), leaders=leaders, reserved=reserved
            )
            new = self._plan(entry, before)
            if new is None:
                continue
            crossing = self._crossing(new, own.approach, own.pz, own.join_m)
            if self._leaves_room(crossing, behind, template) and (accept is None or accept(new)):
                self.queue = [*ahead, crossing, *behind]
                self._records[vehicle_id] = (new, template)
                if self.last is not None and self.last.vehicle_id == vehicle_id:
                    self.last = crossing
                return new, place - index
        return None, 0

    def conflicts_with(self, vehicle_id: str, reservation: Reservation) -> bool:
        """Whether a planned CAV's plan leaves a reserved vehicle no room."""
        record = self._records.get(vehicle_id)
        if record is None:
            return False
        plan_, template = record
        return not RearEndCheck(replace(template, queue=(), leaders=(), reserved=(reservation,)))(
            plan_.trajectory
        )

    def _leaves_room(self, crossing: Crossing, behind: list[Crossing], template) -> bool:
        """Whether every planned CAV behind a new crossing still merges at least the
        recursion's headway after it."""
        for c in behind:
            if c.trajectory is None:
                continue  # no plan to keep: the layer's yield check looks after those
            conflicting = self.spec.conflicting(c.approach, crossing.approach)
            h = headway(crossing, conflicting, c.v_m, *_spacing(template))
            if c.tm < crossing.tm + h - 1e-6:
                return False
        return True

    def leave(self, vehicle_id: str) -> None:
        """Remove a vehicle that has left the merging zone (or the network)."""
        self.queue = [c for c in self.queue if c.vehicle_id != vehicle_id]
        self._records.pop(vehicle_id, None)
        self._templates.pop(vehicle_id, None)
        self._exits.pop(vehicle_id, None)
