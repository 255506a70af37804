"""The control layer between the simulation loop and the zone coordinators (no SUMO calls).

Each step the loop hands it the vehicles' positions along their routes and their speeds (arrays)
and a way to ask for a vehicle's leader; it returns the commands for the CAVs. What it does:

- detects zone boundaries with one vectorised comparison per step (each vehicle carries the
  position of its next boundary), so per-vehicle Python work happens only at events;
- registers every vehicle entering a control zone with that zone's coordinator (HDVs as
  measured; CAVs get their plan once, on entry);
- commands each planned CAV along its trajectory, then at its terminal speed through the
  merging zone, and hands it back to the car-following model after the merging zone;
- switches a CAV to car following for the rest of the zone when the rear-end constraint to
  the vehicle physically ahead becomes active: it is handed back to W99, the model it drives
  between zones (study.md 4.6), with the deceleration |u_min| of its plan;
- makes a CAV yield (hand it, the same way, to W99 and SUMO's right-of-way rules) when a
  vehicle on a conflicting approach that is not following a coordinated plan (an HDV, or a
  switched CAV) is predicted in the merging zone during its own crossing;
- holds a CAV between zones, and an HDV, at a standstill when SUMO's W99 would let it creep
  into a stopped leader (the creep guard);
- records one event row per vehicle and zone: entry state, requested, planned and realised
  merging times, the planned crossing speed, switches, the plan's case, and the planned and
  realised control effort.

Speed modes: planned CAVs run with mode 0 (our commands only; foes already inside a junction
are still regarded), guarded ones with 7, released and switched ones go back to SUMO's default
31. Besides speed commands the layer sends deceleration commands. Outside its plans a CAV
anticipates what is ahead (a lower limit, a yield line) with the deceleration |u_min|, like
its plan and like an HDV, except on its way to a speed reduction zone: there it anticipates
the lower limit more gently (vehicles.cav_decel_mps2), so that it enters the SRZ control zone
in a state its plan can brake from (feasibility enforcement). A switched CAV gets |u_min|
back. This sets how W99 plans its braking, not a bound on it: like an HDV, a CAV driving W99
may brake up to the emergency deceleration when its leader forces it to.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cavcoord.control.coordinator import (
    Controller,
    OptimalCoordination,
    Plan,
    ZoneCoordinator,
    ZoneSpec,
)
from cavcoord.control.schedule import delta
from cavcoord.control.trajectory import Limits
from cavcoord.network import ROUTE_MAIN, ROUTE_RAMP, ROUTE_ROUNDABOUT

ENTER_CONTROL, ENTER_MERGING, EXIT_MERGING = 0, 1, 2

# Speed modes (SUMO bit field) the loop applies with each command.
MODE_PLAN = 0  # no checks of ours to interfere with the plan; foes already inside a junction
#               are still regarded (bit 32 unset), a last net under the coordination
MODE_GUARD = 1 + 2 + 4  # the creep guard: safe speed, within accel/decel, at a standstill
MODE_RELEASE = -1  # hand back to the car-following model with SUMO's default checks
MODE_DECEL = -2  # not a speed command: set the vehicle's deceleration to the value [m/s^2]

CREEP_SPEED_MPS = 1.0  # a vehicle rolling slower than this close to its leader may be creeping
CREEP_GAP_M = 1.0  # [m] beyond gamma
CREEP_HDV_MARGIN_M = 0.1  # [m] beyond CC0 for HDVs
CREEP_RELEASE_M = 0.5  # a held vehicle is let go once its gap exceeds the hold gap by this [m]
LOOKAHEAD_M = 300.0  # leader search distance [m]


def approach_of(zone_kind: str, route: str) -> str:
    """The approach (lane) a route arrives on at a zone."""
    if zone_kind == "merge":
        return route  # the main road or the ramp
    if zone_kind == "roundabout":
        return "circulating" if route == ROUTE_ROUNDABOUT else "entry"
    return ROUTE_MAIN


YIELD_MARGIN_S = 0.3  # yield if an uncoordinated foe may be this close to our window [s]

CONFLICTS = {
    "merge": frozenset({frozenset((ROUTE_MAIN, ROUTE_RAMP))}),
    "roundabout": frozenset({frozenset(("entry", "circulating"))}),
    "speed_reduction": frozenset(),
}


class _ByVehicle:
    """Read one of the loop's per-step arrays by vehicle index, without building a dict
    each step: the values as Python floats, and the vehicles' slots in them (rebuilt only
    when the set of vehicles in the network changes)."""

    __slots__ = ("values", "slot")

    def __init__(self, values: list[float], slot: dict[int, int]) -> None:
        self.values = values
        self.slot = slot

    def get(self, k: int, default: float | None = None) -> float | None:
        j = self.slot.get(k)
        return default if j is None else self.values[j]

    def __getitem__(self, k: int) -> float:
        return self.values[self.slot[k]]


@dataclass
class _RouteZone:
    """One zone as seen from one route, with the limits that apply there."""

    name: str
    approach: str
    control_start: float
    merge_start: float
    merge_end: float
    limits: Limits
    v_terminal_max: float | None
    join_m: float = 0.0  # past merge_start, where the route reaches the zone's shared lane


@dataclass
class _Active:
    """A vehicle between its control-zone entry and its merging-zone exit."""

    k: int
    route_zone: _RouteZone
    event: dict
    plan: Plan | None
    mode: str  # 'plan', 'merging', 'following' (switched), 'yield', 'free' (uncontrolled)
    last_speed: float = 0.0
    effort: float = 0.0


@dataclass
class ControlLayer:
    """Coordinators for every zone plus the per-vehicle bookkeeping of the loop."""

    zones: list[ZoneSpec]
    route_zones: dict[str, list[_RouteZone]]
    vehicle_ids: np.ndarray
    routes: np.ndarray
    kinds: np.ndarray
    step_s: float
    gamma: float
    phi: float
    vehicle_length: float
    u_min: float
    controller: Controller = field(default_factory=OptimalCoordination)
    guard_hdvs: bool = False  # the creep guard for HDVs too (scenario vehicles.hdv_creep_guard)
    # W99 CC0: below it, SUMO's W99 stops braking for a stopped leader [m]
    hdv_standstill_m: float = 1.5
    # the deceleration of CAVs on their way to a speed reduction zone (vehicles.cav_decel_mps2)
    # [m/s^2]; elsewhere, outside their plans, CAVs decelerate at |u_min| like HDVs. None
    # leaves decelerations alone.
    srz_approach_decel: float | None = None
    coordinators: dict[str, ZoneCoordinator] = field(init=False)
    next_boundary: np.ndarray = field(init=False)
    _cursor: np.ndarray = field(init=False)
    _boundaries: dict[str, list[tuple[float, int, int]]] = field(init=False)
    active: dict[int, _Active] = field(init=False, default_factory=dict)
    events: list[dict] = field(init=False, default_factory=list)
    _pending: list[tuple[str, float, int]] = field(init=False, default_factory=list)
    # the active vehicles under our commands (modes plan and merging)
    _controlled: dict[int, _Active] = field(init=False, default_factory=dict)
    # per (zone, approach), the active vehicles that follow no plan (HDVs, CAVs without a plan
    # or switched: modes free, following, yield), and per (zone, approach) the approaches that
    # conflict with it
    _uncoordinated: dict[tuple[str, str], dict[int, _Active]] = field(
        init=False, default_factory=dict
    )
    _foes: dict[tuple[str, str], tuple[str, ...]] = field(init=False, default_factory=dict)
    _guarded: set[int] = field(init=False, default_factory=set)  # held by the creep guard

    def __post_init__(self) -> None:
        self.coordinators = {
            z.name: ZoneCoordinator(z, self.controller, self.gamma, self.phi) for z in self.zones
        }
        self._boundaries = {}
        for route, zones in self.route_zones.items():
            points = []
            for i, rz in enumerate(zones):
                points += [
                    (rz.control_start, i, ENTER_CONTROL),
                    (rz.merge_start, i, ENTER_MERGING),
                    (rz.merge_end, i, EXIT_MERGING),
                ]
            self._boundaries[route] = sorted(points)
        count = len(self.vehicle_ids)
        self._index_of = {vid: k for k, vid in enumerate(self.vehicle_ids)}
        # where each vehicle sits in the loop's current arrays (absent: not in the network)
        self._slot: dict[int, int] = {}
        self._index_seen = np.empty(0, dtype=np.int64)
        self._is_cav = np.asarray(self.kinds) == "cav"
        self._any_guard = self.guard_hdvs or bool(self._is_cav.any())
        # CAVs are held within gamma + 1 m; HDVs only where W99 itself has stopped braking
        # (CC0, plus one slow step), so that their queues keep W99's standstill spacing.
        self._creep_gap = np.where(
            self._is_cav, self.gamma + CREEP_GAP_M, self.hdv_standstill_m + CREEP_HDV_MARGIN_M
        )
        approaches = {rz.approach for zones in self.route_zones.values() for rz in zones}
        for zones in self.route_zones.values():
            for rz in zones:
                spec = self.coordinators[rz.name].spec
                self._foes[_key(rz)] = tuple(
                    sorted(a for a in approaches if spec.conflicting(a, rz.approach))
                )
        # the deceleration each vehicle has now (a CAV's vType has |u_min|), and per route the
        # one for the stretch after each of its zones: gentler if the next zone is an SRZ
        self._decel = np.full(count, -self.u_min)
        self._decel_after: dict[str, list[float | None]] = {}
        for route, zones in self.route_zones.items():
            kinds = [self.coordinators[rz.name].spec.kind for rz in zones]
            # the scenario's order puts the merge or the roundabout first on every route, so
            # a CAV starts at its vType's |u_min|
            assert not kinds or kinds[0] != "speed_reduction", route
            self._decel_after[route] = [
                self.srz_approach_decel if after == "speed_reduction" else -self.u_min
                for after in [*kinds[1:], None]
            ]
        self._cursor = np.zeros(count, dtype=np.int64)
        first = {r: (b[0][0] if b else math.inf) for r, b in self._boundaries.items()}
        self.next_boundary = np.array([first[r] for r in self.routes], dtype=float)

    # ----------------------------------------------------------------------- the step

    def step(
        self,
        now: float,
        index: np.ndarray,
        positions: np.ndarray,
        speeds: np.ndarray,
        leader: Callable[[str], tuple[str, float] | None],
        previous_speeds: np.ndarray,
    ) -> list[tuple[str, float, int]]:
        """Process boundary crossings and return this step's commands.

        ``previous_speeds`` are the same vehicles' speeds one step earlier (0 for a vehicle
        inserted in this step) [m/s]; the HDV creep guard needs them (a creeping W99 driver
        keeps its speed exactly).

        ``index``, ``positions`` and ``speeds`` are the vehicles in the network (index into the
        demand table, distance along their own route [m], speed [m/s]); ``leader(id)`` gives
        the vehicle physically ahead and the net gap to it [m]. A command is (vehicle id,
        speed for the end of the next step [m/s], SUMO speed mode); speed -1 with
        `MODE_RELEASE` hands the vehicle back to its car-following model, and (id, value,
        `MODE_DECEL`) sets its deceleration.
        """
        crossed = np.flatnonzero(positions >= self.next_boundary[index])
        for j in crossed:
            self._handle_boundaries(now, int(index[j]), float(positions[j]), float(speeds[j]))
        commands = self._pending
        self._pending = []
        commands += self._creep_guard(index, speeds, leader, previous_speeds)
        if not self._controlled:
            return commands
        if index is not self._index_seen:  # the loop builds a new array when the set changes
            self._slot = dict(zip(index.tolist(), range(len(index)), strict=True))
            self._index_seen = index
        speed_of = _ByVehicle(speeds.tolist(), self._slot)
        positions_of = _ByVehicle(positions.tolist(), self._slot)
        for k, act in list(self._controlled.items()):
            v = speed_of.get(k)
            if v is None:
                continue
            commands.append(self._command(now, k, act, v, leader, speed_of, positions_of))
        commands += self._pending  # the decelerations of this step's switches
        self._pending = []
        return commands

    def _creep_guard(self, index, speeds, leader, previous_speeds) -> list[tuple[str, float, int]]:
        """Stop a vehicle that W99 lets creep into a stopped leader.

        SUMO's W99 sets a = 0 when the leader is stopped and the gap is below CC0 (its
        regime A), so a follower still rolling there creeps into the leader at constant
        speed, which VISSIM's drivers do not. CAVs driving W99 between zones, and HDVs when
        ``guard_hdvs`` is on, get this guard: when rolling slowly within gamma + 1 m of
        their leader, they are held at a standstill until the gap opens (switched CAVs drive
        W99 too). Vehicles under a plan are not concerned. Regime A keeps the
        speed exactly, so only HDVs whose speed did not change over the step are looked at.
        """
        commands = []
        if not self._any_guard:
            return commands
        slow = np.flatnonzero((speeds > 0.0) & (speeds < CREEP_SPEED_MPS))
        if not len(slow) and not self._guarded:
            return commands
        keep = self._is_cav[index[slow]]
        if self.guard_hdvs:
            keep |= speeds[slow] == previous_speeds[slow]
        # SUMO keeps a commanded speed until it is released, so a held vehicle gets one
        # command when it is held and one when it is let go; in between only its gap is read.
        for k in list(self._guarded):
            vid = self.vehicle_ids[k]
            found = leader(vid)
            if found is None or found[1] >= self._creep_gap[k] + CREEP_RELEASE_M:
                self._guarded.discard(k)
                commands.append((vid, -1.0, MODE_RELEASE))
        for k in index[slow[keep]].tolist():
            if k in self._controlled or k in self._guarded:
                continue
            vid = self.vehicle_ids[k]
            found = leader(vid)
            if found is not None and found[1] < self._creep_gap[k]:
                self._guarded.add(k)
                commands.append((vid, 0.0, MODE_GUARD))
        return commands

    def _command(self, now, k, act, v, leader, speed_of, positions_of):
        """A planned CAV's command for the next step (and its switches)."""
        vid = self.vehicle_ids[k]
        planning = act.mode == "plan"
        if planning:
            u = (v - act.last_speed) / self.step_s
            act.effort += 0.5 * u * u * self.step_s
            planned = self.controller.speed_command(act.plan, now + self.step_s)
        else:
            planned = act.plan.v_m
        act.last_speed = v
        found = leader(vid)
        if found is not None:
            gap = found[1]
            leader_k = self._index_of.get(found[0], -1)
            leader_act = self.active.get(leader_k)
            # study.md 4.5: the rear-end constraint is active (gap <= delta); so that a
            # switch always comes in time, a gap too short to brake to the leader's speed at
            # u_min counts as active too. Before the merging zone, a coordinated vehicle of
            # the conflicting approach seen ahead through the junction is not on our lane
            # yet: the schedule keeps us apart there (the lateral constraint).
            active = gap <= delta(v, self.gamma, self.phi) or planned > self._safe_speed(
                gap, speed_of.get(leader_k, 0.0)
            )
            merging_foe = (
                planning
                and leader_act is not None
                and leader_act.mode in ("plan", "merging")
                and leader_act.route_zone.name == act.route_zone.name
                and leader_act.route_zone.approach != act.route_zone.approach
            )
            if active and not merging_foe:
                act.event["switch_phase"] = act.mode
                act.event["switch_gap_m"] = gap
                act.event["switch_leader"] = found[0]
                act.event["switch_leader_mode"] = leader_act.mode if leader_act else "outside"
                return self._switch(now, act, "rear_end", positions_of[k], v)
        if planning and self._must_yield(now, act, positions_of, speed_of):
            return self._switch(now, act, "yield", positions_of[k], v)
        return vid, max(0.0, planned), MODE_PLAN

    def _switch(
        self, now: float, act: _Active, reason: str, position: float, v: float
    ) -> tuple[str, float, int]:
        """Leave the plan for the rest of the zone ('rear_end': follow the vehicle ahead,
        'yield': give way) and drive W99 with the plan's |u_min|; returns the release command.

        W99 is the car-following model of study.md 4.6. A string-stable ACC law (constant time
        gap delta) that switched CAVs followed before discharged the roundabout entry's queue
        at 3.1 s per vehicle against W99's 2.7 s, and the high volume jammed (README,
        "Rear-end switch").
        """
        vid = self.vehicle_ids[act.k]
        self.coordinators[act.route_zone.name].release(
            vid, now, position, v, act.route_zone.limits.v_min
        )
        act.mode = "following" if reason == "rear_end" else "yield"
        self._uncoordinated.setdefault(_key(act.route_zone), {})[act.k] = act
        self._controlled.pop(act.k, None)
        act.event["switched"] = True
        act.event["switch_time_s"] = now
        act.event["switch_reason"] = reason
        self._set_decel(act.k, -self.u_min)
        return vid, -1.0, MODE_RELEASE

    def _set_decel(self, k: int, decel: float | None) -> None:
        """Give a CAV this deceleration, with a command if it has another one now (None,
        with ``srz_approach_decel`` None: leave it)."""
        if decel is None or not self._is_cav[k] or self._decel[k] == decel:
            return
        self._decel[k] = decel
        self._pending.append((self.vehicle_ids[k], decel, MODE_DECEL))

    def _safe_speed(self, gap: float, v_leader: float) -> float:
        """Largest speed from which the CAV can brake at u_min to its leader's speed before
        the gap shrinks to gamma, after one step's reaction [m/s].

        The leader is assumed to hold its speed (a stopped leader is the worst case of this);
        assuming it may brake to a standstill at any moment (Krauss) would need about 150 m
        at 40 m/s, far more than delta, and would switch CAVs that are in no danger.
        """
        b = -self.u_min
        room = max(0.0, gap - self.gamma - v_leader * self.step_s)
        return v_leader + max(
            0.0, -b * self.step_s + math.sqrt((b * self.step_s) ** 2 + 2 * b * room)
        )

    def _must_yield(self, now, act, positions_of, speed_of) -> bool:
        """Whether an uncoordinated conflicting vehicle may be in the merging zone with us."""
        rz = act.route_zone
        window = None  # our occupancy, worked out only when there is a foe to compare with
        # Coordinated vehicles are kept apart by the schedule; only the others are checked.
        # A stopped one is predicted at 0.5 m/s: a long occupancy, on the safe side.
        for foe in self._foes[_key(rz)]:
            for other_k, other in self._uncoordinated.get((rz.name, foe), {}).items():
                position = positions_of.get(other_k, None)
                if position is None:
                    continue
                if window is None:
                    length = self.coordinators[rz.name].spec.merging_length_m + self.vehicle_length
                    window = act.plan.tm, act.plan.tm + length / max(act.plan.v_m, 0.5)
                window_start, window_end = window
                v = max(speed_of.get(other_k, 0.0), 0.5)
                orz = other.route_zone
                if position >= orz.merge_start:
                    start, end = now, now + (orz.merge_end - position + self.vehicle_length) / v
                else:
                    start = now + (orz.merge_start - position) / v
                    end = start + (orz.merge_end - orz.merge_start + self.vehicle_length) / v
                if start < window_end + YIELD_MARGIN_S and end > window_start - YIELD_MARGIN_S:
                    return True
        return False

    # ------------------------------------------------------------------ boundaries

    def _handle_boundaries(self, now: float, k: int, position: float, speed: float) -> None:
        route = self.routes[k]
        points = self._boundaries[route]
        while self._cursor[k] < len(points) and position >= points[self._cursor[k]][0]:
            at, zone_i, kind = points[self._cursor[k]]
            rz = self.route_zones[route][zone_i]
            if kind == ENTER_CONTROL:
                self._enter(now, k, rz, position, speed)
            elif kind == ENTER_MERGING:
                self._reach_merging(now, k, position, speed, at)
            else:
                self._exit(k, self._decel_after[route][zone_i])
            self._cursor[k] += 1
        self.next_boundary[k] = (
            points[self._cursor[k]][0] if self._cursor[k] < len(points) else math.inf
        )

    def _enter(self, now: float, k: int, rz: _RouteZone, position: float, speed: float) -> None:
        coordinator = self.coordinators[rz.name]
        kind = self.kinds[k]
        vid = self.vehicle_ids[k]
        crossing, plan, replans, requested = coordinator.enter(
            vid,
            kind,
            rz.approach,
            now,
            position,
            speed,
            rz.merge_start,
            rz.limits,
            rz.v_terminal_max,
            rz.join_m,
        )
        for other_id, new in replans.items():
            other = self.active.get(self._index_of[other_id])
            if other is None or other.plan is None:
                continue
            spent = other.plan.trajectory.cost_until(now)
            other.event["planned_cost"] = other.event.get("cost_spent", 0.0) + spent + new.cost()
            other.event["cost_spent"] = other.event.get("cost_spent", 0.0) + spent
            other.event["planned_tm_s"] = new.tm
            other.event["planned_vm_mps"] = new.v_m
            other.event["replanned"] += 1
            other.event["plan"] = new.case
            other.plan = new
        case = "estimate"
        if kind == "cav":
            case = plan.case if plan is not None else "infeasible"
        event = {
            "vehicle_id": vid,
            "kind": kind,
            "zone": rz.name,
            "approach": rz.approach,
            "t0_s": now,
            "v0_mps": speed,
            "p0_m": position,
            "requested_tm_s": requested,
            "planned_tm_s": crossing.tm,
            "realised_tm_s": math.nan,
            "switched": False,
            "switch_time_s": math.nan,
            "switch_reason": "",
            "plan": case,
            "planned_vm_mps": plan.v_m if plan is not None else crossing.v_m,
            "planned_cost": plan.cost() if plan is not None else math.nan,
            "realised_cost": math.nan,
            "replanned": 0,
        }
        self.events.append(event)
        mode = "plan" if plan is not None else "free"
        act = _Active(k, rz, event, plan, mode, last_speed=speed)
        self.active[k] = act
        if plan is not None:
            self._controlled[k] = act
            self._guarded.discard(k)  # the plan takes over from the creep guard
        else:
            self._uncoordinated.setdefault(_key(rz), {})[k] = act

    def _reach_merging(self, now, k, position, speed, merge_start) -> None:
        act = self.active.get(k)
        if act is None:
            return
        # interpolate the crossing within the step (positions are end-of-step)
        act.event["realised_tm_s"] = now - (position - merge_start) / max(speed, 1e-3)
        if act.mode == "plan":
            # the part of this last step that was still inside the control zone
            u = (speed - act.last_speed) / self.step_s
            inside = 1.0 - (position - merge_start) / max(speed * self.step_s, 1e-9)
            act.effort += 0.5 * u * u * self.step_s * min(max(inside, 0.0), 1.0)
            act.event["realised_cost"] = act.effort
            act.mode = "merging"

    def _exit(self, k: int, decel_after: float | None) -> None:
        """A vehicle left its merging zone: released, and with the deceleration of the stretch
        ahead (the gentler one on the way to an SRZ, where a CAV must arrive in a state its
        plan can brake from)."""
        self._controlled.pop(k, None)
        act = self.active.pop(k, None)
        if act is not None:
            self._forget(act)
            if act.mode in ("plan", "merging"):
                self._pending.append((self.vehicle_ids[k], -1.0, MODE_RELEASE))
        self._set_decel(k, decel_after)

    def vehicle_left(self, k: int) -> None:
        """A vehicle left the network: drop it from any zone it was in."""
        self._controlled.pop(k, None)
        self._guarded.discard(k)
        act = self.active.pop(k, None)
        if act is not None:
            self._forget(act)

    def _forget(self, act: _Active) -> None:
        """A vehicle left its zone: out of the coordinator's queue and of the foe lists."""
        self.coordinators[act.route_zone.name].leave(self.vehicle_ids[act.k])
        self._uncoordinated.get(_key(act.route_zone), {}).pop(act.k, None)


def _key(rz: _RouteZone) -> tuple[str, str]:
    return rz.name, rz.approach


def _limits_between(spans, start_m: float, end_m: float) -> list[float]:
    """Speed limits of a route's lanes overlapping [start, end); lanes under 1 m (the
    straight-through junctions between two limits) are left out [m/s]."""
    return [
        s.speed_limit_mps
        for s in spans
        if s.end_m > start_m and s.start_m < end_m and s.length_m >= 1.0
    ]


def build_control_layer(scenario, corridor, demand, controller: Controller | None = None):
    """A control layer for a scenario's corridor and a run's demand table."""
    v = scenario.vehicles
    zones = []
    for zone in scenario.zones():
        zones.append(
            ZoneSpec(
                zone.name,
                zone.kind,
                zone.merging_length_m,
                CONFLICTS[zone.kind],
                # after the merge and the roundabout entry both approaches share one lane
                joins_lane=True,
                vehicle_length_m=v.length_m,
            )
        )
    route_zones: dict[str, list[_RouteZone]] = {}
    joins = corridor.join_offsets()
    for route, route_zone_list in corridor.route_zones.items():
        spans = corridor.route_spans[route]
        items = []
        for zone in route_zone_list:
            control = _limits_between(spans, zone.control_start_m, zone.merge_start_m)
            merging = _limits_between(spans, zone.merge_start_m, zone.merge_end_m)
            v_max = max(control)
            terminal = min(merging) if merging and min(merging) < v_max else None
            items.append(
                _RouteZone(
                    name=zone.name,
                    approach=approach_of(zone.kind, route),
                    control_start=zone.control_start_m,
                    merge_start=zone.merge_start_m,
                    merge_end=zone.merge_end_m,
                    limits=Limits(v.u_min_mps2, v.u_max_mps2, v.v_min_mps, v_max),
                    v_terminal_max=terminal,
                    join_m=joins[(route, zone.name)],
                )
            )
        route_zones[route] = items
    return ControlLayer(
        zones=zones,
        route_zones=route_zones,
        vehicle_ids=demand["vehicle_id"].to_numpy(),
        routes=demand["route"].to_numpy(),
        kinds=demand["kind"].to_numpy(),
        step_s=scenario.simulation.step_s,
        gamma=v.gamma_m,
        phi=v.phi_s,
        vehicle_length=v.length_m,
        u_min=v.u_min_mps2,
        controller=controller or OptimalCoordination(),
        guard_hdvs=v.hdv_creep_guard,
        hdv_standstill_m=v.w99.cc0_m,
        srz_approach_decel=v.cav_decel_mps2,
    )
