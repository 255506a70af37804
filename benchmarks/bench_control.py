"""Benchmark: the control layer's cost at 0, 50 and 100 % CAVs against bare `sumo -c`.

For each penetration, a 1 h high-volume `cavcoord run` and `sumo -c` on that run's own replay
files (every vehicle a human driver: the same input) alternate; prints medians over the
repetitions, the median of per-pair ratios, peak memory, and the control layer's cost in
microseconds per controlled vehicle-step (a vehicle under the layer's speed commands in one
step: planned CAVs, and vehicles the creep guard holds). Target: at most 2x bare SUMO at 100 %.

With CAVs the traffic itself differs from the all-human replay (a jam keeps more vehicles in
the network), so it also prints the traffic factor (vehicle-steps of our run over those of the
bare run, from its tripinfo), SUMO's own step time per vehicle-step in both, and our whole
command against bare SUMO scaled by the traffic factor: the overhead on equal traffic (the
per-vehicle-step figures are our time inside SUMO's steps, and the bare process's whole wall
time, start-up and output included, so they compare only roughly). And it
times `floor_loop.py` on the same replay files: libsumo stepping and reading every vehicle's
speed and odometer each step, the least any per-step Python controller pays. Last, it prints
where the whole command's time goes, stage by stage (`run.json`'s ``stage_wall_s``).

    python benchmarks/bench_control.py [--repeats 3] [--duration 3600] [--penetrations 0,50,100]
                                       [--policy full|legacy|both] [--scenario NAME|FILE]

``--scenario arterial`` measures the six-zone corridor (the any-corridor issue's scaling
figures); the whole command's cost per vehicle-step is printed next to bare SUMO's.

With ``--policy both`` the two coordination policies alternate too (the issue of full
coordination asks that the full policy be no slower at 100 % than the legacy one).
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
FLOOR_LOOP = Path(__file__).resolve().parent / "floor_loop.py"
from common import timed, vehicle_steps  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--volume", default="high")
    parser.add_argument("--record-interval", type=float, default=1.0)
    parser.add_argument("--penetrations", default="0,50,100", help="comma-separated [%%]")
    parser.add_argument("--policy", default="full", choices=["full", "legacy", "both"])
    parser.add_argument("--scenario", default="mcity", help="built-in name or TOML file")
    args = parser.parse_args()
    penetrations = [float(p) for p in args.penetrations.split(",")]
    policies = ["full", "legacy"] if args.policy == "both" else [args.policy]
    cases = [(policy, p) for policy in policies for p in penetrations]

    work = Path(tempfile.mkdtemp(prefix="cavcoord-bench-control-"))

    def cavcoord(penetration: float, out: Path, policy: str = "full") -> list[str]:
        return [
            *(sys.executable, "-m", "cavcoord.cli", "run", "--quiet", "--policy", policy),
            *("--scenario", args.scenario),
            *("--volume", args.volume, "--penetration", f"{penetration:g}"),
            *("--duration", f"{args.duration:g}", "--record-interval", f"{args.record_interval:g}"),
            *("--out", str(out)),
        ]

    try:
        timed(cavcoord(penetrations[0], work / "warm"))  # warm the network cache
        runs: dict[tuple[str, float], list[dict]] = {case: [] for case in cases}
        for k in range(args.repeats):
            for policy, p in cases:  # interleaved: a noisy machine hits every case alike
                out = work / f"{policy}-p{p:g}-{k}"
                wall, memory = timed(cavcoord(p, out, policy))
                meta = json.loads((out / "run.json").read_text())
                replay = out / "sumo" / "replay.sumocfg"
                tripinfo = work / f"bare-p{p:g}-{k}.xml"
                outputs = ["--tripinfo-output", str(tripinfo)]  # what the run writes, too
                outputs += ["--tripinfo-output.write-unfinished", "true"]
                bare, bare_memory = timed([sumo_binary(), "-c", str(replay), *outputs])
                floor, _ = timed([sys.executable, str(FLOOR_LOOP), str(replay), *outputs])
                runs[(policy, p)].append(
                    {
                        "wall": wall,
                        "floor": floor,
                        "mem": memory,
                        "bare": bare,
                        "bare_mem": bare_memory,
                        "bare_vehicle_steps": vehicle_steps(tripinfo, meta["step_s"]),
                        **meta,
                    }
                )
                shutil.rmtree(out)
                tripinfo.unlink(missing_ok=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    median = statistics.median
    print(
        f"scenario {args.scenario}, {args.volume} volume, {args.duration:g} s simulated, "
        f"recording every "
        f"{args.record_interval:g} s, median of {args.repeats} interleaved runs; "
        f"ratios are medians of per-pair ratios"
    )
    print(
        f"{'policy':>6} {'CAV %':>5} {'veh':>6} {'whole s':>8} {'sim s':>7} {'sumo s':>7} "
        f"{'whole/x':>8} "
        f"{'sim/x':>6} {'peak MB':>8} {'sumo MB':>8} {'us/ctl-step':>11} {'ctrl %':>7}"
    )
    for (policy, p), rows in runs.items():
        whole = [r["wall"] / r["bare"] for r in rows]
        inner = [r["wall_s"] / r["bare"] for r in rows]
        costs = [
            r["control_wall_s"] / r["controlled_vehicle_steps"] * 1e6
            for r in rows
            if r["controlled_vehicle_steps"] > 0
        ]
        cost = f"{median(costs):11.2f}" if costs else f"{'n/a':>11}"
        share = median(r["control_wall_s"] / r["wall_s"] * 100.0 for r in rows)
        print(
            f"{policy:>6} {p:5g} {rows[0]['vehicles_scheduled']:6d} "
            f"{median(r['wall'] for r in rows):8.2f} "
            f"{median(r['wall_s'] for r in rows):7.2f} {median(r['bare'] for r in rows):7.2f} "
            f"{median(whole):8.2f} {median(inner):6.2f} {max(r['mem'] for r in rows):8.0f} "
            f"{max(r['bare_mem'] for r in rows):8.0f} {cost} {share:7.1f}"
        )
    print(
        f"\n{'policy':>6} {'CAV %':>5} {'traffic x':>9} {'us/veh-step in our steps':>25} "
        f"{'bare whole':>10} "
        f"{'whole / (sumo x traffic)':>25} {'floor / sumo':>12} {'whole / floor':>13} "
        f"{'whole us/veh-step':>17}"
    )
    for (policy, p), rows in runs.items():
        factor = [r["vehicle_steps"] / r["bare_vehicle_steps"] for r in rows]
        ours = [r["sumo_step_wall_s"] / r["vehicle_steps"] * 1e6 for r in rows]
        theirs = [r["bare"] / r["bare_vehicle_steps"] * 1e6 for r in rows]
        equal = [r["wall"] / (r["bare"] * f) for r, f in zip(rows, factor, strict=True)]
        floor = [r["floor"] / r["bare"] for r in rows]
        over_floor = [r["wall"] / r["floor"] for r in rows]
        whole_step = [r["wall"] / r["vehicle_steps"] * 1e6 for r in rows]
        print(
            f"{policy:>6} {p:5g} {median(factor):9.2f} {median(ours):25.2f} {median(theirs):10.2f} "
            f"{median(equal):25.2f} {median(floor):12.2f} {median(over_floor):13.2f} "
            f"{median(whole_step):17.2f}"
        )
    print_stages(runs)
    for policy in policies:
        if (policy, 100.0) in runs:
            ratio = median(r["wall"] / r["bare"] for r in runs[(policy, 100.0)])
            verdict = "met" if ratio <= 2.0 else "NOT met"
            print(
                f"target (whole command at most 2x bare SUMO at 100 %), {policy}: "
                f"{ratio:.2f} x, {verdict}"
            )
    for policy, p in cases:  # the speed issue's targets, against the libsumo floor
        limit = {0.0: 1.25, 100.0: 1.5}.get(p)
        if limit is not None:
            ratio = median(r["wall"] / r["floor"] for r in runs[(policy, p)])
            verdict = "met" if ratio <= limit else "NOT met"
            print(
                f"target (whole command at most {limit}x the floor loop at {p:g} %), "
                f"{policy}: {ratio:.2f} x, {verdict}"
            )
    if len(policies) == 2 and ("full", 100.0) in runs:
        pairs = zip(runs[("full", 100.0)], runs[("legacy", 100.0)], strict=True)
        slower = median(f["wall"] / g["wall"] for f, g in pairs)
        verdict = "met" if slower <= 1.0 else "NOT met"
        print(f"full against legacy at 100 % (no slower, issue 11): {slower:.2f} x, {verdict}")


STAGES = (  # run.json's stage_wall_s, in the order of a run, and what each one holds
    ("prepare", "network, demand, control layer, SUMO's input files"),
    ("start", "SUMO's start-up (network and routes loaded; the GUI view opened)"),
    ("sumo_step", "SUMO's own simulation steps"),
    ("read", "departures, arrivals, ids, odometers and speeds"),
    ("measures", "fuel, safety measures, trajectory recorder"),
    ("control", "the control layer and its commands to SUMO"),
    ("loop_other", "the rest of the loop: collisions, the GUI view, progress"),
    ("close", "SUMO's shutdown, the last progress report"),
    ("tables", "the run's tables and run.json's summaries"),
    ("write", "writing the Parquet tables"),
)


def print_stages(runs: dict[tuple[str, float], list[dict]]) -> None:
    """Where the whole command's time goes, per stage (medians; "outside" is the whole
    command less every stage: the interpreter, the imports, the summary, the exit), with the
    floor loop's own time for comparison."""
    median = statistics.median
    cases = list(runs)
    print("\nwhere the whole command's time goes [s] (run.json stage_wall_s, medians)")
    print(f"{'stage':>10} " + " ".join(f"{f'{pol} {p:g} %':>12}" for pol, p in cases))
    for stage, meaning in STAGES:
        cells = " ".join(
            f"{median(r['stage_wall_s'][stage] for r in runs[case]):12.2f}" for case in cases
        )
        print(f"{stage:>10} {cells}  {meaning}")
    outside = " ".join(
        f"{median(r['wall'] - sum(r['stage_wall_s'].values()) for r in runs[c]):12.2f}"
        for c in cases
    )
    print(f"{'outside':>10} {outside}  interpreter, imports, summary, exit")
    for label, key in (("whole", "wall"), ("floor loop", "floor"), ("bare SUMO", "bare")):
        cells = " ".join(f"{median(r[key] for r in runs[c]):12.2f}" for c in cases)
        print(f"{label:>10} {cells}")


if __name__ == "__main__":
    main()
