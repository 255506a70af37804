"""Benchmark: the capacity of the roundabout entry and of the on-ramp merge, measured in SUMO,
against the HCM 6th edition, for HDVs (0 % CAVs) and CAVs (100 %).

For every major flow (0-1,200 veh/h) the minor approach is saturated (`cavcoord.capacity`) and
its flow over the yield line is measured over 20 minutes after a 5-minute warm-up, on seeds 11
and 12 by default (the seeds no choice was tuned on; the mean is printed). Prints one table
per place with the HCM curve (roundabout: the single-lane entry, eq. 22-1; merge: the
gap-acceptance capacity of a minor-street right turn)
and the share of the window with a queue before the line (below about 0.8 the approach was not
saturated: the line was not the bottleneck); writes the figure to ``--plot``.

    python benchmarks/capacity.py [--plot docs/capacity.png] [--seeds 2] [--first-seed 11]
                                  [--workers 2]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
from pathlib import Path

import pandas as pd

from cavcoord.capacity import (
    PLACES,
    gap_acceptance_capacity_vph,
    hcm_roundabout_capacity_vph,
    measure_capacity,
)
from cavcoord.scenario import load_scenario

MAJOR_VPH = (0, 200, 400, 600, 800, 1000, 1200)


def _one(job: tuple[str, float, float, int]) -> dict:
    place, major, penetration, seed = job
    c = measure_capacity(load_scenario("mcity"), place, major, penetration, seed)
    return c.__dict__


def hcm(place: str, major: float) -> float:
    if place == "roundabout":
        return hcm_roundabout_capacity_vph(major)
    return gap_acceptance_capacity_vph(major)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--first-seed", type=int, default=11)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--plot", type=Path)
    args = parser.parse_args()
    jobs = [
        (place, major, penetration, seed)
        for place in PLACES
        for major in MAJOR_VPH
        for penetration in (0.0, 100.0)
        for seed in range(args.first_seed, args.first_seed + args.seeds)
    ]
    context = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(args.workers, mp_context=context) as pool:
        rows = list(pool.map(_one, jobs))
    table = pd.DataFrame(rows)
    mean = table.groupby(["place", "major_vph", "penetration_pct"], as_index=False).agg(
        flow_vph=("flow_vph", "mean"),
        queued_share=("queued_share", "mean"),
        collisions=("collisions", "sum"),
    )
    for place in PLACES:
        part = mean[mean["place"] == place]
        wide = part.pivot(index="major_vph", columns="penetration_pct")
        out = pd.DataFrame(
            {
                "major [veh/h]": wide.index.astype(int),
                "HCM [veh/h]": [round(hcm(place, m)) for m in wide.index],
                "HDVs [veh/h]": wide[("flow_vph", 0.0)].round().astype(int).to_numpy(),
                "HDV queued": wide[("queued_share", 0.0)].round(2).to_numpy(),
                "CAVs [veh/h]": wide[("flow_vph", 100.0)].round().astype(int).to_numpy(),
                "CAV queued": wide[("queued_share", 100.0)].round(2).to_numpy(),
            }
        )
        out["HDVs / HCM"] = (out["HDVs [veh/h]"] / out["HCM [veh/h]"]).round(2)
        print(f"\n{place} (minor approach saturated at 2,400 veh/h; mean of {args.seeds} seeds)")
        print(out.to_string(index=False))
    print(f"\ncollisions in {len(table)} runs: {int(table['collisions'].sum())}")
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
        curve = [i * 10.0 for i in range(0, 131)]
        for ax, place in zip(axes, PLACES, strict=True):
            part = mean[mean["place"] == place]
            ax.plot(curve, [hcm(place, m) for m in curve], "k-", lw=1, label="HCM 6th ed.")
            for penetration, label, colour in (
                (0.0, "HDVs (W99)", "#888"),
                (100.0, "CAVs", "#1e78dc"),
            ):
                cell = part[part["penetration_pct"] == penetration]
                saturated = cell["queued_share"] >= 0.8
                ax.plot(cell["major_vph"], cell["flow_vph"], "-", color=colour, lw=1)
                ax.plot(
                    cell["major_vph"][saturated],
                    cell["flow_vph"][saturated],
                    "o",
                    color=colour,
                    label=f"{label}, queue before the line",
                )
                ax.plot(
                    cell["major_vph"][~saturated],
                    cell["flow_vph"][~saturated],
                    "o",
                    mfc="white",
                    color=colour,
                    label=f"{label}, no lasting queue",
                )
            major = "circulating" if place == "roundabout" else "main-road"
            ax.set_xlabel(f"{major} flow [veh/h]")
            ax.set_title(f"{place} entry capacity")
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("entry flow [veh/h]")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120)
        print(f"figure {args.plot}")


if __name__ == "__main__":
    main()
