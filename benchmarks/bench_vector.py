"""Benchmark: one step's speed commands for n planned CAVs, per vehicle in Python against one
NumPy evaluation over a table of all their arcs (the speed issue's item 1).

Plans n CAVs' trajectories with the planner (entry speeds 12-30 m/s, 150 m to the merging
zone, requested merging times 1.0-1.6 times the larger of the time at v_max and 0.8 times
the time at the entry speed; the planner delays the infeasible ones), then times, per step
of 0.1 s over their control zone, (a) `Trajectory.speed_at` for each vehicle, as the
control layer does today, and (b) one NumPy evaluation of the same speeds from a padded
table of every vehicle's arcs (find each vehicle's arc, gather its coefficients, evaluate
the quadratic). Prints the cost per step of each, their ratio, and whether the two give the
same bits. The study's high volume at 100 % CAVs has about 11 CAVs under the layer's
commands per step on average (`controlled_vehicle_steps` / steps in run.json).

    python benchmarks/bench_vector.py [--sizes 5,11,25,50,100,200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from cavcoord.control.trajectory import Limits, plan

LIMITS = Limits(u_min=-3.0, u_max=3.0, v_min=0.0, v_max=30.0)
STEP_S = 0.1


def _plans(n: int, rng: np.random.Generator):
    plans = []
    for _ in range(n):
        v0 = float(rng.uniform(12.0, 30.0))
        fastest = 150.0 / 30.0
        tm = float(rng.uniform(1.0, 1.6)) * max(fastest, 150.0 / max(v0, 1.0) * 0.8)
        plans.append(plan(0.0, 0.0, v0, tm, 150.0, LIMITS))
    return plans


def _table(plans) -> dict[str, np.ndarray]:
    width = max(len(p.arcs) for p in plans)
    shape = (len(plans), width)
    table = {name: np.zeros(shape) for name in ("t_start", "t_end", "v0", "u0", "jerk")}
    table["t_start"][:] = np.inf  # padding: never the arc at any time
    for i, p in enumerate(plans):
        for j, arc in enumerate(p.arcs):
            for name in table:
                table[name][i, j] = getattr(arc, name)
    table["tm"] = np.array([p.tm for p in plans])
    table["v_m"] = np.array([p.terminal_state()[1] for p in plans])
    return table


def _vector_speeds(table, rows: np.ndarray, t: float) -> np.ndarray:
    """speed_at(t) of every plan in one NumPy evaluation (the same arithmetic)."""
    starts = table["t_start"][rows]
    arc = np.maximum((starts <= t).sum(axis=1) - 1, 0)
    t_start = starts[np.arange(len(rows)), arc]
    t_end = table["t_end"][rows, arc]
    tau = np.minimum(np.maximum(t - t_start, 0.0), t_end - t_start)
    jerk = table["jerk"][rows, arc]
    v = table["v0"][rows, arc] + table["u0"][rows, arc] * tau + 0.5 * jerk * tau**2
    return np.where(t > table["tm"][rows], table["v_m"][rows], v)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="5,11,25,50,100,200")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    header = f"{'CAVs':>5} {'python us/step':>15} {'numpy us/step':>14} {'numpy/python':>13}"
    print(header, "same bits")
    for n in (int(s) for s in args.sizes.split(",")):
        plans = _plans(n, rng)
        table = _table(plans)
        rows = np.arange(n)
        times = np.arange(0.0, max(p.tm for p in plans) + 2.0, STEP_S)
        same = True
        for t in times:
            scalar = np.array([p.speed_at(t) for p in plans])
            same &= bool(np.array_equal(scalar, _vector_speeds(table, rows, t)))
        python, vector = [], []
        for _ in range(args.repeats):
            started = time.perf_counter()
            for t in times:
                [p.speed_at(t) for p in plans]
            python.append((time.perf_counter() - started) / len(times) * 1e6)
            started = time.perf_counter()
            for t in times:
                _vector_speeds(table, rows, t).tolist()
            vector.append((time.perf_counter() - started) / len(times) * 1e6)
        py, vec = statistics.median(python), statistics.median(vector)
        print(f"{n:5d} {py:15.1f} {vec:14.1f} {vec / py:13.2f} {same}")


if __name__ == "__main__":
    main()
