"""The control layer between the simulation loop and the zone coordinators (no SUMO calls).

Each step the loop hands it the vehicles' positions along their routes and their speeds (arrays)
and a way to ask for a vehicle's leader; it returns the commands for the CAVs. What it does:

- detects zone boundaries with one vectorised comparison per step (each vehicle carries the
  position of its next boundary), so per-vehicle Python work happens only at events;
- registers every vehicle entering a control zone with that zone's coordinator (HDVs as
  measured; CAVs get their plan on entry);
- commands each planned CAV along its trajectory, then at its terminal speed through the
  merging zone, and hands it back to the car-following model after the merging zone;
- switches a CAV to car following when the rear-end constraint to the vehicle physically
  ahead becomes active: it is handed back to W99, the model it drives between zones
  (study.md 4.6), with the deceleration |u_min| of its plan;
- makes a CAV yield (hand it, the same way, to W99 and SUMO's right-of-way rules) when a
  vehicle on a conflicting approach that is not following a coordinated plan (an HDV, or a
  switched CAV) is predicted in the merging zone during its own crossing;
- holds a CAV between zones, and an HDV, at a standstill when SUMO's W99 would let it creep
  into a stopped leader (the creep guard);
- records one event row per vehicle and zone: entry state, requested, planned and realised
  merging times, the planned crossing speed, switches, the plan's case, the planned and
  realised control effort, and whether the passage was coordinated (and if not, why).

Every vehicle in a zone has one `Mode`; `ControlLayer._move` is the one place that changes it,
against the table `TRANSITIONS`, and keeps the layer's sets and the coordinator's queue
consistent with it.

Two policies (scenario ``coordination.policy``; docs/coordination.md has the details):

- ``legacy``: a planned CAV switches for the rest of the zone as soon as the gap to whatever is
  ahead is at most delta (or too short to brake to its speed at u_min).
- ``full``: a planned CAV behind a CAV that follows an announced trajectory compatible with its
  own plan (checked exactly, once per pair of plans, `keeps_gap`) relies on that plan and does
  not switch at delta. It falls back to the delta rule only behind a vehicle that follows no
  plan or has fallen behind its announced trajectory by more than
  ``coordination.leader_tolerance_m``. A plan that conflicts with the announced trajectory
  ahead is replaced by a new one that respects it. A CAV announces, and flies (mode ``hold``),
  its trajectory past its merging zone up to the next control zone (`_exit_rule`), and after
  its last zone while a CAV behind relies on it. A CAV entering short of delta recovers at
  u_min first; one that had to switch behind or yield to a human driver plans again from its
  state once the reason is gone (`_regain`; one without a feasible plan on entry does not).
  At a zone whose priority approach cannot wait (the merge's main road), the other approach
  leaves room for its vehicles upstream (`_reservations`), its CAVs go first where they can
  and slow before the zone when they could not follow a CAV merging ahead (`_approach`); CAVs
  of a route whose first zone they must be able to wait at are capped before it
  (`entry_caps`). CAVs driving W99 that could not stop
  behind their leader brake at the emergency deceleration (`_braking_guard`).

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
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from cavcoord.control.communication import Channel, Margins
from cavcoord.control.coordinator import (
    COMMIT_HORIZON_S,
    COMMIT_S,
    RESERVATION_MARGIN_M,
    Controller,
    Leader,
    OptimalCoordination,
    Plan,
    ZoneCoordinator,
    ZoneSpec,
    gap_slack,
    join_time,
    keeps_gap,
)
from cavcoord.control.schedule import Reservation, delta, quickest
from cavcoord.control.trajectory import Arc, Limits, Trajectory, chain_arcs, with_exit
from cavcoord.demand import vehicle_types
from cavcoord.scenario import POLICIES

ENTER_CONTROL, ENTER_MERGING, EXIT_MERGING = 0, 1, 2

# Speed modes (SUMO bit field) the loop applies with each command.
MODE_PLAN = 0  # no checks of ours to interfere with the plan; foes already inside a junction
#               are still regarded (bit 32 unset), a last net under the coordination
MODE_GUARD = 1 + 2 + 4  # the creep guard: safe speed, within accel/decel, at a standstill
MODE_RELEASE = -1  # hand back to the car-following model with SUMO's default checks
MODE_DECEL = -2  # not a speed command: set the vehicle's deceleration to the value [m/s^2]
MODE_APPROACH = 31  # slowing before a zone (full policy): all of SUMO's checks stay on
MODE_MAX_SPEED = -3  # not a speed command: set the vehicle's maximum speed to the value [m/s]

CREEP_SPEED_MPS = 1.0  # a vehicle rolling slower than this close to its leader may be creeping
CREEP_GAP_M = 1.0  # [m] beyond gamma
CREEP_HDV_MARGIN_M = 0.1  # [m] beyond CC0 for HDVs
CREEP_RELEASE_M = 0.5  # a held vehicle is let go once its gap exceeds the hold gap by this [m]
LOOKAHEAD_M = 300.0  # leader search distance [m]
ON_TIME_S = 0.2  # a planned CAV reaching its merging zone this close to t^m is coordinated [s]

# 'full' policy
CHECK_TOLERANCE_M = 0.05  # slack of the on-line gap check for tracking round-off [m]
REGAIN_INTERVAL_S = 1.0  # a CAV without a plan tries to plan again this often [s]
HUMAN_CAUSED = frozenset({"behind_hdv", "yield_to_hdv"})  # ... when it lost it to these
REGAIN_MIN_TIME_S = 1.0  # ... if it is at least this far (at its speed) from the merging zone
REGAIN_GAP_FACTOR = 2.0  # ... and, behind a vehicle that follows no plan, this many deltas away
REGAIN_DECEL_FRACTION = 0.5  # ... with a plan that starts braking at most at half |u_min|
REGAIN_DELAY_S = 1.0  # ... and merges at most this much later than at its present speed [s]
TRUSTED_CHECK_S = 0.45  # a CAV behind a compatible announced plan looks again after this [s]
APPROACH_INTERVAL_S = 0.5  # how often a CAV before an inflexible zone checks its entry speed
APPROACH_DECEL_MPS2 = 1.5  # how hard it slows there [m/s^2]
SLOWER_AHEAD_MPS = 1.0  # a vehicle ahead this much slower may make a CAV wait [m/s]
CEILING_MARGIN_MPS = 0.5  # a CAV driving W99 this close to the SRZ-approach profile is capped
CEILING_INTERVAL_S = 0.5  # how often CAVs on that stretch are looked at


class Mode(StrEnum):
    """What a vehicle does in the zone it is in (the event columns keep these values)."""

    PLANNED = "plan"  # a CAV on its plan, before the merging zone
    MERGING = "merging"  # a CAV crossing the merging zone on its announced trajectory
    HOLDING = "hold"  # past the merging zone, keeping that speed for a CAV that relies on it
    FOLLOWING = "following"  # a CAV that left its plan to follow the vehicle ahead (W99)
    YIELDING = "yield"  # a CAV that left its plan to give way (W99, SUMO's right of way)
    FREE = "free"  # no plan in this zone: an HDV, or a CAV without a feasible plan


COMMANDED = frozenset({Mode.PLANNED, Mode.MERGING, Mode.HOLDING})  # under our speed commands
UNPLANNED = frozenset({Mode.FOLLOWING, Mode.YIELDING, Mode.FREE})  # their foes check them

TRANSITIONS: dict[Mode | None, frozenset[Mode]] = {
    None: frozenset({Mode.PLANNED, Mode.FREE}),  # entering a control zone
    Mode.PLANNED: frozenset({Mode.PLANNED, Mode.MERGING, Mode.FOLLOWING, Mode.YIELDING}),
    Mode.MERGING: frozenset({Mode.HOLDING, Mode.FOLLOWING}),
    Mode.HOLDING: frozenset(),
    Mode.FOLLOWING: frozenset({Mode.PLANNED}),
    Mode.YIELDING: frozenset({Mode.PLANNED}),
    Mode.FREE: frozenset(),
}
"""The allowed mode changes. Leaving the zone (past the merging zone, the end of a hold, or out
of the network) is allowed from every mode. PLANNED -> PLANNED is a new plan; FOLLOWING and
YIELDING -> PLANNED is coordination regained (a CAV that a human driver forced off its plan;
'full' policy). A vehicle without a plan on entry (FREE) keeps none in that zone."""

LOST_REASONS = {
    "": "coordinated: crossed the merging zone on a plan within 0.2 s of its t^m",
    "infeasible": "no feasible plan on entry (it drives W99 through the zone)",
    "entered_short": "switched at its entry step: it entered closer than delta to the vehicle "
    "ahead",
    "behind_hdv": "switched behind a human driver (the rear-end constraint became active)",
    "leader_uncoordinated": "switched behind a CAV that follows no plan (switched, yielding, "
    "or without one)",
    "leader_between_zones": "switched behind a CAV outside every control zone (driving W99)",
    "leader_off_plan": "switched behind a CAV that fell behind its announced trajectory",
    "leader_plan_conflict": "the announced trajectory ahead leaves too small a gap and no new "
    "plan fits",
    "gap_at_delta": "switched at a gap of delta behind a CAV on its plan (legacy policy)",
    "yield_to_hdv": "gave way to a human driver on a conflicting approach",
    "yield_to_cav": "gave way to a CAV on a conflicting approach that follows no plan",
    "late": "reached the merging zone on its plan more than 0.2 s away from t^m",
    "unfinished": "had not crossed its merging zone when the run ended (not counted)",
    "hdv": "a human driver (not counted)",
}
"""Every value of the event column ``lost_reason``, with its meaning."""


YIELD_MARGIN_S = 0.3  # yield if an uncoordinated foe may be this close to our window [s]
BRAKING_LEADER_MPS2 = 0.5  # a leader braking harder than this is assumed to go on (full) [m/s^2]
WAITING_SPEED_MPS = 0.1  # ... and one slower than this before its merging zone waits there
RATE_WINDOW_S = 300.0  # metering: the feeder flows are counted over this last stretch [s]
MINOR_MARGIN_S = 1.0  # `_hold_minor` holds a CAV this close to a priority CAV's window [s]
GIVE_WAY_MARGIN_M = 2.0  # a minor-approach driver this far short of stopping still gives way


# Verdicts on the vehicle ahead (full policy).
_UNPLANNED, _OFF_PLAN, _TRUSTED, _CONFLICT = range(4)


class _ByVehicle:
    """Read one of the loop's per-step arrays by vehicle index, without building a dict
    each step: the values (as a list of Python floats where many are read, else the array
    itself), and the vehicles' slots in them (rebuilt only when the set of vehicles in the
    network changes)."""

    __slots__ = ("values", "slot")

    def __init__(self, values: Sequence[float], slot: dict[int, int]) -> None:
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


@dataclass(eq=False)
class _Active:
    """A vehicle in a zone: from its control-zone entry to its merging-zone exit (or the end
    of its hold)."""

    k: int
    route_zone: _RouteZone
    event: dict
    plan: Plan | None
    mode: Mode | None  # None until its entry into the zone is processed
    # its plan as announced to the CAVs behind (continued past the merging time, full policy)
    announced: Trajectory | None = None
    last_speed: float = 0.0
    effort: float = 0.0
    # the merging-zone exit on its plan [s]: how long a CAV behind may rely on the plan ahead
    window_end: float = math.inf
    # per vehicle ahead: its plan this vehicle's plan was checked against, and the verdict
    trust: dict[int, tuple[Plan, int]] = field(default_factory=dict)
    dependents: set[int] = field(default_factory=set)  # CAVs whose plans rely on this one's
    relies_on: set[_Active] = field(default_factory=set)  # whose plans this one relies on
    next_regain: float = 0.0  # earliest time of its next attempt to plan again [s]
    next_check: float = 0.0  # when to look at the vehicle ahead again (full policy) [s]
    regain_attempts: int = 0  # attempts to plan again since it left its plan
    hold_until: float = math.inf  # the latest end of a hold [s]
    # full policy: where the next zone's control zone starts on its route, up to which it
    # flies its announced trajectory past this zone (None after its last zone) [m]
    commit_end: float | None = None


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
    policy: str = "legacy"  # coordination.policy: 'full' or 'legacy'
    # per route, the speed limit after its last zone [m/s] (default: that zone's v_max)
    exit_limits: dict[str, float] = field(default_factory=dict)
    # the maximum speed of the CAV vType, which an entry cap is lifted to (set by the loop)
    cav_max_speed: float = 200.0 / 3.6
    emergency_decel: float = 9.0  # vehicles.emergency_decel_mps2 [m/s^2]
    leader_tolerance_m: float = 0.5  # coordination.leader_tolerance_m
    # coordination.crossing_speed_mps [m/s]: None keeps the free terminal speed everywhere
    crossing_speed: float | None = None
    # coordination.priority_slow_down: CAVs of a priority approach that cannot wait at its
    # limit slow down before the zone when they may have to wait (`_slow_down`); the zone's
    # spec then names no priority approach (`build_control_layer`)
    priority_slow_down: bool = False
    # coordination.speed_up_to_cross: a CAV that enters a zone slower than the crossing speed
    # may speed up in the control zone to cross at it (`ZoneEntry.speed_up`; full policy)
    speed_up: bool = False
    # coordination.minor_gives_way: a CAV of a zone's minor approach that follows no plan is
    # held short of its merging zone while a planned CAV of the priority approach may cross
    # near its own passage, so those CAVs need not yield to it (`_hold_minor`; full policy)
    minor_gives_way: bool = False
    # coordination.accelerate_through: a CAV slower than the speed after its merging zone
    # accelerates from its merging time on, through the merging zone (`with_exit`), and the
    # headways are its announced clearing times (`schedule.headway`; full policy)
    accelerate_through: bool = False
    # coordination.meter_next_zone: a CAV entering a zone whose next zone on its route has
    # conflicting approaches (the SRZ before the roundabout) merges no earlier than lets it
    # reach that zone's merging zone when its queue is clear, less `meter_slack_s`
    # (`_not_before`; full policy)
    meter_next_zone: bool = False
    meter_slack_s: float = 1.0
    # told (vehicle index, new mode) whenever a vehicle's mode changes, and (index, None) when
    # it leaves its zone: read-only, for a view such as the GUI's colours (None: nobody)
    mode_listener: Callable[[int, Mode | None], None] | None = None
    # imperfect communication of the HDVs' states (scenario communication; None: perfect) and
    # the error bounds the yield checks allow for (None: measurements taken as exact)
    channel: Channel | None = None
    margins: Margins | None = None
    # the longest a CAV may wait for its coordinator's answer (communication with
    # coordinator_messages: the channel's declared bound): each plan starts that long later
    # from what the CAV does until it hears it (`ZoneCoordinator.answer_s`) [s]
    answer_s: float = 0.0
    coordinators: dict[str, ZoneCoordinator] = field(init=False)
    next_boundary: np.ndarray = field(init=False)
    _cursor: np.ndarray = field(init=False)
    _boundaries: dict[str, list[tuple[float, int, int]]] = field(init=False)
    active: dict[int, _Active] = field(init=False, default_factory=dict)
    events: list[dict] = field(init=False, default_factory=list)
    _pending: list[tuple[str, float, int]] = field(init=False, default_factory=list)
    # the active vehicles under our commands (modes plan, merging and hold)
    _controlled: dict[int, _Active] = field(init=False, default_factory=dict)
    # per (zone, approach), the active vehicles that follow no plan (HDVs, CAVs without a plan
    # or switched: modes free, following, yield), and per (zone, approach) the approaches that
    # conflict with it
    _uncoordinated: dict[tuple[str, str], dict[int, _Active]] = field(
        init=False, default_factory=dict
    )
    # the CAVs among those that may plan again (full policy)
    _regainable: dict[int, _Active] = field(init=False, default_factory=dict)
    _foes: dict[tuple[str, str], tuple[str, ...]] = field(init=False, default_factory=dict)
    _guarded: set[int] = field(init=False, default_factory=set)  # held by the creep guard

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"unknown coordination policy {self.policy!r}")
        self.full = self.policy == "full"
        self.coordinators = {
            z.name: ZoneCoordinator(
                z,
                self.controller,
                self.gamma,
                self.phi,
                through_crossing=self.full,
                answer_s=self.answer_s,
            )
            for z in self.zones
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
        # per-vehicle arrays for the present set of vehicles, by name (`_gathered`)
        self._kept: dict[str, tuple[np.ndarray, Any]] = {}
        self._is_cav = np.asarray(self.kinds) == "cav"
        self._cav_list = self._is_cav.tolist()  # (the same, faster to read one at a time)
        self._any_guard = self.guard_hdvs or bool(self._is_cav.any())
        # the full policy's per-step work concerns CAVs only: none in an all-human run
        self.full = self.full and bool(self._is_cav.any())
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
            # (with the full policy the exit rule brings a CAV to the SRZ; driving W99 it
            # decelerates at |u_min| like the HDVs)
            gentle = self.srz_approach_decel if not self.full else -self.u_min
            self._decel_after[route] = [
                gentle if after == "speed_reduction" else -self.u_min
                for after in [*kinds[1:], None]
            ]
        # full policy: per route and zone, how a plan continues past its merging zone in what
        # the CAV announces (it may have to brake for the next zone, the SRZ, on the way);
        # per route, since positions are along each route
        self._announce: dict[tuple[str, str], Callable[[Trajectory], Trajectory]] = {}
        # and up to where it is committed to it: the next control zone (None after the last)
        self._commit_end: dict[tuple[str, str], float | None] = {}
        if self.full:
            for route, zones in self.route_zones.items():
                v_after = self.exit_limits.get(route, zones[-1].limits.v_max) if zones else 0.0
                for rz, nxt in zip(zones, [*zones[1:], None], strict=True):
                    self._announce[(route, rz.name)] = self._exit_rule(rz, nxt, v_after)
                    self._commit_end[(route, rz.name)] = None if nxt is None else nxt.control_start
        # full policy with meter_next_zone: per (route, zone), the next zone it meters for
        self._metered_by: dict[tuple[str, str], _RouteZone] = {}
        # per metered zone: the vehicles between their zone before and it, with (predicted
        # control-zone entry, predicted merging time) there; the routes that reach it first
        # (their vehicles upstream of its control zone are predicted from their speeds)
        self._expected: dict[str, dict[int, tuple[float, float]]] = {}
        self._feeders: dict[str, list[tuple[int, _RouteZone]]] = {}
        self._expecting: dict[int, str] = {}
        # per feeder route: when its vehicles appeared in the network (the last RATE_WINDOW_S)
        self._insertions: dict[int, deque[float]] = {}
        self._first_seen = math.nan  # when the layer first saw the network [s]
        if self.full and self.meter_next_zone:
            for route, zones in self.route_zones.items():
                for rz, nxt in zip(zones, zones[1:], strict=False):
                    spec = self.coordinators[nxt.name].spec
                    if any(nxt.approach in pair for pair in spec.conflicts):
                        self._metered_by[(route, rz.name)] = nxt
                        self._expected.setdefault(nxt.name, {})
            codes = sorted(self.route_zones)
            for name in self._expected:
                self._feeders[name] = [
                    (codes.index(route), zones[0])
                    for route, zones in self.route_zones.items()
                    if zones and zones[0].name == name
                ]
                for code, _ in self._feeders[name]:
                    self._insertions[code] = deque()
        # full policy: per zone, the routes that reach it on its priority approach, whose
        # vehicles upstream of the control zone a CAV of the other approach leaves room for
        routes = sorted(self.route_zones)
        self._route_code = np.array([routes.index(r) for r in self.routes], dtype=np.int64)
        self._route_codes = self._route_code.tolist()  # (the same, to read one at a time)
        self._priority_routes: dict[str, list[tuple[int, str, _RouteZone]]] = {}
        for route, zones in self.route_zones.items():
            for rz in zones:
                if rz.approach == self.coordinators[rz.name].spec.priority:
                    entry = (routes.index(route), route, rz)
                    self._priority_routes.setdefault(rz.name, []).append(entry)
        # per priority route, the zones it has priority in (full policy)
        self._priority: dict[str, list[tuple[int, str, _RouteZone]]] = {}
        self._seen: set[int] = set()
        self._upstream_index = None
        if self.full:
            for name, coordinator in self.coordinators.items():
                if name in self._priority_routes:
                    coordinator.reservations = self._reservation_source(name)
            for entries in self._priority_routes.values():
                for entry in entries:
                    self._priority.setdefault(entry[1], []).append(entry)
        # the feasibility-enforcement stretches of inflexible priority approaches (full policy)
        self._approach_routes = (
            [e for es in self._priority_routes.values() for e in es] if self.full else []
        )
        # CAVs slowed there: their entry speed, where their control zone starts [m/s, m], and
        # whether `_slow_down` slowed them (at |u_min|; the rule before: APPROACH_DECEL_MPS2)
        self._approaching: dict[int, tuple[float, float, bool]] = {}
        # full policy with priority_slow_down: the stretches before a zone whose priority
        # approach cannot wait at its limit (`_can_wait`), where its CAVs slow down to the speed
        # from which they can when they may have to wait (`_slow_down`): route code, the zone
        # on that route, that speed [m/s], the other approach's route codes and the starts of
        # their merging zones [m]; and the CAVs that have decided
        self._waits: list[tuple[int, _RouteZone, float, np.ndarray, np.ndarray]] = []
        if self.full and self.priority_slow_down:
            for route, zones in self.route_zones.items():
                if not zones:
                    continue
                rz = zones[0]
                spec = self.coordinators[rz.name].spec
                length = rz.merge_start - rz.control_start
                if rz.approach != spec.right_of_way or spec.priority == rz.approach:
                    continue
                if _can_wait(rz.limits, length, self.answer_s):
                    continue
                others = [
                    (routes.index(r), z.merge_start)
                    for r, zs in self.route_zones.items()
                    for z in zs
                    if z.name == rz.name and z.approach != rz.approach
                ]
                cap = _wait_speed(rz.limits, -self.u_min, length, self.answer_s)
                others.sort()
                codes = np.array([c for c, _ in others], dtype=np.int64)
                starts = np.array([m for _, m in others], dtype=float)
                self._waits.append((routes.index(route), rz, cap, codes, starts))
        # the `_gathered` names of each wait's undecided CAVs (made once, not every step)
        self._undecided_names = [f"undecided {w}" for w in range(len(self._waits))]
        self._decided = np.zeros(len(self.routes), dtype=bool)
        # those that reached that speed: driving W99 with it as their maximum speed up to
        # their control zone
        self._waiting_capped: set[int] = set()
        # full policy: per route, the stretches before a speed cap (from the merging-zone exit
        # of the zone before the SRZ to its control zone: route code, start, end [m], arrival
        # speed [m/s]) where CAVs driving W99 get a falling maximum speed (`_ceiling`), and
        # the CAVs that have one now (with the end of their stretch)
        self._ceilings: list[tuple[int, float, float, float]] = []
        if self.full:
            for route, zones in self.route_zones.items():
                for rz, nxt in zip(zones, zones[1:], strict=False):
                    if nxt.v_terminal_max is not None and nxt.control_start > rz.merge_end:
                        code = routes.index(route)
                        arrival = self._arrival_speed(nxt)
                        self._ceilings.append((code, rz.merge_end, nxt.control_start, arrival))
        self._capped: dict[int, tuple[float, float]] = {}
        self._next_ceiling = 0.0
        self._held_minor: set[int] = set()  # held short of their merging zone (`_hold_minor`)
        # full policy: where no speed cap ends the zone, plans that would cross slower than
        # crossing_speed end at that speed if the limits allow (`trajectory.solve`)
        if self.full and self.crossing_speed:  # (None or 0: the free terminal speed)
            for zones in self.route_zones.values():
                for rz in zones:
                    if rz.v_terminal_max is None:
                        floors = self.coordinators[rz.name].crossing_speed_mps
                        floors[rz.approach] = min(self.crossing_speed, rz.limits.v_max)
                        self.coordinators[rz.name].speed_up = self.speed_up
        if self.full and self.accelerate_through:
            for zones in self.route_zones.values():
                for rz in zones:
                    if rz.v_terminal_max is None:
                        self.coordinators[rz.name].accelerate_through = True
        self._next_approach = 0.0
        self._network = (np.empty(0, dtype=np.int64), np.empty(0), np.empty(0))
        self._previous_of = _ByVehicle([], {})  # full policy: the speeds one step earlier
        self._emergency: set[int] = set()  # full policy: CAVs the braking guard holds
        # full policy: per (zone, approach), the reservations of the present step
        self._reserved: dict[tuple[str, str], tuple[float, tuple[Reservation, ...]]] = {}
        # full policy: per route, the speed CAVs are capped at from their insertion to their
        # first control zone, so that they arrive in a state from which they can wait there
        self.entry_caps: dict[str, float] = {}
        if self.full:
            decel = self.srz_approach_decel or -self.u_min
            for route, zones in self.route_zones.items():
                if not zones:
                    continue
                rz = zones[0]
                if rz.approach == self.coordinators[rz.name].spec.priority:
                    continue  # its vehicles cannot wait anyway: the others leave them room
                if any(w[0] == routes.index(route) for w in self._waits):
                    continue  # they slow down when they may have to wait (`_slow_down`)
                length = rz.merge_start - rz.control_start
                cap = _wait_speed(rz.limits, decel, length, self.answer_s)
                if cap < rz.limits.v_max:
                    self.entry_caps[route] = cap
        self._cursor = np.zeros(count, dtype=np.int64)
        first = {r: (b[0][0] if b else math.inf) for r, b in self._boundaries.items()}
        self.next_boundary = np.array([first[r] for r in self.routes], dtype=float)

    def _exit_rule(self, rz: _RouteZone, nxt: _RouteZone | None, v_after: float):
        """How a CAV's announced trajectory continues past zone ``rz`` (`with_exit`): through
        the merging zone at its terminal speed, then accelerating at u_max towards the
        next zone's speed, or braking at the gentle SRZ-approach deceleration so that it
        reaches the next control zone at a speed from which that zone's speed cap is
        reachable at |u_min| / 2 (28.2 m/s for the SRZ without a delay of the answers,
        `_arrival_speed`). After the last zone, towards
        ``v_after``, the limit of the road after it [m/s]."""
        decel = self.srz_approach_decel or -self.u_min
        accel = rz.limits.u_max
        if nxt is None:
            v_next, start = v_after, None
        else:
            v_next, start = self._arrival_speed(nxt), nxt.control_start

        through = self.accelerate_through and rz.v_terminal_max is None

        def extend(trajectory: Trajectory) -> Trajectory:
            return with_exit(
                trajectory, rz.merge_end, start, v_next, decel, -self.u_min, accel, through
            )

        return extend

    def _arrival_speed(self, nxt: _RouteZone) -> float:
        """The highest speed a CAV should enter zone ``nxt``'s control zone with (full
        policy): its limit; before a speed cap (the SRZ) the speed from which the cap is
        reachable at half the braking limit, 28.2 m/s for the SRZ: the plans' control is
        linear in time, so braking to the cap at 2.4 m/s^2 over the whole zone leaves them
        only a narrow window of merging times (they need close to u_min throughout). With a
        delay of the answers (`answer_s`) over the zone less what the CAV drives at that speed
        before it hears its plan (27.5 m/s for 0.5 s)."""
        if nxt.v_terminal_max is None:
            return nxt.limits.v_max
        length = nxt.merge_start - nxt.control_start
        v = _braking_entry(nxt.v_terminal_max, -self.u_min, length, self.answer_s)
        return min(nxt.limits.v_max, v)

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
        self._network = (index, positions, speeds)
        if index is not self._index_seen:  # the loop builds a new array when the set changes
            if self._insertions:
                self._count_insertions(now, index)
            self._slot = dict(zip(index.tolist(), range(len(index)), strict=True))
            self._index_seen = index
        if self.full:
            self._previous_of = _ByVehicle(previous_speeds, self._slot)
        # what the CAVs know of the HDVs (exact unless the communication is imperfect): their
        # zone entries, the yield checks and the vehicles upstream use it
        heard_p, heard_v = positions, speeds
        if self.channel is not None:
            heard_p, heard_v = self.channel.view(now, index, positions, speeds)
        self._heard = (index, heard_p, heard_v)
        self._heard_of = None
        # an HDV is taken into a zone as soon as it may truly be in it, and out of it only
        # once it surely has left (`Margins`); CAVs know their own positions
        entered = left = heard_p
        if self.margins is not None:
            m, hdv = self.margins, ~self._describe(index)[1]
            entered = np.where(hdv, heard_p + m.ahead_m(heard_v), heard_p)
            left = np.where(hdv, heard_p - m.position_m, heard_p)
        upcoming = self._gathered("boundary", index, lambda: self.next_boundary[index])
        for j in (entered >= upcoming).nonzero()[0]:
            self._handle_boundaries(
                now, int(index[j]), float(heard_p[j]), float(heard_v[j]),
                float(entered[j]), float(left[j]),
            )  # fmt: skip
        commands = self._pending
        self._pending = []
        commands += self._creep_guard(index, speeds, leader, previous_speeds)
        if self.full:
            commands += self._braking_guard(index, speeds, leader, previous_speeds)
            if self._ceilings:
                commands += self._ceiling(now)
            if self.minor_gives_way:
                commands += self._hold_minor(now)
        if self._waits:
            self._slow_down(index, positions, speeds)
        approach_due = bool(self._approaching) or (
            bool(self._approach_routes) and now >= self._next_approach
        )
        upstream_due = bool(self._priority) and index is not self._upstream_index
        if not (self._controlled or self._regainable or approach_due or upstream_due):
            return commands
        speed_of = _ByVehicle(speeds.tolist(), self._slot)
        positions_of = _ByVehicle(positions.tolist(), self._slot)
        for k, act in list(self._controlled.items()):
            v = speed_of.get(k)
            if v is None:
                continue
            command = self._command(now, k, act, v, leader, speed_of, positions_of)
            if command is not None:
                commands.append(command)
        if self._regainable:
            commands += self._regain(now, leader, speed_of, positions_of)
        if approach_due:
            commands += self._approach(now)
        if upstream_due:
            self._upstream_index = index
            self._new_upstream(now, *self._heard_dicts(positions_of, speed_of))
        commands += self._pending  # the releases and decelerations of this step's switches
        self._pending = []
        return commands

    def _gathered(self, name: str, index: np.ndarray, make: Callable[[], Any]):
        """``make()``, per-vehicle arrays for the vehicles of ``index``, kept until the set of
        vehicles changes or what they are made of changes (`_forget`)."""
        kept = self._kept.get(name)
        if kept is None or kept[0] is not index:
            kept = self._kept[name] = (index, make())
        return kept[1]

    def _forget(self, name: str) -> None:
        self._kept.pop(name, None)

    def _describe(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per vehicle of ``index``: its route's code, and whether it is a CAV. These change
        only with the set of vehicles in the network (a new index array), so they are worked
        out once per set, not once per guard and step."""
        return self._gathered(
            "description", index, lambda: (self._route_code[index], self._is_cav[index])
        )

    def _ceiling(self, now: float) -> list[tuple[str, float, int]]:
        """Arrive coordinable without a plan (full policy): a CAV that drives W99 on the
        stretch before a speed reduction zone (it lost its plan in the zone before, or a hold
        handed it back) gets, as its maximum speed, the exit rule's braking profile at the
        SRZ-approach deceleration down to the arrival speed at the control zone (28.2 m/s),
        once it is that fast; W99 still follows its leader under that ceiling. Without it
        such a CAV reached the SRZ at up to 35 m/s, with no feasible plan from there. Its
        maximum speed is given back where the stretch ends."""
        commands = []
        index, positions, speeds = self._network
        decel = self.srz_approach_decel or -self.u_min
        if now >= self._next_ceiling:  # new candidates every CEILING_INTERVAL_S
            self._next_ceiling = now + CEILING_INTERVAL_S
            codes, cavs = self._describe(index)
            for code, start, end, arrival in self._ceilings:
                mask = (codes == code) & cavs
                mask &= (positions >= start) & (positions < end)
                for j in mask.nonzero()[0]:
                    k = int(index[j])
                    if k in self._capped or k in self._controlled:
                        continue
                    p, v = float(positions[j]), float(speeds[j])
                    if v > _ceiling_speed(arrival, decel, end - p - v * self.step_s) - (
                        CEILING_MARGIN_MPS
                    ):
                        self._capped[k] = (end, arrival)
        for k, (end, arrival) in list(self._capped.items()):
            j = self._slot.get(k)
            if j is None or k in self._controlled or positions[j] >= end:
                del self._capped[k]
                if j is not None:
                    commands.append((self.vehicle_ids[k], self.cav_max_speed, MODE_MAX_SPEED))
                continue
            p, v = float(positions[j]), float(speeds[j])
            ceiling = _ceiling_speed(arrival, decel, end - p - v * self.step_s)
            commands.append((self.vehicle_ids[k], ceiling, MODE_MAX_SPEED))
        return commands

    def _hold_minor(self, now: float) -> list[tuple[str, float, int]]:
        """A CAV of a minor approach (the ramp, the roundabout's entry) that follows no plan
        and can still stop before its merging zone at |u_min| gets, as its maximum speed, the
        profile that stops it there (`GIVE_WAY_MARGIN_M` short of it) while a planned CAV of
        the priority approach may be in the merging zone near when it could be (W99 and
        SUMO's right of way still act under it); given back once none is. The priority CAVs
        then need not yield to it (`_gives_way`): without this, one CAV whose merging time
        lay beyond what it could take made the circulating CAVs yield, and their followers
        yield to them, the start of the roundabout's collapses."""
        commands = []
        index, positions, speeds = self._network
        cavs = self._cav_list
        held = set()
        for (zone, approach), group in self._uncoordinated.items():
            priority = self.coordinators[zone].spec.right_of_way
            if priority is None or approach == priority:
                continue
            windows = None  # worked out once a CAV of the group may need them (HDVs do not)
            for k, act in group.items():
                if not cavs[k]:
                    continue
                j = self._slot.get(k)
                if j is None:
                    continue
                rz = act.route_zone
                p, v = float(positions[j]), float(speeds[j])
                room = rz.merge_start - p - v * self.step_s - GIVE_WAY_MARGIN_M
                if room < 0.0 or v * v > -2.0 * self.u_min * room:
                    continue  # it can no longer stop: the others' yield checks see it
                length = rz.merge_end - rz.merge_start + self.vehicle_length
                early = now + quickest(rz.merge_start - p, v, rz.limits.v_max, rz.limits.u_max)
                late = now + quickest(rz.merge_start - p + length, v, rz.limits.v_max, 0.5)
                if windows is None:
                    windows = self._priority_windows(zone, priority)
                if any(
                    s - MINOR_MARGIN_S < late and e + MINOR_MARGIN_S > early for s, e in windows
                ):
                    held.add(k)
                    cap = math.sqrt(max(-2.0 * self.u_min * room, 0.0))
                    commands.append((self.vehicle_ids[k], cap, MODE_MAX_SPEED))
        for k in self._held_minor - held:
            if k in self._slot:
                commands.append((self.vehicle_ids[k], self.cav_max_speed, MODE_MAX_SPEED))
        self._held_minor = held
        return commands

    def _priority_windows(self, zone: str, priority: str) -> list[tuple[float, float]]:
        """When the planned CAVs of a zone's priority approach occupy its merging zone [s]."""
        windows = []
        for act in self._controlled.values():
            rz = act.route_zone
            if rz.name != zone or rz.approach != priority or act.mode is Mode.HOLDING:
                continue
            length = rz.merge_end - rz.merge_start + self.vehicle_length
            windows.append((act.plan.tm, act.plan.tm + length / max(act.plan.v_m, 0.5)))
        return windows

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
        slow = ((speeds > 0.0) & (speeds < CREEP_SPEED_MPS)).nonzero()[0]
        if not len(slow) and not self._guarded:
            return commands
        keep = self._describe(index)[1][slow]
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
            if self._held(k):
                continue
            vid = self.vehicle_ids[k]
            found = leader(vid)
            if found is not None and found[1] < self._creep_gap[k]:
                self._guarded.add(k)
                commands.append((vid, 0.0, MODE_GUARD))
        return commands

    def _braking_guard(self, index, speeds, leader, previous_speeds):
        """CAVs driving W99 that cannot stop behind their leader brake at the emergency
        deceleration (full policy).

        SUMO's W99 is not collision-free: behind a leader that brakes hard it may ask for no
        more than the vehicle's deceleration (then SUMO brakes at exactly that) and run into
        it. A CAV braking at its deceleration limit is looked at: if it could not stop behind
        its leader (assumed to go on braking at its present rate) at |u_min|, it is commanded
        to brake at the emergency deceleration (no SUMO checks) until it could.
        """
        commands = []
        for k in list(self._emergency):  # (`vehicle_left` drops those out of the network)
            vid = self.vehicle_ids[k]
            v = float(speeds[self._slot[k]])
            if not self._unsafe(k, vid, v, leader):
                self._emergency.discard(k)
                commands.append((vid, -1.0, MODE_RELEASE))
                continue
            commands.append((vid, max(0.0, v - self.emergency_decel * self.step_s), MODE_PLAN))
        # a CAV braking at 95 % of its deceleration or harder (HDVs: never)
        cavs = self._describe(index)[1]
        limit = self._gathered(
            "braking", index, lambda: np.where(cavs, -0.95 * self._decel[index], -np.inf)
        )
        accel = (speeds - previous_speeds) / self.step_s
        for j in ((speeds > 1.0) & (accel <= limit)).nonzero()[0]:
            k = int(index[j])
            if self._held(k):
                continue
            vid = self.vehicle_ids[k]
            v = float(speeds[j])
            if self._unsafe(k, vid, v, leader):
                self._emergency.add(k)
                commands.append((vid, max(0.0, v - self.emergency_decel * self.step_s), MODE_PLAN))
        return commands

    def _held(self, k: int) -> bool:
        """Whether a vehicle is under one of our speed commands already: a plan or a hold, a
        guard, or the slow-down before an inflexible zone (each holds it until it lets go)."""
        return (
            k in self._controlled
            or k in self._guarded
            or k in self._emergency
            or k in self._approaching
        )

    def _unsafe(self, k: int, vid: str, v: float, leader) -> bool:
        """Whether a CAV at speed v could not stop behind its leader at |u_min| (the leader
        assumed to go on braking at its present rate) [m/s]."""
        found = leader(vid)
        if found is None:
            return False
        leader_k = self._index_of.get(found[0], -1)
        j = self._slot.get(leader_k)
        if j is None:
            return False
        v_leader = float(self._network[2][j])
        a_leader = self._acceleration(leader_k, v_leader)
        return v > self._safe_speed(found[1], v_leader, min(a_leader, -BRAKING_LEADER_MPS2 - 1e-3))

    def _command(self, now, k, act, v, leader, speed_of, positions_of):
        """A commanded CAV's command for the next step (None if it left its plan: the release
        is among the pending commands)."""
        vid = self.vehicle_ids[k]
        mode = act.mode
        if mode is Mode.PLANNED:
            u = (v - act.last_speed) / self.step_s
            act.effort += 0.5 * u * u * self.step_s
            planned = self.controller.speed_command(act.plan, now + self.step_s)
        elif mode is Mode.HOLDING or self.accelerate_through:
            planned = act.announced.speed_at(now + self.step_s)
        else:
            planned = act.plan.v_m
        act.last_speed = v
        if mode is Mode.HOLDING and (act.commit_end is None or now >= act.hold_until):
            return self._hold(now, act, planned, leader, speed_of)
        # (the vehicle ahead was on a compatible plan just now: look again a little later)
        found = None if now < act.next_check else leader(vid)
        if found is not None:
            gap = found[1]
            leader_k = self._index_of.get(found[0], -1)
            leader_act = self.active.get(leader_k)
            # study.md 4.5: the rear-end constraint is active (gap <= delta); so that a
            # switch always comes in time, a gap too short to brake to the leader's speed at
            # u_min counts as active too; not towards a merging foe (`_merging_foe`).
            merging_foe = self._merging_foe(act, leader_act, positions_of[k])
            verdict = _UNPLANNED
            if self.full:
                verdict = self._verdict(now, act, v, gap, leader_k, leader_act, positions_of)
                if verdict == _TRUSTED:
                    act.next_check = now + TRUSTED_CHECK_S
                if verdict == _CONFLICT and not merging_foe:
                    if mode is Mode.PLANNED and self._plan_behind(
                        now, act, positions_of[k], v, gap, leader_act
                    ):
                        planned = self.controller.speed_command(act.plan, now + self.step_s)
                    elif mode is Mode.HOLDING:
                        self._leave_zone(act, now)  # to W99 for the rest of the stretch
                        return None
                    else:
                        self._record_switch(act, gap, found[0], leader_act)
                        self._switch(now, act, "rear_end", positions_of[k], v,
                                     "leader_plan_conflict")  # fmt: skip
                        return None
            if verdict in (_UNPLANNED, _OFF_PLAN) and not merging_foe:
                v_leader = speed_of.get(leader_k, 0.0)
                a_leader = self._acceleration(leader_k, v_leader)
                active = gap <= delta(v, self.gamma, self.phi) or planned > self._safe_speed(
                    gap, v_leader, a_leader
                )
                if active and mode is Mode.HOLDING:
                    self._leave_zone(act, now)
                    return None
                if active:
                    self._record_switch(act, gap, found[0], leader_act)
                    lost = self._rear_end_reason(now, act, leader_k, leader_act, verdict)
                    self._switch(now, act, "rear_end", positions_of[k], v, lost)
                    return None
        if mode is Mode.PLANNED:
            foe = self._yield_foe(now, act, act.plan, positions_of, speed_of)
            if foe is not None:
                lost = "yield_to_cav" if self._is_cav[foe] else "yield_to_hdv"
                self._record_switch(act, math.nan, self.vehicle_ids[foe], self.active.get(foe))
                self._switch(now, act, "yield", positions_of[k], v, lost)
                return None
        return vid, max(0.0, planned), MODE_PLAN

    def _merging_foe(self, act: _Active, leader_act: _Active | None, position: float) -> bool:
        """Whether the vehicle seen ahead is a coordinated CAV of the conflicting approach that
        is not on our lane yet: before our merging zone (with the full policy also in it, up
        to where the lanes join) the schedule keeps us apart (the lateral constraint)."""
        if leader_act is None or not _conflicting(leader_act, act):
            return False
        if act.mode is Mode.PLANNED:
            return leader_act.mode in (Mode.PLANNED, Mode.MERGING)
        rz = act.route_zone
        return (
            self.full
            and act.mode is Mode.MERGING
            and leader_act.mode in COMMANDED
            and position < rz.merge_start + rz.join_m
        )

    def _record_switch(self, act: _Active, gap: float, leader_id: str, leader_act) -> None:
        """The switch columns of the event: the first switch of the passage."""
        if act.event["switched"]:
            return
        act.event["switch_phase"] = act.mode.value
        act.event["switch_gap_m"] = gap
        act.event["switch_leader"] = leader_id
        act.event["switch_leader_mode"] = leader_act.mode.value if leader_act else "outside"

    def _rear_end_reason(self, now, act, leader_k, leader_act, verdict) -> str:
        """Why a rear-end switch lost the passage its coordination (`LOST_REASONS`)."""
        if now <= act.event["t0_s"] + 1e-9:
            return "entered_short"
        if leader_k < 0 or not self._is_cav[leader_k]:
            return "behind_hdv"
        if leader_act is None:
            return "leader_between_zones"
        if leader_act.mode in UNPLANNED:
            return "leader_uncoordinated"
        return "leader_off_plan" if verdict == _OFF_PLAN else "gap_at_delta"

    def _reservations(self, zone: str, approach: str, now: float) -> tuple[Reservation, ...]:
        """The vehicles of the zone's priority approach still upstream of its control zone
        (full policy), with the window in which they can reach the merging zone: a CAV of the
        other approach leaves them room (the order by earliest arrival: a main-road vehicle
        at 40 m/s can lose less than a second within the 150 m of its control zone)."""
        priority = self._priority_routes[zone]  # (the coordinators of these zones ask)
        if approach == priority[0][2].approach:
            return ()
        cached = self._reserved.get((zone, approach))
        if cached is not None and cached[0] == now:  # the network's state is the step's
            return cached[1]
        index, positions, speeds = self._network
        found = []
        codes = self._describe(index)[0]
        for code, route, prz in priority:
            for j in ((codes == code) & (positions < prz.control_start)).nonzero()[0]:
                found.append(
                    self._reservation(now, int(index[j]), route, prz, positions[j], speeds[j])
                )
        self._reserved[(zone, approach)] = (now, tuple(found))
        return tuple(found)

    def _reservation(self, now, k, route, prz: _RouteZone, position, v) -> Reservation:
        """One upstream vehicle's reservation (`_reservations`)."""
        limits = prz.limits
        v, position = float(v), float(position)
        late = now + (prz.merge_start - position) / max(v, limits.v_min)
        early = _fastest(now, position, v, prz.merge_start, limits).tm
        # the most it can do for a CAV merging ahead of it: brake at u_min through its
        # control zone (then go on as it would announce)
        start = self._braking_from(prz, v)
        slowest = _slowest(now, position, v, start, prz.merge_start, limits)
        follower, end = self._committed(route, prz, slowest)
        return Reservation(
            self.vehicle_ids[k], prz.approach, early, late, max(v, 0.1),
            follower, prz.merge_start, prz.join_m, end, slowest.tm,
        )  # fmt: skip

    def _braking_from(self, prz: _RouteZone, v: float) -> float:
        """Where a vehicle upstream of zone ``prz`` at speed v can start braking for a plan at
        the latest: it is seen in its control zone up to a step after it enters it, and hears
        its plan up to `answer_s` later [m]."""
        return prz.control_start + v * (self.step_s + self.answer_s)

    def _committed(self, route: str, prz: _RouteZone, trajectory: Trajectory):
        """A trajectory to zone ``prz`` continued as the CAV would announce it, and when that
        reaches the end of its commitment (the next control zone, or its merging-zone exit
        after its last zone) [s]."""
        announced = self._announce[(route, prz.name)](trajectory)
        commit_end = self._commit_end[(route, prz.name)]
        end_m = prz.merge_end if commit_end is None else commit_end
        return announced, announced.time_at(end_m, trajectory.tm, trajectory.tm + COMMIT_HORIZON_S)

    def _approach(self, now: float) -> list[tuple[str, float, int]]:
        """CAVs on the stretch before a zone whose priority approach cannot wait (full policy:
        the merge's main road at 40 m/s) slow down there when they could not keep delta
        behind the CAV of the other approach that merges ahead of them: to the highest
        control-zone entry speed from which they can (`_entry_speed`, every
        `APPROACH_INTERVAL_S`), braking at `APPROACH_DECEL_MPS2`, with SUMO's checks on.
        This is the feasibility-enforcement stretch of that approach; the others get their
        entry speed from their exit rules and the ramp's cap."""
        commands = []
        index, positions, speeds = self._network
        if now >= self._next_approach:
            self._next_approach = now + APPROACH_INTERVAL_S
            codes, cavs = self._describe(index)
            for code, route, prz in self._approach_routes:
                mask = (codes == code) & cavs & (positions < prz.control_start)
                for j in mask.nonzero()[0]:
                    k, v = int(index[j]), float(speeds[j])
                    slowed = k in self._approaching
                    if not slowed and self._held(k):
                        continue
                    # a CAV already slowed may speed up again, up to what still fits
                    ceiling = prz.limits.v_max if slowed else v
                    target = self._entry_speed(now, route, prz, float(positions[j]), v, ceiling)
                    if target is not None and (slowed or target < v - 0.05):
                        self._approaching[k] = (target, prz.control_start, False)
                    elif slowed:
                        del self._approaching[k]
                        commands.append((self.vehicle_ids[k], -1.0, MODE_RELEASE))
        for k, (target, control_start, waits) in list(self._approaching.items()):
            j = self._slot[k]  # (`vehicle_left` drops those out of the network)
            if positions[j] >= control_start:  # in its zone: its plan takes over, or W99
                del self._approaching[k]
                if k not in self._controlled:
                    commands.append((self.vehicle_ids[k], -1.0, MODE_RELEASE))
                continue
            v = float(speeds[j])
            if waits and v <= target + 1e-3:
                # slowed down to where it can wait (`_slow_down`): W99 follows its leader
                # from here, with that speed as its maximum (a speed command would push it
                # into a queue ahead once it drives slower than the target)
                del self._approaching[k]
                self._waiting_capped.add(k)
                commands.append((self.vehicle_ids[k], target, MODE_MAX_SPEED))
                commands.append((self.vehicle_ids[k], -1.0, MODE_RELEASE))
                continue
            decel = -self.u_min if waits else APPROACH_DECEL_MPS2
            commanded = max(target, v - decel * self.step_s)
            commands.append((self.vehicle_ids[k], commanded, MODE_APPROACH))
        return commands

    def _slow_down(self, index: np.ndarray, positions: np.ndarray, speeds: np.ndarray) -> None:
        """Arrive able to wait (full policy, ``priority_slow_down``): a CAV on the stretch
        before a zone whose priority approach cannot wait at its limit (the merge's main road
        at 40 m/s over 150 m) slows down, at |u_min| with SUMO's checks on, to the speed from
        which it can slow to v_min within the control zone (30.4 m/s), if it may have to wait
        there: a vehicle of the other approach is upstream of its merging zone, or the vehicle
        ahead of it before the merging zone is slower than it (by `SLOWER_AHEAD_MPS`). Looked
        at every step until the last point from which that braking still ends before the
        control zone; a CAV that passes it without a reason keeps its speed, and then no CAV
        of the other approach can come before it in the FIFO order (on the ramp CAVs are
        capped at 27.3 m/s: from insertion there to the control zone 100 m take 3.7 s, from
        the decision point on the main road 3.0 s; a ramp HDV at 40 m/s can). The zone is
        scheduled FIFO, as the study's zones are: so slowed, the approach can wait, and the
        order by earliest arrival with its reservations is not needed. A lone CAV is not
        slowed. A CAV that a guard holds (`_held`) is left to it and decides later."""
        codes, cavs = self._describe(index)
        b = -self.u_min
        for name, (code, rz, cap, other_codes, other_starts) in zip(
            self._undecided_names, self._waits, strict=True
        ):
            undecided = self._gathered(
                name, index, lambda c=code: (codes == c) & cavs & ~self._decided[index]
            )
            deciding = (undecided & (positions < rz.control_start)).nonzero()[0]
            if not len(deciding):
                continue
            waits = False
            if len(other_codes):
                at = np.searchsorted(other_codes, codes)  # (sorted: one per route)
                at = np.minimum(at, len(other_codes) - 1)
                other = (other_codes[at] == codes) & (positions < other_starts[at])
                waits = bool(other.any())
            lane = ((codes == code) & (positions < rz.merge_start)).nonzero()[0]
            lane = lane[np.argsort(positions[lane])]
            for j in deciding:
                k, v, p = int(index[j]), float(speeds[j]), float(positions[j])
                if self._held(k):
                    continue  # (the braking or creep guard has it; it decides after)
                place = int(np.searchsorted(positions[lane], p, side="right"))
                slower = place < len(lane) and speeds[lane[place]] < v - SLOWER_AHEAD_MPS
                if v > cap and (waits or slower):
                    self._approaching[k] = (cap, rz.control_start, True)
                    self._decide(k)
                elif p + max(v * v - cap * cap, 0.0) / (2.0 * b) + 2.0 * v * self.step_s >= (
                    rz.control_start
                ):
                    self._decide(k)  # it passes at its speed

    def _decide(self, k: int) -> None:
        """A CAV before an inflexible zone has decided whether to slow down (`_slow_down`)."""
        self._decided[k] = True
        for name in self._undecided_names:
            self._forget(name)

    def _entry_speed(self, now, route, prz: _RouteZone, position, v, ceiling) -> float | None:
        """The highest entry speed into the control zone, up to ``ceiling``, from which a CAV
        on the stretch before it can still keep delta behind the last planned CAV of the
        other approach, and behind the last planned CAV of its own lane (a CAV ahead that
        waits for the other approach is slow too), braking at u_min through the zone if need
        be (None: ``ceiling`` will do)."""
        coordinator = self.coordinators[prz.name]
        spec = coordinator.spec
        earliest = _fastest(now, position, v, prz.merge_start, prz.limits).tm
        before = [
            c
            for c in coordinator.queue
            if c.trajectory is not None
            and spec.conflicting(c.approach, prz.approach)
            and c.tm < earliest
        ]
        lane = [
            c for c in coordinator.queue if c.trajectory is not None and c.approach == prz.approach
        ]
        if not before and not lane:
            return None
        ahead = max(before, key=lambda c: c.tm) if before else None  # just ahead of it
        same = lane[-1] if lane else None  # the last of its lane to enter: physically ahead
        limits = prz.limits
        start = self._braking_from(prz, v)

        def keeps(follower, leader, from_s, end) -> bool:
            offset = (prz.merge_start + prz.join_m) - (leader.pz + leader.join_m)
            slack = gap_slack(
                follower, leader.trajectory, offset, self.vehicle_length, self.gamma,
                self.phi, from_s, max(from_s, end),
            )  # fmt: skip
            return slack >= RESERVATION_MARGIN_M

        def fits(v_entry: float) -> bool:
            slowest = _slowest(
                now, position, v, start, prz.merge_start, limits, v_entry, APPROACH_DECEL_MPS2
            )
            follower, end = self._committed(route, prz, slowest)
            if same is not None:
                entered = follower.time_at(start, now, slowest.tm)
                if not keeps(follower, same, entered, end):
                    return False
            if ahead is None or slowest.tm <= ahead.tm:
                return True
            # (behind it on the shared lane from where it reaches the point where the lanes
            # join, as in the planner's check)
            joined = join_time(ahead.tm, ahead.join_m, ahead.v_m)
            return keeps(follower, ahead, max(joined, now), end)

        if fits(ceiling):
            return None
        low, high = limits.v_min, ceiling
        if not fits(low):
            return low
        for _ in range(6):
            middle = 0.5 * (low + high)
            if fits(middle):
                low = middle
            else:
                high = middle
        return low

    def _new_upstream(self, now: float, positions_of, speed_of) -> None:
        """A vehicle has appeared upstream on a priority approach (full policy): the planned
        CAVs of the other approach whose plans leave it no room plan again while they can
        (their plans were made before it could be seen: from its insertion a main-road
        vehicle reaches the merge in 10 s, ramp plans look further ahead)."""
        index = self._network[0]
        current = set(index.tolist())
        new = current - self._seen
        self._seen = current
        for k in new:
            route = self.routes[k]
            for _code, route_name, prz in self._priority.get(route, ()):
                position = positions_of.get(k)
                if position is None or position >= prz.control_start:
                    continue
                reservation = self._reservation(
                    now, k, route_name, prz, position, speed_of.get(k, 0.0)
                )
                coordinator = self.coordinators[prz.name]
                for other in list(self._controlled.values()):
                    rz = other.route_zone
                    if rz.name != prz.name or rz.approach == prz.approach:
                        continue
                    if other.mode is not Mode.PLANNED or other.plan.tm <= now + COMMIT_S:
                        continue
                    vid = self.vehicle_ids[other.k]
                    if not coordinator.conflicts_with(vid, reservation):
                        continue
                    p, v = positions_of.get(other.k), speed_of.get(other.k)
                    if p is not None:
                        self._take_new_plan(now, other, p, v, ())

    def _reservation_source(self, zone: str):
        def reservations(approach: str, now: float) -> tuple[Reservation, ...]:
            return self._reservations(zone, approach, now)

        return reservations

    def _verdict(self, now, act, v, gap, leader_k, leader_act, positions_of) -> int:
        """Whether this CAV may rely on the vehicle ahead (full policy): it follows an
        announced trajectory (within the tolerance) that keeps the gap with our plan up to
        our merging-zone exit (checked once per pair of plans)."""
        if leader_act is None or leader_act.mode not in COMMANDED:
            return _UNPLANNED
        announced = leader_act.announced
        measured = positions_of.get(leader_k)
        if measured is None or measured < announced.position_at(now) - self.leader_tolerance_m:
            return _OFF_PLAN
        cached = act.trust.get(leader_k)
        if cached is not None and cached[0] is leader_act.plan:
            return cached[1]
        own = act.announced
        offset = self._leader(now, gap, own.position_at(now), announced).offset_m
        start = max(now, own.recovery_end or now)  # the recovery itself was checked by the planner
        if _conflicting(leader_act, act):
            # a CAV of the other approach is on our lane from where one of us joins the other's
            # (as in the planner's check, `joined_lane_from`)
            spec = self.coordinators[act.route_zone.name].spec
            plan, rz = act.plan, act.route_zone
            if rz.approach == spec.through:
                plan, rz = leader_act.plan, leader_act.route_zone
            start = max(now, join_time(plan.tm, rz.join_m, plan.v_m))
        ok = keeps_gap(
            own,
            announced,
            offset,
            self.vehicle_length,
            self.gamma,
            self.phi,
            start,
            max(act.window_end, start),
            CHECK_TOLERANCE_M,
        )
        verdict = _TRUSTED if ok else _CONFLICT
        act.trust[leader_k] = (leader_act.plan, verdict)
        if ok:
            leader_act.dependents.add(act.k)
            act.relies_on.add(leader_act)
        return verdict

    def _plan_behind(self, now, act, position, v, gap, leader_act) -> bool:
        """Plan again behind a vehicle whose announced trajectory conflicts with our plan
        (full policy); True if a plan was found and taken."""
        if self.answer_s > 0.0:
            return False  # it could not hear a new plan in time: it switches
        leaders = (self._leader(now, gap, position, leader_act.announced),)
        return self._take_new_plan(now, act, position, v, leaders)

    def _leader(self, now: float, gap: float, position: float, trajectory: Trajectory) -> Leader:
        """The vehicle a net ``gap`` ahead of a CAV at ``position`` now, moving on
        ``trajectory`` (in its own route coordinates), as a `Leader` in the CAV's [m]."""
        offset = gap + self.vehicle_length + position - trajectory.position_at(now)
        return Leader(trajectory, offset)

    def _take_new_plan(self, now, act, position, v, leaders, accept=None) -> bool:
        """Ask the coordinator for a new plan from the CAV's state now; adopt it if found. A
        CAV on its plan flies that until it can hear the new one (`ZoneCoordinator.answer_s`)."""
        coordinator = self.coordinators[act.route_zone.name]
        flown = act.plan.trajectory if act.mode is Mode.PLANNED else None
        new, moved = coordinator.replan(
            self.vehicle_ids[act.k], now, position, v, leaders, accept=accept, before=flown
        )
        if new is None:
            return False
        self._adopt(act, new, now, moved)
        return True

    def _adopt(self, act: _Active, new: Plan, now: float, moved: int) -> None:
        """A CAV takes a new plan (re-planned, or coordination regained): the plan columns of
        its event follow it; ``moved``: how many places it moved in the crossing order."""
        event = act.event
        _spend(act, now)
        event["planned_cost"] = event.get("cost_spent", 0.0) + new.cost()
        event["planned_tm_s"] = new.tm
        event["planned_vm_mps"] = new.v_m
        event["plan"] = new.case
        event["order_changes"] += moved
        event["replanned" if act.mode is Mode.PLANNED else "regained"] += 1
        self._move(act, Mode.PLANNED, now, plan=new)

    def _regain(self, now, leader, speed_of, positions_of) -> list[tuple[str, float, int]]:
        """CAVs that left their plan (or had none) plan again from their state once the
        reason is gone (full policy): the vehicle ahead follows a plan they can respect, or
        is far enough beyond delta to keep delta to it at its present speed, and no
        uncoordinated foe is in the way of the new crossing."""
        commands = []
        for k, act in list(self._regainable.items()):
            if now < act.next_regain:
                continue
            # each failed attempt waits a little longer for the next (up to 3 intervals)
            act.regain_attempts += 1
            act.next_regain = now + REGAIN_INTERVAL_S * min(act.regain_attempts, 3)
            position, v = positions_of.get(k), speed_of.get(k)
            if position is None:
                continue
            rz = act.route_zone
            if rz.merge_start - position < max(v, rz.limits.v_min) * REGAIN_MIN_TIME_S:
                self._regainable.pop(k, None)  # too close to its merging zone to plan
                continue
            leaders = ()
            found = leader(self.vehicle_ids[k])
            if found is not None:
                gap = found[1]
                leader_k = self._index_of.get(found[0], -1)
                leader_act = self.active.get(leader_k)
                if leader_act is not None and leader_act.mode in COMMANDED:
                    ahead = leader_act.announced
                elif gap < REGAIN_GAP_FACTOR * delta(v, self.gamma, self.phi):
                    continue  # the driver that forced it off its plan must be well ahead by now
                else:
                    ahead = _cruise(now, speed_of.get(leader_k, 0.0))
                leaders = (self._leader(now, gap, position, ahead),)

            own_arrival = now + (rz.merge_start - position) / max(v, rz.limits.v_min)

            def no_foe(plan: Plan, act=act, own_arrival=own_arrival) -> bool:
                # a plan that must brake hard at once, or wait much longer than the CAV's
                # own arrival at its speed, does not mean the reason is gone: the CAV would
                # crawl in front of the drivers behind it (on W99, they may not brake in time)
                if self._first_control(plan) < REGAIN_DECEL_FRACTION * self.u_min:
                    return False
                if plan.tm > own_arrival + REGAIN_DELAY_S:
                    return False
                return self._yield_foe(now, act, plan, positions_of, speed_of) is None

            if self._take_new_plan(now, act, position, v, leaders, no_foe):
                commands.append(
                    (
                        self.vehicle_ids[k],
                        self.controller.speed_command(act.plan, now + self.step_s),
                        MODE_PLAN,
                    )
                )
        return commands

    def _first_control(self, plan: Plan) -> float:
        """The control a plan starts with once it is heard (after the stretch before its
        answer, `answer_s`) [m/s^2]."""
        heard = plan.trajectory.t0 + self.answer_s - 1e-9
        return next((a.u0 for a in plan.trajectory.arcs if a.t_start >= heard), 0.0)

    def _hold(self, now, act, speed, leader, speed_of):
        """Past its merging zone, a CAV follows the trajectory it announced (full policy):
        up to the next control zone (the feasibility-enforcement stretch: the exit rule brings
        it there at a speed from which that zone's plans are feasible), and after its last
        zone while a CAV behind relies on it; unless its own leader makes that unsafe."""
        vid = self.vehicle_ids[act.k]
        if (not act.dependents and act.commit_end is None) or now >= act.hold_until:
            self._leave_zone(act, now)
            return None
        found = leader(vid)
        if found is not None:
            leader_k = self._index_of.get(found[0], -1)
            v_leader = speed_of.get(leader_k, 0.0)
            if speed > self._safe_speed(found[1], v_leader, self._acceleration(leader_k, v_leader)):
                self._leave_zone(act, now)
                return None
        return vid, speed, MODE_PLAN

    def _switch(
        self, now: float, act: _Active, reason: str, position: float, v: float, lost: str
    ) -> None:
        """Leave the plan ('rear_end': follow the vehicle ahead, 'yield': give way) and drive
        W99 with the plan's |u_min|; the release goes among the pending commands.

        W99 is the car-following model of study.md 4.6. A string-stable ACC law (constant time
        gap delta) that switched CAVs followed before discharged the roundabout entry's queue
        at 3.1 s per vehicle against W99's 2.7 s, and the high volume jammed (README,
        "Rear-end switch").
        """
        self.coordinators[act.route_zone.name].release(
            self.vehicle_ids[act.k], now, position, v, act.route_zone.limits.v_min
        )
        event = act.event
        _spend(act, now)
        if not event["switched"]:
            event["switched"] = True
            event["switch_time_s"] = now
            event["switch_reason"] = reason
        event["switches"] += 1
        event["lost_reason"] = lost
        event["coordinated"] = False
        self._move(act, Mode.FOLLOWING if reason == "rear_end" else Mode.YIELDING, now)
        self._set_decel(act.k, -self.u_min)

    def _move(self, act: _Active, mode: Mode, now: float, plan: Plan | None = None) -> None:
        """The one place that changes a vehicle's mode: it keeps the layer's sets (commanded,
        uncoordinated, regainable) and the reliances between plans consistent; a vehicle
        leaving our commands gets its release command. The coordinator's queue is kept by
        the callers' requests to it (`release`, `replan`)."""
        old = act.mode
        if mode not in TRANSITIONS[old]:
            raise ValueError(f"a vehicle cannot go from mode {old} to {mode}")
        k, key = act.k, _key(act.route_zone)
        if old in UNPLANNED:
            self._uncoordinated.get(key, {}).pop(k, None)
            self._regainable.pop(k, None)
        if mode is Mode.PLANNED:
            if old in UNPLANNED:
                act.last_speed = plan.trajectory.arcs[0].v0  # its speed now, for the effort
            act.plan = plan
            act.announced = self.coordinators[act.route_zone.name].announced(plan)
            act.event["plan_t0_s"] = plan.trajectory.t0
            act.event["recovery_end_s"] = plan.trajectory.recovery_end or math.nan
            act.trust.clear()
            self._drop_reliances(act)
            crossing = act.route_zone.merge_end - act.route_zone.merge_start
            act.window_end = plan.tm + crossing / max(plan.v_m, 0.1)
            if act.commit_end is not None:  # it flies its announced trajectory on to that point
                horizon = plan.tm + COMMIT_HORIZON_S
                reached = act.announced.time_at(act.commit_end, plan.tm, horizon)
                act.window_end = max(act.window_end, reached)
            self._guarded.discard(k)  # the plan takes over from the creep guard
            self._emergency.discard(k)
        elif mode in UNPLANNED:
            self._uncoordinated.setdefault(key, {})[k] = act
            self._drop_reliances(act)
            # (only after a human driver forced it off its plan: regaining after a CAV did
            # feeds the cascades, measured in docs/coordination.md)
            if self.full and self._is_cav[k] and act.event.get("lost_reason") in HUMAN_CAUSED:
                act.next_regain = now + REGAIN_INTERVAL_S
                act.regain_attempts = 0
                self._regainable[k] = act
        elif mode is Mode.HOLDING:
            # (it relies on the vehicle ahead up to the window end set with its plan)
            self._drop_reliances(act)
            act.trust.clear()
            act.hold_until = act.plan.tm + COMMIT_HORIZON_S
        if mode in COMMANDED:
            self._controlled[k] = act
        elif old in COMMANDED:
            self._controlled.pop(k, None)
            self._pending.append((self.vehicle_ids[k], -1.0, MODE_RELEASE))
        act.mode = mode
        if self.mode_listener is not None:
            self.mode_listener(k, mode)

    def _drop_reliances(self, act: _Active) -> None:
        """This vehicle's plan no longer relies on the ones ahead."""
        for other in act.relies_on:
            other.dependents.discard(act.k)
        act.relies_on.clear()

    def _set_decel(self, k: int, decel: float | None) -> None:
        """Give a CAV this deceleration, with a command if it has another one now (None,
        with ``srz_approach_decel`` None: leave it)."""
        if decel is None or not self._is_cav[k] or self._decel[k] == decel:
            return
        self._decel[k] = decel
        self._forget("braking")
        self._pending.append((self.vehicle_ids[k], decel, MODE_DECEL))

    def _acceleration(self, k: int, v: float) -> float:
        """A vehicle's acceleration over the last step [m/s^2] (0 if unknown, or with the
        legacy policy, which does not use it)."""
        if not self.full or k < 0:
            return 0.0
        previous = self._previous_of.get(k)
        return 0.0 if previous is None else (v - float(previous)) / self.step_s

    def _safe_speed(self, gap: float, v_leader: float, a_leader: float = 0.0) -> float:
        """Largest speed from which the CAV can brake at u_min to its leader's speed before
        the gap shrinks to gamma, after one step's reaction [m/s].

        The leader is assumed to hold its speed (a stopped leader is the worst case of this);
        assuming it may brake to a standstill at any moment (Krauss) would need about 150 m
        at 40 m/s, far more than delta, and would switch CAVs that are in no danger. With the
        full policy a leader that is braking now (``a_leader`` below -0.5 m/s^2) is assumed to
        go on braking at that rate to a standstill: the CAV must be able to stop behind it.
        """
        b = -self.u_min
        if self.full and a_leader < -BRAKING_LEADER_MPS2:
            stop = v_leader * v_leader / (-2.0 * a_leader)
            room = max(0.0, gap - self.gamma + stop)
            return max(0.0, -b * self.step_s + math.sqrt((b * self.step_s) ** 2 + 2 * b * room))
        room = max(0.0, gap - self.gamma - v_leader * self.step_s)
        return v_leader + max(
            0.0, -b * self.step_s + math.sqrt((b * self.step_s) ** 2 + 2 * b * room)
        )

    def _heard_dicts(self, positions_of, speed_of):
        """The positions and speeds by vehicle as the CAVs know them (`_heard`): the given
        exact ones when the communication is perfect."""
        if self.channel is None:
            return positions_of, speed_of
        if self._heard_of is None:
            _, p, v = self._heard
            self._heard_of = (
                _ByVehicle(p.tolist(), self._slot),
                _ByVehicle(v.tolist(), self._slot),
            )
        return self._heard_of

    def _yield_foe(self, now, act, plan, positions_of, speed_of) -> int | None:
        """An uncoordinated conflicting vehicle that may be in the merging zone with us on
        ``plan``, or None.

        With the full policy a CAV of the approach with the right of way does not yield to
        one that can still stop before the merging zone: that one gives way by SUMO's
        right-of-way rules (`_gives_way`)."""
        positions_of, speed_of = self._heard_dicts(positions_of, speed_of)
        margins = self.margins
        rz = act.route_zone
        window = None  # our occupancy, worked out only when there is a foe to compare with
        priority = self.full and rz.approach == self.coordinators[rz.name].spec.right_of_way
        # Coordinated vehicles are kept apart by the schedule; only the others are checked.
        # A stopped one is predicted at 0.5 m/s: a long occupancy, on the safe side.
        for foe in self._foes[_key(rz)]:
            for other_k, other in self._uncoordinated.get((rz.name, foe), {}).items():
                position = positions_of.get(other_k, None)
                if position is None:
                    continue
                speed = speed_of.get(other_k, 0.0)
                if priority and self._gives_way(other_k, other.route_zone, position, speed):
                    continue
                if window is None:
                    length = self.coordinators[rz.name].spec.merging_length_m + self.vehicle_length
                    window = plan.tm, plan.tm + length / max(plan.v_m, 0.5)
                window_start, window_end = window
                v = max(speed, 0.5)
                orz = other.route_zone
                if margins is not None and not self._is_cav[other_k]:
                    # an HDV's occupancy for every true state the bounds allow: as early as
                    # it can be there (furthest along, fastest), as late as it can leave
                    # (furthest back, slowest, predicted at 0.5 m/s at the least)
                    ahead = position + margins.ahead_m(speed)
                    fast = max(margins.fastest_mps(speed), 0.5)
                    back = position - margins.position_m
                    slow = max(margins.slowest_mps(speed), 0.5)
                    start = now + max(0.0, orz.merge_start - ahead) / fast
                    end = now + (orz.merge_end - back + self.vehicle_length) / slow
                elif position >= orz.merge_start:
                    start, end = now, now + (orz.merge_end - position + self.vehicle_length) / v
                else:
                    start = now + (orz.merge_start - position) / v
                    end = start + (orz.merge_end - orz.merge_start + self.vehicle_length) / v
                if start < window_end + YIELD_MARGIN_S and end > window_start - YIELD_MARGIN_S:
                    return other_k
        return None

    def _gives_way(self, k: int, rz: _RouteZone, position: float, speed: float) -> bool:
        """Whether an uncoordinated vehicle of a minor approach (driving W99 under SUMO's
        right-of-way rules) will give way to the priority approach: it can still stop before
        its merging zone at |u_min| (after one step, with a margin), and it is braking, or
        still twice that far away. Being able to stop is not enough: SUMO's gap acceptance
        lets a driver go when it judges the gap before a planned CAV large enough. A driver
        waiting at its yield line (slower than `WAITING_SPEED_MPS`) gives way: it starts only
        when that gap acceptance, which sees the CAV's approach, lets it; before, a stopped
        ramp CAV within 2 m of its line counted as one that cannot stop, and every main-road
        CAV yielded to it in turn."""
        if k in self._held_minor:
            return True  # held short of its merging zone (`_hold_minor`)
        reported = self.channel is not None and not self._is_cav[k]  # an HDV, as heard
        margins = self.margins if reported else None
        if margins is not None:  # the furthest along and fastest it may truly be
            position, speed = position + margins.ahead_m(speed), margins.fastest_mps(speed)
        if speed < WAITING_SPEED_MPS and position < rz.merge_start:
            return True  # waiting at its yield line: it goes only when SUMO judges the gap
        room = rz.merge_start - position - speed * self.step_s - GIVE_WAY_MARGIN_M
        if room < 0.0 or speed * speed > -2.0 * self.u_min * room:
            return False
        # (braking is told from the speeds of two steps: not from reports that may be stale)
        braking = not reported and self._acceleration(k, speed) < -BRAKING_LEADER_MPS2
        return braking or speed * speed <= -self.u_min * room

    def _skipped(self, rz: _RouteZone) -> frozenset[str]:
        """For a CAV entering on a zone's priority approach (full policy): the queued
        uncoordinated vehicles of the other approach that will give way to it by the rules,
        so its merging time does not wait for them."""
        if not self.full or rz.approach != self.coordinators[rz.name].spec.right_of_way:
            return frozenset()
        _, positions, speeds = self._heard
        skipped = []
        for foe in self._foes[_key(rz)]:
            for other_k, other in self._uncoordinated.get((rz.name, foe), {}).items():
                j = self._slot.get(other_k)
                if j is not None and self._gives_way(
                    other_k, other.route_zone, float(positions[j]), float(speeds[j])
                ):
                    skipped.append(self.vehicle_ids[other_k])
        return frozenset(skipped)

    # ------------------------------------------------------------------ boundaries

    def _handle_boundaries(
        self,
        now: float,
        k: int,
        position: float,
        speed: float,
        entered: float,
        left: float,
    ) -> None:
        """Process the zone boundaries a vehicle has passed; ``entered`` and ``left`` are the
        positions to compare with entries and with exits (``position`` but for HDVs whose
        reported state may be off: `Margins`)."""
        route = self.routes[k]
        points = self._boundaries[route]
        while self._cursor[k] < len(points):
            at, zone_i, kind = points[self._cursor[k]]
            if (left if kind == EXIT_MERGING else entered) < at:
                break
            rz = self.route_zones[route][zone_i]
            if kind == ENTER_CONTROL:
                self._enter(now, k, rz, max(position, at), speed)
            elif kind == ENTER_MERGING:
                self._reach_merging(now, k, max(position, at), speed, at)
            else:
                self._exit(now, k, self._decel_after[route][zone_i])
            self._cursor[k] += 1
        self.next_boundary[k] = (
            points[self._cursor[k]][0] if self._cursor[k] < len(points) else math.inf
        )
        self._forget("boundary")

    def _enter(self, now: float, k: int, rz: _RouteZone, position: float, speed: float) -> None:
        previous = self.active.get(k)
        before = None  # what it flies until it can have heard its plan (`answer_s`)
        if previous is not None:  # still holding for a CAV behind in the zone before
            if previous.mode is Mode.HOLDING and previous.commit_end is not None:
                before = previous.announced  # committed to it up to this control zone
            self._leave_zone(previous, now)
        route = self.routes[k]
        if k in self._waiting_capped:  # its control zone: the maximum speed is lifted
            self._waiting_capped.discard(k)
            self._pending.append((self.vehicle_ids[k], self.cav_max_speed, MODE_MAX_SPEED))
        if route in self.entry_caps and rz is self.route_zones[route][0] and self._is_cav[k]:
            # its entry cap has done its work: its plan (and W99 after it) take over
            self._pending.append((self.vehicle_ids[k], self.cav_max_speed, MODE_MAX_SPEED))
        coordinator = self.coordinators[rz.name]
        kind = self.kinds[k]
        vid = self.vehicle_ids[k]
        commit_end = self._commit_end.get((route, rz.name))
        if self._expecting.get(k) is not None:
            self._expected[self._expecting.pop(k)].pop(k, None)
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
            announce=self._announce.get((route, rz.name)) if kind == "cav" else None,
            commit_end_m=commit_end,
            skip=self._skipped(rz) if kind == "cav" else frozenset(),
            not_before=self._not_before(now, route, rz, position, speed) if kind == "cav" else None,
            before=before,
        )
        for other_id, new in replans.items():  # (planned CAVs not yet committed to their t^m)
            other = self.active.get(self._index_of[other_id])
            if other is not None and other.mode is Mode.PLANNED:
                self._adopt(other, new, now, 1)
        nxt = self._metered_by.get((route, rz.name))
        if nxt is not None:  # where it will be in the next zone's order (`_predicted_slot`)
            entry_s, own = self._arrival_model(now, rz, nxt, position, speed)(crossing.tm)
            slot = self._predicted_slot(now, nxt, entry_s)
            self._expected[nxt.name][k] = (entry_s, own if slot is None else max(own, slot))
            self._expecting[k] = nxt.name
        case = "estimate"
        if kind == "cav":
            case = plan.case if plan is not None else "infeasible"
        lost = "hdv" if kind != "cav" else ("unfinished" if plan is not None else "infeasible")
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
            "coordinated": False,
            "lost_reason": lost,
            "switches": 0,
            "regained": 0,
            "order_changes": 1 if plan is not None and plan.case.startswith("resequenced") else 0,
        }
        self.events.append(event)
        act = _Active(k, rz, event, None, None, last_speed=speed, commit_end=commit_end)
        self.active[k] = act
        if plan is not None:
            self._move(act, Mode.PLANNED, now, plan=plan)
        else:
            self._move(act, Mode.FREE, now)
            if self.full:
                self._set_decel(k, -self.u_min)  # it drives W99 in the zone, like a switched CAV

    def _not_before(self, now, route, rz: _RouteZone, position, speed) -> float | None:
        """Metering (``meter_next_zone``): the earliest merging time at zone ``rz`` from
        which the CAV, crossing it and flying its announced trajectory on, reaches the next
        zone's merging zone no earlier than its predicted slot there, less ``meter_slack_s``;
        None where that asks for no delay. A target later than the slowest plan the limits
        allow (the v_min bound) is cut to that bound: the CAV then waits there as long as it
        can, and the rest of the wait falls to the next zone.

        A CAV that must wait in the roundabout's 150 m control zone crosses slowly (it cannot
        speed up there, and one that slows down cannot accelerate back within u_max), and the
        CAVs behind it cannot cross faster: a burst of arrivals ends in a queue of crossings
        at v_min, whose capacity is below the high volume's demand. Taken in the SRZ's
        control zone instead, where 500 veh/h cross, the delay costs no capacity.

        The predicted slot is a headway after the last of the next zone's FIFO order ahead
        of it: the vehicles in its queue (at their merging times), those of this route
        between the two zones (at their predicted arrivals, `_expected`), and those of the
        other approaches upstream of its control zone that will enter it first (at their
        present speeds), each a headway after the one before (`_predicted_slot`)."""
        nxt = self._metered_by.get((route, rz.name))
        if nxt is None:
            return None
        arrival = self._arrival_model(now, rz, nxt, position, speed)
        lim = rz.limits
        distance = rz.merge_start - position
        v0 = max(speed, lim.v_min)
        lo = now + distance / min(v0, lim.v_max)
        entry0, reach0 = arrival(lo)
        slot = self._predicted_slot(now, nxt, entry0)
        if slot is None:
            return None
        target = slot - self.meter_slack_s
        if reach0 >= target:
            return None
        hi = now + 3.0 * distance / (2.0 * lim.v_min + v0)  # the v_min bound (models.md 4.3)
        if arrival(hi)[1] <= target:
            return hi
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if arrival(mid)[1] < target else (lo, mid)
        return hi

    def _count_insertions(self, now: float, index: np.ndarray) -> None:
        """Record the feeder routes' vehicles that appeared since the last step."""
        if math.isnan(self._first_seen):
            self._first_seen = now
        seen, codes = self._slot, self._route_codes  # (the slots of the last step's vehicles)
        for k in index.tolist():
            if k not in seen:
                times = self._insertions.get(codes[k])
                if times is not None:
                    times.append(now)

    def _feeder_rate(self, code: int, now: float) -> float:
        """The flow of a feeder route over the last `RATE_WINDOW_S` (at least a vehicle a
        minute, over at least the first minute) [veh/s]."""
        times = self._insertions[code]
        while times and times[0] < now - RATE_WINDOW_S:
            times.popleft()
        seen = min(RATE_WINDOW_S, max(now - self._first_seen, 60.0)) if times else 60.0
        return max(len(times), 1) / seen

    def _headway_at(self, nxt: _RouteZone) -> float:
        """The headway of crossings at zone ``nxt`` at its crossing speed [s]."""
        v_c = min(self.crossing_speed or nxt.limits.v_max, nxt.limits.v_max)
        return (delta(v_c, self.gamma, self.phi) + self.vehicle_length) / v_c

    def _arrival_model(self, now, rz: _RouteZone, nxt: _RouteZone, position, speed):
        """For a merging time at ``rz``: when the CAV enters ``nxt``'s control zone and
        reaches its merging zone, undelayed there. Through ``rz``'s merging zone at the
        plan's terminal speed (the free-terminal-speed optimum's, (3 D / T - v0) / 2, within
        [v_min, the zone's cap]), then at u_max towards the next zone's arrival speed, then
        its control zone at the speed it entered with (plans do not accelerate there,
        models.md 4.3)."""
        lim = rz.limits
        distance = rz.merge_start - position
        v0 = max(speed, lim.v_min)
        cap = rz.v_terminal_max or lim.v_max
        v_next = self._arrival_speed(nxt)
        accel = lim.u_max
        crossing = rz.merge_end - rz.merge_start
        stretch = nxt.control_start - rz.merge_end
        control = nxt.merge_start - nxt.control_start

        def arrival(tm: float) -> tuple[float, float]:
            v_t = min(max(0.5 * (3.0 * distance / max(tm - now, 1e-6) - v0), lim.v_min), cap)
            t = tm + crossing / v_t
            if v_next <= v_t:
                v_cz = v_t
                t += stretch / v_t
            else:
                v_cz = min(v_next, math.sqrt(v_t * v_t + 2.0 * accel * stretch))
                run_up = (v_cz * v_cz - v_t * v_t) / (2.0 * accel)
                t += (v_cz - v_t) / accel + (stretch - run_up) / v_cz
            return t, t + control / v_cz

        return arrival

    def _predicted_slot(self, now: float, nxt: _RouteZone, entry_s: float) -> float | None:
        """The earliest merging time at zone ``nxt`` for a vehicle entering its control zone
        at ``entry_s`` (`_not_before`); None if nothing is ahead of it."""
        queue = self.coordinators[nxt.name].queue
        h = self._headway_at(nxt)
        last = max((c.tm for c in queue), default=-math.inf)
        ahead = [v for v in self._expected[nxt.name].values() if v[0] < entry_s]
        index, positions, speeds = self._network
        codes = self._describe(index)[0]
        for code, prz in self._feeders[nxt.name]:
            for j in ((codes == code) & (positions < prz.control_start)).nonzero()[0]:
                v = max(float(speeds[j]), prz.limits.v_min)
                enter = now + (prz.control_start - float(positions[j])) / v
                if enter < entry_s:
                    ahead.append((enter, now + (prz.merge_start - float(positions[j])) / v))
        for code, prz in self._feeders[nxt.name]:
            # and those not yet seen that will enter first, at the flow measured on their road
            # (inserted at its start at its limit; the adjacent road's 200 m show a vehicle
            # some 10 s before the roundabout, a CAV entering the SRZ's control zone is 20 s
            # from it)
            v = prz.limits.v_max
            rate = self._feeder_rate(code, now)
            unseen = round(rate * max(entry_s - prz.control_start / v - now, 0.0))
            for i in range(unseen):
                inserted = now + (i + 0.5) / rate
                ahead.append((inserted + prz.control_start / v, inserted + prz.merge_start / v))
        for _enter, own in sorted(ahead):
            last = max(own, last + h)
        return None if last == -math.inf else last + h

    def _reach_merging(self, now, k, position, speed, merge_start) -> None:
        act = self.active.get(k)
        if act is None:
            return
        # interpolate the crossing within the step (positions are end-of-step)
        realised = now - (position - merge_start) / max(speed, 1e-3)
        act.event["realised_tm_s"] = realised
        if act.mode is Mode.PLANNED:
            # the part of this last step that was still inside the control zone
            u = (speed - act.last_speed) / self.step_s
            inside = 1.0 - (position - merge_start) / max(speed * self.step_s, 1e-9)
            act.effort += 0.5 * u * u * self.step_s * min(max(inside, 0.0), 1.0)
            act.event["realised_cost"] = act.effort
            on_time = abs(realised - act.plan.tm) <= ON_TIME_S
            act.event["coordinated"] = on_time
            act.event["lost_reason"] = "" if on_time else "late"
            self._move(act, Mode.MERGING, now)
        elif act.mode in UNPLANNED:
            self._regainable.pop(k, None)

    def _exit(self, now: float, k: int, decel_after: float | None) -> None:
        """A vehicle left its merging zone: released (or, with the full policy, following
        its announced trajectory on to the next zone, or while a CAV behind
        relies on it: `_hold`), and with the deceleration of the stretch ahead (the gentler
        one on the way to an SRZ, where a CAV must arrive in a state its plan can brake
        from)."""
        act = self.active.get(k)
        holds = act is not None and act.mode is Mode.MERGING and self.full
        if holds and (act.dependents or act.commit_end is not None):
            self._move(act, Mode.HOLDING, now)
            return
        if act is not None:
            self._leave_zone(act, now)
        self._set_decel(k, decel_after)

    def _leave_zone(self, act: _Active, now: float, release: bool = True) -> None:
        """A vehicle leaves its zone (past its merging zone, at the end of a hold, or out of
        the network): out of the coordinator's queue and every set; a commanded one is
        released unless ``release`` is False (it enters another zone in the same step)."""
        k = act.k
        self.active.pop(k, None)
        self.coordinators[act.route_zone.name].leave(self.vehicle_ids[k])
        self._uncoordinated.get(_key(act.route_zone), {}).pop(k, None)
        self._regainable.pop(k, None)
        self._drop_reliances(act)
        act.dependents.clear()
        if self.mode_listener is not None:
            self.mode_listener(k, None)
        if self._controlled.pop(k, None) is not None and release:
            self._pending.append((self.vehicle_ids[k], -1.0, MODE_RELEASE))
            if act.mode is Mode.HOLDING:  # (the full policy's stretches all have |u_min|)
                self._set_decel(k, -self.u_min)

    def vehicle_left(self, k: int) -> None:
        """A vehicle left the network: drop it from any zone it was in."""
        self._guarded.discard(k)
        self._emergency.discard(k)
        self._approaching.pop(k, None)
        self._capped.pop(k, None)
        self._waiting_capped.discard(k)
        if self._expecting.get(k) is not None:
            self._expected[self._expecting.pop(k)].pop(k, None)
        act = self.active.get(k)
        if act is not None:
            self._leave_zone(act, math.nan, release=False)


def _spend(act: _Active, now: float) -> None:
    """Book the control effort a planned CAV's plan spent until now (it leaves the plan)."""
    if act.mode is Mode.PLANNED:
        event = act.event
        event["cost_spent"] = event.get("cost_spent", 0.0) + act.plan.trajectory.cost_until(now)


def _conflicting(one: _Active, other: _Active) -> bool:
    """Whether two vehicles are in the same zone on different approaches."""
    return (
        one.route_zone.name == other.route_zone.name
        and one.route_zone.approach != other.route_zone.approach
    )


def _key(rz: _RouteZone) -> tuple[str, str]:
    return rz.name, rz.approach


def _fastest(now: float, position: float, v: float, pz: float, limits: Limits) -> Trajectory:
    """The quickest way from (position, v) to pz: at u_max up to v_max, then cruising; its
    tm is the arrival at pz."""
    distance = pz - position
    v = min(v, limits.v_max)
    ramp = (limits.v_max**2 - v * v) / (2.0 * limits.u_max)
    if ramp >= distance:
        t = (math.sqrt(v * v + 2.0 * limits.u_max * distance) - v) / limits.u_max
        pieces = [(t, limits.u_max, 0.0)]
    else:
        accelerating = (limits.v_max - v) / limits.u_max
        pieces = [(accelerating, limits.u_max, 0.0), ((distance - ramp) / limits.v_max, 0.0, 0.0)]
    arcs = chain_arcs(now, position, v, pieces)
    return Trajectory(arcs or (Arc(now, now + 1e-6, position, v, 0.0, 0.0),), "fastest")


def _slowest(
    now: float,
    position: float,
    v: float,
    control_start: float,
    pz: float,
    limits: Limits,
    v_entry: float | None = None,
    decel: float = 0.0,
) -> Trajectory:
    """The slowest way from (position, v) upstream of a control zone to pz: braking at
    ``decel`` to ``v_entry`` first (if given and lower), holding the speed to the control
    zone, then braking at u_min (to v_min at most); its tm is the arrival at pz."""
    v = max(min(v, limits.v_max), limits.v_min)
    pieces = []
    entry = v
    if v_entry is not None and v_entry < v and decel > 0:
        entry = max(v_entry, limits.v_min)
        pieces.append(((v - entry) / decel, -decel, 0.0))
        position_after = position + (v * v - entry * entry) / (2.0 * decel)
    else:
        position_after = position
    b, length = -limits.u_min, pz - control_start
    pieces.append((max(control_start - position_after, 0.0) / entry, 0.0, 0.0))
    if entry * entry - limits.v_min**2 >= 2.0 * b * length:
        pieces.append(((entry - math.sqrt(entry * entry - 2.0 * b * length)) / b, -b, 0.0))
    else:
        braking = (entry - limits.v_min) / b
        ramp = (entry * entry - limits.v_min**2) / (2.0 * b)
        pieces += [(braking, -b, 0.0), ((length - ramp) / limits.v_min, 0.0, 0.0)]
    arcs = chain_arcs(now, position, v, pieces)
    return Trajectory(arcs or (Arc(now, now + 1e-6, position, v, 0.0, 0.0),), "slowest")


def _ceiling_speed(arrival: float, decel: float, room: float) -> float:
    """The braking profile's speed ``room`` metres before the end of the stretch [m/s]."""
    return math.sqrt(arrival * arrival + 2.0 * decel * max(room, 0.0))


def _cruise(now: float, v: float) -> Trajectory:
    """A vehicle at position 0 at ``now`` that holds its speed v (a prediction) [m/s]."""
    return Trajectory((Arc(now, now + 1.0, 0.0, v, 0.0, 0.0),), "cruise")


def _limits_between(spans, start_m: float, end_m: float) -> list[float]:
    """Speed limits of a route's lanes overlapping [start, end); lanes under 1 m (the
    straight-through junctions between two limits) are left out [m/s]."""
    return [
        s.speed_limit_mps
        for s in spans
        if s.end_m > start_m and s.start_m < end_m and s.length_m >= 1.0
    ]


def _wait_speed(limits: Limits, decel: float, length: float, lead: float = 0.0) -> float:
    """The highest control-zone entry speed from which braking at ``decel`` reaches v_min
    within the zone's ``length``: sqrt(v_min^2 + 2 decel L) [m/s] (30.4 m/s at |u_min| over
    150 m, 27.3 m/s at 2.4 m/s^2); after holding it for ``lead`` (`_braking_entry`)."""
    return _braking_entry(limits.v_min, 2.0 * decel, length, lead)


def _braking_entry(v_end: float, c: float, length: float, lead: float) -> float:
    """The highest speed v that, held for ``lead`` and then braked from at c / 2 over the
    rest of ``length``, ends at ``v_end``: v^2 = v_end^2 + c (L - v lead) [m/s]. A CAV that
    waits up to ``lead`` for its coordinator's answer drives that long on what it did
    (`ZoneCoordinator.answer_s`), so its plan has the rest of the control zone."""
    if lead <= 0.0:
        return math.sqrt(v_end**2 + c * length)
    b = c * lead
    return 0.5 * (-b + math.sqrt(b * b + 4.0 * (v_end**2 + c * length)))


def _can_wait(limits: Limits, length: float, lead: float = 0.0) -> bool:
    """Whether a vehicle entering a control zone of this ``length`` at the limit can slow to
    v_min within it at u_min (the merge's main road at 40 m/s over 150 m cannot:
    1,575 > 900 m^2/s^2; from 30.4 m/s it can), after ``lead`` at its speed."""
    return limits.v_max <= _wait_speed(limits, -limits.u_min, length, lead)


def _inflexible_priority(
    zone,
    right_of_way: str | None,
    route_zones: dict[str, list[_RouteZone]],
    slow_down: bool = False,
    lead: float = 0.0,
) -> str | None:
    """The zone's approach with the ``right_of_way`` if its vehicles cannot wait
    (`_can_wait`); the CAVs of the other approach then leave room for its vehicles still
    upstream, and its CAVs go first when they can (full policy). None otherwise: at the
    roundabout the ring's vehicles (25 m/s) can wait, and giving them the first slots starves
    the entry.

    With ``slow_down`` (scenario field ``coordination.priority_slow_down``) the CAVs of a route
    that reaches the zone first slow down before it when they may have to wait
    (`ControlLayer._slow_down`): such routes do not make the approach inflexible."""
    approach = right_of_way
    for zones in route_zones.values():
        for place, rz in enumerate(zones):
            if rz.name != zone.name or rz.approach != approach or (slow_down and place == 0):
                continue
            if not _can_wait(rz.limits, rz.merge_start - rz.control_start, lead):
                return approach
    return None


def build_control_layer(
    scenario, corridor, demand, controller: Controller | None = None, seed: int = 0
):
    """A control layer for a scenario's corridor and a run's demand table; ``seed`` draws
    the faults of an imperfect communication (`cavcoord.control.communication`)."""
    v = scenario.vehicles
    coordination = scenario.coordination
    slow_down = coordination.policy == "full" and coordination.priority_slow_down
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
                    approach=corridor.approaches[(route, zone.name)],
                    control_start=zone.control_start_m,
                    merge_start=zone.merge_start_m,
                    merge_end=zone.merge_end_m,
                    limits=Limits(v.u_min_mps2, v.u_max_mps2, v.v_min_mps, v_max),
                    v_terminal_max=terminal,
                    join_m=joins[(route, zone.name)],
                )
            )
        route_zones[route] = items
    channel = margins = None
    if not scenario.communication.perfect:
        is_hdv = demand["kind"].to_numpy() != "cav"
        channel = Channel(scenario.communication, is_hdv, scenario.simulation.step_s, seed)
        if scenario.communication.margins:
            hdv = vehicle_types(scenario).hdv
            margins = channel.margins(float(hdv["accel"]), float(hdv["emergencyDecel"]))
    answer_s = 0.0  # the longest a CAV may wait for its coordinator's answer
    if channel is not None and scenario.communication.delays_answers:
        answer_s = channel.staleness_s
    zones = []
    for zone in scenario.intervals():
        right_of_way = corridor.right_of_way[zone.name]
        zones.append(
            ZoneSpec(
                zone.name,
                zone.kind,
                zone.merging_length_m,
                corridor.conflicts(zone.name),
                # after a merge, a roundabout entry and a T the approaches share one lane
                joins_lane=corridor.joins_lane[zone.name],
                vehicle_length_m=v.length_m,
                priority=_inflexible_priority(zone, right_of_way, route_zones, slow_down, answer_s),
                through=corridor.through[zone.name],
                right_of_way=right_of_way,
            )
        )
    return ControlLayer(
        channel=channel,
        margins=margins,
        answer_s=answer_s,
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
        guard_hdvs=v.hdv_creep_guard and v.hdv_model == "W99",  # a W99 artefact
        hdv_standstill_m=v.hdv_min_gap_m,
        srz_approach_decel=v.cav_decel_mps2,
        policy=scenario.coordination.policy,
        emergency_decel=v.emergency_decel_mps2,
        exit_limits={
            route: corridor.route_spans[route][-1].speed_limit_mps for route in corridor.route_zones
        },
        leader_tolerance_m=scenario.coordination.leader_tolerance_m,
        crossing_speed=scenario.coordination.crossing_speed_mps,
        priority_slow_down=slow_down,
        speed_up=coordination.speed_up_to_cross,
        minor_gives_way=coordination.minor_gives_way,
        accelerate_through=coordination.accelerate_through,
        meter_next_zone=coordination.meter_next_zone,
        meter_slack_s=coordination.meter_slack_s,
    )
