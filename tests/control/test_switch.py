"""Switches and decelerations in the control layer, without SUMO: a CAV that leaves its plan
is handed to W99, and decelerations follow the stretch of road it is on."""

from __future__ import annotations

import numpy as np
from helpers import merge_spec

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

U_MIN, SRZ_APPROACH = -3.0, 2.4
LIMITS = Limits(U_MIN, 1.5, 5.0, 40.0)
MERGE = merge_spec()
SRZ = ZoneSpec("speed_reduction", "speed_reduction", 120.0, vehicle_length_m=5.0)
# the corridor's main road: merge (control 250-400 m, merging 400-430 m), then the SRZ
# (control 550-700 m, reduced limit 700-820 m)
MAIN = [
    _RouteZone("merge", "main", 250.0, 400.0, 430.0, LIMITS, None),
    _RouteZone("speed_reduction", "main", 550.0, 700.0, 820.0, LIMITS, 18.6),
]
RAMP = [_RouteZone("merge", "ramp", 83.0, 233.0, 263.0, LIMITS, None)]


def _layer(kinds=("cav",), routes=("main",)) -> ControlLayer:
    return ControlLayer(
        zones=[MERGE, SRZ],
        route_zones={"main": MAIN, "ramp": RAMP},
        vehicle_ids=np.array(kinds),
        routes=np.array(routes),
        kinds=np.array(kinds),
        step_s=0.1,
        gamma=1.5,
        phi=1.2,
        vehicle_length=5.0,
        u_min=U_MIN,
        srz_approach_decel=SRZ_APPROACH,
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


def _through_the_merge(layer):
    """A lone CAV crosses the merge on its plan and heads for the SRZ."""
    [(_, _, mode)] = _step(layer, 0.0, 260.0, 40.0)
    assert mode == MODE_PLAN
    # leaving the merging zone: released, and it anticipates the SRZ's limit gently
    assert _step(layer, 4.4, 431.0, 40.0) == [
        ("cav", -1.0, MODE_RELEASE),
        ("cav", SRZ_APPROACH, MODE_DECEL),
    ]


def test_a_cav_anticipates_gently_only_on_its_way_to_the_srz():
    layer = _layer()
    _through_the_merge(layer)
    [(_, speed, mode)] = _step(layer, 8.0, 560.0, 30.0)
    assert mode == MODE_PLAN and speed < 30.0  # the plan brakes for 18.6 m/s
    # after the SRZ it brakes for what is ahead at |u_min| again
    assert _step(layer, 16.0, 821.0, 18.6) == [
        ("cav", -1.0, MODE_RELEASE),
        ("cav", -U_MIN, MODE_DECEL),
    ]
    assert _step(layer, 16.1, 823.0, 18.6) == []


def test_a_switched_cav_is_handed_to_w99_at_u_min():
    layer = _layer()
    _through_the_merge(layer)
    _step(layer, 8.0, 560.0, 30.0)
    # an HDV 5 m ahead, far inside delta = 1.5 + 1.2 * 30 m: leave the plan for W99, which
    # anticipates the reduced limit at the plan's own |u_min|
    switch = _step(layer, 8.1, 563.0, 29.9, leader=("hdv.7", 5.0))
    assert switch == [("cav", -1.0, MODE_RELEASE), ("cav", -U_MIN, MODE_DECEL)]
    event = layer.events[-1]
    assert event["zone"] == "speed_reduction" and event["switched"]
    assert event["switch_reason"] == "rear_end"
    assert event["switch_leader"] == "hdv.7" and event["switch_gap_m"] == 5.0
    # W99 drives it now: no more commands for the rest of the zone, nor when it leaves it
    assert _step(layer, 8.2, 566.0, 29.6, leader=("hdv.7", 5.5)) == []
    assert _step(layer, 17.0, 810.0, 18.6) == []
    assert _step(layer, 17.6, 821.0, 18.6) == []


def test_a_switched_cav_slowing_behind_a_stopped_leader_is_held_by_the_creep_guard():
    """Switched CAVs drive W99 inside their zone, so W99's creep (regime A) concerns them too."""
    layer = _layer()
    _through_the_merge(layer)
    _step(layer, 8.0, 560.0, 30.0)
    _step(layer, 8.1, 563.0, 29.9, leader=("hdv.7", 5.0))  # switched
    # rolling at 0.5 m/s within gamma + 1 m of a stopped leader: held, once
    assert _step(layer, 20.0, 690.0, 0.5, leader=("hdv.7", 2.0)) == [("cav", 0.0, MODE_GUARD)]
    assert _step(layer, 20.1, 690.0, 0.0, leader=("hdv.7", 2.0)) == []
    # the gap opens: let go, back to W99 (still at |u_min|: no deceleration command)
    assert _step(layer, 25.0, 690.0, 0.0, leader=("hdv.7", 3.1)) == [("cav", -1.0, MODE_RELEASE)]


def test_a_yielding_cav_is_handed_to_w99_the_same_way():
    """A planned main-road CAV whose crossing window an HDV from the ramp will reach first."""
    layer = _layer(kinds=("cav", "hdv"), routes=("main", "ramp"))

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
    # 25 m/s, will occupy it from 2.1 to 3.5 s: within 0.3 s of the CAV's window. At the
    # merge the CAV already has |u_min|: the release is the only command.
    assert step(0.0, [260.0, 180.0], [40.0, 25.0]) == [("cav", -1.0, MODE_RELEASE)]
    event = next(e for e in layer.events if e["vehicle_id"] == "cav")
    assert event["switch_reason"] == "yield" and event["plan"] == "unconstrained"
    assert step(0.1, [264.0, 182.5], [40.0, 25.0]) == []
    # both leave the merging zone; the CAV heads for the SRZ and anticipates it gently
    assert step(4.0, [431.0, 264.0], [30.0, 25.0]) == [("cav", SRZ_APPROACH, MODE_DECEL)]
