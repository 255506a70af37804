"""Check: the same runs on two commits give the same results (for a change meant to move none).

Checks both commits out into temporary git worktrees and runs, on each, a set of runs that
exercises the policies, the corridors and the guards: mcity 20 min at 0, 50 and 100 % CAVs
(seed 1), 100 % with seed 2, the legacy policy at 100 %, arterial at 50 and 100 %, the all-way
stop at 50 %, and with ``--long`` also 1 h runs (mcity high 100 %, arterial 50 %, mcity low
50 %). Then compares every Parquet table (NaN equal to NaN, every other value exactly,
the order of each dictionary's categories too) and
`run.json` (wall times aside), prints each difference, and exits with 1 if there is any.

    python benchmarks/same_results.py BEFORE AFTER [--long]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import remove_worktree, worktree  # noqa: E402

SHORT = {
    "mcity-p0": ["--penetration", "0"],
    "mcity-p50": ["--penetration", "50"],
    "mcity-p100": ["--penetration", "100"],
    "mcity-p100-seed2": ["--penetration", "100", "--seed", "2"],
    "mcity-p100-legacy": ["--penetration", "100", "--policy", "legacy"],
    "arterial-p50": ["--scenario", "arterial", "--penetration", "50"],
    "arterial-p100": ["--scenario", "arterial", "--penetration", "100"],
    "all-way-p50": ["--scenario", "intersection", "--set", "crossing.right_of_way=all_way",
                    "--penetration", "50"],
}  # fmt: skip
LONG = {
    "1h-mcity-p100": ["--penetration", "100", "--duration", "3600"],
    "1h-arterial-p50": ["--scenario", "arterial", "--penetration", "50", "--duration", "3600"],
    "1h-mcity-low-p50": ["--volume", "low", "--penetration", "50", "--duration", "3600"],
}
UNCOMPARED = {"started_utc", "finished_utc", "created_utc", "host"}  # (and every *wall* key)


def _differences(a: Path, b: Path) -> list[str]:
    found = []
    for table in sorted(p.name for p in a.glob("*.parquet")):
        left = pq.read_table(a / table).to_pandas()
        right = pq.read_table(b / table).to_pandas()
        # (NaN equal to NaN, exact otherwise; pandas ignores the order of a dictionary's
        # categories, which a reader sees, so it is compared too)
        categories = [
            (name, list(left[name].cat.categories), list(right[name].cat.categories))
            for name in left.columns
            if left[name].dtype == "category" and name in right and right[name].dtype == "category"
        ]
        if not left.equals(right) or any(a != b for _, a, b in categories):
            found.append(table)
    meta_a, meta_b = (json.loads((d / "run.json").read_text()) for d in (a, b))
    for key in sorted(set(meta_a) | set(meta_b)):
        if "wall" not in key and key not in UNCOMPARED and meta_a.get(key) != meta_b.get(key):
            found.append(f"run.json {key}")
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before")
    parser.add_argument("after")
    parser.add_argument("--long", action="store_true", help="add three 1 h runs")
    args = parser.parse_args()
    runs = {**SHORT, **(LONG if args.long else {})}
    work = Path(tempfile.mkdtemp(prefix="cavcoord-same-"))
    trees = {}
    try:
        for label, revision in (("before", args.before), ("after", args.after)):
            trees[label] = worktree(revision, work / label)
        bad = 0
        for name, options in runs.items():
            for label, tree in trees.items():
                command = [
                    *(sys.executable, "-m", "cavcoord.cli", "run", "--quiet"),
                    *("--duration", "1200", "--record-interval", "1"),
                    *("--out", str(work / f"{label}-runs" / name), *options),
                ]  # (a later --duration wins)
                env = dict(os.environ, PYTHONPATH=str(tree / "src"))
                subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
            found = _differences(work / "before-runs" / name, work / "after-runs" / name)
            bad += len(found)
            print(f"{name}: {'identical' if not found else 'DIFFERENT: ' + ', '.join(found)}")
        print(f"{len(runs)} runs, {'no difference' if not bad else f'{bad} differences'}")
    finally:
        for tree in trees.values():
            remove_worktree(tree)
        subprocess.run(["rm", "-rf", str(work)], check=False)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
