"""The study report: tables T1, T2 and the full change tables, figures F1-F6, report.html.

Everything is computed from the study directory (manifest and run directories) with the pure
functions of `cavcoord.metrics`; the report can be rebuilt at any time with
``cavcoord report DIR``. Choices where study.md is silent:

- Changes are paired by seed against the baseline (0 %) of the same volume, all vehicles.
  Means are over seeds, with a 95 % t-interval (none with a single seed).
- T1 gives, for 60, 70 and 80 %, the fuel-economy improvement of all test-route vehicles per
  volume (mean and sd over seeds) and, as the original's single-run table did, the mean and sd
  over the three volumes of the per-volume means.
- F4-F6 use the high volume (or the study's first volume when it has no "high").
- The "critical" penetration of F5 is the lowest rate below 100 % from which the mean
  fuel-economy improvement at that volume stays positive at every higher rate, 100 %
  included; if there is none, the rate below 100 % with the lowest mean improvement. The
  report says which rule chose it.
- F5 draws the first seed's test-route vehicles.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from cavcoord.capacity import volume_capacity_table  # noqa: E402
from cavcoord.fuel import SEGMENT_M  # noqa: E402
from cavcoord.metrics import (  # noqa: E402
    CHANGE_COLUMNS,
    arrived_vehicles,
    changes_against_baseline,
    coverage,
    fuel_by_segment,
    run_metrics,
    selected_vehicles,
    speed_profile,
    stop_and_go,
    summarise,
    t_interval,
)
from cavcoord.study import (  # noqa: E402
    DEFAULT_VARIANT,
    ResolvedStudy,
    StudyError,
    StudyStore,
    damaged_run,
)

PROFILE_BIN_M = 10.0
CHANGE_LABELS = {
    "fuel_economy_change_pct": "fuel economy change [%]",
    "fuel_economy_sumo_change_pct": "fuel economy change by SUMO's emission model [%]",
    "travel_time_change_pct": "travel time change [%]",
    "average_speed_change_pct": "average speed change [%]",
}


@dataclass
class StudyResults:
    """A study's per-run figures, gathered from its run directories."""

    folder: Path
    resolved: ResolvedStudy
    manifest: pd.DataFrame
    per_run: pd.DataFrame  # volume, penetration, seed, kind + run_metrics columns
    changes: pd.DataFrame  # volume, penetration, seed, kind + CHANGE_COLUMNS
    profiles: pd.DataFrame  # volume, penetration, seed, kind, position_m, speed_mps
    travel_times: pd.DataFrame  # volume, penetration, seed, kind, travel_time_s
    # volume, penetration, seed, zone, passages, coordinated, lost_<reason> (metrics.coverage)
    coverage: pd.DataFrame = field(default_factory=pd.DataFrame)
    # volume, penetration, seed + metrics.fuel_by_segment columns (runs that have the table)
    fuel_places: pd.DataFrame = field(default_factory=pd.DataFrame)
    # every variant's (the fields above are the 'default' variant's): per_run, changes and
    # coverage with a variant column, and the baselines' stop-and-go (metrics.stop_and_go)
    variant_per_run: pd.DataFrame = field(default_factory=pd.DataFrame)
    variant_changes: pd.DataFrame = field(default_factory=pd.DataFrame)
    variant_coverage: pd.DataFrame = field(default_factory=pd.DataFrame)
    stop_and_go: pd.DataFrame = field(default_factory=pd.DataFrame)
    # volume, penetration, seed + cavcoord.safety.SAFETY_COLUMNS (runs that have the table),
    # and every variant's, with a variant column
    safety: pd.DataFrame = field(default_factory=pd.DataFrame)
    variant_safety: pd.DataFrame = field(default_factory=pd.DataFrame)

    @property
    def has_variants(self) -> bool:
        return len(self.resolved.variants) > 1


def gather(folder: Path) -> StudyResults:
    """Read the manifest and every finished run of a study directory.

    The speed profiles, travel times and fuel places are read for the 'default' variant;
    of the other variants only what the sensitivity section needs (their figures, coverage
    and the baselines' stop-and-go)."""
    store = StudyStore(folder)
    if not store.exists():
        raise StudyError(f"{folder} holds no study (no study.json): give a study directory.")
    resolved = store.load_definition()
    manifest = store.read_manifest()
    warmup = resolved.study.warmup_s
    runs, profiles, times, covered, places, stops, safety = [], [], [], [], [], [], []
    for row in manifest[manifest["status"] == "ok"].itertuples(index=False):
        run_dir = store.resolve(row.run_dir)
        main = row.variant == DEFAULT_VARIANT
        key = {"volume": row.volume, "penetration": row.penetration, "seed": row.seed}
        vehicles, events, collisions = store.read_run(row.run_dir)
        try:
            trajectories = _read_trajectories(run_dir) if main or row.penetration == 0 else None
        except OSError:
            raise damaged_run(run_dir) from None
        metrics = run_metrics(vehicles, events, warmup)
        runs.append(metrics.assign(variant=row.variant, **key, collisions=collisions))
        covered.append(coverage(events).assign(variant=row.variant, **key))
        if row.penetration == 0:
            measures = stop_and_go(vehicles, trajectories, warmup)
            stops.append({"variant": row.variant, **key, **measures})
        if (run_dir / "safety.parquet").exists():
            table = pq.read_table(run_dir / "safety.parquet").to_pandas()
            pets = pq.read_table(run_dir / "encroachments.parquet").to_pandas()
            table = table.assign(variant=row.variant, **key, **on_plan_encroachments(events, pets))
            safety.append(table)
        if not main:
            continue
        if (run_dir / "fuel_segments.parquet").exists():
            segments = pq.read_table(run_dir / "fuel_segments.parquet").to_pandas()
            places.append(fuel_by_segment(vehicles, segments, warmup).assign(**key))
        profiles.append(speed_profile(trajectories, vehicles, warmup, PROFILE_BIN_M).assign(**key))
        done = arrived_vehicles(vehicles, warmup)
        times.append(done[["kind", "travel_time_s"]].assign(**key))
    if not profiles:
        which = "run" if not runs else f"run of the '{DEFAULT_VARIANT}' variant"
        raise StudyError(f"{folder} has no finished {which} to report on.")
    everything = pd.concat(runs, ignore_index=True)
    changes = changes_against_baseline(everything)
    all_coverage = pd.concat(covered, ignore_index=True).fillna(0)

    def default(table: pd.DataFrame) -> pd.DataFrame:
        part = table[table["variant"] == DEFAULT_VARIANT]
        return part.drop(columns="variant").reset_index(drop=True)

    return StudyResults(
        folder=store.folder,
        resolved=resolved,
        manifest=manifest,
        per_run=default(everything),
        changes=default(changes),
        profiles=pd.concat(profiles, ignore_index=True),
        travel_times=pd.concat(times, ignore_index=True),
        coverage=default(all_coverage),
        fuel_places=pd.concat(places, ignore_index=True) if places else pd.DataFrame(),
        variant_per_run=everything,
        variant_changes=changes,
        variant_coverage=all_coverage,
        stop_and_go=pd.DataFrame(stops),
        safety=default(pd.concat(safety, ignore_index=True)) if safety else pd.DataFrame(),
        variant_safety=pd.concat(safety, ignore_index=True) if safety else pd.DataFrame(),
    )


def on_plan_encroachments(events: pd.DataFrame, pets: pd.DataFrame) -> dict:
    """How often a CAV that crossed on its plan entered a merging zone that a vehicle of
    another approach was still in (a negative PET), the most negative such PET, and how many
    of them were behind another CAV on its plan (the lateral constraint the schedule keeps)."""
    done = events[(events["kind"] == "cav") & events["coordinated"]]
    on_plan = set(zip(done["vehicle_id"], done["zone"], strict=True))
    late = pets[pets["pet_s"] < 0]
    mine = [(v, z) in on_plan for v, z in zip(late["vehicle_id"], late["zone"], strict=True)]
    theirs = [(v, z) in on_plan for v, z in zip(late["other_id"], late["zone"], strict=True)]
    both = np.array(mine, dtype=bool) & np.array(theirs, dtype=bool)
    values = late["pet_s"].to_numpy()[np.array(mine, dtype=bool)]
    return {
        "on_plan_encroachments": int(sum(mine)),
        "on_plan_encroachments_behind_plan": int(both.sum()),
        "on_plan_pet_min_s": float(values.min()) if len(values) else np.nan,
    }


def _read_trajectories(run_dir: Path) -> pd.DataFrame:
    """The columns of a run's trajectories the report uses, with string vehicle ids."""
    trajectories = pq.read_table(
        run_dir / "trajectories.parquet",
        columns=["vehicle_id", "time_s", "position_m", "speed_mps"],
    ).to_pandas()
    trajectories["vehicle_id"] = trajectories["vehicle_id"].astype(str)
    return trajectories


# --------------------------------------------------------------------------------- tables


def _fmt(value: float, digits: int = 2) -> str:
    return f"{value:.{digits}f}" if np.isfinite(value) else ""


def _interval(mean: float, low: float, high: float) -> str:
    if not np.isfinite(mean):
        return "n/a"
    if not (np.isfinite(low) and np.isfinite(high)):
        return f"{mean:+.2f}"
    return f"{mean:+.2f} [{low:+.2f}, {high:+.2f}]"


def markdown_table(frame: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table of a small frame (values as shown)."""
    header = "| " + " | ".join(str(c) for c in frame.columns) + " |"
    rule = "|" + "|".join("---" for _ in frame.columns) + "|"
    body = ["| " + " | ".join(str(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join([header, rule, *body]) + "\n"


def _volumes(results: StudyResults) -> list[str]:
    present = set(results.per_run["volume"])
    return [v for v in results.resolved.study.volumes if v in present]


def change_table(results: StudyResults, column: str, kind: str = "all") -> pd.DataFrame:
    """A change column summarised per volume and penetration (mean, sd, 95 % interval, seeds),
    in long form; the baseline's own row is left out."""
    summary = summarise(results.changes[results.changes["kind"] == kind], column)
    summary = summary[summary["penetration"] > 0]
    return summary.drop(columns="kind").reset_index(drop=True)


def _wide(summary: pd.DataFrame, volumes: list[str]) -> pd.DataFrame:
    rows = []
    for penetration in sorted(summary["penetration"].unique()):
        row = {"penetration [%]": f"{penetration:g}"}
        for volume in volumes:
            hit = summary[(summary["penetration"] == penetration) & (summary["volume"] == volume)]
            row[volume] = (
                _interval(*hit[["mean", "ci_low", "ci_high"]].iloc[0]) if len(hit) else "n/a"
            )
        rows.append(row)
    return pd.DataFrame(rows, columns=["penetration [%]", *volumes])


def table_t1(results: StudyResults) -> tuple[pd.DataFrame, pd.DataFrame]:
    """T1: fuel-economy improvement at 60, 70, 80 %: per volume and across volumes."""
    volumes = _volumes(results)
    long = change_table(results, "fuel_economy_change_pct")
    long = long[long["penetration"].isin([60.0, 70.0, 80.0])]
    columns = ["penetration [%]"]
    for volume in volumes:
        columns += [f"{volume} mean", f"{volume} sd"]
    columns += ["volumes", "all volumes mean", "all volumes sd"]
    rows = []
    for penetration in sorted(long["penetration"].unique()):
        row = {"penetration [%]": f"{penetration:g}"}
        here = long[long["penetration"] == penetration]
        means = []
        for volume in volumes:
            hit = here[here["volume"] == volume]
            mean = float(hit["mean"].iloc[0]) if len(hit) else np.nan
            sd = float(hit["sd"].iloc[0]) if len(hit) else np.nan
            row[f"{volume} mean"] = _fmt(mean) or "n/a"
            row[f"{volume} sd"] = _fmt(sd)
            means.append(mean)
        mean, sd, _, _, count = t_interval(means)
        row["volumes"] = count
        row["all volumes mean"] = _fmt(mean) or "n/a"
        row["all volumes sd"] = _fmt(sd)
        rows.append(row)
    return pd.DataFrame(rows, columns=columns), long


def table_t2(results: StudyResults) -> tuple[pd.DataFrame, pd.DataFrame]:
    """T2: fuel-economy improvement of the HDVs alone, 40-90 % x volumes."""
    long = change_table(results, "fuel_economy_change_pct", kind="hdv")
    long = long[(long["penetration"] >= 40) & (long["penetration"] <= 90)]
    return _wide(long, _volumes(results)), long


# -------------------------------------------------------------------------------- figures


def _save(fig, folder: Path, name: str) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"{name}.png", folder / f"{name}.svg"]
    fig.savefig(paths[0], dpi=130)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


def _focus_volume(results: StudyResults) -> str:
    volumes = _volumes(results)
    return "high" if "high" in volumes else volumes[0]


def _change_lines(ax, results: StudyResults, column: str) -> None:
    summary = summarise(results.changes[results.changes["kind"] == "all"], column)
    for volume in _volumes(results):
        s = summary[summary["volume"] == volume].sort_values("penetration")
        ax.plot(s["penetration"], s["mean"], marker="o", ms=4, label=volume)
        if s["ci_low"].notna().any():
            ax.fill_between(s["penetration"], s["ci_low"], s["ci_high"], alpha=0.18)
    ax.axhline(0, color="k", lw=0.7)
    ax.set_xlabel("CAV penetration [%]")
    ax.grid(alpha=0.3)


def figure_f2(results: StudyResults, folder: Path) -> list[Path]:
    fig, ax = plt.subplots(figsize=(7, 4.2))
    _change_lines(ax, results, "fuel_economy_change_pct")
    ax.set_ylabel("fuel economy improvement [%]")
    ax.set_title("F2: fuel-economy improvement against the baseline (mean, 95 % interval)")
    ax.legend(title="volume")
    fig.tight_layout()
    return _save(fig, folder, "F2")


def figure_f3(results: StudyResults, folder: Path) -> list[Path]:
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    shown = ("fuel_economy_change_pct", "travel_time_change_pct", "average_speed_change_pct")
    for ax, column in zip(axes, shown, strict=True):
        _change_lines(ax, results, column)
        ax.set_ylabel(CHANGE_LABELS[column])
    axes[0].legend(title="volume")
    fig.suptitle("F3: change against the baseline per volume (mean, 95 % interval over seeds)")
    fig.tight_layout()
    return _save(fig, folder, "F3")


def _mean_profiles(results: StudyResults, volume: str) -> pd.DataFrame:
    p = results.profiles[results.profiles["volume"] == volume]
    return p.groupby(["penetration", "kind", "position_m"], as_index=False)["speed_mps"].mean()


def _zone_shading(ax, results: StudyResults) -> None:
    for zone in results.resolved.scenario.intervals():
        ax.axvspan(zone.control_start_m, zone.merge_start_m, color="#f4a261", alpha=0.12, lw=0)
        ax.axvspan(zone.merge_start_m, zone.merge_end_m, color="#e63946", alpha=0.12, lw=0)


def figure_f4(results: StudyResults, folder: Path) -> list[Path]:
    volume = _focus_volume(results)
    profiles = _mean_profiles(results, volume)
    profiles = profiles[profiles["kind"] == "all"]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    _zone_shading(ax, results)
    rates = sorted(profiles["penetration"].unique())
    colours = plt.cm.viridis(np.linspace(0, 1, max(len(rates), 2)))
    for colour, rate in zip(colours, rates, strict=False):
        p = profiles[profiles["penetration"] == rate]
        ax.plot(p["position_m"], p["speed_mps"], color=colour, lw=1.4, label=f"{rate:g} %")
    ax.set_xlabel("corridor position [m]")
    ax.set_ylabel("average speed [m/s]")
    ax.set_title(f"F4: average speed profile, {volume} volume (control / merging zones shaded)")
    ax.legend(title="CAVs", ncol=2, fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, folder, "F4")


FUEL_RATES = (0.0, 50.0, 100.0)  # the rates "where the fuel goes" shows, when in the study


def fuel_places_table(results: StudyResults) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Where the fuel goes: cruise and traction fuel per test-route vehicle [mL], per volume,
    rate, kind and place (50 m segment, or zone part), pooled over seeds (the sum over the
    seeds' vehicles over their number); shown: per zone part, every kind, at 0, 50 and 100 %."""
    places = results.fuel_places
    if places.empty:
        return pd.DataFrame(), pd.DataFrame()
    keys = ["volume", "penetration", "kind", "place", "segment_m", "zone", "part"]
    parts = ["fuel_cruise_ml", "fuel_traction_ml"]
    summed = places.fillna({"segment_m": -1.0}).groupby(keys, dropna=False)[parts].sum()
    # every run counts its vehicles once per kind, whatever place they used fuel in
    counts = (
        places.drop_duplicates(["volume", "penetration", "seed", "kind"])
        .groupby(["volume", "penetration", "kind"])["vehicles"]
        .sum()
    )
    long = summed.reset_index()
    n = long.set_index(["volume", "penetration", "kind"]).index.map(counts).to_numpy(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        for column in parts:
            long[column.replace("_ml", "_ml_per_vehicle")] = long[column] / n
    long["segment_m"] = long["segment_m"].where(long["segment_m"] >= 0)
    long = long.drop(columns=parts)
    zones = long[(long["place"] == "zone") & long["penetration"].isin(FUEL_RATES)]
    if zones.empty:
        return pd.DataFrame(), long
    zones = zones.assign(
        where=zones["zone"] + np.where(zones["part"] != "", " " + zones["part"], "")
    )
    cells = zones.assign(
        cell=[
            f"{c:.1f} / {t:.1f}"
            for c, t in zip(
                zones["fuel_cruise_ml_per_vehicle"],
                zones["fuel_traction_ml_per_vehicle"],
                strict=True,
            )
        ]
    )
    shown = cells.pivot_table(
        index=["volume", "penetration", "kind"], columns="where", values="cell", aggfunc="first"
    )
    order = {v: i for i, v in enumerate(_volumes(results))}
    # the places in corridor order: before the zones, the zones' parts, between and after them
    rank = {"before": 0, "between": 2, "after": 3}
    shown = shown[sorted(shown.columns, key=lambda c: (rank.get(c, 1), c))]
    shown = shown.reset_index()
    shown = shown.sort_values(
        ["volume", "penetration", "kind"], key=lambda c: c.map(order) if c.name == "volume" else c
    )
    shown.columns.name = None
    return shown.reset_index(drop=True), long


def figure_fuel_places(results: StudyResults, folder: Path) -> list[Path]:
    """F7, where the fuel goes: traction and cruise fuel per test-route vehicle in each 50 m
    segment, at 0, 50 and 100 % CAVs, one row of panels per volume."""
    _, long = fuel_places_table(results)
    if long.empty:
        return []
    segments = long[(long["place"] == "segment") & (long["kind"] == "all")]
    volumes = [v for v in _volumes(results) if v in set(segments["volume"])]
    fig, axes = plt.subplots(len(volumes), 2, figsize=(11, 2.6 * len(volumes) + 0.6), squeeze=False)
    colours = {0.0: "#264653", 50.0: "#e9c46a", 100.0: "#2a9d8f"}
    route_end = results.resolved.scenario.test_route_length_m
    for row, volume in enumerate(volumes):
        mine = segments[segments["volume"] == volume]
        for col, (column, label) in enumerate(
            [("fuel_traction_ml_per_vehicle", "traction"), ("fuel_cruise_ml_per_vehicle", "cruise")]
        ):
            ax = axes[row][col]
            _zone_shading(ax, results)
            for rate in FUEL_RATES:
                p = mine[mine["penetration"] == rate].sort_values("segment_m")
                if p.empty:
                    continue
                # each value holds over its segment: repeat the last one to its end (the
                # route's end where the last segment is shorter)
                end = min(p["segment_m"].iloc[-1] + SEGMENT_M, route_end)
                x = [*p["segment_m"], end]
                y = [*p[column], p[column].iloc[-1]]
                ax.step(x, y, where="post", color=colours[rate], lw=1.6, label=f"{rate:g} % CAVs")
            ax.set_title(f"{volume} volume: {label} fuel per 50 m", fontsize=10)
            ax.set_ylabel("mL per vehicle")
            ax.grid(alpha=0.3)
            if row == len(volumes) - 1:
                ax.set_xlabel("test-route position [m]")
            if row == 0 and col == 0:
                ax.legend(fontsize=8)
    fig.suptitle("F7: where the fuel goes (control / merging zones shaded)")
    fig.tight_layout()
    return _save(fig, folder, "F7")


def critical_penetration(results: StudyResults, volume: str) -> tuple[float | None, str]:
    """The F5 'critical' rate at a volume and the rule that chose it (see the module doc)."""
    s = summarise(results.changes[results.changes["kind"] == "all"], "fuel_economy_change_pct")
    s = s[(s["volume"] == volume) & (s["penetration"] > 0)].sort_values("penetration")
    means = s["mean"].to_numpy(dtype=float)
    rates = s["penetration"].to_numpy()
    candidates = np.flatnonzero(rates < 100)  # 100 % is a panel of F5 anyway
    if not len(candidates):
        return None, "no penetration rate between 0 and 100 % in the study"
    if not np.isfinite(means[candidates]).any():
        return None, "no change against a baseline could be computed at this volume"
    for k in candidates:
        if np.all(means[k:] > 0):  # every higher rate, 100 % included
            return float(rates[k]), "lowest rate from which the mean improvement stays positive"
    k = candidates[int(np.nanargmin(means[candidates]))]
    return float(rates[k]), "no rate with lasting improvement: the rate with the lowest mean"


def _speed_traces(ax, results: StudyResults, volume: str, penetration: float) -> bool:
    hits = results.manifest[
        (results.manifest["volume"] == volume)
        & (results.manifest["penetration"] == penetration)
        & (results.manifest["status"] == "ok")
    ].sort_values("seed")
    if hits.empty:
        return False
    run_dir = StudyStore(results.folder).resolve(hits["run_dir"].iloc[0])
    seed = int(hits["seed"].iloc[0])
    vehicles = pq.read_table(run_dir / "vehicles.parquet").to_pandas()
    chosen = selected_vehicles(vehicles, results.resolved.study.warmup_s)
    kind_of = dict(zip(chosen["vehicle_id"], chosen["kind"], strict=True))
    trace = _read_trajectories(run_dir)
    trace = trace[trace["vehicle_id"].isin(kind_of.keys())].sort_values(["vehicle_id", "time_s"])
    colours = {"hdv": "#1f77b4", "cav": "#d62728"}
    for kind in ("hdv", "cav"):
        segments = [
            np.column_stack([g["position_m"].to_numpy(), g["speed_mps"].to_numpy()])
            for vid, g in trace.groupby("vehicle_id", sort=False)
            if kind_of[vid] == kind
        ]
        if segments:
            ax.add_collection(LineCollection(segments, colors=colours[kind], lw=0.3, alpha=0.3))
    ax.autoscale()
    ax.set_title(f"{penetration:g} % CAVs (seed {seed})")
    ax.set_xlabel("corridor position [m]")
    ax.grid(alpha=0.3)
    return True


def figure_f5(results: StudyResults, folder: Path) -> tuple[list[Path], str]:
    volume = _focus_volume(results)
    critical, rule = critical_penetration(results, volume)
    rates = [0.0] + ([critical] if critical is not None else []) + [100.0]
    # one panel per row, each the page's width: side by side, at a laptop's width (about
    # 1,000 px) the traces of a panel a third as wide ran into one band
    fig, axes = plt.subplots(
        len(rates), 1, figsize=(10, 0.6 + 3.0 * len(rates)), sharex=True, sharey=True
    )
    for ax, rate in zip(np.atleast_1d(axes), rates, strict=True):
        if not _speed_traces(ax, results, volume, rate):
            ax.set_title(f"{rate:g} % CAVs: not in the study")
        ax.set_ylabel("speed [m/s]")
    for ax in np.atleast_1d(axes)[:-1]:
        ax.set_xlabel("")
    fig.suptitle(
        f"F5: speed of every test-route vehicle, {volume} volume (HDV blue, CAV red)\n"
        f"critical rate: {rule}",
        fontsize=10,
    )
    fig.tight_layout()
    note = (
        f"critical penetration {critical:g} % ({rule})"
        if critical is not None
        else f"no critical penetration ({rule})"
    )
    return _save(fig, folder, "F5"), note


def figure_f6(results: StudyResults, folder: Path) -> list[Path]:
    volume = _focus_volume(results)
    profiles = _mean_profiles(results, volume)
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.3), sharey=True)
    for ax, rate in zip(axes, (50.0, 60.0), strict=True):
        _zone_shading(ax, results)
        lines = [
            (0.0, "all", "baseline (0 %)", "k", "-"),
            (rate, "hdv", f"HDVs at {rate:g} %", "#1f77b4", "-"),
            (rate, "cav", f"CAVs at {rate:g} %", "#d62728", "-"),
            (100.0, "all", "100 % CAVs", "#2ca02c", "--"),
        ]
        drawn = 0
        for penetration, kind, label, colour, style in lines:
            p = profiles[(profiles["penetration"] == penetration) & (profiles["kind"] == kind)]
            if len(p) and p["speed_mps"].notna().any():
                ax.plot(p["position_m"], p["speed_mps"], style, color=colour, lw=1.3, label=label)
                drawn += 1
        ax.set_title(f"{rate:g} % CAVs" + ("" if drawn > 2 else " (rate not in the study)"))
        ax.set_xlabel("corridor position [m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("average speed [m/s]")
    fig.suptitle(f"F6: average speed profile of CAVs and HDVs, {volume} volume")
    fig.tight_layout()
    return _save(fig, folder, "F6")


def figure_travel_times(results: StudyResults, folder: Path) -> list[Path]:
    volumes = _volumes(results)
    fig, axes = plt.subplots(1, len(volumes), figsize=(5 * len(volumes), 4.2), squeeze=False)
    for ax, volume in zip(axes[0], volumes, strict=True):
        t = results.travel_times[results.travel_times["volume"] == volume]
        rates = sorted(t["penetration"].unique())
        data = [t.loc[t["penetration"] == r, "travel_time_s"].to_numpy() for r in rates]
        ax.boxplot(
            data, tick_labels=[f"{r:g}" for r in rates], showfliers=True, flierprops={"ms": 2}
        )
        ax.set_title(f"{volume} volume")
        ax.set_xlabel("CAV penetration [%]")
        ax.grid(alpha=0.3, axis="y")
    axes[0][0].set_ylabel("test-route travel time [s]")
    fig.suptitle("Travel-time distributions per penetration rate (all seeds pooled)")
    fig.tight_layout()
    return _save(fig, folder, "travel_time_distribution")


def figure_f1(results: StudyResults, folder: Path) -> list[Path]:
    from cavcoord.network import build_network, load_corridor
    from cavcoord.plot import plot_corridor

    scenario = results.resolved.scenario
    files = build_network(scenario)
    corridor = load_corridor(scenario, files)
    paths = [folder / "F1.png", folder / "F1.svg"]
    for path in paths:
        plot_corridor(scenario, files, corridor, path)
    return paths


def coverage_table(results: StudyResults) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The coordination coverage per volume and penetration rate (seeds pooled): the share of
    CAV zone passages coordinated in each zone and over all zones, and the main reasons of
    the others, with their counts (`cavcoord.control.layer.LOST_REASONS`); the long form
    has every count."""
    table = results.coverage
    if table.empty or "passages" not in table:
        return pd.DataFrame(), pd.DataFrame()
    table = table[table["passages"] > 0]
    lost = [c for c in table.columns if c.startswith("lost_")]
    long = (
        table.groupby(["volume", "penetration", "zone"], sort=False)[
            ["passages", "coordinated", *lost]
        ]
        .sum()
        .reset_index()
    )
    long["coordinated_share"] = long["coordinated"] / long["passages"]
    zones = [z for z in dict.fromkeys(long["zone"]) if z != "all"] + ["all"]
    rows = []
    for volume in _volumes(results):
        part = long[long["volume"] == volume]
        for penetration in sorted(part["penetration"].unique()):
            cell = part[part["penetration"] == penetration].set_index("zone")
            row = {"volume": volume, "penetration": f"{penetration:g}"}
            for zone in zones:
                share = cell["coordinated_share"].get(zone, np.nan)
                row[zone] = f"{100 * share:.1f}" if np.isfinite(share) else ""
            causes = cell.loc["all", lost] if "all" in cell.index else pd.Series(dtype=float)
            causes = causes[causes > 0].sort_values(ascending=False).head(3)
            row["main causes (passages)"] = ", ".join(
                f"{c.removeprefix('lost_')} {int(n)}" for c, n in causes.items()
            )
            rows.append(row)
    return pd.DataFrame(rows), long


def safety_table(results: StudyResults) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The surrogate safety measures per volume and penetration rate, seeds pooled (minima
    over the seeds' runs, times as shares of the vehicle-time), for HDVs and CAVs over their
    whole routes, and the smallest post-encroachment time at each shared zone over all
    vehicles (`cavcoord.safety`); the long form has every kind and zone."""
    table = results.safety
    if table.empty:
        return pd.DataFrame(), pd.DataFrame()
    keys = ["volume", "penetration", "kind", "zone"]
    grouped = table.groupby(keys, sort=False)
    long = grouped[
        [
            "vehicle_time_s",
            "following_time_s",
            "below_delta_s",
            "ttc_below_1_5_s",
            "ttc_below_3_s",
            "braking_beyond_u_min_s",
            "pet_pairs",
            "pet_below_1_s",
        ]
    ].sum()
    lows = grouped[["min_gap_ratio", "min_ttc_s", "hardest_braking_mps2", "pet_min_s"]].min()
    long = long.join(lows).reset_index()
    # (per run, repeated on its rows: counted once per run, on the 'all' zone rows)
    extra = ["on_plan_encroachments", "on_plan_encroachments_behind_plan", "on_plan_pet_min_s"]
    per_run = table[(table["kind"] == "all") & (table["zone"] == "all")]
    if set(extra) <= set(table.columns):
        runs = per_run.groupby(["volume", "penetration"], sort=False).agg(
            on_plan_encroachments=("on_plan_encroachments", "sum"),
            on_plan_encroachments_behind_plan=("on_plan_encroachments_behind_plan", "sum"),
            on_plan_pet_min_s=("on_plan_pet_min_s", "min"),
        )
        long = long.merge(runs.reset_index(), on=["volume", "penetration"], how="left")
    long = long[long["vehicle_time_s"] > 0]
    shares = {
        "below_delta_s": "below_delta_pct",
        "ttc_below_1_5_s": "ttc_below_1_5_pct",
        "ttc_below_3_s": "ttc_below_3_pct",
        "braking_beyond_u_min_s": "braking_beyond_u_min_pct",
    }
    for column, share in shares.items():
        long[share] = 100 * long[column] / long["vehicle_time_s"]
    shared = [
        z
        for z in dict.fromkeys(long["zone"])
        if z != "all" and long.loc[long["zone"] == z, "pet_pairs"].sum() > 0
    ]
    rows = []
    for volume in _volumes(results):
        part = long[long["volume"] == volume]
        for penetration in sorted(part["penetration"].unique()):
            cell = part[part["penetration"] == penetration].set_index(["kind", "zone"])
            row = {"volume": volume, "penetration": f"{penetration:g}"}
            for kind in ("hdv", "cav"):
                if (kind, "all") not in cell.index:
                    continue
                c = cell.loc[(kind, "all")]
                k = kind.upper()
                row[f"{k} min gap/delta"] = _fmt(c["min_gap_ratio"])
                row[f"{k} below delta [%]"] = _fmt(c["below_delta_pct"], 1)
                row[f"{k} min TTC [s]"] = _fmt(c["min_ttc_s"])
                row[f"{k} TTC < 3 s [%]"] = _fmt(c["ttc_below_3_pct"], 2)
                row[f"{k} hardest braking [m/s^2]"] = _fmt(c["hardest_braking_mps2"], 1)
                row[f"{k} braking beyond u_min [%]"] = _fmt(c["braking_beyond_u_min_pct"], 3)
            for zone in shared:
                if ("all", zone) in cell.index:
                    row[f"min PET {zone} [s]"] = _fmt(cell.loc[("all", zone), "pet_min_s"])
            if "on_plan_encroachments" in cell.columns and ("all", "all") in cell.index:
                c = cell.loc[("all", "all")]
                count = int(c["on_plan_encroachments"])
                row["on-plan CAV into an occupied merging zone"] = str(count)
                row["of them behind a CAV on its plan"] = (
                    str(int(c["on_plan_encroachments_behind_plan"])) if count else ""
                )
                row["their min PET [ms]"] = f"{1000 * c['on_plan_pet_min_s']:.1f}" if count else ""
            rows.append(row)
    shown = pd.DataFrame(rows)
    pets = [c for c in shown.columns if c.startswith("min PET")]
    kinds = [c for k in ("HDV", "CAV") for c in shown.columns if c.startswith(f"{k} ")]
    pets += [c for c in shown.columns if c.startswith(("on-plan", "of them", "their min"))]
    return shown[["volume", "penetration", *kinds, *pets]].fillna(""), long


SENSITIVITY_RATES = (50.0, 100.0)
"""The penetration rates the sensitivity section compares the variants at (those the study
has; else its highest)."""
SENSITIVITY_CHANGES = {
    "fuel_economy_change_pct": "fuel economy",
    "fuel_economy_sumo_change_pct": "fuel economy (SUMO)",
    "travel_time_change_pct": "travel time",
}


def _sensitivity_rates(results: StudyResults) -> list[float]:
    rates = [p for p in results.resolved.study.penetrations_pct if p > 0]
    chosen = [p for p in SENSITIVITY_RATES if p in rates]
    return chosen or rates[-1:]


def sensitivity_table(results: StudyResults) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per variant and volume: the changes at 50 and 100 % CAVs against the variant's own
    baseline (mean and 95 % interval over seeds), the coverage at the highest rate (seeds
    pooled), and the baseline's stop-and-go (means over seeds, `metrics.stop_and_go`).
    Empty for a study without variants."""
    if not results.has_variants:
        return pd.DataFrame(), pd.DataFrame()
    changes = results.variant_changes[results.variant_changes["kind"] == "all"]
    rates = _sensitivity_rates(results)
    top = max(results.resolved.study.penetrations_pct)
    passages = results.variant_coverage
    if "passages" in passages:
        passages = passages[(passages["zone"] == "all") & (passages["penetration"] == top)]
    stops = results.stop_and_go
    long_rows, shown_rows = [], []
    for variant in results.resolved.variants:
        for volume in _volumes(results):
            where = (changes["variant"] == variant) & (changes["volume"] == volume)
            part = changes[where]
            row = {"variant": variant, "volume": volume}
            shown = {"variant": variant, "volume": volume}
            for column, label in SENSITIVITY_CHANGES.items():
                for rate in rates:
                    values = part.loc[part["penetration"] == rate, column]
                    mean, _, low, high, n = t_interval(values)
                    row.update(
                        {
                            f"{column}_{rate:g}_mean": mean,
                            f"{column}_{rate:g}_ci_low": low,
                            f"{column}_{rate:g}_ci_high": high,
                            f"{column}_{rate:g}_seeds": n,
                        }
                    )
                    if column != "fuel_economy_sumo_change_pct":
                        shown[f"{label} {rate:g} % [%]"] = _interval(mean, low, high)
            if "passages" in passages:
                cell = passages[(passages["variant"] == variant) & (passages["volume"] == volume)]
                total = cell["passages"].sum()
                share = cell["coordinated"].sum() / total if total else np.nan
            else:
                share = np.nan
            row["coverage_share"] = share
            shown[f"coverage {top:g} % [%]"] = _fmt(100 * share, 1)
            base = stops[(stops["variant"] == variant) & (stops["volume"] == volume)]
            for column in ("stops_per_vehicle", "speed_sd_mps", "traction_share"):
                row[f"baseline_{column}"] = float(base[column].mean()) if len(base) else np.nan
            shown["baseline stops / veh"] = _fmt(row["baseline_stops_per_vehicle"])
            shown["baseline speed sd [m/s]"] = _fmt(row["baseline_speed_sd_mps"])
            shown["baseline traction share [%]"] = _fmt(100 * row["baseline_traction_share"], 1)
            long_rows.append(row)
            shown_rows.append(shown)
    return pd.DataFrame(shown_rows), pd.DataFrame(long_rows)


def sensitivity_summary(results: StudyResults, long: pd.DataFrame) -> pd.DataFrame:
    """The sensitivity table in short, for a README: per variant and volume, the fuel-economy
    change at the highest sensitivity rate by the Kamal model and by SUMO's, as mean +- the
    half width of the 95 % interval over seeds (Kamal's)."""
    rate = _sensitivity_rates(results)[-1]
    rows = []
    for variant, part in long.groupby("variant", sort=False):
        row = {"variant": variant}
        for cell in part.to_dict("records"):
            prefix = f"fuel_economy_change_pct_{rate:g}"
            mean = cell[f"{prefix}_mean"]
            half = (cell[f"{prefix}_ci_high"] - cell[f"{prefix}_ci_low"]) / 2
            text = f"{mean:+.1f}" if np.isfinite(mean) else "n/a"
            if np.isfinite(half):
                text += f" ±{half:.1f}"
            sumo = cell[f"fuel_economy_sumo_change_pct_{rate:g}_mean"]
            if np.isfinite(sumo):
                text += f" ({sumo:+.1f})"
            row[cell["volume"]] = text
        rows.append(row)
    return pd.DataFrame(rows)


def figure_sensitivity(results: StudyResults, long: pd.DataFrame, folder: Path) -> list[Path]:
    """F8, a tornado figure: per volume (rows) the fuel-economy and travel-time change
    (columns) of every variant at the highest sensitivity rate (bars, 95 % intervals) and at
    the lower one (dots); the variants sorted by how far their fuel-economy change at that
    rate lies from the default's, the default's drawn as a line."""
    rates = _sensitivity_rates(results)
    high = rates[-1]
    volumes = _volumes(results)
    changes = ("fuel_economy_change_pct", "travel_time_change_pct")
    key = f"fuel_economy_change_pct_{high:g}_mean"
    reference = long[long["variant"] == DEFAULT_VARIANT].set_index("volume")[key]
    spread = (long[key] - long["volume"].map(reference)).abs()
    order = long.assign(spread=spread).groupby("variant", sort=False)["spread"].max().fillna(0)
    order = order.drop(DEFAULT_VARIANT).sort_values().index.tolist() + [DEFAULT_VARIANT]
    height = 1.2 + 0.22 * len(order) * len(volumes)
    fig, axes = plt.subplots(
        len(volumes), len(changes), figsize=(10, height), squeeze=False, sharey=True
    )
    y = np.arange(len(order))
    for i, volume in enumerate(volumes):
        part = long[long["volume"] == volume].set_index("variant").reindex(order)
        for j, column in enumerate(changes):
            ax = axes[i][j]
            mean = part[f"{column}_{high:g}_mean"].to_numpy(dtype=float)
            low = part[f"{column}_{high:g}_ci_low"].to_numpy(dtype=float)
            upper = part[f"{column}_{high:g}_ci_high"].to_numpy(dtype=float)
            errors = np.vstack([mean - low, upper - mean])
            colours = ["#444" if v == DEFAULT_VARIANT else "#3a78c2" for v in order]
            ax.barh(y, mean, color=colours, height=0.6, label=f"{high:g} % CAVs")
            if np.isfinite(errors).any():
                ax.errorbar(mean, y, xerr=np.nan_to_num(errors), fmt="none", ecolor="k", lw=0.8)
            if len(rates) > 1:
                ax.plot(
                    part[f"{column}_{rates[0]:g}_mean"],
                    y,
                    "o",
                    mfc="white",
                    mec="#c2553a",
                    label=f"{rates[0]:g} % CAVs",
                )
            ax.axvline(
                float(part.loc[DEFAULT_VARIANT, f"{column}_{high:g}_mean"]),
                color="#444",
                lw=0.8,
                ls="--",
            )
            ax.axvline(0, color="k", lw=0.6)
            ax.set_yticks(y, order, fontsize=8)
            ax.grid(axis="x", alpha=0.3)
            ax.set_title(f"{volume}: {CHANGE_LABELS[column]}", fontsize=10)
            if i == 0 and j == 0:
                ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _save(fig, folder, "F8")


def absolute_table(per_run: pd.DataFrame) -> pd.DataFrame:
    """Per volume, penetration and kind: the run figures' means over seeds; on the "all"
    rows also the total number of collisions over seeds (a run's figure, so it is empty on
    the per-kind rows)."""
    keys = ["volume", "penetration", "kind"]
    grouped = per_run.drop(columns="seed").groupby(keys)
    absolute = grouped.mean(numeric_only=True)
    totals = grouped["collisions"].sum()
    # assigned by index (the keys), not by position
    absolute["collisions"] = totals.where(totals.index.get_level_values("kind") == "all")
    absolute["collisions"] = absolute["collisions"].astype("Int64")  # whole, or empty
    return absolute.reset_index()


def _shown_absolute(absolute: pd.DataFrame) -> pd.DataFrame:
    """The all-vehicles rows of the absolute table, formatted for Markdown and HTML."""
    other_roads = sorted(
        c
        for c in absolute.columns
        if c.startswith("unserved_share_") and c != "unserved_share_main"
    )
    counts = ("arrived", "running", "switched")
    figures = ("fuel_economy_km_per_l", "travel_time_mean_s", "travel_time_p90_s")
    shown = absolute[absolute["kind"] == "all"][
        [
            "volume",
            "penetration",
            *counts[:2],
            "unserved_share",
            *other_roads,
            counts[2],
            *figures,
            "average_speed_mps",
            "collisions",
        ]
    ].copy()
    for column in ("unserved_share", *other_roads):
        shown[column] = (100 * shown[column]).map(lambda v: f"{v:.1f} %")
    for column in (*figures, "average_speed_mps", *counts):
        shown[column] = shown[column].map(lambda v: _fmt(v, 1))
    shown["penetration"] = shown["penetration"].map(lambda v: f"{v:g}")
    shown["collisions"] = shown["collisions"].map(lambda v: f"{int(v)}")
    return shown.rename(
        columns={
            "unserved_share": "unserved (test route)",
            **{c: f"unserved ({c.removeprefix('unserved_share_')})" for c in other_roads},
        }
    )


# ---------------------------------------------------------------------------------- report


HEADLINE_FIGURES = ("F2", "F3")
"""The figures report.html shows right after its summary."""


def summary_table(results: StudyResults) -> pd.DataFrame:
    """The report's opening summary, per volume: the changes at the study's highest rate
    (mean [95 % interval] over seeds; fuel economy by both fuel models), the critical rate
    (F5's rule), the coverage at that rate (seeds pooled), collisions over every run of the
    volume, and the largest unserved share of any road in any run."""
    top = max(results.resolved.study.penetrations_pct)
    changes = results.changes[results.changes["kind"] == "all"]
    rows = []
    for volume in _volumes(results):
        row: dict[str, str] = {"volume": volume}
        at_top = changes[(changes["volume"] == volume) & (changes["penetration"] == top)]
        for column, label in (
            ("fuel_economy_change_pct", "fuel economy"),
            ("fuel_economy_sumo_change_pct", "fuel economy (SUMO)"),
            ("travel_time_change_pct", "travel time"),
        ):
            mean, _, low, high, _ = (
                t_interval(at_top[column])
                if column in at_top
                else (np.nan, np.nan, np.nan, np.nan, 0)
            )
            row[f"{label} at {top:g} % [%]"] = _interval(mean, low, high)
        rate, _ = critical_penetration(results, volume)
        row["critical rate [%]"] = "" if rate is None else f"{rate:g}"
        cov = results.coverage
        if "passages" in cov and len(cov):
            cell = cov[
                (cov["volume"] == volume) & (cov["penetration"] == top) & (cov["zone"] == "all")
            ]
            total = cell["passages"].sum()
            row[f"coordinated at {top:g} % [%]"] = (
                _fmt(100 * cell["coordinated"].sum() / total, 1) if total else ""
            )
        runs = results.per_run[
            (results.per_run["volume"] == volume) & (results.per_run["kind"] == "all")
        ]
        row["collisions"] = f"{int(runs['collisions'].sum())}"
        unserved = [c for c in runs.columns if c.startswith("unserved_share_")]
        worst = float(runs[unserved].max().max()) if unserved else np.nan
        row["most unserved [%]"] = _fmt(100 * worst, 1) if np.isfinite(worst) else ""
        rows.append(row)
    return pd.DataFrame(rows)


MARKDOWN_TABLES = (
    "fuel_economy_change",
    "fuel_economy_sumo_change",
    "travel_time_change",
    "coverage",
    "sensitivity_summary",
)
"""The tables `cavcoord report --markdown` prints (from tables/*.md)."""


def write_report(folder: Path) -> Path:
    """Write tables/, figures/ and report.html for a study directory; return the HTML path."""
    folder = Path(folder)
    results = gather(folder)
    tables = folder / "tables"
    figures = folder / "figures"
    tables.mkdir(parents=True, exist_ok=True)
    sections: list[tuple[str, str, pd.DataFrame]] = []

    def table(name: str, title: str, shown: pd.DataFrame, long: pd.DataFrame) -> None:
        long.to_csv(tables / f"{name}.csv", index=False)
        if shown.empty or not len(shown.columns):
            shown = pd.DataFrame({"note": ["none of its penetration rates is in this study"]})
        (tables / f"{name}.md").write_text(f"# {title}\n\n" + markdown_table(shown))
        sections.append((name, title, shown))

    t1, t1_long = table_t1(results)
    table("T1", "T1: fuel-economy improvement [%] at 60, 70 and 80 % CAVs", t1, t1_long)
    t2, t2_long = table_t2(results)
    table("T2", "T2: fuel-economy improvement [%] of the HDVs alone", t2, t2_long)
    volumes = _volumes(results)
    for column in CHANGE_COLUMNS:
        for kind in ("all", "hdv", "cav"):
            long = change_table(results, column, kind)
            if long["mean"].notna().sum() == 0 and (kind != "all" or "sumo" in column):
                continue  # (runs written before SUMO's fuel estimate have none)
            name = column.removesuffix("_pct") + ("" if kind == "all" else f"_{kind}")
            who = {"all": "all vehicles", "hdv": "HDVs", "cav": "CAVs"}[kind]
            title = f"{CHANGE_LABELS[column]}, {who}: mean [95 % interval] over seeds"
            table(name, title, _wide(long, volumes), long)
    shown, long = coverage_table(results)
    if not long.empty:
        table(
            "coverage",
            "Coordination coverage [%]: CAV zone passages that crossed the merging zone on a "
            "plan within 0.2 s of its t^m, per zone (seeds pooled), and the main causes of the "
            "others",
            shown,
            long,
        )
    shown, long = safety_table(results)
    if not long.empty:
        table(
            "safety",
            "Surrogate safety measures from every step (seeds pooled): per kind over the whole "
            "route, the smallest gap / delta and the time below 1, the smallest time-to-"
            "collision and the time below 3 s, the hardest braking and the time braking beyond "
            "u_min; the smallest post-encroachment time at each shared zone (negative: two "
            "approaches inside at once), and how often a CAV on its plan entered a merging zone "
            "that a vehicle of another approach was still in; every kind and zone in safety.csv "
            "(docs/safety.md)",
            shown,
            long,
        )
    shown, long = fuel_places_table(results)
    if not long.empty:
        table(
            "fuel_places",
            "Where the fuel goes: cruise / traction fuel per test-route vehicle [mL] in each "
            "part of each zone and before, between and after them (seeds pooled; per 50 m "
            "segment in fuel_places.csv and F7)",
            shown,
            long,
        )
    shown, sensitivity = sensitivity_table(results)
    if not sensitivity.empty:
        rates = " and ".join(f"{r:g}" for r in _sensitivity_rates(results))
        table(
            "sensitivity",
            f"Sensitivity: the changes at {rates} % CAVs against each variant's own baseline "
            "(mean [95 % interval] over seeds), the coverage, and the baseline's stop-and-go",
            shown,
            sensitivity,
        )
        rate = _sensitivity_rates(results)[-1]
        table(
            "sensitivity_summary",
            f"Sensitivity in short: the fuel-economy change [%] at {rate:g} % CAVs per variant "
            "and volume, mean ± half the 95 % interval over seeds (in brackets: by SUMO's "
            "emission model); travel times, coverage and stop-and-go in tables/sensitivity",
            sensitivity_summary(results, sensitivity),
            sensitivity,
        )
    ratios = pd.DataFrame(
        volume_capacity_table(results.resolved.scenario, volumes),
        columns=["volume", "place", "demand_vph", "major_vph", "hcm_capacity_vph",
                 "volume_to_capacity"],
    )  # fmt: skip
    shown = ratios.assign(
        **{
            c: ratios[c].round(0).astype(int)
            for c in ("demand_vph", "major_vph", "hcm_capacity_vph")
        },
        volume_to_capacity=ratios["volume_to_capacity"].round(2),
    )
    table(
        "volume_capacity",
        "Volume-to-capacity ratios of the yield lines by the HCM 6th ed. (roundabout entry: "
        "test route and ramp against the circulating flow; merge: the ramp against the test "
        "route; priority intersection: each side road against the test route; capacities "
        "measured in SUMO: docs/capacity.md)",
        shown,
        ratios,
    )
    results.per_run.to_csv(tables / "per_run.csv", index=False)
    results.changes.to_csv(tables / "changes_per_run.csv", index=False)
    absolute = absolute_table(results.per_run)
    table(
        "absolute",
        "Absolute figures (mean over seeds; collisions: total over seeds): test-route "
        "vehicles, every road's unserved share",
        _shown_absolute(absolute),
        absolute,
    )

    figure_list: list[tuple[str, str, list[Path]]] = [
        ("F1", "Corridor, control zones and merging zones", figure_f1(results, figures)),
        ("F2", "Fuel-economy improvement against penetration", figure_f2(results, figures)),
        ("F3", "Fuel economy, travel time and average speed change", figure_f3(results, figures)),
        ("F4", "Average speed profile per penetration rate", figure_f4(results, figures)),
    ]
    f5, f5_note = figure_f5(results, figures)
    figure_list.append(("F5", f"Speed profiles of all vehicles; {f5_note}", f5))
    figure_list.append(
        ("F6", "Average speed profiles of CAVs and HDVs", figure_f6(results, figures))
    )
    fuel_figure = figure_fuel_places(results, figures)
    if fuel_figure:
        figure_list.append(("F7", "Where the fuel goes: traction and cruise fuel", fuel_figure))
    figure_list.append(
        (
            "travel_time_distribution",
            "Travel-time distributions",
            figure_travel_times(results, figures),
        )
    )
    if not sensitivity.empty:
        figure_list.append(
            (
                "F8",
                "Sensitivity: fuel-economy and travel-time change per variant",
                figure_sensitivity(results, sensitivity, figures),
            )
        )
    out = folder / "report.html"
    out.write_text(_html(results, sections, figure_list, folder))
    return out


def _figure_html(figure: tuple[str, str, list[Path]], folder: Path, esc) -> str:
    """One figure of report.html: its PNG embedded, its SVG linked."""
    name, title, paths = figure
    png = next(p for p in paths if p.suffix == ".png")
    data = base64.b64encode(png.read_bytes()).decode()
    svg = png.with_suffix(".svg").relative_to(folder)
    return (
        f"<h3 id='f-{esc(name)}'>{esc(name)}: {esc(title)}</h3><img alt='{esc(name)}' "
        f"src='data:image/png;base64,{data}'><p><a href='{svg.as_posix()}'>SVG</a></p>"
    )


def _html(
    results: StudyResults,
    sections: list[tuple[str, str, pd.DataFrame]],
    figure_list: list[tuple[str, str, list[Path]]],
    folder: Path,
) -> str:
    study = results.resolved.study
    scenario = results.resolved.scenario
    manifest = results.manifest
    ok = int((manifest["status"] == "ok").sum())
    failed = manifest[manifest["status"] == "failed"]
    grid = len(results.resolved.grid())
    esc = html.escape
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>cavcoord study '{esc(study.name)}'</title>",
        "<style>body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;"
        "padding:0 1em;color:#222}table{border-collapse:collapse;margin:.5em 0 1.5em}"
        "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right;font-size:13px}"
        "th{background:#f3f3f3}img{max-width:100%;border:1px solid #eee}"
        "code{background:#f5f5f5;padding:0 3px}</style></head><body>",
        f"<h1>cavcoord study '{esc(study.name)}'</h1>",
        f"<p>{esc(study.description)}</p>",
        "<h2 id='summary'>Summary</h2>",
        f"<p>{ok} of {grid} runs finished. Changes against the all-human baseline of the same "
        "volume and seed, test-route vehicles; the critical rate is the lowest from which the "
        "fuel-economy gain lasts (F5).</p>",
        summary_table(results).to_html(index=False, escape=True, na_rep="", border=0),
        *(_figure_html(f, folder, esc) for f in figure_list if f[0] in HEADLINE_FIGURES),
        "<h2 id='contents'>Contents</h2><ul>"
        "<li><a href='#settings'>Scenario and settings</a></li>"
        + "".join(
            f"<li><a href='#t-{esc(name)}'>{esc(title.split(':')[0].split(' (')[0])}</a></li>"
            for name, title, _ in sections
        )
        + "".join(
            f"<li><a href='#f-{esc(name)}'>{esc(name)}: {esc(title)}</a></li>"
            for name, title, _ in figure_list
        )
        + "</ul>",
        "<h2 id='settings'>Scenario and settings</h2><ul>",
        f"<li>Scenario <code>{esc(scenario.name)}</code>: {esc(scenario.description)}; "
        f"content hash <code>{scenario.content_hash()}</code>.</li>",
        "<li>Zones: "
        + "; ".join(
            f"{esc(z.name)} (control {z.control_start_m:g}-{z.merge_start_m:g} m, merging "
            f"{z.merge_start_m:g}-{z.merge_end_m:g} m, limit {z.speed_limit_mps:g} m/s)"
            for z in scenario.intervals()
        )
        + ".</li>",
        "<li>Volumes [veh/h, "
        + " / ".join(
            "test route" if road == "main" else esc(road)
            for road in scenario.road_rates_vph(study.volumes[0])
        )
        + "]: "
        + ", ".join(
            f"{esc(v)} " + "/".join(f"{r:g}" for r in scenario.road_rates_vph(v).values())
            for v in study.volumes
        )
        + ".</li>",
        f"<li>Penetration rates: {', '.join(f'{p:g}' for p in study.penetrations_pct)} %; "
        f"seeds {study.first_seed}-{study.first_seed + study.seeds - 1}; "
        f"{study.duration_s:g} s simulated per run, the first {study.warmup_s:g} s of "
        f"departures left out; trajectories every {study.record_interval_s:g} s.</li>",
        *(
            [
                "<li>Variants (each runs the whole grid on the same seeds; the tables and "
                "figures other than the sensitivity section are of 'default'): "
                + "; ".join(
                    f"<code>{esc(v.name)}</code> "
                    + (esc(v.description) + " " if v.description else "")
                    + "("
                    + ", ".join(f"{esc(k)} = {esc(json.dumps(x))}" for k, x in v.set.items())
                    + ")"
                    for v in study.variants
                )
                + ".</li>"
            ]
            if study.variants
            else []
        ),
        f"<li>Fuel: Kamal et al. (2013), braking gate "
        f"{'on' if scenario.fuel.gate_braking else 'off'}, integrated every "
        f"{scenario.simulation.step_s:g} s step.</li>",
        f"<li>Runs: {ok} of {grid} finished"
        + (f", {len(failed)} failed (listed below)" if len(failed) else "")
        + ". Metrics are over test-route vehicles that completed the route; changes are "
        "paired by seed with the baseline of the same volume; intervals are 95 % "
        "t-intervals over seeds (none with one seed).</li></ul>",
    ]
    if len(failed):
        parts.append("<h3>Failed runs</h3><ul>")
        for row in failed.itertuples(index=False):
            parts.append(
                f"<li>{esc(row.variant)}, {esc(row.volume)}, {row.penetration:g} %, "
                f"seed {row.seed}: "
                f"{esc(row.error)}</li>"
            )
        parts.append("</ul>")
    parts.append("<h2>Tables</h2>")
    for name, title, frame in sections:
        parts.append(
            f"<h3 id='t-{esc(name)}'>{esc(title)}</h3>"
            + frame.to_html(index=False, escape=True, na_rep="", border=0)
            + f"<p><a href='tables/{name}.csv'>CSV</a> · "
            f"<a href='tables/{name}.md'>Markdown</a></p>"
        )
    parts.append("<h2>Figures</h2>")
    for figure in figure_list:
        if figure[0] not in HEADLINE_FIGURES:  # (those follow the summary)
            parts.append(_figure_html(figure, folder, esc))
    parts.append(
        "<p>Run directories: <code>runs/</code>; one row per grid point in "
        "<code>manifest.parquet</code>; the study definition in <code>study.json</code>.</p>"
        f"<p><small>{esc(json.dumps(results.resolved.identity(), sort_keys=True))}</small></p>"
        "</body></html>"
    )
    return "\n".join(parts)
