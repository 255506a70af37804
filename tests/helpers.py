"""Small builders shared by the tests."""

from __future__ import annotations

import numpy as np
import pandas as pd

from cavcoord.network import ROUTE_MAIN
from cavcoord.scenario import scenario_from_dict


def with_vehicles(scenario, **fields):
    """The scenario with some fields of its [vehicles] section changed."""
    data = scenario.model_dump(mode="json")
    data["vehicles"].update(fields)
    return scenario_from_dict(data, "test")


def deterministic_drivers(scenario):
    """The scenario with every driver at exactly the speed limit (no desired-speed spread)."""
    return with_vehicles(scenario, speed_factor_sd=0.0)


def lone_vehicle(kind: str = "hdv", route: str = ROUTE_MAIN) -> pd.DataFrame:
    """A demand table with a single vehicle departing at t = 0."""
    return pd.DataFrame(
        {
            "vehicle_id": [f"{route}.0"],
            "route": [route],
            "scheduled_s": [0.0],
            "cav_draw": [0.5],
            "kind": [kind],
        }
    )


GAMMA, PHI, LENGTH, U_MIN = 1.5, 1.2, 5.0, -3.0  # the built-in scenario's vehicles


def control_layer(kinds, routes, route_zones, zones, policy="full", controller=None, **options):
    """A control layer without SUMO: vehicles named by kind and index, the built-in vehicles'
    constants, 0.1 s steps."""
    from cavcoord.control.coordinator import OptimalCoordination
    from cavcoord.control.layer import ControlLayer

    return ControlLayer(
        zones=list(zones),
        route_zones=route_zones,
        vehicle_ids=np.array([f"{kind}{i}" for i, kind in enumerate(kinds)]),
        routes=np.array(routes),
        kinds=np.array(kinds),
        step_s=0.1,
        gamma=GAMMA,
        phi=PHI,
        vehicle_length=LENGTH,
        u_min=U_MIN,
        srz_approach_decel=2.4,
        policy=policy,
        controller=controller or OptimalCoordination(),
        **options,
    )


def merge_spec(priority=None, through=None, length_m=LENGTH):
    """The corridor's merge as its coordinator sees it (30 m merging zone, the main road has
    the right of way); ``priority``: the approach that cannot wait (None: FIFO), ``through``:
    the approach whose lane continues."""
    from cavcoord.control.coordinator import ZoneSpec

    return ZoneSpec(
        "merge",
        "merge",
        30.0,
        frozenset({frozenset(("main", "ramp"))}),
        True,
        length_m,
        priority,
        through,
        right_of_way="main",
    )


def roundabout_spec():
    """The corridor's roundabout as its coordinator sees it (15 m merging zone, the ring has
    the right of way and its lane continues)."""
    from cavcoord.control.coordinator import ZoneSpec

    return ZoneSpec(
        "roundabout",
        "roundabout",
        15.0,
        frozenset({frozenset(("entry", "circulating"))}),
        True,
        LENGTH,
        None,
        "circulating",
        right_of_way="circulating",
    )
