"""Study metrics: pure functions on a run's tables, and their comparison with the baseline.

Which vehicles count: those of one route (the test route by default) scheduled at or after the
warm-up time. Travel time, fuel economy and average speed are taken over the vehicles that
completed the route (``status == "arrived"``); vehicles still running at the end and vehicles
SUMO could not insert are counted, not averaged. The unserved share is also given for every
road (``unserved_share_<route>``): a queue on an adjacent road that reaches the road's start
keeps vehicles out of the network there, not on the test route.

- fuel economy = total distance / total fuel [km/L] (a fleet figure, so that a long trip
  weighs more than a short one, as distance per fuel of the whole flow);
- average speed = total distance / total travel time [m/s] (space-mean speed of the flow);
- travel time statistics over the vehicles' own travel times [s];
- the speed profile: each vehicle's speed interpolated at the centre of every position bin,
  averaged over vehicles (a profile over space, so a queued vehicle counts once per bin, not
  once per second spent in it).

Changes against the baseline pair every run with the 0 % run of the same volume and seed, and
are summarised over seeds as mean, standard deviation and a 95 % t-interval.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from cavcoord.fuel import fuel_economy_km_per_l, km_per_l_to_mpg
from cavcoord.network import ROUTE_MAIN

KINDS = ("all", "hdv", "cav")
CHANGE_COLUMNS = {
    "fuel_economy_change_pct": "fuel_economy_km_per_l",
    # the same change by SUMO's own emission model (`Fuel.sumo_emission_class`)
    "fuel_economy_sumo_change_pct": "fuel_economy_sumo_km_per_l",
    "travel_time_change_pct": "travel_time_mean_s",
    "average_speed_change_pct": "average_speed_mps",
}


def selected_vehicles(
    vehicles: pd.DataFrame, warmup_s: float = 0.0, route: str = ROUTE_MAIN
) -> pd.DataFrame:
    """The vehicles of ``route`` scheduled at or after the warm-up [s]."""
    return vehicles[(vehicles["route"] == route) & (vehicles["scheduled_s"] >= warmup_s)]


def arrived_vehicles(
    vehicles: pd.DataFrame, warmup_s: float = 0.0, route: str = ROUTE_MAIN
) -> pd.DataFrame:
    """The `selected_vehicles` that completed their route (those the figures average over)."""
    chosen = selected_vehicles(vehicles, warmup_s, route)
    return chosen[chosen["status"] == "arrived"]


def _of_kind(table: pd.DataFrame, kind: str) -> pd.DataFrame:
    return table if kind == "all" else table[table["kind"] == kind]


def run_metrics(
    vehicles: pd.DataFrame,
    events: pd.DataFrame | None = None,
    warmup_s: float = 0.0,
    route: str = ROUTE_MAIN,
) -> pd.DataFrame:
    """One row per vehicle kind ("all", "hdv", "cav") with the run's figures."""
    chosen = selected_vehicles(vehicles, warmup_s, route)
    after_warmup = vehicles[vehicles["scheduled_s"] >= warmup_s]
    roads = sorted(after_warmup["route"].unique())
    switched_ids: set[str] = set()
    if events is not None and len(events):
        switched_ids = set(events.loc[events["switched"].astype(bool), "vehicle_id"])
    rows = []
    for kind in KINDS:
        group = _of_kind(chosen, kind)
        done = group[group["status"] == "arrived"]
        distance = float(done["distance_m"].sum())
        fuel = float(done["fuel_ml"].sum())
        time_total = float(done["travel_time_s"].sum())
        times = done["travel_time_s"].to_numpy(dtype=float)
        economy = float(fuel_economy_km_per_l(distance, fuel))
        # SUMO's estimate, where the run has one (NaN otherwise)
        # (NaN if any arrived vehicle lacks it: a partial sum would overstate the economy)
        sumo_fuel = (
            float(done["fuel_sumo_ml"].sum(min_count=len(done)))
            if "fuel_sumo_ml" in done
            else np.nan
        )
        sumo_economy = float(fuel_economy_km_per_l(distance, sumo_fuel))

        def pct(q: float, times=times) -> float:
            return float(np.percentile(times, q)) if len(times) else np.nan

        rows.append(
            {
                "kind": kind,
                "scheduled": len(group),
                "arrived": len(done),
                "running": int((group["status"] == "running").sum()),
                "unserved": int(group["unserved"].sum()),
                "unserved_share": float(group["unserved"].mean()) if len(group) else np.nan,
                "switched": int(group["vehicle_id"].isin(switched_ids).sum()),
                "distance_m": distance,
                "fuel_ml": fuel,
                "fuel_economy_km_per_l": economy,
                "fuel_economy_mpg": float(km_per_l_to_mpg(economy)),
                "fuel_sumo_ml": sumo_fuel,
                "fuel_economy_sumo_km_per_l": sumo_economy,
                "travel_time_mean_s": float(times.mean()) if len(times) else np.nan,
                "travel_time_std_s": float(times.std(ddof=1)) if len(times) > 1 else np.nan,
                "travel_time_median_s": pct(50),
                "travel_time_p10_s": pct(10),
                "travel_time_p90_s": pct(90),
                "travel_time_p95_s": pct(95),
                "average_speed_mps": distance / time_total if time_total > 0 else np.nan,
                # every road's share of vehicles SUMO could not insert (study.md 2: report
                # the unserved share of every run), for this kind
                **{
                    f"unserved_share_{road}": _unserved_share(after_warmup, road, kind)
                    for road in roads
                },
            }
        )
    return pd.DataFrame(rows)


def _unserved_share(vehicles: pd.DataFrame, road: str, kind: str) -> float:
    group = _of_kind(vehicles[vehicles["route"] == road], kind)
    return float(group["unserved"].mean()) if len(group) else np.nan


def speed_profile(
    trajectories: pd.DataFrame,
    vehicles: pd.DataFrame,
    warmup_s: float = 0.0,
    bin_m: float = 10.0,
    route: str = ROUTE_MAIN,
) -> pd.DataFrame:
    """Mean speed against corridor position, per kind: position_m (bin centre), kind, speed."""
    chosen = selected_vehicles(vehicles, warmup_s, route)
    chosen = chosen[chosen["status"] == "arrived"]
    kind_of = dict(zip(chosen["vehicle_id"], chosen["kind"], strict=True))
    trace = trajectories[trajectories["vehicle_id"].isin(kind_of.keys())]
    if trace.empty:
        return pd.DataFrame(columns=["position_m", "kind", "speed_mps", "vehicles"])
    trace = trace.sort_values(["vehicle_id", "time_s"], kind="stable")
    top = float(trace["position_m"].max())
    centres = np.arange(bin_m / 2, top, bin_m)
    sums = {kind: np.zeros(len(centres)) for kind in KINDS}
    counts = {kind: np.zeros(len(centres)) for kind in KINDS}
    ids = trace["vehicle_id"].astype(str).to_numpy()
    positions = trace["position_m"].to_numpy()
    speeds = trace["speed_mps"].to_numpy()
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], len(ids)]
    for start, end in zip(starts, ends, strict=True):
        p = np.maximum.accumulate(positions[start:end])  # guard against float jitter
        covered = (centres >= p[0]) & (centres <= p[-1])
        if not covered.any():
            continue
        values = np.interp(centres[covered], p, speeds[start:end])
        kind = kind_of[ids[start]]
        for key in ("all", kind):
            sums[key][covered] += values
            counts[key][covered] += 1
    frames = []
    for kind in KINDS:
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(counts[kind] > 0, sums[kind] / counts[kind], np.nan)
        frames.append(
            pd.DataFrame(
                {"position_m": centres, "kind": kind, "speed_mps": mean, "vehicles": counts[kind]}
            )
        )
    return pd.concat(frames, ignore_index=True)


def changes_against_baseline(per_run: pd.DataFrame) -> pd.DataFrame:
    """Per run and kind, the % change of fuel economy (by both fuel models), travel time and
    speed (paired by seed).

    ``per_run`` has columns volume, penetration, seed, kind and those of `run_metrics`. The
    reference is the baseline run (penetration 0) of the same volume and seed (and variant,
    where ``per_run`` has a ``variant`` column), all vehicles (at 0 % every vehicle is an HDV).
    Runs without a baseline get NaN.
    """
    # a study's variants each have their own baseline
    pairing = [c for c in ("variant", "volume", "seed") if c in per_run]
    base = per_run[(per_run["penetration"] == 0) & (per_run["kind"] == "all")]
    base = base.set_index(pairing)
    out = per_run[[*pairing[:-1], "penetration", "seed", "kind"]].copy()
    keys = pd.MultiIndex.from_frame(per_run[pairing])
    for change, column in CHANGE_COLUMNS.items():
        if column not in per_run:  # (figures of runs written before they existed)
            out[change] = np.nan
            continue
        reference = base[column].reindex(keys).to_numpy(dtype=float)
        values = per_run[column].to_numpy(dtype=float)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[change] = 100.0 * (values - reference) / reference
    return out.reset_index(drop=True)


def t_interval(values) -> tuple[float, float, float, float, int]:
    """Mean, sample standard deviation and 95 % t-interval of the finite values."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return np.nan, np.nan, np.nan, np.nan, 0
    mean = float(x.mean())
    if n == 1:
        return mean, np.nan, np.nan, np.nan, 1
    sd = float(x.std(ddof=1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / np.sqrt(n)
    return mean, sd, mean - half, mean + half, n


def summarise(
    table: pd.DataFrame, column: str, by: tuple[str, ...] = ("volume", "penetration", "kind")
) -> pd.DataFrame:
    """Mean, sd, 95 % interval and number of seeds of ``column`` per group."""
    rows = []
    for key, group in table.groupby(list(by), sort=True):
        mean, sd, low, high, n = t_interval(group[column])
        rows.append(
            {
                **dict(zip(by, key, strict=True)),
                "mean": mean,
                "sd": sd,
                "ci_low": low,
                "ci_high": high,
                "seeds": n,
            }
        )
    return pd.DataFrame(rows, columns=[*by, "mean", "sd", "ci_low", "ci_high", "seeds"])


HALTING_SPEED_MPS = 0.1
"""Below this speed a vehicle halts (SUMO's halting threshold, as in its tripinfo
``waitingCount``)."""


def stop_and_go(
    vehicles: pd.DataFrame, trajectories: pd.DataFrame, warmup_s: float = 0.0
) -> dict[str, float]:
    """How much stop-and-go the test route's arrived vehicles had (selected as for the
    metrics): ``stops_per_vehicle`` (how often a vehicle came to a halt, below
    `HALTING_SPEED_MPS`, in the recorded samples), ``speed_sd_mps`` (the standard deviation of
    each vehicle's speed over its trip, averaged over vehicles) and ``traction_share`` (the
    traction part of the Kamal fuel, over all of it)."""
    done = arrived_vehicles(vehicles, warmup_s)
    samples = trajectories[trajectories["vehicle_id"].isin(set(done["vehicle_id"]))]
    samples = samples.sort_values(["vehicle_id", "time_s"])
    halted = samples["speed_mps"].to_numpy() < HALTING_SPEED_MPS
    same = samples["vehicle_id"].to_numpy()
    starts = np.ones(len(samples), dtype=bool)
    starts[1:] = same[1:] != same[:-1]
    # a halt begins where a vehicle halts and did not in its previous sample
    began = halted & (starts | ~np.roll(halted, 1))
    count = len(done)
    fuel = float(done["fuel_ml"].sum())
    return {
        "stops_per_vehicle": float(began.sum()) / count if count else np.nan,
        "speed_sd_mps": float(samples.groupby("vehicle_id")["speed_mps"].std().mean())
        if count
        else np.nan,
        "traction_share": float(done["fuel_traction_ml"].sum()) / fuel
        if fuel > 0 and "fuel_traction_ml" in done
        else np.nan,
    }


COVERAGE_EXCLUDED = ("unfinished", "hdv")
"""Event rows that do not count in the coordination coverage: HDV passages, and CAV passages
that had not crossed their merging zone when the run ended."""


def fuel_by_segment(
    vehicles: pd.DataFrame,
    segments: pd.DataFrame,
    warmup_s: float = 0.0,
    route: str = ROUTE_MAIN,
) -> pd.DataFrame:
    """Where the fuel goes: per vehicle kind ("all", "hdv", "cav") and place, the cruise and
    traction fuel (metres of its route) summed over the arrived vehicles of ``route``
    scheduled at or after the warm-up, with their number, so that means pool over runs.

    A place is a 50 m segment (``place`` = 'segment', ``segment_m`` its start) or a part of a
    zone (``place`` = 'zone', ``zone`` and ``part`` = 'control' or 'merging'; between zones:
    outside the zones: zone 'before' the first control zone, 'between' two zones, or 'after'
    the last merging zone)."""
    chosen = arrived_vehicles(vehicles, warmup_s, route)
    ids = set(chosen["vehicle_id"].astype(str))
    pieces = segments[segments["vehicle_id"].astype(str).isin(ids)]
    # outside every zone: before the route's first zone, between two, or after its last
    inside = pieces[pieces["zone"] != ""]
    first = inside.groupby("route")["start_m"].min()
    last = inside.groupby("route")["end_m"].max()
    lo = pieces["route"].map(first).to_numpy(dtype=float)
    hi = pieces["route"].map(last).to_numpy(dtype=float)
    outside = np.where(
        pieces["end_m"].to_numpy() <= lo,
        "before",
        np.where(pieces["start_m"].to_numpy() >= hi, "after", "between"),
    )
    pieces = pieces.assign(zone=np.where(pieces["zone"] == "", outside, pieces["zone"]))
    parts = ["fuel_cruise_ml", "fuel_traction_ml"]
    rows = []
    for kind in KINDS:
        mine = _of_kind(pieces, kind)
        count = len(_of_kind(chosen, kind))
        by_segment = mine.groupby("segment_m")[parts].sum().reset_index()
        by_segment = by_segment.assign(place="segment", zone="", part="")
        by_zone = mine.groupby(["zone", "part"])[parts].sum().reset_index()
        by_zone = by_zone.assign(place="zone", segment_m=np.nan)
        both = pd.concat([by_segment, by_zone], ignore_index=True)
        rows.append(both.assign(kind=kind, vehicles=count))
    columns = ["kind", "place", "segment_m", "zone", "part", "vehicles", *parts]
    return pd.concat(rows, ignore_index=True)[columns]


def coverage(events: pd.DataFrame) -> pd.DataFrame:
    """The coordination coverage of a run: per zone (and "all"), the CAV zone passages that
    count, the share of them that were coordinated (crossed the merging zone on a plan within
    0.2 s of its t^m), and how many were lost to each reason (``lost_reason`` of
    `cavcoord.control.layer.LOST_REASONS`), one column ``lost_<reason>`` each.

    Every passage counts, from the first vehicle on (no warm-up): the coordination must work
    from an empty corridor too.
    """
    columns = ["zone", "passages", "coordinated", "coordinated_share"]
    if events is None or not len(events) or "lost_reason" not in events:
        return pd.DataFrame(columns=columns)
    counted = events[(events["kind"] == "cav") & ~events["lost_reason"].isin(COVERAGE_EXCLUDED)]
    rows = []
    zones = list(dict.fromkeys(counted["zone"]))
    for zone in [*zones, "all"]:
        part = counted if zone == "all" else counted[counted["zone"] == zone]
        row = {
            "zone": zone,
            "passages": len(part),
            "coordinated": int(part["coordinated"].sum()),
            "coordinated_share": float(part["coordinated"].mean()) if len(part) else np.nan,
        }
        lost = part.loc[~part["coordinated"], "lost_reason"].value_counts()
        for reason, count in lost.items():
            row[f"lost_{reason}"] = int(count)
        rows.append(row)
    table = pd.DataFrame(rows)
    lost_columns = sorted(c for c in table.columns if c.startswith("lost_"))
    table[lost_columns] = table[lost_columns].fillna(0).astype(int)
    return table[columns + lost_columns]


HALTED_MPS = 0.1  # a vehicle slower than this stands in a queue [m/s] (SUMO's halting speed)


def queues(vehicles: pd.DataFrame, trajectories: pa.Table | None = None) -> dict[str, dict]:
    """Per road (route): how long its queues grew, for the overloaded runs in particular.

    - ``waiting_max``: the most vehicles that were due (``scheduled_s`` passed) but not yet
      inserted at one time, with ``waiting_max_at_s``; SUMO holds them outside the network
      while the road's start is blocked, so this is the queue that does not fit on the road;
    - ``waiting_at_end``: those still waiting when the run ended (its unserved vehicles);
    - ``insertion_delay_max_s``: the longest a vehicle waited to be inserted (None if none was);
    - ``halted_max``: the most vehicles of the road standing (slower than `HALTED_MPS`) in the
      network at one recorded time, from the trajectories (at their record interval; absent
      without them).
    The waiting counts come from every vehicle's scheduled and actual insertion times, exactly
    (not sampled).
    """
    halted = _halted_max(trajectories) if trajectories is not None else None
    result = {}
    for route, group in vehicles.groupby("route", sort=True):
        due = group["scheduled_s"].to_numpy(dtype=float)
        departed = group["depart_s"].to_numpy(dtype=float)
        departed = departed[np.isfinite(departed)]
        # the waiting count steps up at each scheduled time and down at each insertion; at a
        # tie the insertion comes first (a vehicle inserted at once never waited)
        times = np.concatenate([departed, due])
        steps = np.concatenate([-np.ones(len(departed)), np.ones(len(due))])
        order = np.lexsort((steps, times))
        waiting = np.cumsum(steps[order])
        peak = int(np.argmax(waiting)) if len(waiting) else 0
        delays = group["insertion_delay_s"].to_numpy(dtype=float)
        delays = delays[np.isfinite(delays)]
        row = {  # (None where there is no value: run.json is strict JSON)
            "waiting_max": max(int(waiting[peak]), 0) if len(waiting) else 0,
            "waiting_max_at_s": float(times[order][peak]) if len(waiting) else None,
            "waiting_at_end": int(group["unserved"].sum()),
            "insertion_delay_max_s": float(delays.max()) if len(delays) else None,
        }
        if halted is not None:
            row["halted_max"] = halted.get(str(route), 0)
        result[str(route)] = row
    return result


def _halted_max(trajectories: pa.Table) -> dict[str, int]:
    """Per route, the most of its vehicles standing at one recorded time (pyarrow, no copy of
    the trajectories into pandas)."""
    standing = trajectories.filter(pc.less(trajectories["speed_mps"], HALTED_MPS))
    if standing.num_rows == 0:
        return {}
    standing = standing.select(["route", "time_s"]).cast(
        pa.schema([("route", pa.string()), ("time_s", pa.float64())])
    )
    counts = standing.group_by(["route", "time_s"]).aggregate([([], "count_all")])
    peaks = counts.group_by("route").aggregate([("count_all", "max")])
    return dict(zip(peaks["route"].to_pylist(), peaks["count_all_max"].to_pylist(), strict=True))
