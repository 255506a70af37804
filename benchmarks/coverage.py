"""Benchmark: the coordination coverage at 100 % CAVs, the study's "optimal coordination" case.

Runs the built-in scenario at 100 % CAVs for each volume and seed (one simulated hour each,
in parallel processes) and prints, per volume and zone, the share of CAV zone passages that
were coordinated (crossed the merging zone on a plan within 0.2 s of its t^m) and why the
others were not (`cavcoord.control.layer.LOST_REASONS`), with the collisions. Targets
(issue 11): at least 95 % in every zone at the low and medium volumes, 90 % at the high volume,
and no collision.

Design choices are tuned on seeds 1-5 (the default); the paper study is reported on seeds
11-15 (`--first-seed 11`), which no choice was tuned on.

    python benchmarks/coverage.py [--policy full|legacy|both] [--seeds 5] [--first-seed 1]
                                  [--volumes high,medium,low] [--duration 3600] [--workers 2]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import os
import sys
import tempfile
from pathlib import Path

import pandas as pd

from cavcoord.report import markdown_table
from cavcoord.scenario import POLICIES, ScenarioError, load_scenario, with_policy, with_settings

TARGETS = {"low": 0.95, "medium": 0.95, "high": 0.90}


ZONES = ("merge", "speed_reduction", "roundabout")


def _zone_order(zone: str) -> tuple[int, str]:
    """The built-in corridor's zones in their order, then any others by name, then 'all'."""
    if zone == "all":
        return (len(ZONES) + 1, zone)
    return (ZONES.index(zone), zone) if zone in ZONES else (len(ZONES), zone)


def _run(
    policy: str, volume: str, seed: int, duration: float, folder: str, settings: list[str]
) -> dict:
    from cavcoord.metrics import coverage, run_metrics
    from cavcoord.simulation import RunConfig, simulate

    scenario = with_policy(with_settings(load_scenario("mcity"), settings), policy)
    config = RunConfig(scenario, volume, 100.0, seed, duration, record_interval_s=10.0)
    result = simulate(config, Path(folder) / f"{policy}-{volume}-{seed}")
    table = coverage(result.events.to_pandas())
    figures = run_metrics(result.vehicles).set_index("kind").loc["all"]
    table["travel_time_mean_s"] = figures["travel_time_mean_s"]
    table["fuel_economy_km_per_l"] = figures["fuel_economy_km_per_l"]
    table.insert(0, "seed", seed)
    table.insert(0, "volume", volume)
    table.insert(0, "policy", policy)
    return {
        "coverage": table,
        "collisions": result.collisions.to_pandas().assign(policy=policy, volume=volume, seed=seed),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="full", choices=[*POLICIES, "both"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=1)
    parser.add_argument("--volumes", default="high,medium,low")
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="change a scenario field as `cavcoord run --set` does, e.g. "
        "--set merge.ramp_length_m=400",
    )
    args = parser.parse_args()
    policies = list(POLICIES) if args.policy == "both" else [args.policy]
    volumes = args.volumes.split(",")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    try:  # bad settings: one sentence here, not a traceback from every worker
        with_settings(load_scenario("mcity"), args.set)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    work = tempfile.mkdtemp(prefix="cavcoord-coverage-")
    os.environ.setdefault("CAVCOORD_CACHE", str(Path(work) / "cache"))
    jobs = [(p, v, s) for p in policies for v in volumes for s in seeds]
    context = multiprocessing.get_context("spawn")
    results = []
    with cf.ProcessPoolExecutor(args.workers, mp_context=context) as pool:
        futures = [pool.submit(_run, p, v, s, args.duration, work, args.set) for p, v, s in jobs]
        for done, future in enumerate(cf.as_completed(futures), 1):
            results.append(future.result())
            print(f"\r{done}/{len(jobs)} runs", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    table = pd.concat([r["coverage"] for r in results], ignore_index=True).fillna(0)
    collided = pd.concat([r["collisions"] for r in results], ignore_index=True)
    collisions = len(collided)
    lost = [c for c in table.columns if c.startswith("lost_")]
    totals = table.groupby(["policy", "volume", "zone"], sort=False)[
        ["passages", "coordinated", *lost]
    ].sum()
    totals["share"] = totals["coordinated"] / totals["passages"]
    print(
        f"100 % CAVs, seeds {seeds.start}-{seeds.stop - 1}, {args.duration:g} s each; "
        "coordinated share of the CAV zone passages (all seeds pooled)\n"
    )
    for policy in policies:
        shares = totals.loc[policy, "share"].unstack("zone")
        shares = shares.reindex(index=[v for v in volumes if v in shares.index])
        # zones in the corridor's order, whichever run finished first
        shares = shares[sorted(shares.columns, key=_zone_order)]
        print(f"policy {policy}:")
        print(markdown_table((100 * shares).round(1).reset_index()))
        per_seed = table[(table.policy == policy) & (table.zone == "all")]
        print(
            "per seed (all zones): "
            + "; ".join(
                f"{v} "
                + " / ".join(
                    f"{100 * x:.1f}"
                    for x in per_seed[per_seed.volume == v].sort_values("seed")["coordinated_share"]
                )
                + " %"
                for v in volumes
                if v in set(per_seed.volume)
            )
        )
        means = per_seed.groupby("volume")[["travel_time_mean_s", "fuel_economy_km_per_l"]]
        print("test-route vehicles, mean over the seeds (travel time [s], fuel economy [km/l]):")
        print(markdown_table(means.mean().reindex([v for v in volumes]).round(2).reset_index()))
        causes = totals.loc[policy, lost]
        causes = causes.loc[:, causes.sum() > 0]
        causes.columns = [c.removeprefix("lost_") for c in causes.columns]
        print("passages lost, by cause:")
        print(markdown_table(causes.astype(int).reset_index()))
        if policy == "full":
            zone_shares = shares.drop(columns="all", errors="ignore")
            met = all((zone_shares.loc[v] >= TARGETS.get(v, 0.0)).all() for v in zone_shares.index)
            verdict = "met" if met else "NOT met"
            print(f"targets (95 % low/medium, 90 % high, every zone): {verdict}")
        print()
    print(f"collisions in all {len(jobs)} runs: {collisions}")
    if collisions:
        shown = ["policy", "volume", "seed", "time_s", "collider", "victim", "lane", "type"]
        print(markdown_table(collided[shown]))


if __name__ == "__main__":
    main()
