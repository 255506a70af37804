"""Benchmark: where a worker's memory goes, against the speed issue's 200 MB per worker.

In a fresh interpreter per row: the resident memory (peak RSS) after importing each group of
libraries a run needs, alone, then everything a run imports, then after one whole run
(`run_to_directory`, as a study's worker runs it), recorded every 1 s as the studies do and
every step as `cavcoord run` does by default; and the interpreter's wall time, start-up
included, which for the import rows is what the imports cost a `cavcoord run`. For the runs
it also prints the peak when the simulation loop ended (before the tables are built and
written) and, at the end, the private (anonymous) memory apart from the pages of the shared
libraries, which several workers on one machine share. Last, the peak of
`floor_loop.py` (libsumo stepping and reading every vehicle, nothing else) on the first
run's replay files. Prints medians over ``--repeats`` interpreters.

    python benchmarks/bench_memory.py [--penetration 100] [--duration 3600] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GROUPS = {
    "python": "",
    "numpy": "import numpy",
    "pandas (with pyarrow)": "import pandas, pyarrow.parquet",
    "libsumo (SUMO and its libraries)": "import libsumo",
    "cavcoord's modules, without libsumo": "import cavcoord.cli, cavcoord.simulation",
    "everything a run imports": "import cavcoord.cli, cavcoord.simulation, libsumo",
}

RUN = """
import json, resource
from pathlib import Path
from cavcoord.scenario import load_scenario
from cavcoord.simulation import RunConfig, run_to_directory
config = RunConfig(load_scenario("mcity"), "high", {penetration}, 1, {duration}, {interval})
loop = []
def progress(done, total):
    if done >= total:  # the last step's report (loop[0]; a last call follows the loop)
        loop.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
run_to_directory(config, Path({out!r}), progress=progress)
status = dict(line.split(":", 1) for line in open("/proc/self/status"))
kb = lambda key: int(status[key].split()[0]) / 1024.0
print(json.dumps({{"loop": loop[0], "private": kb("RssAnon"), "shared": kb("RssFile")}}))
"""

PEAK = "import resource; print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)"


def _peak_mb_and_s(code: str) -> tuple[float, float, dict]:
    """A fresh interpreter's peak RSS [MB] and wall time [s] for ``code``, and what the code
    printed as JSON on its line before the last, if anything."""
    started = time.perf_counter()
    found = subprocess.run(
        [sys.executable, "-c", f"{code}\n{PEAK}"], check=True, capture_output=True, text=True
    )
    wall = time.perf_counter() - started
    lines = found.stdout.strip().splitlines()
    extra = json.loads(lines[-2]) if len(lines) > 1 and lines[-2].startswith("{") else {}
    return float(lines[-1]), wall, extra


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--penetration", type=float, default=100.0)
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    median = statistics.median
    rows = dict(GROUPS)
    with tempfile.TemporaryDirectory(prefix="cavcoord-bench-memory-") as work:
        hours = args.duration / 3600.0
        runs = {
            f"one {hours:g} h run at {args.penetration:g} %, recorded every {label}": RUN.format(
                penetration=args.penetration,
                duration=args.duration,
                interval=interval,
                out=f"{work}/run-{tag}",
            )
            for label, tag, interval in (("1 s (studies)", "1s", 1.0), ("step", "step", None))
        }
        rows.update(runs)
        peaks = {name: [] for name in rows}
        walls = {name: [] for name in rows}
        extras = {name: [] for name in runs}
        floor = []
        for k in range(args.repeats):
            for name, code in rows.items():
                if name in runs:
                    code = code.replace(f"{work}/run-", f"{work}/{k}-run-")
                peak, wall, extra = _peak_mb_and_s(code)
                peaks[name].append(peak)
                walls[name].append(wall)
                if name in runs:
                    extras[name].append(extra)
            replay = Path(work) / f"{k}-run-1s" / "sumo" / "replay.sumocfg"
            floor.append(_peak_mb_and_s(_floor_code(replay))[0])
    print(
        f"a fresh interpreter's peak resident memory and wall time, median of {args.repeats}; "
        "for the runs also the peak when the simulation loop ended (before the tables), and "
        "at the end the private memory and the shared libraries' pages"
    )
    print(f"{'':52s} {'peak MB':>8} {'wall s':>7} {'loop MB':>8} {'private':>8} {'shared':>7}")
    for name, values in peaks.items():
        line = f"{name:52s} {median(values):8.0f} {median(walls[name]):7.2f}"
        if name in extras:
            line += "".join(
                f" {median(e[key] for e in extras[name]):{width}.0f}"
                for key, width in (("loop", 8), ("private", 8), ("shared", 7))
            )
        print(line)
    label = "the floor loop on the 1 s run's replay (libsumo only)"
    print(f"{label:52s} {median(floor):8.0f}")
    run = median(peaks[next(iter(runs))])
    verdict = "met" if run < 200.0 else "NOT met"
    print(f"target (a worker under 200 MB, a study's run): {run:.0f} MB, {verdict}")


def _floor_code(replay: Path) -> str:
    """`floor_loop.py` on ``replay``, as code for a fresh interpreter."""
    script = str(Path(__file__).resolve().parent / "floor_loop.py")
    return (
        f"import runpy, sys\nsys.argv = ['floor_loop.py', {str(replay)!r}]\n"
        f"runpy.run_path({script!r}, run_name='__main__')"
    )


if __name__ == "__main__":
    main()
