"""Benchmark: a 1 h high-volume baseline `cavcoord run` against bare `sumo -c` on its own files.

Prints medians over several interleaved repetitions (the machine is shared and noisy, so the
ratio measured in the same run is the figure to quote) and the peak memory of each process.

    python benchmarks/bench_run.py [--repeats 5] [--duration 3600] [--volume high]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

from cavcoord.network import sumo_binary

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import timed  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--volume", default="high")
    parser.add_argument("--penetration", type=float, default=0.0)
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="cavcoord-bench-"))
    cavcoord = [
        sys.executable,
        "-m",
        "cavcoord.cli",
        "run",
        "--quiet",
        "--volume",
        args.volume,
        "--penetration",
        f"{args.penetration:g}",
        "--duration",
        f"{args.duration:g}",
    ]
    # warm the network cache and produce the replay files once
    timed([*cavcoord, "--out", str(work / "warm")])
    replay = work / "warm" / "sumo" / "replay.sumocfg"
    ours, inner, bare, ours_mem, bare_mem = [], [], [], [], []
    for k in range(args.repeats):
        out = work / f"run{k}"
        wall, memory = timed([*cavcoord, "--out", str(out)])
        ours.append(wall)
        ours_mem.append(memory)
        inner.append(json.loads((out / "run.json").read_text())["wall_s"])
        # bare SUMO on the same input, writing the same tripinfo our run writes
        wall, memory = timed(
            [sumo_binary(), "-c", str(replay), "--tripinfo-output", str(work / f"bare{k}.xml")]
        )
        bare.append(wall)
        bare_mem.append(memory)
        shutil.rmtree(out)
    rows = json.loads((work / "warm" / "run.json").read_text())
    median = statistics.median
    print(
        f"{args.volume} volume, {args.penetration:g} % CAVs, {args.duration:g} s simulated, "
        f"recording every step, {rows['vehicles_scheduled']} vehicles, "
        f"median of {args.repeats}"
    )
    print(f"  cavcoord run (whole command)   {median(ours):6.2f} s   peak {max(ours_mem):6.0f} MB")
    print(f"  of which simulate + record     {median(inner):6.2f} s")
    print(f"  sumo -c (same files)           {median(bare):6.2f} s   peak {max(bare_mem):6.0f} MB")
    ratios = [a / b for a, b in zip(ours, bare, strict=True)]
    print(f"  ratio cavcoord / sumo          {median(ratios):6.2f} x  (median of per-pair ratios)")
    print(f"  ratio simulate / sumo          {median(inner) / median(bare):6.2f} x")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
