"""The first-in-first-out merging-time recursion of one zone (study.md 4.2, pure).

    t_i^m = max{ min{ t_{i-1}^m + h, t_i^0 + L / v_min },  t_i^0 + L / v_i^0,  t_i^0 + L / v_max }

with h = delta(v_i) / v_{i-1}(t_{i-1}^m) if i-1 is on the same lane and h = S / v_{i-1}(t_{i-1}^m)
if it is on a conflicting lane; delta(v) = gamma + phi * v. An HDV predecessor's merging time is
estimated from the coordinator's measurement at its entry: t^m = t^0 + L / v^0, at speed v^0.

Choices where the study is silent (documented in the README):
- the gap s_i of study.md section 2 is bumper to bumper, so a same-lane headway of delta alone
  would leave a gap of delta minus a vehicle length; we use h = (delta(v_i) + l) / v_{i-1};
- where two approaches continue on one lane after the merging zone (the merge, a roundabout
  entry) the follower ends up behind its conflicting predecessor, so there
  h = max(S, delta(v_i) + l) / v_{i-1}: it enters after i-1 has crossed and at a safe gap;
- delta(v_i) is evaluated at min(v_i^0, v_{i-1}(t_{i-1}^m)), the speed the follower can cross
  with: evaluating it at the entry speed made every delay feed the next (a slow predecessor
  gave a huge headway, a slower crossing, a huger headway) until traffic crawled at v_min;
- L is the distance the vehicle actually has left to the merging zone when it is first seen in
  the control zone (at most one step's travel less than L_z);
- speeds in denominators are floored at v_min, so a vehicle measured at a standstill does not
  give an infinite time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple


@dataclass(frozen=True)
class Crossing:
    """A vehicle's planned (CAV) or estimated (HDV) entry into the merging zone."""

    vehicle_id: str
    kind: str  # 'cav' or 'hdv'
    approach: str  # which lane it comes from, within this zone
    tm: float  # merging time [s]
    v_m: float  # speed entering the merging zone [m/s]
    trajectory: object | None = None  # a CAV's planned Trajectory, in its route coordinates
    pz: float = float("nan")  # its merging-zone entry position in those coordinates [m]
    # how far past pz its route reaches the lane the zone's approaches share (for gaps to
    # vehicles of another approach after the zone) [m]
    join_m: float = 0.0


def delta(v: float, gamma: float, phi: float) -> float:
    """Rear-end safe distance delta(v) = gamma + phi * v [m]."""
    return gamma + phi * v


def hdv_estimate(
    vehicle_id: str,
    approach: str,
    t0: float,
    v0: float,
    distance: float,
    v_min: float,
    kind: str = "hdv",
    pz: float = float("nan"),
) -> Crossing:
    """The coordinator's estimate for a vehicle that follows no plan: constant measured speed
    to the merging zone (for HDVs measured at entry; also used for CAVs without a plan)."""
    speed = max(v0, v_min)
    return Crossing(vehicle_id, kind, approach, t0 + distance / speed, speed, None, pz)


def headway(
    predecessor: Crossing,
    conflicting: bool,
    v0: float,
    merging_length: float,
    gamma: float,
    phi: float,
    v_min: float,
    vehicle_length: float = 0.0,
    joins_lane: bool = False,
    exact: bool = False,
) -> float:
    """h: (delta(v_i) + l) / v_{i-1} on the same lane, S / v_{i-1} on a conflicting one [s].

    With ``joins_lane`` a conflicting predecessor is also followed afterwards, so the larger
    of S and delta + l applies. With ``exact`` (CAVs that accelerate through the merging
    zone) a planned predecessor's headway is the time its announced trajectory takes to
    cover that distance past its merging-zone entry, not the distance over v_{i-1}.
    """
    speed = max(predecessor.v_m, v_min)
    # delta at the speed the follower will cross with: it cannot accelerate in the zone (so at
    # most v0) and a follower held back by a slower predecessor crosses at about its speed
    rear_end = delta(min(v0, speed), gamma, phi) + vehicle_length
    if conflicting:
        distance = max(merging_length, rear_end) if joins_lane else merging_length
    else:
        distance = rear_end
    if exact and predecessor.trajectory is not None and not math.isnan(predecessor.pz):
        return clearing_time(predecessor, distance)
    return distance / speed


def clearing_time(crossing: Crossing, distance: float) -> float:
    """How long a planned crossing's announced trajectory takes from its merging-zone entry
    to ``distance`` past it [s]."""
    start = crossing.tm
    reached = crossing.trajectory.time_at(crossing.pz + distance, start, start + CLEARING_HORIZON_S)
    return max(reached - start, 0.0)


CLEARING_HORIZON_S = 120.0  # `clearing_time` looks this far past the merging time [s]


class Reservation(NamedTuple):
    """A vehicle of a zone's priority approach that has not entered its control zone yet, with
    the window in which it can reach the merging zone: ``early`` if it accelerated at u_max to
    the limit, ``late`` if it held its speed [s], and its speed there [m/s].

    ``trajectory`` is the slowest motion it can have in its own route coordinates (braking at
    u_min through its control zone, reaching the merging zone at ``arrival``, then going on as
    it would announce) up to ``commit_end`` [s]; ``pz`` and ``join_m`` place it like a queued
    `Crossing`. A CAV that merges ahead of it checks that even so it keeps the rear-end gap of
    this follower, which cannot slow down much."""

    vehicle_id: str
    approach: str
    early: float
    late: float
    v: float
    trajectory: object | None = None
    pz: float = float("nan")
    join_m: float = 0.0
    commit_end: float = float("nan")
    arrival: float = float("nan")


class Spacing(NamedTuple):
    """What the headways of one zone depend on: S, gamma, phi, v_min, l and whether the
    approaches continue on one lane (the arguments of `headway` besides the vehicles)."""

    merging_length: float
    gamma: float
    phi: float
    v_min: float
    vehicle_length: float = 0.0
    joins_lane: bool = False
    exact: bool = False

    def conflict_headway(self, predecessor: Crossing, v0: float) -> float:
        """`headway` after a predecessor of a conflicting approach [s]."""
        return headway(predecessor, True, v0, *self)


def leaves_slot(tm: float, v_m: float, reservation: Reservation, spacing: Spacing) -> bool:
    """Whether merging at tm with speed v_m leaves a reserved vehicle its slot: we merge a
    conflict headway before its earliest arrival, or one after its latest."""
    ours = Crossing("", "cav", "", tm, v_m)
    if tm + spacing.conflict_headway(ours, reservation.v) <= reservation.early:
        return True
    return tm >= reservation.late + spacing.conflict_headway(_reserved(reservation), v_m) - 1e-9


def _reserved(reservation: Reservation) -> Crossing:
    """A reserved vehicle as a predecessor crossing at its latest arrival."""
    return Crossing(
        reservation.vehicle_id, "hdv", reservation.approach, reservation.late, reservation.v
    )


def clear_of_reservations(
    tm: float,
    t0: float,
    v0: float,
    distance: float,
    reservations: tuple[Reservation, ...],
    spacing: Spacing,
) -> float:
    """The earliest merging time at or after tm that leaves every reservation its slot [s].

    Our crossing speed is estimated as the free-terminal-speed trajectory's,
    v(tm) = (3 D / T - v0) / 2, at least v_min (`models.md` 4.1).
    """
    for reservation in sorted(reservations, key=lambda r: r.early):
        v_m = max(spacing.v_min, 0.5 * (3.0 * distance / max(tm - t0, 1e-6) - v0))
        if leaves_slot(tm, v_m, reservation, spacing):
            continue
        tm = reservation.late + spacing.conflict_headway(_reserved(reservation), min(v0, v_m))
    return tm


def merging_time(
    t0: float,
    v0: float,
    distance: float,
    v_min: float,
    v_max: float,
    predecessor: Crossing | None,
    conflicting: bool,
    merging_length: float,
    gamma: float,
    phi: float,
    vehicle_length: float = 0.0,
    joins_lane: bool = False,
    own: float | None = None,
    exact: bool = False,
) -> float:
    """t_i^m of the recursion for a CAV entering at t0 with speed v0, ``distance`` from pz [s];
    ``own`` replaces its own bound t0 + distance / v0 (a CAV that may speed up)."""
    if own is None:
        own = t0 + distance / max(v0, v_min)
    fastest = t0 + distance / v_max
    if predecessor is None:
        return max(own, fastest)
    h = headway(
        predecessor,
        conflicting,
        v0,
        merging_length,
        gamma,
        phi,
        v_min,
        vehicle_length,
        joins_lane,
        exact,
    )
    cap = t0 + distance / v_min
    return max(min(predecessor.tm + h, cap), own, fastest)


def quickest(distance: float, v0: float, v_top: float, accel: float) -> float:
    """The least time to cover ``distance`` from v0, accelerating at ``accel`` up to v_top
    and cruising there [s]."""
    if v0 >= v_top:
        return distance / max(v0, 1e-9)
    run_up = (v_top * v_top - v0 * v0) / (2.0 * accel)
    if run_up >= distance:
        return (math.sqrt(v0 * v0 + 2.0 * accel * distance) - v0) / accel
    return (v_top - v0) / accel + (distance - run_up) / v_top
