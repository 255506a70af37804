"""Benchmark: the test route's mean travel time and fuel per seed, for tuning on seeds 1-5.

Runs the built-in scenario (one simulated hour per run, in parallel processes) at the given
volume, penetration rates and seeds, and prints per rate the test-route vehicles' mean travel
time per seed, its mean over the seeds, and the mean fuel per vehicle (every test-route vehicle
that arrived, from the first one: no warm-up, unlike a study's tables). Coverage
(`coverage.py`) is what the coordination is tuned for; near capacity, this is what a researcher
reads next, seed by seed, since one seed that queues decides the mean.

    python benchmarks/travel_times.py [--volume high] [--penetrations 100,50] [--seeds 5]
                                      [--first-seed 1] [--policy full|legacy] [--workers 2]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import os
import statistics
import tempfile
from pathlib import Path


def _run(volume: str, penetration: float, seed: int, policy: str, folder: str):
    from cavcoord.scenario import load_scenario, with_policy
    from cavcoord.simulation import RunConfig, simulate

    scenario = with_policy(load_scenario("mcity"), policy)
    config = RunConfig(scenario, volume, penetration, seed, 3600.0, record_interval_s=10.0)
    result = simulate(config, Path(folder) / f"{volume}-{penetration:g}-{seed}")
    vehicles = result.vehicles
    arrived = vehicles[(vehicles.route == "main") & (vehicles.status == "arrived")]
    return penetration, seed, float(arrived.travel_time_s.mean()), float(arrived.fuel_ml.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--volume", default="high")
    parser.add_argument("--penetrations", default="100,50")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=1)
    parser.add_argument("--policy", default="full", choices=["full", "legacy"])
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    penetrations = [float(p) for p in args.penetrations.split(",")]
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    work = tempfile.mkdtemp(prefix="cavcoord-travel-times-")
    os.environ.setdefault("CAVCOORD_CACHE", str(Path(work) / "cache"))
    jobs = [(args.volume, p, s, args.policy, work) for p in penetrations for s in seeds]
    context = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(args.workers, mp_context=context) as pool:
        results = list(pool.map(_run, *zip(*jobs, strict=True)))
    print(
        f"{args.volume} volume, policy {args.policy}, seeds {seeds[0]}-{seeds[-1]}, 1 h each; "
        "test-route vehicles that arrived"
    )
    for p in penetrations:
        rows = sorted((r for r in results if r[0] == p), key=lambda r: r[1])
        times = " / ".join(f"{r[2]:.1f}" for r in rows)
        print(
            f"{p:g} %: mean travel time per seed {times} s, over the seeds "
            f"{statistics.mean(r[2] for r in rows):.1f} s; mean fuel "
            f"{statistics.mean(r[3] for r in rows):.1f} mL"
        )


if __name__ == "__main__":
    main()
