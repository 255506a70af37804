"""One run: SUMO through a backend (libsumo in-process by default), all vehicles read in bulk
each step.

The loop reads every vehicle's speed and odometer each step into arrays (accelerations are
derived from the speeds), hands them to the control layer, samples them into the trajectory
buffer every ``record_interval_s``, and keeps the per-vehicle book (depart, arrival). Vehicles
that SUMO could not insert before the end are reported as unserved. The result is written as a
run directory (`run_to_directory`, and the README's output contract). libsumo allows one
simulation per process; parallel runs need processes. The loop talks to SUMO only through
`cavcoord.backend` (libsumo, or TraCI to ``sumo`` or ``sumo-gui``); an optional ``gui`` view
(`cavcoord.gui`) colours vehicles and draws the zones.
"""

from __future__ import annotations

import errno
import json
import math
import os
import platform
import shutil
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import sumolib

from cavcoord import __version__, sumo_version
from cavcoord.backend import Backend, LibsumoBackend
from cavcoord.control.coordinator import Controller
from cavcoord.control.layer import (
    LOOKAHEAD_M,
    MODE_DECEL,
    MODE_MAX_SPEED,
    MODE_RELEASE,
    build_control_layer,
)
from cavcoord.demand import KIND_CAV, KIND_HDV, generate_demand, vehicle_types, write_routes
from cavcoord.errors import UserError
from cavcoord.fuel import SEGMENT_M, FuelMeter, RoutePieces, fuel_economy_km_per_l
from cavcoord.metrics import coverage, queues, run_metrics
from cavcoord.network import (
    Corridor,
    NetworkFiles,
    build_network,
    load_corridor,
)
from cavcoord.recorder import TrajectoryBuffer
from cavcoord.safety import SafetyMeter, safety_summary
from cavcoord.scenario import Scenario

OUTPUT_FORMAT_VERSION = "5"
MAX_SEED = 2**31 - 1  # SUMO takes its seed as a 32-bit signed integer
DEFAULT_SPEED_MODE = 31  # SUMO's default: all safety checks on
LOW_DISK_BYTES = 1 << 20  # below this much free space, a cut-short SUMO output is a full disk

COLLISION_COLUMNS = {
    "time_s": pa.float64(),
    "collider": pa.string(),
    "victim": pa.string(),
    "collider_kind": pa.string(),
    "victim_kind": pa.string(),
    "type": pa.string(),
    "lane": pa.string(),
    "position_m": pa.float64(),
}
EVENT_COLUMNS = {
    "vehicle_id": pa.string(),
    "kind": pa.string(),
    "zone": pa.string(),
    "approach": pa.string(),
    "t0_s": pa.float64(),
    "v0_mps": pa.float64(),
    "p0_m": pa.float64(),
    "requested_tm_s": pa.float64(),
    "planned_tm_s": pa.float64(),
    "planned_vm_mps": pa.float64(),
    "realised_tm_s": pa.float64(),
    "tm_error_s": pa.float64(),
    "switched": pa.bool_(),
    "switch_time_s": pa.float64(),
    "switch_reason": pa.string(),
    "switch_gap_m": pa.float64(),
    "switch_leader": pa.string(),
    "switch_leader_mode": pa.string(),
    "switch_phase": pa.string(),
    "plan": pa.string(),
    "planned_cost": pa.float64(),
    "realised_cost": pa.float64(),
    "replanned": pa.int64(),
    "coordinated": pa.bool_(),
    "lost_reason": pa.string(),
    "switches": pa.int64(),
    "regained": pa.int64(),
    "order_changes": pa.int64(),
    "plan_t0_s": pa.float64(),
    "recovery_end_s": pa.float64(),
}


class RunError(UserError):
    """A run that cannot be started or written; the message is one sentence for the user."""


@dataclass(frozen=True)
class RunConfig:
    """Everything that determines a run's results."""

    scenario: Scenario
    volume: str
    penetration_pct: float
    seed: int
    duration_s: float
    record_interval_s: float | None = None  # None: every step

    def __post_init__(self) -> None:
        if self.volume not in self.scenario.demand.volumes:
            names = ", ".join(self.scenario.demand.volumes)
            raise RunError(f"unknown volume '{self.volume}': the scenario defines {names}.")
        if not 0 <= self.penetration_pct <= 100:
            raise RunError(
                f"penetration {self.penetration_pct:g} is out of range: give a percentage "
                "from 0 to 100."
            )
        if not 0 <= self.seed <= MAX_SEED:
            raise RunError(
                f"seed {self.seed} is out of range: give an integer from 0 to {MAX_SEED} "
                "(SUMO's seed range)."
            )
        if not self.duration_s > 0:
            raise RunError(f"duration {self.duration_s:g} s must be positive.")
        step = self.scenario.simulation.step_s
        if self.record_interval_s is not None:
            steps = self.record_interval_s / step
            if steps < 1 - 1e-9 or abs(steps - round(steps)) > 1e-6:
                raise RunError(
                    f"record interval {self.record_interval_s:g} s must be a whole multiple "
                    f"of the simulation step {step:g} s."
                )

    @property
    def record_every_steps(self) -> int:
        """Record every this many steps."""
        if self.record_interval_s is None:
            return 1
        return round(self.record_interval_s / self.scenario.simulation.step_s)

    def identity(self) -> dict:
        """The JSON-able description that two equal runs share."""
        return {
            "scenario_hash": self.scenario.content_hash(),
            "volume": self.volume,
            "penetration_pct": float(self.penetration_pct),
            "seed": int(self.seed),
            "duration_s": float(self.duration_s),
            "record_interval_s": self.record_every_steps * self.scenario.simulation.step_s,
        }


@dataclass
class RunResult:
    """Tables and metadata of one finished run."""

    vehicles: pd.DataFrame
    trajectories: pa.Table
    events: pa.Table
    collisions: pa.Table
    meta: dict = field(default_factory=dict)
    # per vehicle and piece of its route: cruise and traction fuel (`route_pieces`)
    fuel_segments: pa.Table | None = None
    # surrogate safety measures per kind and zone, and the merging zones' PET (cavcoord.safety)
    safety: pa.Table | None = None
    encroachments: pa.Table | None = None


def sumo_arguments(scenario: Scenario, seed: int, duration_s: float) -> list[str]:
    """The SUMO options shared by a libsumo run and its replay configuration."""
    arguments = [
        "--step-length",
        f"{scenario.simulation.step_s:g}",
        "--step-method.ballistic",
        "true",
        "--collision.check-junctions",
        "true",
        "--collision.action",
        "warn",
        # A collision is physical contact (gap < 0). SUMO's W99 default (0.1 minGap) also
        # counts queued vehicles that stop within 15 cm of their leader, which W99 does at
        # yield lines with the ballistic update; the minimum gaps are measured separately.
        "--collision.mingap-factor",
        "0",
        "--seed",
        str(seed),
        "--end",
        f"{duration_s:g}",
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--time-to-teleport",
        "-1",
    ]
    if scenario.fuel.sumo_emission_class:
        # SUMO's second fuel estimate, in mL (its default unit is mg) (`sumo_fuel_ml`)
        arguments += ["--device.emissions.probability", "1", "--emissions.volumetric-fuel", "true"]
    return arguments


def write_sumo_files(
    config: RunConfig,
    network: NetworkFiles,
    demand: pd.DataFrame,
    folder: Path,
    cav_max_speeds: dict[str, float] | None = None,
) -> dict[str, Path]:
    """The run's SUMO inputs: network, routes (with kinds, and all-HDV for replay), .sumocfg."""
    folder.mkdir(parents=True, exist_ok=True)
    net = folder / "corridor.net.xml"
    shutil.copy(network.net_file, net)
    run_routes = folder / "run.rou.xml"
    replay_routes = folder / "replay.rou.xml"
    write_routes(config.scenario, network, demand, run_routes, cav_max_speeds=cav_max_speeds)
    write_routes(config.scenario, network, demand, replay_routes, as_hdv=True)
    cfg = folder / "replay.sumocfg"
    root = ET.Element("configuration")
    inputs = ET.SubElement(root, "input")
    ET.SubElement(inputs, "net-file", value=net.name)
    ET.SubElement(inputs, "route-files", value=replay_routes.name)
    arguments = sumo_arguments(config.scenario, config.seed, config.duration_s)
    groups = {
        "step-length": "time",
        "end": "time",
        "step-method.ballistic": "processing",
        "collision.check-junctions": "processing",
        "collision.action": "processing",
        "time-to-teleport": "processing",
        "seed": "random_number",
        "collision.mingap-factor": "processing",
        "no-step-log": "report",
        "no-warnings": "report",
        "device.emissions.probability": "emissions",
        "emissions.volumetric-fuel": "emissions",
    }
    sections: dict[str, ET.Element] = {}
    for name, value in zip(arguments[::2], arguments[1::2], strict=True):
        key = name.removeprefix("--")
        group = groups[key]
        if group not in sections:
            sections[group] = ET.SubElement(root, group)
        ET.SubElement(sections[group], key, value=value)
    ET.indent(root)
    ET.ElementTree(root).write(cfg, encoding="utf-8", xml_declaration=True)
    return {"net": net, "run_routes": run_routes, "replay_routes": replay_routes, "cfg": cfg}


ProgressCallback = Callable[[float, float], None]


def simulate(
    config: RunConfig,
    sumo_folder: Path,
    progress: ProgressCallback | None = None,
    demand: pd.DataFrame | None = None,
    controller: Controller | None = None,
    backend: Backend | None = None,
    gui=None,
) -> RunResult:
    """Run one simulation; SUMO inputs and SUMO's own tripinfo go to ``sumo_folder``.

    ``demand`` replaces the generated Poisson demand (columns of `generate_demand`), for
    experiments with hand-placed vehicles; ``controller`` replaces the study's CAV controller
    (see `cavcoord.control.coordinator.Controller`). ``backend`` is how SUMO is driven
    (default: libsumo in this process, `cavcoord.backend`); ``gui`` is a `cavcoord.gui.GuiView`
    for a `TraciBackend` on sumo-gui, told of every step's changes.
    """
    backend = LibsumoBackend() if backend is None else backend
    scenario = config.scenario
    sumo_folder = Path(sumo_folder)
    started = time.perf_counter()
    network = build_network(scenario)
    corridor = load_corridor(scenario, network)
    if demand is None:
        demand = generate_demand(
            scenario, config.volume, config.penetration_pct, config.seed, config.duration_s
        )
    layer = build_control_layer(scenario, corridor, demand, controller, seed=config.seed)
    files = write_sumo_files(config, network, demand, sumo_folder, layer.entry_caps)
    step_s = scenario.simulation.step_s
    steps = int(round(config.duration_s / step_s))
    record_every = config.record_every_steps

    index_of = {vid: k for k, vid in enumerate(demand["vehicle_id"])}
    kind_of = dict(zip(demand["vehicle_id"], demand["kind"], strict=True))
    count = len(demand)
    depart = np.full(count, np.nan)
    arrival = np.full(count, np.nan)
    offset = np.zeros(count)  # lane position of the front bumper at insertion [m]
    distance = np.full(count, np.nan)  # odometer at the end, for vehicles still running [m]
    last_speed = np.zeros(count)  # speed at the previous step [m/s]
    buffer = TrajectoryBuffer()
    pieces, piece_table = route_pieces(corridor, demand["route"].to_numpy())
    fuel = FuelMeter(count, scenario.simulation.step_s, scenario.fuel, pieces=pieces)
    collisions: dict[tuple[str, str], dict] = {}
    vehicle_spec = scenario.vehicles
    safety = SafetyMeter(
        corridor,
        demand["route"].to_numpy(),
        demand["kind"].to_numpy(),
        vehicle_spec.length_m,
        vehicle_spec.gamma_m,
        vehicle_spec.phi_s,
        vehicle_spec.u_min_mps2,
        step_s,
    )

    controlled: dict[str, int] = {}  # CAVs under our speed commands -> their speed mode
    perf_counter = time.perf_counter
    control_s = 0.0  # wall time in the control layer and its commands [s]
    commanded_vehicle_steps = 0  # commands sent (speed, release, mode, deceleration)
    controlled_vehicle_steps = 0  # vehicles under our speed commands, summed over the steps
    sumo_step_s = 0.0  # wall time inside SUMO's own simulation steps [s]
    read_s = 0.0  # reading the state: departures, arrivals, ids, odometers and speeds [s]
    measures_s = 0.0  # fuel, safety measures and the trajectory recorder [s]
    vehicle_steps = 0  # vehicles in the network, summed over the steps
    # SUMO's leader gap leaves out the follower's own minGap (W99's CC0: gamma for CAVs)
    types = vehicle_types(scenario)
    standstill = {KIND_CAV: float(types.cav["minGap"]), KIND_HDV: float(types.hdv["minGap"])}
    min_gap_of = {vid: standstill[kind] for vid, kind in kind_of.items()}

    def leader(vid: str) -> tuple[str, float] | None:
        found = get_leader(vid, LOOKAHEAD_M)
        if not found or not found[0]:
            return None
        return found[0], found[1] + min_gap_of[vid]  # the net bumper gap

    prepared = time.perf_counter()
    backend.start(
        [
            "-n",
            str(files["net"]),
            "-r",
            str(files["run_routes"]),
            "--tripinfo-output",
            str(sumo_folder / "tripinfo.xml"),
            *sumo_arguments(scenario, config.seed, config.duration_s),
        ]
    )
    # bound once: the backend's fastest entry points (libsumo's SWIG functions), after its start
    get_accel, get_leader = backend.get_acceleration, backend.get_leader
    set_speed, sumo_step = backend.set_speed, backend.step
    get_lane_position = backend.get_lane_position
    set_speed_mode = backend.set_speed_mode
    set_decel = backend.set_decel
    set_max_speed = backend.set_max_speed
    get_departed, get_arrived, get_ids = backend.departed, backend.arrived, backend.vehicle_ids
    read, get_collisions = backend.read, backend.collisions
    try:
        layer.cav_max_speed = backend.type_max_speed(KIND_CAV)  # what a cap lifts to
        if gui is not None:
            gui.open(backend, network, corridor, demand, config.duration_s, step_s)
            layer.mode_listener = gui.mode_changed
        ids: tuple[str, ...] = ()
        index = np.empty(0, dtype=np.int32)
        departed: tuple[str, ...] = ()
        slot_of = {}.__getitem__
        report_every = max(1, int(round(10.0 / step_s)))
        loop_started = perf_counter()
        for step in range(1, steps + 1):
            # SUMO labels a step with the time at its start (tripinfo, FCD): insertions,
            # arrivals and the states after this step's movement all carry that time.
            now = (step - 1) * step_s
            step_started = perf_counter()
            sumo_step()
            read_started = perf_counter()
            sumo_step_s += read_started - step_started
            departed = get_departed()
            arrived = get_arrived()
            if arrived:
                for vid in arrived:
                    k = index_of[vid]
                    arrival[k] = now
                    layer.vehicle_left(k)
                    controlled.pop(vid, None)
            if departed or arrived:
                ids = get_ids()
                index = np.fromiter((index_of[v] for v in ids), dtype=np.int32, count=len(ids))
                slots = {vid: j for j, vid in enumerate(ids)} if departed else {}
                slot_of = slots.__getitem__
                for vid in departed:
                    k = index_of[vid]
                    depart[k] = now
                    offset[k] = get_lane_position(vid)
            if ids:
                count_now = len(ids)
                vehicle_steps += count_now
                odometer, speed = read(ids)
                measures_started = perf_counter()
                read_s += measures_started - read_started
                position = odometer + offset[index]
                previous = last_speed[index]  # 0 for a vehicle inserted in this step
                start_speed = previous
                if departed:
                    # A vehicle inserted in this step has not moved yet: its step counts as one
                    # at its insertion speed, so fuel covers exactly its travel time (the step
                    # in which it leaves the network is the one not seen).
                    new = [slot_of(vid) for vid in departed]
                    start_speed = previous.copy()
                    start_speed[new] = speed[new]
                fuel.add(index, start_speed, speed, position)
                safety.step(now, index, position, speed, start_speed)
                if step % record_every == 0:
                    # SUMO's acceleration is the last step's speed change over the step, so it
                    # is derived from the speeds read anyway; a vehicle inserted in this step
                    # has no previous speed and is asked.
                    accel = (speed - start_speed) / step_s
                    if departed:
                        accel[new] = [get_accel(vid) for vid in departed]
                    buffer.append(index, now, position, speed, accel)
                last_speed[index] = speed
                control_started = perf_counter()
                measures_s += control_started - measures_started
                # the creep guard compares with the raw previous speeds: an inserted vehicle
                # (previous 0, speed > 0) never looks like a constant-speed creeper
                commands = layer.step(now, index, position, speed, leader, previous)
                for vid, command, mode in commands:
                    if mode == MODE_DECEL:
                        set_decel(vid, command)
                        continue
                    if mode == MODE_MAX_SPEED:
                        set_max_speed(vid, command)
                        continue
                    if mode == MODE_RELEASE:
                        controlled.pop(vid, None)
                        set_speed_mode(vid, DEFAULT_SPEED_MODE)
                    elif controlled.get(vid) != mode:
                        set_speed_mode(vid, mode)
                        controlled[vid] = mode
                    set_speed(vid, command)  # -1 on release: back to the car-following model
                control_s += perf_counter() - control_started
                commanded_vehicle_steps += len(commands)
                controlled_vehicle_steps += len(controlled)
            else:  # no vehicle in the network: only the departures and arrivals were read
                read_s += perf_counter() - read_started
            for c in get_collisions():
                key = (c.collider, c.victim)
                if key not in collisions:
                    collisions[key] = collision_row(c, now, kind_of)
            if gui is not None:
                gui.step(now, departed, arrived)
            if progress is not None and step % report_every == 0:
                progress(step * step_s, config.duration_s)
        loop_s = perf_counter() - loop_started
        if progress is not None:
            progress(config.duration_s, config.duration_s)
        if ids:
            distance[index] = odometer  # the last step's reading
    except backend.disconnected:  # (libsumo: none) SUMO's process went away mid-run
        raise backend.stopped() from None
    finally:
        backend.close()
    wall_s = time.perf_counter() - started

    fuel.flush()
    vehicles = _vehicle_table(demand, depart, arrival, offset, distance, fuel, corridor)
    if scenario.fuel.sumo_emission_class:
        sumo_fuel = sumo_fuel_ml(sumo_folder / "tripinfo.xml")
        vehicles["fuel_sumo_ml"] = vehicles["vehicle_id"].map(sumo_fuel).astype(float)
    fuel_segments = _fuel_segment_table(demand, fuel, piece_table, vehicles["unserved"].to_numpy())
    trajectories = _trajectory_table(buffer, demand, corridor)
    events = _event_table(layer.events)
    encroachments = safety.encroachments(demand["vehicle_id"].to_numpy())
    safety_table = safety.table(encroachments)
    for column, values in safety.per_vehicle().items():
        vehicles[column] = values
    collision_table = _collision_table(list(collisions.values()))
    summaries = {
        "coverage": coverage_summary(events.to_pandas()),
        "queues": queues(vehicles, trajectories),
        "safety": safety_summary(safety_table.to_pandas()),
    }
    loop_ended = loop_started + loop_s
    stages = {
        "prepare": prepared - started,
        "start": loop_started - prepared,
        "sumo_step": sumo_step_s,
        "read": read_s,
        "measures": measures_s,
        "control": control_s,
        "loop_other": loop_s - sumo_step_s - read_s - measures_s - control_s,
        "close": started + wall_s - loop_ended,
        "tables": time.perf_counter() - started - wall_s,
    }
    meta = {
        "format_version": OUTPUT_FORMAT_VERSION,
        **config.identity(),
        "scenario": scenario.stored_data(),
        "step_s": step_s,
        "cavcoord_version": __version__,
        "sumo_version": sumo_version(),
        "python_version": platform.python_version(),
        "network_key": network.key,
        "simulated_s": steps * step_s,
        "wall_s": wall_s,
        "vehicles_scheduled": int(count),
        "vehicles_unserved": int(vehicles["unserved"].sum()),
        "collisions": len(collisions),
        "control_wall_s": control_s,
        "commanded_vehicle_steps": commanded_vehicle_steps,
        "controlled_vehicle_steps": controlled_vehicle_steps,
        "sumo_step_wall_s": sumo_step_s,
        "vehicle_steps": vehicle_steps,
        "backend": backend.name + ("-gui" if gui is not None else ""),
        "controller": getattr(layer.controller, "name", type(layer.controller).__name__),
        "coordination_policy": scenario.coordination.policy,
        "stage_wall_s": stages,
        **summaries,
    }
    return RunResult(
        vehicles=vehicles,
        trajectories=trajectories,
        events=events,
        collisions=collision_table,
        meta=meta,
        fuel_segments=fuel_segments,
        safety=safety_table,
        encroachments=encroachments,
    )


def coverage_summary(events: pd.DataFrame) -> dict:
    """The coordination coverage of a run for run.json: over all zones and per zone, the CAV
    passages counted, the coordinated share and the passages lost to each reason
    (`cavcoord.metrics.coverage`)."""
    table = coverage(events)
    summary: dict = {"zones": {}}
    for row in table.to_dict("records"):
        entry = {
            "passages": int(row["passages"]),
            "coordinated": int(row["coordinated"]),
            "coordinated_share": None
            if math.isnan(row["coordinated_share"])
            else round(float(row["coordinated_share"]), 6),
            "lost": {
                k.removeprefix("lost_"): int(v)
                for k, v in row.items()
                if k.startswith("lost_") and v
            },
        }
        if row["zone"] == "all":
            summary.update(entry)
        else:
            summary["zones"][row["zone"]] = entry
    return summary


def _vehicle_table(
    demand: pd.DataFrame,
    depart: np.ndarray,
    arrival: np.ndarray,
    offset: np.ndarray,
    distance: np.ndarray,
    fuel: FuelMeter,
    corridor: Corridor,
) -> pd.DataFrame:
    route_length = demand["route"].map(corridor.route_lengths_m).to_numpy()
    arrived = ~np.isnan(arrival)
    # An arrived vehicle drove from its insertion point to the end of its route; for the others
    # the odometer of their last step counts.
    driven = np.where(arrived, route_length - offset, distance)
    unserved = np.isnan(depart)
    status = np.where(unserved, "unserved", np.where(arrived, "arrived", "running"))
    fuel_ml = np.where(unserved, np.nan, fuel.total_ml)
    cruise_ml = np.where(unserved, np.nan, fuel.cruise_ml)
    traction_ml = np.where(unserved, np.nan, fuel.traction_ml)
    driven = np.where(unserved, 0.0, driven)
    return pd.DataFrame(
        {
            "vehicle_id": demand["vehicle_id"].to_numpy(),
            "kind": demand["kind"].to_numpy(),
            "route": demand["route"].to_numpy(),
            "scheduled_s": demand["scheduled_s"].to_numpy(),
            "depart_s": depart,
            "arrival_s": arrival,
            "unserved": unserved,
            "status": status,
            "insertion_delay_s": depart - demand["scheduled_s"].to_numpy(),
            "travel_time_s": arrival - depart,
            "distance_m": driven,
            "fuel_ml": fuel_ml,
            "fuel_cruise_ml": cruise_ml,
            "fuel_traction_ml": traction_ml,
            "fuel_economy_km_per_l": fuel_economy_km_per_l(driven, fuel_ml),
            "cav_draw": demand["cav_draw"].to_numpy(),
        }
    )


def sumo_fuel_ml(tripinfo: Path) -> dict[str, float]:
    """SUMO's own fuel estimate per arrived vehicle [mL]: the ``fuel_abs`` of its emissions
    device in the tripinfo output (volumetric, `sumo_arguments`)."""
    found = {}
    try:
        for trip in sumolib.xml.parse(str(tripinfo), "tripinfo"):
            emissions = trip.getChild("emissions") if trip.hasChild("emissions") else None
            if emissions:
                found[trip.id] = float(emissions[0].fuel_abs)
    except ET.ParseError as exc:
        # SUMO writes its outputs without telling us when the disk is full: a file cut short
        # on a nearly full disk is that, and is said so
        if shutil.disk_usage(tripinfo.parent).free < LOW_DISK_BYTES:
            raise OSError(
                errno.ENOSPC,
                f"{os.strerror(errno.ENOSPC)} (SUMO's {tripinfo.name} is cut short: {exc})",
                str(tripinfo),
            ) from None
        raise RunError(f"SUMO's output {tripinfo} is not well-formed XML ({exc}).") from None
    return found


def route_pieces(corridor: Corridor, routes: np.ndarray) -> tuple[RoutePieces, pd.DataFrame]:
    """Every route cut at each multiple of `SEGMENT_M` and at each boundary of its zones
    (control zone, merging zone), for the fuel of each piece; and the pieces as a table
    (route, piece, start_m, end_m, segment_m: the 50 m segment it lies in, zone, part)."""
    names = sorted(corridor.route_lengths_m)
    codes = np.array([names.index(r) for r in routes], dtype=np.int64)
    boundaries, rows = {}, []
    for code, route in enumerate(names):
        length = corridor.route_lengths_m[route]
        zones = corridor.route_zones.get(route, [])
        cuts = set(np.arange(0.0, length, SEGMENT_M).tolist()) | {length}
        for zone in zones:
            cuts |= {zone.control_start_m, zone.merge_start_m, zone.merge_end_m}
        cuts = np.array(sorted(c for c in cuts if 0.0 <= c <= length))
        boundaries[code] = cuts
        for j, (start, end) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
            found = corridor.zone_of(0.5 * (start + end), route)
            zone, part = (found[0].name, found[1]) if found is not None else ("", "")
            segment = SEGMENT_M * np.floor(start / SEGMENT_M + 1e-9)
            rows.append((route, j, float(start), float(end), float(segment), zone, part))
    table = pd.DataFrame(
        rows, columns=["route", "piece", "start_m", "end_m", "segment_m", "zone", "part"]
    )
    return RoutePieces(codes, boundaries), table


def _fuel_segment_table(
    demand: pd.DataFrame, fuel: FuelMeter, pieces: pd.DataFrame, unserved: np.ndarray
) -> pa.Table:
    """One row per served vehicle and piece of its route where it used fuel."""
    k, j = np.nonzero((fuel.piece_cruise_ml + fuel.piece_traction_ml) != 0.0)
    keep = ~unserved[k]
    k, j = k[keep], j[keep]
    routes = demand["route"].to_numpy()[k]
    # the pieces table holds each route's pieces in order: piece j of a route is j rows
    # below the route's first
    first: dict[str, int] = {}
    for row, route in enumerate(pieces["route"].tolist()):
        first.setdefault(route, row)
    at = np.fromiter((first[r] for r in routes), dtype=np.int64, count=len(routes)) + j

    def column(name: str) -> np.ndarray:
        return pieces[name].to_numpy()[at]

    return pa.table(
        {
            "vehicle_id": demand["vehicle_id"].to_numpy()[k].astype(str),
            "kind": demand["kind"].to_numpy()[k].astype(str),
            "route": routes.astype(str),
            "start_m": column("start_m").astype(float),
            "end_m": column("end_m").astype(float),
            "segment_m": column("segment_m").astype(float),
            "zone": column("zone").astype(str),
            "part": column("part").astype(str),
            "fuel_cruise_ml": fuel.piece_cruise_ml[k, j],
            "fuel_traction_ml": fuel.piece_traction_ml[k, j],
        }
    )


def _trajectory_table(
    buffer: TrajectoryBuffer, demand: pd.DataFrame, corridor: Corridor
) -> pa.Table:
    """The recorded rows as a table, without copying the buffer's numeric columns (each of
    its chunks becomes a chunk of the table) and without a Python string per row: the
    vehicle, kind, route and edge columns are dictionary-encoded from integer codes, each
    dictionary in the order of first appearance (as ``dictionary_encode`` of the strings
    gives it)."""
    chunks = buffer.chunks()
    route_names, route_of = np.unique(demand["route"].to_numpy().astype(str), return_inverse=True)
    kind_names, kind_of = np.unique(demand["kind"].to_numpy().astype(str), return_inverse=True)
    # every route's spans as codes into one table of edge names
    edge_code: dict[str, int] = {}
    span_starts, span_codes = [], []
    for route in route_names:
        spans = corridor.route_spans[str(route)]
        span_starts.append(np.array([span.start_m for span in spans]))
        span_codes.append(
            np.array([edge_code.setdefault(span.edge_id, len(edge_code)) for span in spans])
        )
    edge_names = list(edge_code)
    routes, kinds, edges = [], [], []
    for chunk in chunks:
        route = route_of[chunk["vehicle"]]
        edge = np.empty(len(route), dtype=np.int64)
        for code, (starts, codes) in enumerate(zip(span_starts, span_codes, strict=True)):
            rows = (route == code).nonzero()[0]
            if len(rows):
                found = np.searchsorted(starts, chunk["position_m"][rows], side="right") - 1
                edge[rows] = codes[np.clip(found, 0, len(starts) - 1)]
        routes.append(route)
        kinds.append(kind_of[chunk["vehicle"]])
        edges.append(edge)

    def encoded(codes: list[np.ndarray], names) -> pa.DictionaryArray:
        found = pa.array(np.concatenate(codes)).dictionary_encode()
        dictionary = np.asarray(names, dtype=object)[found.dictionary.to_numpy()]
        return pa.DictionaryArray.from_arrays(found.indices, pa.array(dictionary, pa.string()))

    ids = pa.array(demand["vehicle_id"].to_numpy(), pa.string())

    def column(name: str) -> pa.ChunkedArray:
        return pa.chunked_array([chunk[name] for chunk in chunks])

    return pa.table(
        {
            "vehicle_id": pa.chunked_array(
                [pa.DictionaryArray.from_arrays(chunk["vehicle"], ids) for chunk in chunks]
            ),
            "kind": encoded(kinds, kind_names),
            "route": encoded(routes, route_names),
            "time_s": column("time_s"),
            "position_m": column("position_m"),
            "speed_mps": column("speed_mps"),
            "accel_mps2": column("accel_mps2"),
            "edge": encoded(edges, edge_names),
        }
    )


def _event_table(rows: list[dict]) -> pa.Table:
    for row in rows:
        row["tm_error_s"] = row["realised_tm_s"] - row["planned_tm_s"]
        for key, empty in (
            ("switch_gap_m", math.nan),
            ("switch_leader", ""),
            ("switch_leader_mode", ""),
            ("switch_phase", ""),
            ("plan_t0_s", math.nan),
            ("recovery_end_s", math.nan),
        ):
            row.setdefault(key, empty)
        row.pop("cost_spent", None)
    if not rows:
        return pa.table({k: pa.array([], type=t) for k, t in EVENT_COLUMNS.items()})
    return pa.Table.from_pylist(rows, schema=pa.schema(EVENT_COLUMNS))


def collision_row(collision, now: float, kind_of: dict[str, str]) -> dict:
    """One row of collisions.parquet from a libsumo collision record.

    The kinds come from the demand table, not from SUMO's type ids: a vehicle whose decel
    the loop changes (a switched CAV) gets a type of its own, "cav@<id>".
    """
    return {
        "time_s": now,
        "collider": collision.collider,
        "victim": collision.victim,
        "collider_kind": kind_of[collision.collider],
        "victim_kind": kind_of[collision.victim],
        "type": collision.type,
        "lane": collision.lane,
        "position_m": collision.pos,
    }


def _collision_table(rows: list[dict]) -> pa.Table:
    if not rows:
        return pa.table({k: pa.array([], type=t) for k, t in COLLISION_COLUMNS.items()})
    return pa.Table.from_pylist(rows, schema=pa.schema(COLLISION_COLUMNS))


# ------------------------------------------------------------------------- run directory


def finished_run_meta(out: Path, config: RunConfig) -> dict | None:
    """The run.json of ``out`` if it holds this very run, complete and in the current output
    format; otherwise None."""
    try:
        meta = json.loads((Path(out) / "run.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    same = meta.get("format_version") == OUTPUT_FORMAT_VERSION and not _differing(meta, config)
    return meta if same else None


def _differing(meta: dict, config: RunConfig) -> list[str]:
    """The identity keys in which a stored run.json differs from ``config``."""
    return [k for k, v in config.identity().items() if meta.get(k) != v]


def check_output_dir(out: Path, config: RunConfig) -> None:
    """Refuse an output directory that holds something other than this same run."""
    if not out.exists():
        return
    if not out.is_dir():
        raise RunError(f"output path {out} exists and is not a directory.")
    meta_path = out / "run.json"
    if not any(out.iterdir()):
        return
    if not meta_path.is_file():
        raise RunError(
            f"output directory {out} is not empty and holds no cavcoord run: choose another --out."
        )
    try:
        previous = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError):
        raise RunError(f"output directory {out} holds an unreadable run.json: remove it.") from None
    differing = _differing(previous, config)
    if differing:
        raise RunError(
            f"output directory {out} already holds a different run ({', '.join(differing)} "
            "differ): "
            "choose another --out or remove it."
        )


def run_to_directory(
    config: RunConfig,
    out: Path,
    progress: ProgressCallback | None = None,
    demand: pd.DataFrame | None = None,
    backend: Backend | None = None,
    gui=None,
) -> RunResult:
    """Simulate and write the run directory atomically (a same-config run is replaced);
    ``backend`` and ``gui`` as in `simulate`."""
    out = Path(out)
    check_output_dir(out, config)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        result = simulate(
            config, staging / "sumo", progress=progress, demand=demand, backend=backend, gui=gui
        )
        write_tables(result, staging)
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, trash / "run")
            os.replace(staging, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return result


# The trajectories, the largest table, are written with Parquet's dictionary encoding only
# where values repeat (ids, kinds, routes, edges, times): on the continuous positions, speeds
# and accelerations the writer's dictionary attempt fails after buffering the whole row group.
# With row groups of 2^17 rows, the writer's buffer stays small whatever the run's size
# (the peaks before and after: docs/speed-plan.md, third session).
TRAJECTORY_DICTIONARY_COLUMNS = ["vehicle_id", "kind", "route", "edge", "time_s"]
TRAJECTORY_ROW_GROUP_ROWS = 1 << 17


def write_tables(result: RunResult, folder: Path) -> None:
    """Write the Parquet tables and run.json of a result into a folder (the tables' writing
    time goes into run.json's ``stage_wall_s``)."""
    writing = time.perf_counter()
    pq.write_table(
        pa.Table.from_pandas(result.vehicles, preserve_index=False), folder / "vehicles.parquet"
    )
    pq.write_table(
        result.trajectories,
        folder / "trajectories.parquet",
        use_dictionary=TRAJECTORY_DICTIONARY_COLUMNS,
        row_group_size=TRAJECTORY_ROW_GROUP_ROWS,
    )
    pq.write_table(result.events, folder / "events.parquet")
    pq.write_table(result.collisions, folder / "collisions.parquet")
    if result.fuel_segments is not None:
        pq.write_table(result.fuel_segments, folder / "fuel_segments.parquet")
    if result.safety is not None:
        pq.write_table(result.safety, folder / "safety.parquet")
        pq.write_table(result.encroachments, folder / "encroachments.parquet")
    result.meta.setdefault("stage_wall_s", {})["write"] = time.perf_counter() - writing
    (folder / "run.json").write_text(json.dumps(result.meta, indent=2, sort_keys=True) + "\n")


def summary_lines(result: RunResult) -> list[str]:
    """A short human summary: served/unserved per route, travel times, collisions."""
    v = result.vehicles
    lines = []
    queued = result.meta.get("queues", {})
    for route, group in v.groupby("route", sort=False):
        served = int((~group["unserved"]).sum())
        unserved = int(group["unserved"].sum())
        share = unserved / len(group) if len(group) else 0.0
        queue = queued.get(str(route))
        lines.append(
            f"route {route:<10} vehicles {len(group):5d}  served {served:5d}  "
            f"unserved {unserved:4d} ({share:.1%})"
            + (
                f"  queue: up to {queue['waiting_max']} waiting to enter, "
                f"{queue.get('halted_max', 0)} standing"
                if queue
                else ""
            )
        )
    main = run_metrics(v).set_index("kind").loc["all"]  # every test-route vehicle, no warm-up
    if main["arrived"]:
        lines.append(
            f"test route travel time: mean {main['travel_time_mean_s']:.1f} s, "
            f"90th percentile {main['travel_time_p90_s']:.1f} s ({int(main['arrived'])} arrived)"
        )
        lines.append(
            f"test route fuel economy: {main['fuel_economy_km_per_l']:.2f} km/L "
            f"({main['fuel_economy_mpg']:.1f} mpg)"
        )
    else:
        lines.append("test route travel time: no vehicle arrived")
    collisions = result.collisions.to_pandas()
    by_cav = int((collisions["collider_kind"] == "cav").sum()) if len(collisions) else 0
    into_cav = (
        int(((collisions["collider_kind"] != "cav") & (collisions["victim_kind"] == "cav")).sum())
        if len(collisions)
        else 0
    )
    lines.append(
        f"collisions: {result.meta['collisions']}"
        + (f" ({by_cav} caused by a CAV, {into_cav} HDV into CAV)" if len(collisions) else "")
    )
    lines += safety_lines(result.meta.get("safety", {}))
    covered = result.meta.get("coverage", {})
    if covered.get("passages"):
        zones = ", ".join(
            f"{zone} {100 * z['coordinated_share']:.1f} %"
            for zone, z in covered["zones"].items()
            if z["coordinated_share"] is not None
        )
        lines.append(
            f"CAV zone passages: {covered['passages']}, coordinated "
            f"{100 * covered['coordinated_share']:.1f} % ({zones}); "
            f"policy {result.meta.get('coordination_policy', '')}"
        )
        lost = sorted(covered["lost"].items(), key=lambda item: -item[1])
        if lost:
            lines.append("  not coordinated: " + ", ".join(f"{n} {why}" for why, n in lost))
    lines.append(
        f"wall time {result.meta['wall_s']:.1f} s for {result.meta['simulated_s']:g} s simulated"
    )
    return lines


def safety_lines(safety: dict) -> list[str]:
    """The run summary's lines on the surrogate safety measures (`cavcoord.safety`), per
    vehicle kind present, over the whole route; the minimum PET per shared zone."""
    kinds = [k for k in ("hdv", "cav") if safety.get(k, {}).get("all", {}).get("vehicle_time_s")]
    if not kinds:
        return []

    def each(measure: str, fmt: str, scale: float = 1.0) -> str:
        parts = []
        for kind in kinds:
            value = safety[kind]["all"][measure]
            parts.append(f"{kind.upper()} " + ("-" if value is None else fmt.format(scale * value)))
        return ", ".join(parts)

    lines = [
        "safety: min gap/delta "
        + each("min_gap_ratio", "{:.2f}")
        + "; time below delta "
        + each("below_delta_share", "{:.1f} %", 100),
        "  min TTC "
        + each("min_ttc_s", "{:.2f} s")
        + "; TTC < 3 s "
        + each("ttc_below_3_share", "{:.2f} %", 100)
        + "; hardest braking "
        + each("hardest_braking_mps2", "{:.1f} m/s^2"),
    ]
    pets = [
        f"{zone} {'-' if z['pet_min_s'] is None else format(z['pet_min_s'], '.2f') + ' s'}"
        f" ({z['pet_pairs']} pairs)"
        for zone, z in safety.get("all", {}).items()
        if zone != "all" and z["pet_pairs"]
    ]
    if pets:
        lines.append("  min post-encroachment time: " + ", ".join(pets))
    return lines
