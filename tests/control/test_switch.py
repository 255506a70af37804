"""A rear-end switch in the control layer, without SUMO: the CAV leaves its plan for W99."""

from __future__ import annotations

import numpy as np

from cavcoord.control.coordinator import ZoneSpec
from cavcoord.control.layer import MODE_DECEL, MODE_PLAN, MODE_RELEASE, ControlLayer, _RouteZone
from cavcoord.control.trajectory import Limits

U_MIN, BETWEEN = -3.0, 2.4


def _srz_layer() -> ControlLayer:
    """One CAV and the speed reduction zone: control zone 550-700 m, reduced limit 700-820 m."""
    spec = ZoneSpec("speed_reduction", "speed_reduction", 120.0, vehicle_length_m=5.0)
    zone = _RouteZone(
        name="speed_reduction",
        approach="main",
        control_start=550.0,
        merge_start=700.0,
        merge_end=820.0,
        limits=Limits(U_MIN, 1.5, 5.0, 40.0),
        v_terminal_max=18.6,
    )
    return ControlLayer(
        zones=[spec],
        route_zones={"main": [zone]},
        vehicle_ids=np.array(["cav"]),
        routes=np.array(["main"]),
        kinds=np.array(["cav"]),
        step_s=0.1,
        gamma=1.5,
        phi=1.2,
        vehicle_length=5.0,
        u_min=U_MIN,
        between_decel=BETWEEN,
    )


def _step(layer, now, position, speed, leader=None):
    return layer.step(
        now,
        np.array([0]),
        np.array([position]),
        np.array([speed]),
        lambda vid: leader,
        np.array([speed]),
    )


def test_a_switched_cav_is_handed_to_w99_at_u_min_and_gets_its_gentler_decel_back_after():
    layer = _srz_layer()
    [(vid, speed, mode)] = _step(layer, 0.0, 560.0, 30.0)
    assert (vid, mode) == ("cav", MODE_PLAN) and speed < 30.0  # the plan brakes for 18.6 m/s
    # an HDV 5 m ahead, far inside delta = 1.5 + 1.2 * 30 m: leave the plan for W99, which
    # anticipates the reduced limit at the plan's own |u_min|
    switch = _step(layer, 0.1, 563.0, 29.9, leader=("hdv.7", 5.0))
    assert switch == [("cav", -1.0, MODE_RELEASE), ("cav", -U_MIN, MODE_DECEL)]
    [event] = layer.events
    assert event["switched"] and event["switch_reason"] == "rear_end"
    assert event["switch_leader"] == "hdv.7" and event["switch_gap_m"] == 5.0
    # W99 drives it now: no more commands for the rest of the zone
    assert _step(layer, 0.2, 566.0, 29.6, leader=("hdv.7", 5.5)) == []
    assert _step(layer, 9.0, 810.0, 18.6) == []
    # leaving the zone it brakes for limits ahead at the between-zones deceleration again
    assert _step(layer, 9.6, 821.0, 18.6) == [("cav", BETWEEN, MODE_DECEL)]
    assert _step(layer, 9.7, 823.0, 18.6) == []
