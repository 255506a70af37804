"""A study's results in one Markdown table: the README's table for each built-in scenario.

Reads a finished study directory (for example `cavcoord study --study intersection --out S`)
and prints, per volume and for 50 % and 100 % CAVs (or the penetration rates given), the change
against the all-human baseline of the same volume and seed of the test-route vehicles (mean
over seeds, with its 95 % interval): fuel economy by the study's Kamal model and by SUMO's
HBEFA4, travel time; the share of CAV zone passages coordinated (seeds pooled) over all zones
and in the zone where it is lowest; then the collisions of all runs.

    python benchmarks/study_table.py STUDY_DIR [--penetrations 50,100]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from cavcoord.report import _volumes, change_table, coverage_table, gather, markdown_table

MEASURES = {
    "fuel_economy_change_pct": "fuel economy",
    "fuel_economy_sumo_change_pct": "(HBEFA4)",
    "travel_time_change_pct": "travel time",
}


def _cell(row: pd.Series) -> str:
    if pd.isna(row["ci_low"]):
        return f"{row['mean']:+.1f} %"
    return f"{row['mean']:+.1f} % [{row['ci_low']:+.1f}, {row['ci_high']:+.1f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", type=Path)
    parser.add_argument("--penetrations", default="50,100", help="rates to show [%%]")
    args = parser.parse_args()
    results = gather(args.study)
    rates = [float(p) for p in args.penetrations.split(",")]
    tables = {
        column: change_table(results, column).set_index(["volume", "penetration"])
        for column in MEASURES
    }
    _, coverage = coverage_table(results)
    seeds = sorted(results.per_run["seed"].unique())
    print(
        f"study {results.resolved.study.name!r} on scenario {results.resolved.scenario.name!r}, "
        f"seeds {seeds[0]}-{seeds[-1]}, change against the all-human baseline, mean "
        "[95 % interval]:\n"
    )
    rows = []
    for volume in _volumes(results):
        for rate in rates:
            row = {"volume": volume, "CAVs": f"{rate:g} %"}
            for column, title in MEASURES.items():
                row[title] = _cell(tables[column].loc[(volume, rate)])
            part = coverage[(coverage["volume"] == volume) & (coverage["penetration"] == rate)]
            shares = part.set_index("zone")["coordinated_share"]
            zones = shares.drop("all")
            row["coordinated"] = f"{100 * shares['all']:.1f} %"
            row["lowest zone"] = f"{zones.idxmin()} {100 * zones.min():.1f} %"
            rows.append(row)
    print(markdown_table(pd.DataFrame(rows)))
    collisions = int(results.per_run.loc[results.per_run["kind"] == "all", "collisions"].sum())
    print(f"\ncollisions in the {len(results.manifest)} runs: {collisions}")


if __name__ == "__main__":
    main()
