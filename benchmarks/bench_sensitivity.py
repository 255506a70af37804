"""Benchmark: the one-seed built-in `sensitivity` study on 2 workers, and its report.

Runs `cavcoord study --study sensitivity --seeds 1 --workers 2 --no-report`, then
`cavcoord report` on the result, ``--repeats`` times (the network of every variant is built
in the first repetition's runs and cached, as on any machine after its first study), and
prints the medians of the study's and the report's wall times, the runs per minute and the
largest peak memory of any worker. Target: under 5 minutes on 2 cores.

    python benchmarks/bench_sensitivity.py [--repeats 1] [--seeds 1] [--keep DIR]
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
from common import finished_manifest, timed  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--keep", type=Path, help="keep the last study in this directory")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="cavcoord-bench-sensitivity-"))
    os.environ.setdefault("CAVCOORD_CACHE", str(work / "cache"))
    cli = [sys.executable, "-m", "cavcoord.cli"]
    studies, reports, peaks = [], [], []
    runs = 0
    out = work / "study"
    for repeat in range(args.repeats):
        shutil.rmtree(out, ignore_errors=True)
        command = [
            *cli, "study", "--study", "sensitivity", "--out", str(out), "--seeds",
            str(args.seeds), "--workers", "2", "--quiet", "--no-report",
        ]  # fmt: skip
        wall, _ = timed(command)
        manifest = finished_manifest(out)
        runs = len(manifest)
        peaks.append(float(manifest["worker_peak_rss_mb"].max()))
        report_wall, _ = timed([*cli, "report", str(out)])
        studies.append(wall)
        reports.append(report_wall)
        print(f"repeat {repeat + 1}: study {wall:.1f} s, report {report_wall:.1f} s", flush=True)
    study = statistics.median(studies)
    print()
    print(f"sensitivity study, {args.seeds} seed(s), {runs} runs, 2 workers")
    print(f"  study : {study:7.1f} s  ({60 * runs / study:.1f} runs/min)")
    print(f"  report: {statistics.median(reports):7.1f} s")
    print(f"  peak memory per worker: {max(peaks):.0f} MB")
    if args.keep is not None:
        shutil.rmtree(args.keep, ignore_errors=True)
        shutil.move(out, args.keep)
        print(f"  study kept in {args.keep}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
