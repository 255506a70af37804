"""Benchmark: demand above capacity. Each road's high volume times a factor, one run each.

For each factor and penetration, one `cavcoord run` (the whole command, trajectories every
second) at the built-in scenario's high volume with every road's demand multiplied by the
factor; prints per run the wall time, the peak resident memory of the process, the collisions,
the coordinated share of CAV zone passages, and per road the unserved vehicles, the most
vehicles waiting for insertion at once and the most standing on the road (run.json's
`queues`). The runs must end, with no collision; the memory should not grow with the factor
beyond what the larger demand table and trajectories take.

    python benchmarks/overload.py [--factors 1,2,3] [--penetrations 0,100] [--duration 3600]
                                  [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import timed  # noqa: E402

from cavcoord.scenario import load_scenario  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--factors", default="1,2,3", help="comma-separated demand factors")
    parser.add_argument("--penetrations", default="0,100", help="comma-separated [%%]")
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    high = load_scenario("mcity").demand.volumes["high"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="cavcoord-overload-") as work:
        for factor in [float(f) for f in args.factors.split(",")]:
            for penetration in [float(p) for p in args.penetrations.split(",")]:
                out = Path(work) / f"x{factor:g}-p{penetration:g}"
                settings = [
                    f"demand.volumes.high.{field}={factor * value:g}"
                    for field, value in high.model_dump().items()
                ]
                command = [
                    *(sys.executable, "-m", "cavcoord.cli", "run", "--quiet"),
                    *("--volume", "high", "--penetration", f"{penetration:g}"),
                    *("--seed", str(args.seed), "--duration", f"{args.duration:g}"),
                    *("--record-interval", "1", "--out", str(out)),
                    *(item for setting in settings for item in ("--set", setting)),
                ]
                wall, memory = timed(command)
                meta = json.loads((out / "run.json").read_text())
                coverage = meta["coverage"]["coordinated_share"]
                rows.append((factor, penetration, wall, memory, meta, coverage))
                print(f"factor {factor:g}, {penetration:g} % done: {wall:.1f} s", file=sys.stderr)
    print(
        f"high volume times a factor, seed {args.seed}, {args.duration:g} s simulated, "
        "trajectories every second; per road: unserved / most waiting to enter / most standing"
    )
    roads = sorted(rows[0][4]["queues"])
    header = f"{'factor':>6} {'CAV %':>5} {'wall s':>7} {'peak MB':>8} {'coll.':>5} {'coord.':>6}"
    print(header + "".join(f" {road:>22}" for road in roads))
    for factor, penetration, wall, memory, meta, coverage in rows:
        share = f"{100 * coverage:.1f}" if coverage is not None else "-"
        line = f"{factor:6g} {penetration:5g} {wall:7.1f} {memory:8.0f} "
        line += f"{meta['collisions']:5d} {share:>6}"
        for road in roads:
            q = meta["queues"][road]
            cell = f"{q['waiting_at_end']} / {q['waiting_max']} / {q.get('halted_max', 0)}"
            line += f" {cell:>22}"
        print(line)


if __name__ == "__main__":
    main()
