"""Benchmark: one run on each SUMO backend, libsumo in-process and TraCI over the socket.

The same run (by default 10 minutes at the high volume, 50 % CAVs, seed 1) through
`LibsumoBackend` and `TraciBackend` (plain ``sumo``, no GUI), interleaved; prints each run's
wall time, SUMO's steps, the control layer with its commands, and checks that the vehicle
tables are equal.

    python benchmarks/bench_backend.py [--repeats 1] [--duration 600] [--penetration 50]
"""

from __future__ import annotations

import argparse
import os
import tempfile

import pandas as pd

from cavcoord.backend import LibsumoBackend, TraciBackend
from cavcoord.scenario import load_scenario
from cavcoord.simulation import RunConfig, simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--volume", default="high")
    parser.add_argument("--penetration", type=float, default=50.0)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    config = RunConfig(
        load_scenario("mcity"), args.volume, args.penetration, args.seed, args.duration
    )
    print(f"load average before: {os.getloadavg()[0]:.2f} (2 cores, shared)")
    tables = {}
    for repeat in range(args.repeats):
        for name, make in (("libsumo", LibsumoBackend), ("traci", TraciBackend)):
            with tempfile.TemporaryDirectory() as folder:
                result = simulate(config, folder, backend=make())
            meta = result.meta
            tables[name] = result.vehicles
            print(
                f"{repeat} {name:8s} wall {meta['wall_s']:6.2f} s  sumo steps "
                f"{meta['sumo_step_wall_s']:5.2f} s  control {meta['control_wall_s']:5.2f} s  "
                f"({meta['vehicle_steps']} vehicle-steps)"
            )
    pd.testing.assert_frame_equal(tables["libsumo"], tables["traci"], check_exact=True)
    print("vehicles.parquet equal on both backends")


if __name__ == "__main__":
    main()
