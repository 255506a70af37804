"""Benchmark: a study on a local Dask cluster, two one-thread workers against one two-thread worker.

A worker with one thread runs its runs in its own process; a worker with several threads runs
each in a child process (`cavcoord.children`), one per thread. This measures what that costs:
for each repetition, a fresh `LocalCluster` of each shape (interleaved) and `cavcoord study
--dask ADDRESS` on it, timed from the command's start to its end (the cluster's own start is
not counted; the children's start is, since they start with the first run). Prints the
medians, their ratio, and the largest peak memory of any run.

    python benchmarks/bench_dask.py [--repeats 3] [--duration 3600] [--seeds 2]
                                    [--volumes high] [--penetrations 0,100]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import timed, timed_study  # noqa: E402

SHAPES = {"2 workers x 1 thread": (2, 1), "1 worker x 2 threads": (1, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--volumes", default="high")
    parser.add_argument("--penetrations", default="0,100")
    args = parser.parse_args()
    from distributed import LocalCluster

    work = Path(tempfile.mkdtemp(prefix="cavcoord-bench-dask-"))
    os.environ.setdefault("CAVCOORD_CACHE", str(work / "cache"))
    cli = [sys.executable, "-m", "cavcoord.cli"]
    timed([*cli, "run", "--out", str(work / "warm"), "--duration", "10", "--quiet"])
    walls: dict[str, list[float]] = {name: [] for name in SHAPES}
    peaks: dict[str, float] = dict.fromkeys(SHAPES, 0.0)
    runs = 0
    for repeat in range(args.repeats):
        for name, (workers, threads) in SHAPES.items():
            out = work / f"study-{repeat}-{workers}x{threads}"
            with LocalCluster(
                n_workers=workers, threads_per_worker=threads, processes=True,
                dashboard_address=None, silence_logs=50,
            ) as cluster:  # fmt: skip
                command = [
                    *cli, "study", "--out", str(out), "--dask", cluster.scheduler_address,
                    "--seeds", str(args.seeds), "--volumes", args.volumes,
                    "--penetrations", args.penetrations, "--duration", f"{args.duration:g}",
                    "--quiet", "--no-report",
                ]  # fmt: skip
                wall, manifest = timed_study(command, out)
            runs = len(manifest)
            walls[name].append(wall)
            peaks[name] = max(peaks[name], float(manifest["worker_peak_rss_mb"].max()))
            print(f"repeat {repeat + 1}, {name}: {wall:.1f} s for {runs} runs", flush=True)
            shutil.rmtree(out, ignore_errors=True)
    print()
    print(f"{runs} runs of {args.duration:g} s ({args.volumes}, {args.penetrations} % CAVs)")
    medians = {name: statistics.median(w) for name, w in walls.items()}
    for name, wall in medians.items():
        print(f"  {name}: {wall:6.1f} s  ({60 * runs / wall:.1f} runs/min), "
              f"peak memory per run {peaks[name]:.0f} MB")  # fmt: skip
    one, two = medians.values()
    ratio = statistics.median(b / a for a, b in zip(*walls.values(), strict=True))
    print(f"  two threads over two workers: {two / one:.3f} (median of pairs {ratio:.3f})")


if __name__ == "__main__":
    main()
