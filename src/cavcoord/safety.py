"""Surrogate safety measures of a run, from every simulation step (issue 14, item 1).

`LaneLeaders` finds every vehicle's leader from the positions read in bulk each step: the
vehicles are sorted along each lane (junction lanes included), and the front-most vehicle of a
lane looks along its own route's next lanes, up to `LOOKAHEAD_M`. `SafetyMeter` accumulates,
per vehicle and per zone of the vehicle's position (control zone and merging zone of each
scenario zone, or between zones):

- the gap ratio gap / delta(v), delta(v) = gamma + phi v the rear-end safety distance of the
  study (models.md 4.1) at the follower's own speed, its minimum and the time spent below 1;
  the same yardstick is applied to human drivers;
- the time-to-collision gap / (v - v_leader) while closing in (faster than `CLOSING_MPS`), its
  minimum and the time spent
  below 1.5 s and 3 s (shares of all vehicle-time there);
- the hardest braking (the most negative speed change per step over the step) and the time
  spent braking harder than the CAVs' plans may (u_min);
- at each zone that two approaches share, the post-encroachment time of every vehicle that
  enters the merging zone after one of the other approach: its entry minus the last exit of
  a vehicle of another approach that entered before it (negative: both were inside at once);
  the two side roads of a four-leg crossing pass each other and are not paired. Entries and
  exits are interpolated within the step. A pair counts for the kind of the later vehicle, the
  one that took the gap.

Choices where the issue is silent: a vehicle without a leader within the look-ahead counts in
the vehicle-time but has no gap or TTC; the gap is the net bumper gap; every step of the run
counts, warm-up included (a safety measure should hide nothing); the leader is the one on
the follower's lanes, so at a junction a vehicle of the other approach becomes the leader
once it is on a lane of the follower's route (the merging zone's lateral conflict is what the
PET measures). SUMO's own leader (``getLeader``) agrees with this one on plain lanes; near
junctions SUMO also reports vehicles that approach the same lane through a foe link
(`tests/test_safety.py`).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pyarrow as pa

from cavcoord.control.layer import LOOKAHEAD_M
from cavcoord.network import Corridor

TTC_THRESHOLDS_S = (1.5, 3.0)
CLOSING_MPS = 0.01  # a TTC counts while the follower closes in faster than this [m/s]
OUTSIDE = "between zones"
BATCH_STEPS = 300  # steps measured in one NumPy pass (30 s; a few MB at 3x the high volume)
ROUTE_BIG = 1.0e7  # route code x this + position: one sorted key over all routes [m]

SAFETY_COLUMNS = {
    "kind": pa.string(),
    "zone": pa.string(),
    "vehicle_time_s": pa.float64(),
    "following_time_s": pa.float64(),
    "min_gap_ratio": pa.float64(),
    "below_delta_s": pa.float64(),
    "min_ttc_s": pa.float64(),
    "ttc_below_1_5_s": pa.float64(),
    "ttc_below_3_s": pa.float64(),
    "hardest_braking_mps2": pa.float64(),
    "braking_beyond_u_min_s": pa.float64(),
    "pet_pairs": pa.int64(),
    "pet_min_s": pa.float64(),
    "pet_p5_s": pa.float64(),
    "pet_median_s": pa.float64(),
    "pet_below_1_s": pa.int64(),
}
ENCROACHMENT_COLUMNS = {
    "zone": pa.string(),
    "vehicle_id": pa.string(),
    "kind": pa.string(),
    "approach": pa.string(),
    "entry_s": pa.float64(),
    "exit_s": pa.float64(),
    "other_id": pa.string(),
    "other_kind": pa.string(),
    "other_exit_s": pa.float64(),
    "pet_s": pa.float64(),
}


class LaneLeaders:
    """Leaders and net gaps of all vehicles in the network from their route positions."""

    def __init__(self, corridor: Corridor, route_names: list[str], lookahead_m: float) -> None:
        lanes: dict[str, int] = {}
        starts, lane_of, route_of, lengths = [], [], [], []
        first_span, last_span = [], []
        for code, route in enumerate(route_names):
            spans = corridor.route_spans[route]
            first_span.append(len(starts))
            for span in spans:
                starts.append(code * ROUTE_BIG + span.start_m)
                lane_of.append(lanes.setdefault(span.lane_id, len(lanes)))
                route_of.append(code)
                lengths.append(span.length_m)
            last_span.append(len(starts) - 1)
        self.lane_count = len(lanes)
        self._key = np.array(starts)
        self._lane = np.array(lane_of, dtype=np.int64)
        self._start = self._key - ROUTE_BIG * np.array(route_of, dtype=np.float64)
        self._last = np.array(last_span, dtype=np.int64)
        # per span: the spans that follow it on its route within the look-ahead (padded with
        # a span index of -1) and how far their starts are past this span's start [m]
        following: list[list[tuple[int, float]]] = []
        for g, code in enumerate(route_of):
            ahead, offset = [], lengths[g]
            h = g + 1
            while h <= last_span[code] and offset <= lookahead_m + lengths[g]:
                ahead.append((h, offset))
                offset += lengths[h]
                h += 1
            following.append(ahead)
        width = max(1, max(len(a) for a in following))
        self._next = np.full((len(starts), width), -1, dtype=np.int64)
        self._next_offset = np.full((len(starts), width), np.inf)
        for g, ahead in enumerate(following):
            for j, (h, offset) in enumerate(ahead):
                self._next[g, j] = h
                self._next_offset[g, j] = offset
        self._lookahead = lookahead_m

    def find(
        self,
        route_code: np.ndarray,
        position: np.ndarray,
        length: np.ndarray,
        group: np.ndarray | None = None,
        groups: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(leader row or -1, net gap [m] or inf) for every row.

        ``route_code`` indexes the routes given at construction, ``position`` is each front
        bumper's distance along its route and ``length`` each vehicle's length [m]. Rows of
        different ``group`` (0 .. groups - 1: the steps of a batch) never lead each other.
        """
        n = len(position)
        leader = np.full(n, -1, dtype=np.int64)
        gap = np.full(n, np.inf)
        if n == 0:
            return leader, gap
        if group is None:
            group = np.zeros(n, dtype=np.int64)
        span = np.searchsorted(self._key, route_code * ROUTE_BIG + position, side="right") - 1
        span = np.minimum(span, self._last[route_code])
        lane = self._lane[span]
        local = position - self._start[span]
        slot = group * (self.lane_count + 1) + lane  # one per step and lane
        order = np.lexsort((local, slot))
        slot_sorted, local_sorted = slot[order], local[order]
        same = slot_sorted[1:] == slot_sorted[:-1]
        followers, leaders = order[:-1][same], order[1:][same]
        leader[followers] = leaders
        gap[followers] = local[leaders] - length[leaders] - local[followers]
        # the front-most vehicle of each lane looks at the rear-most one of the lanes ahead
        front = np.ones(n, dtype=bool)
        front[:-1] = ~same
        rear = np.ones(n, dtype=bool)
        rear[1:] = ~same
        width = self.lane_count + 1  # the last lane: "no span"
        rear_local = np.full(groups * width, np.inf)
        rear_row = np.full(groups * width, -1, dtype=np.int64)
        rear_local[slot_sorted[rear]] = local_sorted[rear]
        rear_row[slot_sorted[rear]] = order[rear]
        heads = order[front]
        ahead = self._next[span[heads]]  # (heads, spans ahead)
        ahead_lane = np.where(ahead >= 0, self._lane[ahead], self.lane_count)
        ahead_slot = group[heads, None] * width + ahead_lane
        reach = self._next_offset[span[heads]] + rear_local[ahead_slot]
        best = np.argmin(reach, axis=1)
        rows = np.arange(len(heads))
        found = np.isfinite(reach[rows, best])
        heads, best, rows = heads[found], best[found], rows[found]
        ahead_rows = rear_row[ahead_slot[rows, best]]
        net = reach[rows, best] - length[ahead_rows] - local[heads]
        near = net <= self._lookahead
        leader[heads[near]] = ahead_rows[near]
        gap[heads[near]] = net[near]
        return leader, gap


class SafetyMeter:
    """Accumulates the surrogate safety measures over a run's steps (module docstring)."""

    def __init__(
        self,
        corridor: Corridor,
        routes: np.ndarray,
        kinds: np.ndarray,
        length_m: float,
        gamma_m: float,
        phi_s: float,
        u_min_mps2: float,
        step_s: float,
    ) -> None:
        self.route_names = sorted(corridor.route_lengths_m)
        code_of = {r: c for c, r in enumerate(self.route_names)}
        self.route_code = np.array([code_of[r] for r in routes], dtype=np.int64)
        self.kinds = np.asarray(kinds)
        count = len(routes)
        self.length = np.full(count, float(length_m))
        self.leaders = LaneLeaders(corridor, self.route_names, LOOKAHEAD_M)
        self.gamma, self.phi, self.step_s = gamma_m, phi_s, step_s
        self.u_min = u_min_mps2
        # zones by their order on the test route; zone code 0 is "between zones"
        self.zone_names = [OUTSIDE] + [z.name for z in corridor.zones]
        z_of = {name: j for j, name in enumerate(self.zone_names)}
        cuts, codes = [], []
        for c, route in enumerate(self.route_names):
            cuts.append(c * ROUTE_BIG - 1.0)
            codes.append(0)
            for zone in sorted(corridor.route_zones.get(route, []), key=lambda z: z.merge_start_m):
                cuts += [c * ROUTE_BIG + zone.control_start_m, c * ROUTE_BIG + zone.merge_end_m]
                codes += [z_of[zone.name], 0]
        self._zone_cut = np.array(cuts)
        self._zone_code = np.array(codes, dtype=np.int64)
        zones = len(self.zone_names)
        self.zones = zones
        shape = count * zones
        self.vehicle_time = np.zeros(shape)
        self.following_time = np.zeros(shape)
        self.min_ratio = np.full(shape, np.inf)
        self.below_delta = np.zeros(shape)
        self.min_ttc = np.full(shape, np.inf)
        self.ttc_below = [np.zeros(shape) for _ in TTC_THRESHOLDS_S]
        self.hardest = np.full(shape, np.inf)
        self.beyond_u_min = np.zeros(shape)
        # merging-zone boundaries of the zones two approaches share, for the PET
        self._shared = self._shared_zones(corridor)
        self._compatible = corridor.compatible
        self._boundaries: list[list[tuple[float, int, int]]] = []  # per route code
        for route in self.route_names:
            marks = []
            for zone in corridor.route_zones.get(route, []):
                if zone.name in self._shared:
                    z = z_of[zone.name]
                    marks += [(zone.merge_start_m, z, 0), (zone.merge_end_m, z, 1)]
            self._boundaries.append(sorted(marks))
        width = max(1, max(len(m) for m in self._boundaries))
        self._marks = np.full((len(self.route_names), width), np.inf)
        self._mark_zone = np.zeros((len(self.route_names), width), dtype=np.int64)
        self._mark_exit = np.zeros((len(self.route_names), width), dtype=np.int64)
        for code, marks in enumerate(self._boundaries):
            for j, (mark, zone, which) in enumerate(marks):
                self._marks[code, j] = mark
                self._mark_zone[code, j] = zone
                self._mark_exit[code, j] = which
        self.last_position = np.full(count, np.nan)
        self.crossings: dict[tuple[int, int], list[float]] = {}  # (vehicle, zone) -> [in, out]
        self._batch: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    @staticmethod
    def _shared_zones(corridor: Corridor) -> dict[str, dict[str, str]]:
        """The zones that routes reach from different approaches: zone -> route -> its
        approach (`Corridor.approaches`, as in events.parquet)."""
        approach: dict[str, dict[str, str]] = {}
        for route, zones in corridor.route_zones.items():
            for zone in zones:
                approach.setdefault(zone.name, {})[route] = corridor.approaches[(route, zone.name)]
        return {z: a for z, a in approach.items() if len(set(a.values())) > 1}

    def step(
        self,
        now: float,
        index: np.ndarray,
        position: np.ndarray,
        speed: np.ndarray,
        start_speed: np.ndarray,
    ) -> None:
        """Add one step: the vehicles in the network (demand index), their positions and
        speeds after the step, and their speeds before it (the speed after it for a vehicle
        inserted in this step) [m, m/s]; ``now`` is the step's time label [s]. The steps are
        measured in batches of `BATCH_STEPS` (one NumPy pass over all their rows); the arrays
        must not be changed afterwards (the run loop makes new ones every step)."""
        self._batch.append((now, index, position, speed, start_speed))
        if len(self._batch) >= BATCH_STEPS:
            self._measure()

    def _measure(self) -> None:
        """Measure the batched steps at once: every row is a vehicle at a step."""
        batch, self._batch = self._batch, []
        if not batch:
            return
        dt = self.step_s
        counts = np.array([len(b[1]) for b in batch])
        index = np.concatenate([b[1] for b in batch])
        if not len(index):
            return
        now = np.repeat(np.array([b[0] for b in batch]), counts)
        group = np.repeat(np.arange(len(batch)), counts)
        position = np.concatenate([b[2] for b in batch])
        speed = np.concatenate([b[3] for b in batch])
        start_speed = np.concatenate([b[4] for b in batch])
        cells = len(self.vehicle_time)
        codes = self.route_code[index]
        zone = self._zone_code[
            np.searchsorted(self._zone_cut, codes * ROUTE_BIG + position, side="right") - 1
        ]
        cell = index * self.zones + zone
        self.vehicle_time += dt * np.bincount(cell, minlength=cells)
        accel = (speed - start_speed) / dt
        np.minimum.at(self.hardest, cell, accel)
        self.beyond_u_min += dt * np.bincount(cell[accel < self.u_min - 1e-6], minlength=cells)
        leader, gap = self.leaders.find(codes, position, self.length[index], group, len(batch))
        has = leader >= 0
        f, v, g = cell[has], speed[has], gap[has]
        self.following_time += dt * np.bincount(f, minlength=cells)
        ratio = g / (self.gamma + self.phi * v)
        np.minimum.at(self.min_ratio, f, ratio)
        self.below_delta += dt * np.bincount(f[ratio < 1.0], minlength=cells)
        closing = v - speed[leader[has]]
        with np.errstate(divide="ignore", invalid="ignore"):
            ttc = np.where(closing > CLOSING_MPS, np.maximum(g, 0.0) / closing, np.inf)
        np.minimum.at(self.min_ttc, f, ttc)
        for below, threshold in zip(self.ttc_below, TTC_THRESHOLDS_S, strict=True):
            below += dt * np.bincount(f[ttc < threshold], minlength=cells)
        self._crossings(now, index, codes, position)

    def _crossings(self, now, index, codes, position) -> None:
        """Record where the batch's rows crossed a shared merging zone's entry or exit,
        interpolated within the step (a vehicle inserted past a mark is not seen crossing)."""
        order = np.argsort(index, kind="stable")  # by vehicle, then step
        k, p, c, t = index[order], position[order], codes[order], now[order]
        before = np.empty_like(p)
        before[1:] = p[:-1]
        first = np.ones(len(k), dtype=bool)
        first[1:] = k[1:] != k[:-1]
        before[first] = self.last_position[k[first]]
        last = np.ones(len(k), dtype=bool)
        last[:-1] = first[1:]
        self.last_position[k[last]] = p[last]
        for j in range(self._marks.shape[1]):
            mark = self._marks[c, j]
            hit = np.flatnonzero((before < mark) & (p >= mark))
            for r in hit.tolist():
                m, b = mark[r], before[r]
                at = t[r] - self.step_s + self.step_s * (m - b) / (p[r] - b)
                key = (int(k[r]), int(self._mark_zone[c[r], j]))
                self.crossings.setdefault(key, [math.nan, math.nan])[self._mark_exit[c[r], j]] = (
                    float(at)
                )

    # ------------------------------------------------------------------ results

    def encroachments(self, vehicle_ids: np.ndarray) -> pa.Table:
        """One row per vehicle that entered a shared merging zone after a vehicle of another
        approach had entered it (`ENCROACHMENT_COLUMNS`)."""
        self._measure()
        rows = []
        by_zone: dict[int, list[tuple[float, float, int]]] = {}
        for (k, zone), (entry, leave) in self.crossings.items():
            if not math.isnan(entry):
                by_zone.setdefault(zone, []).append((entry, leave, k))
        for zone, visits in sorted(by_zone.items()):
            name = self.zone_names[zone]
            approach_of = self._shared[name]
            passing = self._compatible.get(name, frozenset())  # pairs whose paths never meet
            visits.sort()
            last_exit: dict[str, tuple[float, int]] = {}  # approach -> latest exit so far
            for entry, leave, k in visits:
                mine = approach_of[self.route_names[self.route_code[k]]]
                others = [
                    e
                    for a, e in last_exit.items()
                    if a != mine and frozenset((a, mine)) not in passing
                ]
                if others:
                    other_exit, other = max(others)
                    rows.append(
                        {
                            "zone": name,
                            "vehicle_id": str(vehicle_ids[k]),
                            "kind": str(self.kinds[k]),
                            "approach": mine,
                            "entry_s": entry,
                            "exit_s": leave,
                            "other_id": str(vehicle_ids[other]),
                            "other_kind": str(self.kinds[other]),
                            "other_exit_s": other_exit,
                            "pet_s": entry - other_exit,
                        }
                    )
                if not math.isnan(leave):
                    previous = last_exit.get(mine)
                    if previous is None or leave > previous[0]:
                        last_exit[mine] = (leave, k)
        if not rows:
            return pa.table({k: pa.array([], type=t) for k, t in ENCROACHMENT_COLUMNS.items()})
        return pa.Table.from_pylist(rows, schema=pa.schema(ENCROACHMENT_COLUMNS))

    def per_vehicle(self) -> dict[str, np.ndarray]:
        """Each vehicle's minimum gap ratio and TTC and its hardest braking over its whole
        route (NaN where it never had a leader, or never moved in the network)."""
        self._measure()
        shape = (-1, self.zones)

        def lowest(values: np.ndarray) -> np.ndarray:
            low = values.reshape(shape).min(axis=1)
            return np.where(np.isfinite(low), low, np.nan)

        return {
            "min_gap_ratio": lowest(self.min_ratio),
            "min_ttc_s": lowest(self.min_ttc),
            "hardest_braking_mps2": lowest(self.hardest),
        }

    def table(self, encroachments: pa.Table) -> pa.Table:
        """The measures per vehicle kind ('all', 'hdv', 'cav') and zone (each zone, between
        zones, and 'all') (`SAFETY_COLUMNS`)."""
        self._measure()
        pet = encroachments.to_pandas()
        zone_of = np.tile(np.arange(self.zones), len(self.route_code))
        kind_of = np.repeat(self.kinds, self.zones)
        rows = []
        for kind in ("all", "hdv", "cav"):
            in_kind = np.ones(len(kind_of), bool) if kind == "all" else kind_of == kind
            for z, name in [*enumerate(self.zone_names), (None, "all")]:
                mask = in_kind if z is None else in_kind & (zone_of == z)
                mine = pet if kind == "all" else pet[pet["kind"] == kind]
                if z is not None:
                    mine = mine[mine["zone"] == name]
                rows.append(self._row(kind, name, mask, mine["pet_s"].to_numpy()))
        return pa.Table.from_pylist(rows, schema=pa.schema(SAFETY_COLUMNS))

    def _row(self, kind: str, zone: str, mask: np.ndarray, pet: np.ndarray) -> dict:
        def low(values: np.ndarray) -> float:
            chosen = values[mask]
            value = chosen.min() if len(chosen) else math.inf
            return float(value) if math.isfinite(value) else math.nan

        return {
            "kind": kind,
            "zone": zone,
            "vehicle_time_s": float(self.vehicle_time[mask].sum()),
            "following_time_s": float(self.following_time[mask].sum()),
            "min_gap_ratio": low(self.min_ratio),
            "below_delta_s": float(self.below_delta[mask].sum()),
            "min_ttc_s": low(self.min_ttc),
            "ttc_below_1_5_s": float(self.ttc_below[0][mask].sum()),
            "ttc_below_3_s": float(self.ttc_below[1][mask].sum()),
            "hardest_braking_mps2": low(self.hardest),
            "braking_beyond_u_min_s": float(self.beyond_u_min[mask].sum()),
            "pet_pairs": len(pet),
            "pet_min_s": float(pet.min()) if len(pet) else math.nan,
            "pet_p5_s": float(np.percentile(pet, 5)) if len(pet) else math.nan,
            "pet_median_s": float(np.median(pet)) if len(pet) else math.nan,
            "pet_below_1_s": int((pet < 1.0).sum()),
        }


def safety_summary(table: pd.DataFrame) -> dict:
    """The measures for run.json: kind -> zone -> measure (rounded; None for no value); time
    shares as fractions of the vehicle-time there."""
    out: dict = {}
    for row in table.to_dict("records"):
        time_s = row["vehicle_time_s"]

        def share(column: str, row=row, time_s=time_s):
            return round(row[column] / time_s, 6) if time_s > 0 else None

        def value(column: str, row=row):
            x = row[column]
            return None if x is None or not math.isfinite(x) else round(float(x), 4)

        out.setdefault(row["kind"], {})[row["zone"]] = {
            "vehicle_time_s": round(time_s, 1),
            "min_gap_ratio": value("min_gap_ratio"),
            "below_delta_share": share("below_delta_s"),
            "min_ttc_s": value("min_ttc_s"),
            "ttc_below_1_5_share": share("ttc_below_1_5_s"),
            "ttc_below_3_share": share("ttc_below_3_s"),
            "hardest_braking_mps2": value("hardest_braking_mps2"),
            "braking_beyond_u_min_share": share("braking_beyond_u_min_s"),
            "pet_pairs": int(row["pet_pairs"]),
            "pet_min_s": value("pet_min_s"),
            "pet_median_s": value("pet_median_s"),
        }
    return out
