"""A rear-end switch in the control layer, without SUMO: the CAV leaves its plan for W99."""

from __future__ import annotations

import numpy as np

from cavcoord.control.coordinator import ZoneSpec
from cavcoord.control.layer import (
    MODE_DECEL,
    MODE_GUARD,
    MODE_PLAN,
    MODE_RELEASE,
    ControlLayer,
    _RouteZone,
)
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


def test_a_switched_cav_slowing_behind_a_stopped_leader_is_held_by_the_creep_guard():
    """Switched CAVs drive W99 inside their zone, so W99's creep (regime A) concerns them too."""
    layer = _srz_layer()
    _step(layer, 0.0, 560.0, 30.0)
    _step(layer, 0.1, 563.0, 29.9, leader=("hdv.7", 5.0))  # switched
    # rolling at 0.5 m/s within gamma + 1 m of a stopped leader: held, once
    assert _step(layer, 20.0, 690.0, 0.5, leader=("hdv.7", 2.0)) == [("cav", 0.0, MODE_GUARD)]
    assert _step(layer, 20.1, 690.0, 0.0, leader=("hdv.7", 2.0)) == []
    # the gap opens: let go, back to W99 (still at |u_min|: no deceleration command)
    assert _step(layer, 25.0, 690.0, 0.0, leader=("hdv.7", 3.1)) == [("cav", -1.0, MODE_RELEASE)]
    assert _step(layer, 40.0, 821.0, 18.0) == [("cav", BETWEEN, MODE_DECEL)]


def test_a_yielding_cav_is_handed_to_w99_the_same_way():
    """A planned main-road CAV whose crossing window an HDV from the ramp will reach first."""
    spec = ZoneSpec(
        "merge",
        "merge",
        30.0,
        frozenset({frozenset(("main", "ramp"))}),
        joins_lane=True,
        vehicle_length_m=5.0,
    )
    limits = Limits(U_MIN, 1.5, 5.0, 40.0)
    main = _RouteZone("merge", "main", 250.0, 400.0, 430.0, limits, None)
    ramp = _RouteZone("merge", "ramp", 83.0, 233.0, 263.0, limits, None)
    layer = ControlLayer(
        zones=[spec],
        route_zones={"main": [main], "ramp": [ramp]},
        vehicle_ids=np.array(["cav", "hdv"]),
        routes=np.array(["main", "ramp"]),
        kinds=np.array(["cav", "hdv"]),
        step_s=0.1,
        gamma=1.5,
        phi=1.2,
        vehicle_length=5.0,
        u_min=U_MIN,
        between_decel=BETWEEN,
    )

    def step(now, positions, speeds):
        return layer.step(
            now,
            np.array([0, 1]),
            np.array(positions),
            np.array(speeds),
            lambda vid: None,
            np.array(speeds),
        )

    # the CAV enters first and plans t^m = 3.5 s; the HDV, 53 m from its merging zone at
    # 25 m/s, will occupy it from 2.1 to 3.5 s: within 0.3 s of the CAV's window
    commands = step(0.0, [260.0, 180.0], [40.0, 25.0])
    assert commands == [("cav", -1.0, MODE_RELEASE), ("cav", -U_MIN, MODE_DECEL)]
    event = next(e for e in layer.events if e["vehicle_id"] == "cav")
    assert event["switch_reason"] == "yield" and event["plan"] == "unconstrained"
    assert step(0.1, [264.0, 182.5], [40.0, 25.0]) == []
    # both cross and leave the merging zone: the CAV gets its between-zones deceleration back
    assert step(4.0, [431.0, 264.0], [30.0, 25.0]) == [("cav", BETWEEN, MODE_DECEL)]
