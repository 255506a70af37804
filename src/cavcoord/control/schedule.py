"""The first-in-first-out merging-time recursion of one zone (study.md 4.2, pure).

    t_i^m = max{ min{ t_{i-1}^m + h, t_i^0 + L / v_min },  t_i^0 + L / v_i^0,  t_i^0 + L / v_max }

with h = delta(v_i) / v_{i-1}(t_{i-1}^m) if i-1 is on the same lane and h = S / v_{i-1}(t_{i-1}^m)
if it is on a conflicting lane; delta(v) = gamma + phi * v. An HDV predecessor's merging time is
estimated from the coordinator's measurement at its entry: t^m = t^0 + L / v^0, at speed v^0.

Choices where the study is silent (documented in the README):
- delta(v_i) is evaluated at the CAV's entry speed v_i^0, the speed known when t_i^m is fixed;
- L is the distance the vehicle actually has left to the merging zone when it is first seen in
  the control zone (at most one step's travel less than L_z);
- speeds in denominators are floored at v_min, so a vehicle measured at a standstill does not
  give an infinite time.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Crossing:
    """A vehicle's planned (CAV) or estimated (HDV) entry into the merging zone."""

    vehicle_id: str
    kind: str  # 'cav' or 'hdv'
    approach: str  # which lane it comes from, within this zone
    tm: float  # merging time [s]
    v_m: float  # speed entering the merging zone [m/s]


def delta(v: float, gamma: float, phi: float) -> float:
    """Rear-end safe distance delta(v) = gamma + phi * v [m]."""
    return gamma + phi * v


def hdv_estimate(
    vehicle_id: str, approach: str, t0: float, v0: float, distance: float, v_min: float
) -> Crossing:
    """The coordinator's estimate for an HDV: constant entry speed to the merging zone."""
    speed = max(v0, v_min)
    return Crossing(vehicle_id, "hdv", approach, t0 + distance / speed, speed)


def headway(
    predecessor: Crossing,
    approach: str,
    conflicting: bool,
    v0: float,
    merging_length: float,
    gamma: float,
    phi: float,
    v_min: float,
) -> float:
    """h: delta(v_i) / v_{i-1} on the same lane, S / v_{i-1} on a conflicting lane [s]."""
    speed = max(predecessor.v_m, v_min)
    if conflicting:
        return merging_length / speed
    return delta(v0, gamma, phi) / speed


def merging_time(
    t0: float,
    v0: float,
    distance: float,
    v_min: float,
    v_max: float,
    predecessor: Crossing | None,
    approach: str,
    conflicting: bool,
    merging_length: float,
    gamma: float,
    phi: float,
) -> float:
    """t_i^m of the recursion for a CAV entering at t0 with speed v0, ``distance`` from pz [s]."""
    own = t0 + distance / max(v0, v_min)
    fastest = t0 + distance / v_max
    if predecessor is None:
        return max(own, fastest)
    h = headway(predecessor, approach, conflicting, v0, merging_length, gamma, phi, v_min)
    cap = t0 + distance / v_min
    return max(min(predecessor.tm + h, cap), own, fastest)
