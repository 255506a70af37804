"""The least a per-step Python controller pays: libsumo stepping a SUMO configuration and
reading every vehicle's speed and odometer after each step, nothing else.

Used by `bench_control.py` as a floor under `cavcoord run`, with the run's own SUMO output
(tripinfo) so that it pays what the run's SUMO pays; on its own:

    python benchmarks/floor_loop.py sumo/replay.sumocfg [--touch-kb N] [SUMO options]

It prints the checksum of the readings, then the time spent in SUMO's steps and in the whole
loop. ``--touch-kb N`` writes N KB of memory after each step, as a controller's own per-step
work touches its data: SUMO's step then finds less of its own data in the CPU's caches, and
the time in its steps shows what that costs (SUMO's step takes longer inside `cavcoord run`
than here: docs/speed-plan.md).
"""

from __future__ import annotations

import sys
import time

import libsumo
import numpy as np


def main() -> None:
    config, *options = sys.argv[1:]
    touch_kb = 0
    if options[:1] == ["--touch-kb"]:
        touch_kb, options = int(options[1]), options[2:]
    libsumo.start(["sumo", "-c", config, *options])
    vehicle, simulation = libsumo.vehicle, libsumo.simulation
    get_speed, get_distance = vehicle.getSpeed, vehicle.getDistance
    ids: tuple[str, ...] = ()
    end = simulation.getEndTime()
    readings = 0.0
    scratch = np.zeros(touch_kb * 128)  # float64: touch_kb KB
    in_steps = 0.0
    started = time.perf_counter()
    while simulation.getTime() < end - 1e-9:
        step_started = time.perf_counter()
        libsumo.simulationStep()
        in_steps += time.perf_counter() - step_started
        if simulation.getDepartedNumber() or simulation.getArrivedNumber():
            ids = vehicle.getIDList()
        readings += sum(map(get_speed, ids)) + sum(map(get_distance, ids))
        if touch_kb:
            scratch += 1.0
    loop = time.perf_counter() - started
    libsumo.close()
    print(readings)
    print(f"SUMO's steps {in_steps:.2f} s, the whole loop {loop:.2f} s, touching {touch_kb} KB")


if __name__ == "__main__":
    main()
