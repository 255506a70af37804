"""Demand: Poisson arrivals per road and CAV assignment with common random numbers.

For a given seed, each road's arrivals come from its own random stream and do not depend on the
penetration rate; each vehicle also has its own fixed uniform draw, and it is a CAV iff that
draw is below the penetration rate. So the CAV set at 50 % is a subset of the one at 60 %, and
a longer duration only appends vehicles (study.md section 2).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from cavcoord.network import NetworkFiles
from cavcoord.scenario import EIDM, Krauss, Scenario, Vehicles, Wiedemann99

KIND_HDV = "hdv"
KIND_CAV = "cav"

_BLOCK = 256  # arrivals are drawn in fixed blocks so that a longer horizon extends a shorter one


def road_rates_vph(scenario: Scenario, volume: str) -> dict[str, float]:
    """Arrival rate of each road at a volume level, in a fixed order (the test route, then the
    zones' roads along the corridor): each road's index selects its random streams [veh/h]."""
    return scenario.road_rates_vph(volume)


def poisson_arrivals(rate_vph: float, duration_s: float, rng: np.random.Generator) -> np.ndarray:
    """Arrival times of a Poisson process on [0, duration) [s]."""
    if rate_vph <= 0:
        return np.empty(0)
    mean_gap_s = 3600.0 / rate_vph
    times: list[np.ndarray] = []
    last = 0.0
    while last < duration_s:
        block = last + np.cumsum(rng.exponential(mean_gap_s, size=_BLOCK))
        times.append(block)
        last = block[-1]
    arrivals = np.concatenate(times)
    return arrivals[arrivals < duration_s]


def generate_demand(
    scenario: Scenario, volume: str, penetration_pct: float, seed: int, duration_s: float
) -> pd.DataFrame:
    """Every vehicle of a run: id, route, kind, scheduled depart time [s], CAV draw."""
    if volume not in scenario.demand.volumes:
        raise KeyError(volume)
    frames = []
    for road_index, (road, rate) in enumerate(road_rates_vph(scenario, volume).items()):
        arrivals_rng = np.random.default_rng([seed, road_index, 0])
        draws_rng = np.random.default_rng([seed, road_index, 1])
        # SUMO reads depart times to 0.01 s; keep the table identical to the route file.
        times = np.round(poisson_arrivals(rate, duration_s, arrivals_rng), 2)
        # Draw in the same blocks as the arrivals so vehicle k's draw never depends on duration.
        count = len(times)
        blocks = -(-count // _BLOCK) if count else 0
        draws = draws_rng.random(blocks * _BLOCK)[:count]
        frames.append(
            pd.DataFrame(
                {
                    "vehicle_id": [f"{road}.{k}" for k in range(count)],
                    "route": road,
                    "scheduled_s": times,
                    "cav_draw": draws,
                }
            )
        )
    table = pd.concat(frames, ignore_index=True)
    is_cav = table["cav_draw"] < penetration_pct / 100.0
    table["kind"] = np.where(is_cav, KIND_CAV, KIND_HDV)
    order = np.lexsort((table["vehicle_id"].to_numpy(), table["scheduled_s"].to_numpy()))
    return table.iloc[order].reset_index(drop=True)


@dataclass(frozen=True)
class VehicleTypes:
    """SUMO vType attributes of HDVs and CAVs for a scenario."""

    hdv: dict[str, str]
    cav: dict[str, str]


def vehicle_types(scenario: Scenario) -> VehicleTypes:
    """vTypes: the HDV model with the scenario's parameters; CAVs keep the speed limit exactly.

    Between control zones CAVs drive the same model as the HDVs, with headway phi (W99's CC1,
    the IDM's and Krauss' tau; a scenario field), standstill gap gamma, deceleration |u_min|
    and without the human errors (Krauss' sigma, EIDM's estimation errors, the driver-state
    device), so that they reach each control zone at a gap their plans can keep. On the way
    to the SRZ the control layer sets a gentler deceleration (vehicles.cav_decel_mps2).

    SUMO's W99 uses cc8 as its acceleration cap and ignores ``accel``, so the effective cc8 is
    min(cc8, u_max): the study's limit u_max applies to every vehicle.
    """
    v = scenario.vehicles
    sd = v.speed_factor_sd
    common = {
        "vClass": "passenger",
        "length": f"{v.length_m:g}",
        "accel": f"{v.u_max_mps2:g}",
        "decel": f"{-v.u_min_mps2:g}",
        "emergencyDecel": f"{v.emergency_decel_mps2:g}",
        "laneChangeModel": "LC2013",
    }
    if scenario.fuel.sumo_emission_class:
        common["emissionClass"] = scenario.fuel.sumo_emission_class
    cav_headway = f"{v.phi_s if v.cav_cc1_s is None else v.cav_cc1_s:g}"
    hdv_model, cav_model = _car_following(v)
    # A plain speedFactor="1" would still get the vClass default deviation (0.1): always give
    # the full distribution.
    hdv_speed = f"normc(1,{sd:g},{1 - 2 * sd:g},{1 + 2 * sd:g})" if sd > 0 else "1"
    hdv = {
        "id": KIND_HDV,
        **common,
        **hdv_model,
        "jmTimegapMinor": f"{v.timegap_minor_s:g}",
        "impatience": f"{v.impatience:g}",
        **(
            {"actionStepLength": f"{v.imperfection.action_step_s:g}"}
            if v.imperfection.action_step_s is not None
            else {}
        ),
        "speedFactor": hdv_speed,
        "color": "200,200,200",
    }
    cav = {"id": KIND_CAV, **common, **cav_model, "speedFactor": "1", "color": "30,120,220"}
    if sd == 0:
        hdv["speedDev"] = "0"
    cav["speedDev"] = "0"
    cav["minGap"] = f"{v.gamma_m:g}"  # the model's standstill gap: its desired gap is then
    cav["cc1" if v.hdv_model == "W99" else "tau"] = cav_headway  # gamma + phi v
    return VehicleTypes(hdv=hdv, cav=cav)


def _car_following(v: Vehicles) -> tuple[dict[str, str], dict[str, str]]:
    """The car-following attributes of the HDV and the CAV vType (before the CAV's headway)."""
    m = v.hdv_parameters
    if isinstance(m, Wiedemann99):
        w = m
        hdv = {
            "minGap": f"{w.cc0_m:g}",
            "carFollowModel": "W99",
            "cc1": f"{w.cc1_s:g}",
            "cc2": f"{w.cc2_m:g}",
            "cc3": f"{w.cc3_s:g}",
            "cc4": f"{w.cc4_mps:g}",
            "cc5": f"{w.cc5_mps:g}",
            "cc6": f"{w.cc6:g}",
            "cc7": f"{w.cc7_mps2:g}",
            "cc8": f"{min(w.cc8_mps2, v.u_max_mps2):g}",
            "cc9": f"{w.cc9_mps2:g}",
        }
        return hdv, dict(hdv)
    if isinstance(m, Krauss):
        hdv = {
            "minGap": f"{m.min_gap_m:g}",
            "carFollowModel": "Krauss",
            "tau": f"{m.tau_s:g}",
            "sigma": f"{m.sigma:g}",
        }
        return hdv, {**hdv, "sigma": "0"}
    hdv = {
        "minGap": f"{m.min_gap_m:g}",
        "carFollowModel": v.hdv_model,
        "tau": f"{m.tau_s:g}",
        "delta": f"{m.delta:g}",
        "decel": f"{m.decel_mps2:g}",
    }
    cav = {**hdv, "decel": f"{-v.u_min_mps2:g}"}
    if isinstance(m, EIDM):
        errors = {
            "treaction": f"{m.reaction_time_s:g}",
            "sigmaleader": f"{m.sigma_leader:g}",
            "sigmagap": f"{m.sigma_gap:g}",
            "sigmaerror": f"{m.sigma_error:g}",
            "jerkmax": f"{m.jerk_max_mps3:g}",
        }
        hdv.update(errors)
        cav.update(
            {**errors, "treaction": "0", "sigmaleader": "0", "sigmagap": "0", "sigmaerror": "0"}
        )
    return hdv, cav


def driver_state_params(scenario: Scenario) -> dict[str, str]:
    """The vType parameters that give HDVs SUMO's driver-state device (none when the
    scenario's human imperfection is off)."""
    e = scenario.vehicles.imperfection
    if not e.perceives_imperfectly:
        return {}
    prefix = "device.driverstate."
    return {
        "has.driverstate.device": "true",
        f"{prefix}initialAwareness": f"{e.awareness:g}",
        f"{prefix}minAwareness": f"{e.awareness:g}",
        f"{prefix}freeSpeedErrorCoefficient": f"{e.free_speed_error:g}",
        f"{prefix}headwayErrorCoefficient": f"{e.headway_error:g}",
        f"{prefix}speedDifferenceErrorCoefficient": f"{e.speed_difference_error:g}",
        f"{prefix}errorTimeScaleCoefficient": f"{e.error_time_scale:g}",
        f"{prefix}errorNoiseIntensityCoefficient": f"{e.error_noise_intensity:g}",
    }


def write_routes(
    scenario: Scenario,
    network: NetworkFiles,
    demand: pd.DataFrame,
    path: Path,
    as_hdv: bool = False,
    cav_max_speeds: dict[str, float] | None = None,
) -> None:
    """Write a SUMO route file with the vTypes, the routes and every vehicle of the demand.

    With ``as_hdv`` every vehicle gets the HDV type (the replay files of a run directory).
    ``cav_max_speeds`` caps the speed of the CAVs of some routes from their insertion on (a
    vType "cav_<route>" with that maxSpeed [m/s]): the speed from which they can wait in the
    control zone of their first zone (the full coordination policy); the control layer lifts
    the cap when they enter it.
    """
    root = ET.Element("routes")
    types = vehicle_types(scenario)
    hdv_type = ET.SubElement(root, "vType", types.hdv)
    for key, value in driver_state_params(scenario).items():
        ET.SubElement(hdv_type, "param", key=key, value=value)
    ET.SubElement(root, "vType", types.cav)
    capped = {} if as_hdv else dict(cav_max_speeds or {})
    for route, cap in sorted(capped.items()):
        ET.SubElement(
            root, "vType", {**types.cav, "id": f"{KIND_CAV}_{route}", "maxSpeed": f"{cap:g}"}
        )
    for name, edges in network.routes.items():
        ET.SubElement(root, "route", id=name, edges=" ".join(edges))
    depart_speed = scenario.demand.depart_speed
    depart_pos = scenario.demand.depart_pos
    for vehicle_id, route, scheduled, kind in zip(
        demand["vehicle_id"], demand["route"], demand["scheduled_s"], demand["kind"], strict=True
    ):
        ET.SubElement(
            root,
            "vehicle",
            id=vehicle_id,
            type=KIND_HDV
            if as_hdv
            else (f"{kind}_{route}" if kind == KIND_CAV and route in capped else kind),
            route=route,
            depart=f"{scheduled:.2f}",
            departSpeed=depart_speed,
            departPos=depart_pos,
            departLane="first",
        )
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
