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

from cavcoord.control.schedule import Crossing, delta, hdv_estimate, merging_time
from cavcoord.control.trajectory import (
    InfeasibleError,
    Limits,
    Trajectory,
    min_headway_slack,
    plan,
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

    def conflicting(self, a: str, b: str) -> bool:
        """Whether vehicles from approaches a and b conflict laterally in the merging zone."""
        return a != b and frozenset((a, b)) in self.conflicts


@dataclass(frozen=True)
class ZoneEntry:
    """What a controller receives when a CAV enters a control zone."""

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

Scheduler = Callable[[ZoneEntry], float]
Planner = Callable[[ZoneEntry, float], Trajectory]


def fifo_recursion(entry: ZoneEntry) -> float:
    """The study's merging time: the recursion of study.md 4.2 on the zone's FIFO queue."""
    predecessor = entry.predecessor
    conflicting = predecessor is not None and entry.zone.conflicting(
        predecessor.approach, entry.approach
    )
    return merging_time(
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
        self.ahead = next((c for c in reversed(entry.same_lane) if c.trajectory is not None), None)
        self.crossed = None
        if entry.zone.joins_lane:
            self.crossed = next(
                (c for c in reversed(entry.conflict_lane) if c.trajectory is not None), None
            )

    def __call__(self, candidate: Trajectory) -> bool:
        if self.ahead is not None and not self._keeps_gap_to_ahead(candidate):
            return False
        if self.crossed is not None:
            start = max(self.crossed.tm, candidate.t0)
            if self._slack(self.crossed, candidate, start, candidate.tm) < -1e-6:
                return False
        return True

    def _keeps_gap_to_ahead(self, candidate: Trajectory) -> bool:
        """gap(t) >= min(delta(v(t)), g0) on [t0, tm], g0 the gap at entry (delta alone when
        g0 >= delta(v0)): exact, on the pieces between the times where delta(v(t)) = g0."""
        entry, t0, tm = self.entry, candidate.t0, candidate.tm
        g0 = self._slack(self.ahead, candidate, t0, t0, required=0.0)
        if g0 >= delta(candidate.arcs[0].v0, entry.gamma, entry.phi):
            return self._slack(self.ahead, candidate, t0, tm) >= -1e-6
        v_at_g0 = (g0 - entry.gamma) / entry.phi  # phi > 0 (scenario): delta = g0 there
        cuts = [t0, *candidate.times_at_speed(v_at_g0, t0, tm), tm]
        for a, b in zip(cuts, cuts[1:], strict=False):
            below = delta(candidate.speed_at(0.5 * (a + b)), entry.gamma, entry.phi) <= g0
            if self._slack(self.ahead, candidate, a, b, None if below else g0) < -1e-6:
                return False
        return True

    def _slack(
        self,
        other: Crossing,
        candidate: Trajectory,
        start: float,
        end: float,
        required: float | None = None,
    ) -> float:
        """The least bumper gap from the candidate to ``other`` minus what is required (delta
        at the candidate's speed, or the constant ``required``) over [start, end] [m]."""
        entry = self.entry
        # positions compared past the point where the two lanes join (the same for vehicles
        # of one approach; at the roundabout the circulating lane reaches it 1.9 m later)
        ahead_of_us = (other.pz + other.join_m) - (entry.pz + entry.join_m)
        standstill, phi = (entry.gamma, entry.phi) if required is None else (required, 0.0)
        distance = ahead_of_us + entry.zone.vehicle_length_m + standstill
        return min_headway_slack(candidate, other.trajectory, start, end, distance, phi)


def energy_optimal(entry: ZoneEntry, tm: float) -> Trajectory:
    """The energy-optimal trajectory to tm, or the earliest feasible later merging time that
    also keeps the rear-end constraint to the planned CAV ahead."""
    return plan(
        entry.t0,
        entry.p0,
        entry.v0,
        tm,
        entry.pz,
        entry.limits,
        entry.v_terminal_max,
        accept=RearEndCheck(entry),
    )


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


def _crossing(plan_: Plan, approach: str, pz: float, join_m: float) -> Crossing:
    """A planned CAV's place in a queue."""
    return Crossing(
        plan_.vehicle_id, "cav", approach, plan_.tm, plan_.v_m, plan_.trajectory, pz, join_m
    )


class Admission(NamedTuple):
    """What `ZoneCoordinator.enter` decided for an entering vehicle."""

    crossing: Crossing
    plan: Plan | None
    replans: dict[str, Plan]
    requested_tm: float  # the merging time the scheduler asked for [s]; NaN for HDVs


@dataclass
class ZoneCoordinator:
    """The roadside unit of one zone: its FIFO queue and the plans it hands out."""

    spec: ZoneSpec
    controller: Controller
    gamma: float
    phi: float
    queue: list[Crossing] = field(default_factory=list)
    last: Crossing | None = None  # the most recent vehicle to enter (i - 1 for the next one)
    # planned CAVs that may still be re-planned: their plan and the entry it was made from
    _records: dict[str, tuple[Plan, ZoneEntry]] = field(default_factory=dict)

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
    ) -> Admission:
        """Register a vehicle entering the control zone; a CAV gets its plan (once).

        Returns the vehicle's crossing, its plan (None for HDVs and for CAVs without a
        feasible plan), the plans of CAVs that were re-planned because of it, and the merging
        time the scheduler asked for (NaN for HDVs).

        If a CAV cannot wait as long as the FIFO order asks (its requested merging time is
        later than any it can reach without breaking a limit, as for a 40 m/s main-road
        vehicle behind a slower ramp vehicle that entered first), it is placed before the
        queued CAVs it cannot wait for, provided they have not yet reached their merging
        zone; those are re-planned from their current planned state, in order. This is the
        only event that changes a plan after entry.
        """
        replans: dict[str, Plan] = {}
        plan_ = None
        requested = float("nan")
        resequenced: tuple[int, list[Crossing]] | None = None
        if kind == "cav":
            ahead = tuple(self.queue) if self.queue else ((self.last,) if self.last else ())
            entry = self._entry(
                vehicle_id, approach, t0, p0, v0, pz, limits, v_terminal_max, ahead, join_m
            )
            plan_ = self.controller.plan(entry)
            if plan_ is not None:
                requested = plan_.tm_requested
            else:
                # what was asked, for the record; a controller without a scheduler has none
                scheduler = getattr(self.controller, "scheduler", None)
                requested = scheduler(entry) if scheduler is not None else float("nan")
                plan_, replans, resequenced = self._insert_earlier(entry)
                if plan_ is not None:
                    plan_ = replace(plan_, case=f"resequenced:{plan_.case}")
        if plan_ is not None:
            crossing = _crossing(plan_, approach, pz, join_m)
            self._records[vehicle_id] = (plan_, replace(entry, queue=()))
        else:
            # HDVs, and CAVs left to car following, are estimated from their entry state.
            crossing = hdv_estimate(
                vehicle_id, approach, t0, v0, pz - p0, limits.v_min, kind=kind, pz=pz
            )
        if resequenced is None:
            self.queue.append(crossing)
        else:
            position, displaced = resequenced
            self.queue = self.queue[:position] + [crossing] + displaced
            for vid, new in replans.items():
                self._records[vid] = (new, self._records[vid][1])
        self.last = self.queue[-1]
        return Admission(crossing, plan_, replans, requested)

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
        )

    def _insert_earlier(self, entry: ZoneEntry):
        """The plan of a CAV placed before the queued CAVs it cannot wait for, the re-plans of
        those, and where the queue changes (position, the crossings from there on)."""
        for k in range(len(self.queue) - 1, -1, -1):
            displaced = self.queue[k:]
            if any(
                c.vehicle_id not in self._records
                or c.tm <= entry.t0 + COMMIT_S
                or not self.spec.conflicting(c.approach, entry.approach)
                for c in displaced
            ):
                # HDVs, switched and committed CAVs keep their place, and so does any vehicle
                # on our own lane: it is physically ahead of us.
                break
            ahead = self.queue[:k]
            own = self.controller.plan(replace(entry, queue=tuple(ahead)))
            if own is None:
                continue
            order = [*ahead, _crossing(own, entry.approach, entry.pz, entry.join_m)]
            replans: dict[str, Plan] = {}
            for c in displaced:
                old, template = self._records[c.vehicle_id]
                p, v, _ = old.trajectory.state(entry.t0)
                new = self.controller.plan(
                    replace(template, t0=entry.t0, p0=float(p), v0=float(v), queue=tuple(order))
                )
                if new is None:
                    break
                replans[c.vehicle_id] = new
                order.append(_crossing(new, c.approach, c.pz, c.join_m))
            else:
                return own, replans, (k, order[k + 1 :])
        return None, {}, None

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

    def leave(self, vehicle_id: str) -> None:
        """Remove a vehicle that has left the merging zone (or the network)."""
        self.queue = [c for c in self.queue if c.vehicle_id != vehicle_id]
        self._records.pop(vehicle_id, None)
