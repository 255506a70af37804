"""Benchmark: the cost per vehicle-step of a run against bare SUMO as the traffic grows.

For each scenario and demand factor (every road's volume at ``--volume`` times the factor,
written as a scenario file) and each penetration, a `cavcoord run` (the whole command) and
`sumo -c` on that run's own replay files (the same vehicles, every one a human driver)
alternate; prints, as medians over the repetitions, the vehicles, our vehicle-steps, both
wall times and both costs per vehicle-step (ours over our run's vehicle-steps, SUMO's over the
bare run's, from its tripinfo), and the ratio of the two. The speed issue's scaling table
(volumes up to twice the high volume, and the `arterial` corridor, at 0 and 100 %):

    python benchmarks/bench_scaling.py [--scenarios mcity,arterial] [--factors 0.5,1,1.5,2]
                                       [--penetrations 0,100] [--repeats 3] [--duration 3600]
                                       [--plot docs/scaling.png]

``--plot`` also draws the table: the cost per vehicle-step against the demand factor, ours per
scenario and penetration and bare SUMO's, and the ratio of the two (the README's figure).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import tomli_w

from cavcoord.network import sumo_binary
from cavcoord.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import timed, vehicle_steps  # noqa: E402


def scaled(name: str, level: str, factor: float, folder: Path) -> Path:
    """The scenario with every road's volume at ``level`` times ``factor``, as a file."""
    scenario = load_scenario(name)
    data = scenario.model_dump(mode="json", exclude_none=True)
    volumes = data["demand"]["volumes"][level]
    for key, value in volumes.items():
        volumes[key] = value * factor
    for spec, zone in zip(scenario.zones, data["zones"], strict=True):
        for _, field in spec.road_fields():
            zone[field][level] = zone[field][level] * factor
    data["name"] = f"{scenario.name}-x{factor:g}"
    path = folder / f"{data['name']}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="mcity,arterial", help="built-in names or files")
    parser.add_argument("--factors", default="0.5,1,1.5,2", help="demand factors")
    parser.add_argument("--penetrations", default="0,100", help="comma-separated [%%]")
    parser.add_argument("--volume", default="high")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--plot", type=Path, help="write the figure to this PNG")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="cavcoord-bench-scaling-"))
    cases = [
        (scaled(name, args.volume, float(f), work), name, float(f), float(p))
        for name in args.scenarios.split(",")
        for f in args.factors.split(",")
        for p in args.penetrations.split(",")
    ]
    runs: dict[tuple[str, float, float], list[dict]] = {c[1:]: [] for c in cases}
    try:
        for k in range(args.repeats):
            for path, name, factor, p in cases:  # interleaved: noise hits every case alike
                out = work / f"{path.stem}-p{p:g}-{k}"
                wall, _ = timed(
                    [
                        *(sys.executable, "-m", "cavcoord.cli", "run", "--quiet"),
                        *("--scenario", str(path), "--volume", args.volume),
                        *("--penetration", f"{p:g}", "--duration", f"{args.duration:g}"),
                        *("--record-interval", "1", "--out", str(out)),
                    ]
                )
                meta = json.loads((out / "run.json").read_text())
                tripinfo = work / f"bare-{k}.xml"
                bare, _ = timed(
                    [
                        *(sumo_binary(), "-c", str(out / "sumo" / "replay.sumocfg")),
                        *("--tripinfo-output", str(tripinfo)),
                        *("--tripinfo-output.write-unfinished", "true"),
                    ]
                )
                runs[(name, factor, p)].append(
                    {
                        "wall": wall,
                        "bare": bare,
                        "bare_steps": vehicle_steps(tripinfo, meta["step_s"]),
                        **meta,
                    }
                )
                print(f"{name} x{factor:g} {p:g} % ({k + 1}): {wall:.1f} s", file=sys.stderr)
                shutil.rmtree(out)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    if args.plot is not None:
        _plot(runs, args.plot, args)
    median = statistics.median
    print(
        f"{args.volume} volume times a factor, {args.duration:g} s simulated, median of "
        f"{args.repeats} interleaved runs; us per vehicle-step of the whole command (ours) and "
        "of bare SUMO on the run's own vehicles (ratio: median of per-pair ratios)\n"
    )
    print("| scenario | factor | CAVs | vehicles | vehicle-steps | ours s | SUMO s | ours us | "
          "SUMO us | ratio |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (name, factor, p), rows in runs.items():
        ours = [r["wall"] / r["vehicle_steps"] * 1e6 for r in rows]
        theirs = [r["bare"] / r["bare_steps"] * 1e6 for r in rows]
        ratio = median(o / t for o, t in zip(ours, theirs, strict=True))
        print(
            f"| {name} | {factor:g} | {p:g} % | {rows[0]['vehicles_scheduled']} | "
            f"{median(r['vehicle_steps'] for r in rows):.0f} | "
            f"{median(r['wall'] for r in rows):.1f} | {median(r['bare'] for r in rows):.1f} | "
            f"{median(ours):.2f} | {median(theirs):.2f} | {ratio:.2f} |"
        )


def _plot(runs: dict[tuple[str, float, float], list[dict]], path: Path, args) -> None:
    """Cost per vehicle-step and its ratio to bare SUMO's against the demand factor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    median = statistics.median
    fig, (cost, ratio) = plt.subplots(1, 2, figsize=(10, 4))
    names = sorted({name for name, _, _ in runs})
    markers = dict(zip(names, "os^v", strict=False))
    styles = dict(zip(names, ["-", "--", "-.", ":"], strict=False))
    for name, p in sorted({(n, p) for n, _, p in runs}):
        style = styles[name]
        keys = sorted(k for k in runs if k[0] == name and k[2] == p)
        factors = [k[1] for k in keys]
        ours = [median(r["wall"] / r["vehicle_steps"] * 1e6 for r in runs[k]) for k in keys]
        theirs = [median(r["bare"] / r["bare_steps"] * 1e6 for r in runs[k]) for k in keys]
        colour = "tab:blue" if p == 0 else "tab:red"
        label = f"{name}, {p:g} % CAVs"
        cost.plot(factors, ours, style, marker=markers[name], color=colour, label=label)
        ratio.plot(
            factors, [o / t for o, t in zip(ours, theirs, strict=True)], style,
            marker=markers[name], color=colour, label=label,
        )  # fmt: skip
        if p == min(q for n, _, q in runs if n == name):
            cost.plot(factors, theirs, style, marker=markers[name], color="grey",
                      label=f"bare SUMO ({name})")  # fmt: skip
    cost.set(xlabel="demand factor (x the high volume)", ylabel="wall time per vehicle-step [us]",
             title="whole command and bare SUMO", ylim=(0, None))  # fmt: skip
    ratio.set(xlabel="demand factor (x the high volume)", ylabel="ours / bare SUMO",
              title="cost per vehicle-step, ours over SUMO's", ylim=(0, None))  # fmt: skip
    cost.legend(fontsize=7)
    ratio.legend(fontsize=7)
    fig.suptitle(
        f"{args.duration:g} s simulated, medians of {args.repeats}: "
        "python benchmarks/bench_scaling.py",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
