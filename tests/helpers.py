"""Small builders shared by the SUMO tests."""

from __future__ import annotations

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
