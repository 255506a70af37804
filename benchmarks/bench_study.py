"""Benchmark: the one-seed `paper` study (33 one-hour runs) with 1 and with 2 workers.

For each repetition, `cavcoord study --seeds 1 --no-report` runs with 1 worker and then with
2 workers (alternating, on the same network cache), then `cavcoord report` on the result.
Prints medians of the total wall time, runs per minute, parallel efficiency T1 / (2 T2) and
the report's time; the largest peak memory of any worker over all repetitions; and the disk
used per run. Targets (the speed issue's, printed with their verdicts): under 30 s on 2 cores,
efficiency at 2 workers of at least 90 %, under 200 MB per worker (an earlier issue asked
for 3 minutes and 85 %).

    python benchmarks/bench_study.py [--repeats 3] [--duration 3600] [--seeds 1]
                                     [--study NAME|FILE] [--volumes high] [--penetrations 0,100]

``--study arterial --volumes high --penetrations 0,100`` times the six-zone corridor's study at
its high volume (the any-corridor issue's scaling figures).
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


def _disk_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--study", default="paper", help="built-in name or TOML file")
    parser.add_argument("--volumes", default=None, help="comma-separated (default: the study's)")
    parser.add_argument("--penetrations", default=None, help="comma-separated [%%]")
    args = parser.parse_args()
    grid = ["--study", args.study]
    if args.volumes:
        grid += ["--volumes", args.volumes]
    if args.penetrations:
        grid += ["--penetrations", args.penetrations]
    work = Path(tempfile.mkdtemp(prefix="cavcoord-bench-study-"))
    os.environ.setdefault("CAVCOORD_CACHE", str(work / "cache"))
    cli = [sys.executable, "-m", "cavcoord.cli"]
    # Build the network once, so that no timed run pays for it.
    from cavcoord.study import load_study

    scenario = load_study(args.study).scenario
    timed([*cli, "run", "--out", str(work / "warm"), "--duration", "10", "--quiet",
           "--scenario", scenario])  # fmt: skip

    walls: dict[int, list[float]] = {1: [], 2: []}
    serial: list[float] = []
    peaks: list[float] = []
    reports: list[float] = []
    disk: list[float] = []
    runs = 0
    for repeat in range(args.repeats):
        for workers in (1, 2):
            out = work / f"study-{repeat}-{workers}"
            command = [
                *cli, "study", "--out", str(out), "--seeds", str(args.seeds), *grid,
                "--duration", f"{args.duration:g}", "--workers", str(workers),
                "--quiet", "--no-report",
            ]  # fmt: skip
            wall, manifest = timed_study(command, out)
            runs = len(manifest)
            walls[workers].append(wall)
            peaks.append(float(manifest["worker_peak_rss_mb"].max()))
            if workers == 1:
                serial.append(float(manifest["wall_s"].sum()))
                report_wall, _ = timed([*cli, "report", str(out)])
                reports.append(report_wall)
                disk.append(_disk_mb(out / "runs") / runs)
            print(
                f"repeat {repeat + 1}, {workers} worker(s): {wall:.1f} s for {runs} runs",
                flush=True,
            )
            if workers == 2 and repeat < args.repeats - 1:
                shutil.rmtree(out, ignore_errors=True)

    one, two = statistics.median(walls[1]), statistics.median(walls[2])
    efficiency = statistics.median(a / (2 * b) for a, b in zip(walls[1], walls[2], strict=True))
    print()
    print(f"{args.study} study, {args.seeds} seed(s), {args.duration:g} s per run, {runs} runs")
    print(f"  1 worker : {one:7.1f} s  ({60 * runs / one:.1f} runs/min)")
    print(f"  2 workers: {two:7.1f} s  ({60 * runs / two:.1f} runs/min)")
    print(f"  parallel efficiency at 2 workers (median of pairs): {efficiency:.0%}")
    print(f"  sum of the runs' own wall times (1 worker): {statistics.median(serial):.1f} s")
    print(f"  report: {statistics.median(reports):.1f} s")
    print(f"  peak memory per worker: {max(peaks):.0f} MB")
    print(f"  disk per run: {statistics.median(disk):.2f} MB")
    print(f"  (work folder {work})")
    for name, met in (
        (f"under 30 s on 2 workers: {two:.1f} s", two < 30.0),
        (f"parallel efficiency at least 90 %: {efficiency:.0%}", efficiency >= 0.9),
        (f"under 200 MB per worker: {max(peaks):.0f} MB", max(peaks) < 200.0),
    ):
        print(f"target ({name}), {'met' if met else 'NOT met'}")


if __name__ == "__main__":
    main()
