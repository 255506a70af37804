"""Benchmark: one run on two commits, alternated, to say whether a change slowed the code.

Checks both commits out into temporary git worktrees, then alternates the same `cavcoord run`
(the whole command, as a user runs it) between them, ``--repeats`` times each, and prints for
each commit the medians of the whole command's wall time, the control layer's time
(`control_wall_s` of run.json) and that time per controlled vehicle-step, with the median of
the per-pair ratios (after / before). Alternating makes a noisy shared machine hit both alike.
A change that moves the traffic (fewer vehicles queueing) also moves the number of controlled
vehicle-steps: compare the per-step cost for the control layer, the whole command for the user.

    python benchmarks/compare_commits.py BEFORE AFTER [--repeats 3] [--penetration 100]
        [--volume high] [--seed 1] [--duration 3600] [--policy full] [--scenario mcity]
        [--record-interval 1|step]

It prints each commit's peak memory (the largest over its runs) too; ``--record-interval
step`` records every step, as `cavcoord run` does by default (the largest tables).

BEFORE and AFTER are anything `git worktree add` takes (a commit, a branch, HEAD).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import remove_worktree, timed, worktree  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before")
    parser.add_argument("after")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--penetration", type=float, default=100.0)
    parser.add_argument("--volume", default="high")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--policy", default="full")
    parser.add_argument("--scenario", default="mcity", help="built-in name or TOML file")
    parser.add_argument("--record-interval", default="1", help="[s], or 'step'")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="cavcoord-compare-"))
    trees = {}
    try:
        for label, revision in (("before", args.before), ("after", args.after)):
            trees[label] = worktree(revision, work / label)

        interval = args.record_interval
        every = () if interval == "step" else ("--record-interval", interval)

        def run(label: str, out: Path) -> dict:
            env = dict(os.environ, PYTHONPATH=str(trees[label] / "src"))
            command = [
                *(sys.executable, "-m", "cavcoord.cli", "run", "--quiet"),
                *("--policy", args.policy, "--volume", args.volume),
                *("--penetration", f"{args.penetration:g}", "--seed", str(args.seed)),
                *("--duration", f"{args.duration:g}", "--scenario", args.scenario),
                *every,
                *("--out", str(out)),
            ]
            wall, memory = timed(command, env=env)
            meta = json.loads((out / "run.json").read_text())
            steps = max(meta["controlled_vehicle_steps"], 1)
            return {
                "wall_s": wall,
                "control_s": meta["control_wall_s"],
                "us_per_step": 1e6 * meta["control_wall_s"] / steps,
                "steps": steps,
                "peak_mb": memory,
            }

        run("after", work / "warm")  # warm the network cache
        runs = {"before": [], "after": []}
        for k in range(args.repeats):
            for label in ("before", "after"):
                runs[label].append(run(label, work / f"{label}-{k}"))
                print(f"{label} {k + 1}/{args.repeats}: {runs[label][-1]['wall_s']:.2f} s",
                      file=sys.stderr)  # fmt: skip
        print(
            f"{args.scenario}, {args.volume} volume, {args.penetration:g} % CAVs, "
            f"seed {args.seed}, {args.duration:g} s, policy {args.policy}, "
            f"recording every {interval}; "
            f"medians of {args.repeats} alternated runs"
        )
        print(
            f"{'commit':>8} {'whole s':>8} {'control s':>10} {'ctl steps':>10} {'us/ctl-step':>12}"
            f" {'peak MB':>8}"
        )
        for label, revision in (("before", args.before), ("after", args.after)):
            rows = runs[label]
            print(
                f"{revision[:8]:>8} {statistics.median(r['wall_s'] for r in rows):8.2f} "
                f"{statistics.median(r['control_s'] for r in rows):10.2f} "
                f"{statistics.median(r['steps'] for r in rows):10.0f} "
                f"{statistics.median(r['us_per_step'] for r in rows):12.2f} "
                f"{max(r['peak_mb'] for r in rows):8.0f}"
            )
        for key, name in (("wall_s", "whole command"), ("us_per_step", "per controlled step")):
            ratios = [a[key] / b[key] for a, b in zip(runs["after"], runs["before"], strict=True)]
            print(f"after / before, {name}: {statistics.median(ratios):.2f} (per-pair median)")
    finally:
        for tree in trees.values():
            remove_worktree(tree)
        subprocess.run(["rm", "-rf", str(work)], check=False)


if __name__ == "__main__":
    main()
