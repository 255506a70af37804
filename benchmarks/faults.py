"""Benchmark: the `faults` study (imperfect communication, issue 14), as one Markdown table.

Runs `cavcoord study --study faults --out DIR` (or resumes it: a finished study is only read),
then prints per variant and penetration rate: collisions; the coordinated share of CAV zone
passages; the CAVs' smallest gap / delta and their share of time below delta in the control
and merging zones; their share of time with a time-to-collision below 3 s; the smallest
post-encroachment time at the merge and the roundabout over all vehicles, and how many times
a CAV on its plan entered a merging zone that a vehicle of another approach was still in; the
fuel-economy and travel-time change of the test route against the variant's own all-human
baseline (`cavcoord.report`).

    python benchmarks/faults.py DIR [--seeds N]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from cavcoord.report import gather, markdown_table, on_plan_encroachments
from cavcoord.study import StudyStore

ZONES = ("merge", "speed_reduction", "roundabout")


def _coordinated_encroachments(run_dir: Path) -> int:
    """Negative PETs in which the later vehicle was a CAV that crossed on its plan."""
    events = pq.read_table(run_dir / "events.parquet").to_pandas()
    pets = pq.read_table(run_dir / "encroachments.parquet").to_pandas()
    return on_plan_encroachments(events, pets)["on_plan_encroachments"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--seeds", type=int, default=None, help="seeds (default: the file's)")
    args = parser.parse_args()
    cli = Path(sys.executable).with_name("cavcoord")  # the one installed with this Python
    command = [str(cli) if cli.exists() else "cavcoord", "study", "--study", "faults"]
    command += ["--out", str(args.out)]
    if args.seeds:
        command += ["--seeds", str(args.seeds)]
    if (args.out / "study.json").exists():
        command.append("--resume")
    subprocess.run(command, check=True)
    results = gather(args.out)
    store = StudyStore(args.out)
    manifest = store.read_manifest()
    manifest = manifest[manifest["status"] == "ok"]
    safety = results.variant_safety
    changes = results.variant_changes
    changes = changes[changes["kind"] == "all"]
    coverage = results.variant_coverage
    rows = []
    variants = list(results.resolved.variants)
    for variant in variants:
        for rate in sorted(manifest["penetration"].unique()):
            runs = manifest[(manifest["variant"] == variant) & (manifest["penetration"] == rate)]
            if runs.empty:
                continue
            part = safety[(safety["variant"] == variant) & (safety["penetration"] == rate)]
            cav = part[(part["kind"] == "cav") & part["zone"].isin(ZONES)]
            everyone = part[part["kind"] == "all"]
            covered = coverage[
                (coverage["variant"] == variant)
                & (coverage["penetration"] == rate)
                & (coverage["zone"] == "all")
            ]
            change = changes[(changes["variant"] == variant) & (changes["penetration"] == rate)]
            collisions = results.variant_per_run
            collisions = collisions[
                (collisions["variant"] == variant)
                & (collisions["penetration"] == rate)
                & (collisions["kind"] == "all")
            ]["collisions"].sum()
            time_s = cav["vehicle_time_s"].sum()
            passages = covered["passages"].sum()
            row = {
                "variant": variant,
                "penetration": f"{rate:g}",
                "collisions": int(collisions),
                "coordinated [%]": (
                    f"{100 * covered['coordinated'].sum() / passages:.1f}" if passages else ""
                ),
                "CAV min gap/delta in zones": (
                    f"{cav['min_gap_ratio'].min():.2f}" if time_s else ""
                ),
                "CAV below delta [%]": (
                    f"{100 * cav['below_delta_s'].sum() / time_s:.1f}" if time_s else ""
                ),
                "CAV TTC < 3 s [%]": (
                    f"{100 * cav['ttc_below_3_s'].sum() / time_s:.2f}" if time_s else ""
                ),
            }
            for zone in ("merge", "roundabout"):
                value = everyone.loc[everyone["zone"] == zone, "pet_min_s"].min()
                row[f"min PET {zone} [s]"] = f"{value:.2f}" if np.isfinite(value) else ""
            row["on-plan CAV entered an occupied merging zone"] = sum(
                _coordinated_encroachments(store.resolve(r)) for r in runs["run_dir"]
            )
            for column, label in (
                ("fuel_economy_change_pct", "fuel economy change [%]"),
                ("travel_time_change_pct", "travel time change [%]"),
            ):
                value = change[column].mean() if len(change) else np.nan
                row[label] = f"{value:+.1f}" if np.isfinite(value) and rate > 0 else ""
            rows.append(row)
    seeds = sorted(manifest["seed"].unique())
    print(f"faults study, high volume, seeds {seeds[0]}-{seeds[-1]}, {args.out}\n")
    print(markdown_table(pd.DataFrame(rows)))


if __name__ == "__main__":
    main()
