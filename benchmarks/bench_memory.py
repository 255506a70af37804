"""Benchmark: where a worker's memory goes, against the speed issue's 200 MB per worker.

In a fresh interpreter per row: the resident memory (peak RSS) after importing each group of
libraries a run needs, alone, then everything a run imports, then after one whole run
(`run_to_directory`, as a study's worker runs it); and the interpreter's wall time, start-up
included, which for the import rows is what the imports cost a `cavcoord run`. Prints
medians over ``--repeats`` interpreters.

    python benchmarks/bench_memory.py [--penetration 100] [--duration 3600] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time

GROUPS = {
    "python": "",
    "numpy": "import numpy",
    "pandas (with pyarrow)": "import pandas, pyarrow.parquet",
    "libsumo (SUMO and its libraries)": "import libsumo",
    "cavcoord's modules, without libsumo": "import cavcoord.cli, cavcoord.simulation",
    "everything a run imports": "import cavcoord.cli, cavcoord.simulation, libsumo",
}

RUN = """
from pathlib import Path
from cavcoord.scenario import load_scenario
from cavcoord.simulation import RunConfig, run_to_directory
config = RunConfig(load_scenario("mcity"), "high", {penetration}, 1, {duration}, 1.0)
run_to_directory(config, Path({out!r}))
"""

PEAK = "import resource; print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)"


def _peak_mb_and_s(code: str) -> tuple[float, float]:
    started = time.perf_counter()
    found = subprocess.run(
        [sys.executable, "-c", f"{code}\n{PEAK}"], check=True, capture_output=True, text=True
    )
    return float(found.stdout.strip().splitlines()[-1]), time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--penetration", type=float, default=100.0)
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    rows = dict(GROUPS)
    with tempfile.TemporaryDirectory(prefix="cavcoord-bench-memory-") as work:
        rows[f"one 1 h run at {args.penetration:g} % CAVs (high volume, seed 1)"] = RUN.format(
            penetration=args.penetration, duration=args.duration, out=f"{work}/run"
        )
        peaks = {name: [] for name in rows}
        walls = {name: [] for name in rows}
        for k in range(args.repeats):
            for name, code in rows.items():
                if "run_to_directory" in code:
                    code = code.replace(f"{work}/run", f"{work}/run{k}")
                peak, wall = _peak_mb_and_s(code)
                peaks[name].append(peak)
                walls[name].append(wall)
    print(f"a fresh interpreter's peak resident memory and wall time, median of {args.repeats}")
    print(f"{'':52s} {'peak MB':>8} {'wall s':>7}")
    for name, values in peaks.items():
        median = statistics.median
        print(f"{name:52s} {median(values):8.0f} {median(walls[name]):7.2f}")
    run = statistics.median(list(peaks.values())[-1])
    verdict = "met" if run < 200.0 else "NOT met"
    print(f"target (a worker under 200 MB): {run:.0f} MB, {verdict}")


if __name__ == "__main__":
    main()
