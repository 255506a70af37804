"""The README's comparison of two coordination policies on the same seeds, as Markdown.

Reads two finished study directories of the same grid (for example `cavcoord study --out A`
and `cavcoord study --out B --policy legacy`) and prints, per measure (fuel-economy change,
travel-time change against the all-human baseline), the first study's mean [95 % interval] and
the second's mean per volume and penetration rate (and the fuel-economy change by SUMO's own
emission model, where the studies have it), in how many cells of the mixed range the second's
mean lies within the first's interval (Kamal fuel economy and travel time), then both
studies' coordination coverage at 100 % per zone, and the collisions of both.

    python benchmarks/policy_tables.py STUDY_DIR OTHER_STUDY_DIR
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from cavcoord.report import _volumes, change_table, coverage_table, gather, markdown_table

MEASURES = {
    "fuel_economy_change_pct": "Fuel economy change [%]",
    "travel_time_change_pct": "Travel-time change [%]",
    "fuel_economy_sumo_change_pct": "Fuel economy change by SUMO's emission model (HBEFA4) [%]",
}
COUNTED = ("fuel_economy_change_pct", "travel_time_change_pct")  # the mixed-range comparison


def _policy(results) -> str:
    return results.resolved.scenario.coordination.policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", type=Path)
    parser.add_argument("other", type=Path)
    args = parser.parse_args()
    first, second = gather(args.study), gather(args.other)
    names = _policy(first), _policy(second)
    volumes = _volumes(first)
    seeds = sorted(first.per_run["seed"].unique())
    print(f"seeds {seeds[0]}-{seeds[-1]}; {names[0]}: mean [95 % interval], {names[1]}: mean\n")
    outside, cells = [], 0
    for column, title in MEASURES.items():
        a = change_table(first, column).set_index(["volume", "penetration"])
        b = change_table(second, column).set_index(["volume", "penetration"])
        if a["mean"].notna().sum() == 0:
            continue  # (studies written before SUMO's fuel estimate have none)
        rows = []
        top = a.index.get_level_values("penetration").max()
        for rate in sorted(a.index.get_level_values("penetration").unique()):
            row = {"penetration [%]": f"{rate:g}"}
            for volume in volumes:
                x, y = a.loc[(volume, rate)], b.loc[(volume, rate)]
                row[f"{volume}, {names[0]}"] = (
                    f"{x['mean']:+.2f} [{x['ci_low']:+.2f}, {x['ci_high']:+.2f}]"
                )
                row[f"{volume}, {names[1]}"] = f"{y['mean']:+.2f}"
                if rate < top and column in COUNTED:  # the mixed range
                    cells += 1
                    if not x["ci_low"] <= y["mean"] <= x["ci_high"]:
                        outside.append(f"{title.split(' [')[0].lower()} {volume} {rate:g} %")
            rows.append(row)
        print(f"{title}, test-route vehicles:\n")
        print(markdown_table(pd.DataFrame(rows)))
    print(
        f"mixed range (below {top:g} %): the {names[1]} mean lies within the {names[0]} 95 % "
        f"interval in {cells - len(outside)} of {cells} cells"
        + (f"; outside: {', '.join(outside)}" if outside else "")
        + "\n"
    )
    rows = []
    for results, name in ((first, names[0]), (second, names[1])):
        _, long = coverage_table(results)
        full = long[long["penetration"] == long["penetration"].max()]
        for volume in volumes:
            part = full[full["volume"] == volume].set_index("zone")["coordinated_share"]
            row = {"volume": volume, "policy": name}
            row.update({zone: f"{100 * share:.1f}" for zone, share in part.items()})
            rows.append(row)
    print("Coordination coverage at 100 % CAVs [%] (seeds pooled):\n")
    print(markdown_table(pd.DataFrame(rows).fillna("")))
    for results, name in ((first, names[0]), (second, names[1])):
        collisions = int(results.per_run.loc[results.per_run["kind"] == "all", "collisions"].sum())
        print(f"collisions in the {len(results.manifest)} runs of the {name} study: {collisions}")


if __name__ == "__main__":
    main()
