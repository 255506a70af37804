"""The creep guard of the control layer, without SUMO: hold once, release once."""

from __future__ import annotations

import numpy as np

from cavcoord.control.layer import MODE_GUARD, MODE_RELEASE, ControlLayer


def _layer(guard_hdvs: bool = True) -> ControlLayer:
    return ControlLayer(
        zones=[],
        route_zones={"main": []},
        vehicle_ids=np.array(["cav", "hdv"]),
        routes=np.array(["main", "main"]),
        kinds=np.array(["cav", "hdv"]),
        step_s=0.1,
        gamma=1.5,
        phi=1.2,
        vehicle_length=5.0,
        u_min=-3.0,
        guard_hdvs=guard_hdvs,
        hdv_standstill_m=1.5,
    )


def _step(layer, gaps, speeds, previous):
    index = np.array([0, 1])
    return layer.step(
        0.0,
        index,
        np.array([0.0, 100.0]),
        np.array(speeds),
        lambda vid: ("ahead", gaps[vid]),
        np.array(previous),
    )


def test_a_creeping_vehicle_is_held_with_one_command_and_released_with_one():
    layer = _layer()
    # the CAV rolls at 0.5 m/s within gamma + 1 m = 2.5 m; the HDV keeps 0.5 m/s within
    # CC0 + 0.1 m = 1.6 m (SUMO's W99 regime A)
    gaps = {"cav": 2.0, "hdv": 1.55}
    held = _step(layer, gaps, [0.5, 0.5], [0.6, 0.5])
    assert sorted(held) == [("cav", 0.0, MODE_GUARD), ("hdv", 0.0, MODE_GUARD)]
    # held: SUMO keeps the commanded speed, so nothing more is sent
    assert _step(layer, gaps, [0.0, 0.0], [0.5, 0.5]) == []
    # a gap that opens by less than the release margin keeps the hold
    assert _step(layer, {"cav": 2.9, "hdv": 2.0}, [0.0, 0.0], [0.0, 0.0]) == []
    released = _step(layer, {"cav": 3.1, "hdv": 2.2}, [0.0, 0.0], [0.0, 0.0])
    assert sorted(released) == [("cav", -1.0, MODE_RELEASE), ("hdv", -1.0, MODE_RELEASE)]
    assert _step(layer, {"cav": 3.1, "hdv": 2.2}, [0.0, 0.0], [0.0, 0.0]) == []


def test_an_hdv_is_held_only_at_constant_speed_and_only_when_asked():
    gaps = {"cav": 50.0, "hdv": 1.55}
    assert _step(_layer(), gaps, [0.5, 0.5], [0.5, 0.6]) == []  # W99 is still braking
    assert _step(_layer(guard_hdvs=False), gaps, [0.5, 0.5], [0.5, 0.5]) == []
    # beyond CC0 + 0.1 m W99 keeps its own spacing
    assert _step(_layer(), {"cav": 50.0, "hdv": 1.7}, [0.5, 0.5], [0.5, 0.5]) == []
