"""The least a per-step Python controller pays: libsumo stepping a SUMO configuration and
reading every vehicle's speed and odometer after each step, nothing else.

Used by `bench_control.py` as a floor under `cavcoord run`, with the run's own SUMO output
(tripinfo) so that it pays what the run's SUMO pays; on its own:

    python benchmarks/floor_loop.py sumo/replay.sumocfg [SUMO options, e.g. --tripinfo-output F]
"""

from __future__ import annotations

import sys

import libsumo


def main() -> None:
    config, *options = sys.argv[1:]
    libsumo.start(["sumo", "-c", config, *options])
    vehicle, simulation = libsumo.vehicle, libsumo.simulation
    get_speed, get_distance = vehicle.getSpeed, vehicle.getDistance
    ids: tuple[str, ...] = ()
    end = simulation.getEndTime()
    readings = 0.0
    while simulation.getTime() < end - 1e-9:
        libsumo.simulationStep()
        if simulation.getDepartedNumber() or simulation.getArrivedNumber():
            ids = vehicle.getIDList()
        readings += sum(map(get_speed, ids)) + sum(map(get_distance, ids))
    libsumo.close()
    print(readings)


if __name__ == "__main__":
    main()
