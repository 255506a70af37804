"""Metrics on small synthetic tables whose answers are known by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from cavcoord.metrics import (
    changes_against_baseline,
    queues,
    run_metrics,
    speed_profile,
    summarise,
    t_interval,
)


def _vehicles() -> pd.DataFrame:
    rows = [
        # id, route, kind, scheduled, status, distance, fuel, travel time
        ("m0", "main", "hdv", 10.0, "arrived", 1000.0, 100.0, 50.0),  # before the warm-up
        ("m1", "main", "hdv", 100.0, "arrived", 1000.0, 100.0, 50.0),
        ("m2", "main", "cav", 110.0, "arrived", 1000.0, 80.0, 40.0),
        ("m3", "main", "hdv", 120.0, "arrived", 1000.0, 120.0, 70.0),
        ("m4", "main", "cav", 130.0, "running", 300.0, 30.0, np.nan),
        ("m5", "main", "hdv", 140.0, "unserved", 0.0, np.nan, np.nan),
        ("r0", "ramp", "hdv", 100.0, "arrived", 800.0, 10.0, 30.0),  # another route
    ]
    frame = pd.DataFrame(
        rows,
        columns=[
            "vehicle_id",
            "route",
            "kind",
            "scheduled_s",
            "status",
            "distance_m",
            "fuel_ml",
            "travel_time_s",
        ],
    )
    frame["unserved"] = frame["status"] == "unserved"
    return frame


def test_run_metrics_by_kind():
    events = pd.DataFrame({"vehicle_id": ["m2", "m2", "m4"], "switched": [False, True, True]})
    m = run_metrics(_vehicles(), events, warmup_s=50.0).set_index("kind")
    everyone = m.loc["all"]
    assert everyone["scheduled"] == 5
    assert (everyone["arrived"], everyone["running"], everyone["unserved"]) == (3, 1, 1)
    assert everyone["unserved_share"] == pytest.approx(0.2)
    assert everyone["switched"] == 2  # m2 and m4, each counted once
    assert everyone["fuel_economy_km_per_l"] == pytest.approx(3000.0 / 300.0)
    assert everyone["average_speed_mps"] == pytest.approx(3000.0 / 160.0)
    assert everyone["travel_time_mean_s"] == pytest.approx(160.0 / 3)
    assert everyone["travel_time_median_s"] == pytest.approx(50.0)
    assert everyone["travel_time_p90_s"] == pytest.approx(50.0 + 0.8 * 20.0)
    assert everyone["fuel_economy_mpg"] == pytest.approx(10.0 * 3785.41 / 1609.344)
    assert everyone["unserved_share_main"] == pytest.approx(0.2)
    assert everyone["unserved_share_ramp"] == pytest.approx(0.0)
    hdv, cav = m.loc["hdv"], m.loc["cav"]
    assert hdv["unserved_share_main"] == pytest.approx(1 / 3)
    assert hdv["fuel_economy_km_per_l"] == pytest.approx(2000.0 / 220.0)
    assert cav["fuel_economy_km_per_l"] == pytest.approx(1000.0 / 80.0)
    assert cav["arrived"] == 1 and np.isnan(cav["travel_time_std_s"])


def test_sumo_s_fuel_economy_uses_every_arrived_vehicle_or_none():
    vehicles = _vehicles()
    vehicles["fuel_sumo_ml"] = vehicles["fuel_ml"] * 0.9
    m = run_metrics(vehicles, warmup_s=50.0).set_index("kind")
    assert m.loc["all", "fuel_economy_sumo_km_per_l"] == pytest.approx(3000.0 / 270.0)
    # an arrived vehicle without SUMO's figure: no economy, rather than one on less fuel
    vehicles.loc[vehicles["vehicle_id"] == "m3", "fuel_sumo_ml"] = np.nan
    m = run_metrics(vehicles, warmup_s=50.0).set_index("kind")
    assert np.isnan(m.loc["all", "fuel_economy_sumo_km_per_l"])
    assert m.loc["cav", "fuel_economy_sumo_km_per_l"] == pytest.approx(1000.0 / 72.0)
    # runs written before SUMO's estimate have none at all
    assert np.isnan(run_metrics(_vehicles()).set_index("kind").loc["all", "fuel_sumo_ml"])


def test_run_metrics_with_no_vehicle_of_a_kind():
    v = _vehicles()
    v = v[v["kind"] == "hdv"]
    cav = run_metrics(v).set_index("kind").loc["cav"]
    assert cav["scheduled"] == 0
    assert np.isnan(cav["fuel_economy_km_per_l"]) and np.isnan(cav["travel_time_mean_s"])


def test_speed_profile_averages_vehicles_not_samples():
    # An HDV at 20 m/s, and a CAV at 10 m/s that waits 100 s standing at 55 m: sampled every
    # second, the CAV has 100 extra samples in one bin, yet counts once there.
    rows = []
    for t in range(6):
        rows.append(("h", float(t), 20.0 * t, 20.0))
    position = 0.0
    t = 0.0
    while position < 100.0:
        rows.append(("c", t, position, 10.0))
        if position == 50.0:
            for _ in range(100):
                t += 1.0
                rows.append(("c", t, 55.0, 0.0))
            position = 55.0
        t += 1.0
        position += 5.0
    rows.append(("c", t, 100.0, 10.0))
    trajectories = pd.DataFrame(rows, columns=["vehicle_id", "time_s", "position_m", "speed_mps"])
    vehicles = pd.DataFrame(
        {
            "vehicle_id": ["h", "c"],
            "route": ["main", "main"],
            "kind": ["hdv", "cav"],
            "scheduled_s": [0.0, 0.0],
            "status": ["arrived", "arrived"],
        }
    )
    p = speed_profile(trajectories, vehicles, bin_m=10.0)
    hdv = p[p["kind"] == "hdv"].set_index("position_m")["speed_mps"]
    assert hdv.loc[5.0:95.0].to_numpy() == pytest.approx(np.full(10, 20.0))
    everyone = p[p["kind"] == "all"].set_index("position_m")
    assert everyone.loc[15.0, "speed_mps"] == pytest.approx(15.0)
    assert everyone.loc[15.0, "vehicles"] == 2
    # At 55 m the CAV's own samples interpolate to a standstill; averaged with the HDV once.
    assert everyone.loc[55.0, "speed_mps"] == pytest.approx(10.0, abs=1e-9)
    assert everyone.loc[55.0, "vehicles"] == 2


def test_changes_are_paired_by_seed():
    per_run = pd.DataFrame(
        {
            "volume": ["high"] * 4,
            "penetration": [0.0, 0.0, 50.0, 50.0],
            "seed": [1, 2, 1, 2],
            "kind": ["all"] * 4,
            "fuel_economy_km_per_l": [10.0, 8.0, 12.0, 8.8],
            "travel_time_mean_s": [100.0, 50.0, 90.0, 60.0],
            "average_speed_mps": [20.0, 25.0, 22.0, 25.0],
        }
    )
    c = changes_against_baseline(per_run).set_index(["penetration", "seed"])
    assert c.loc[(50.0, 1), "fuel_economy_change_pct"] == pytest.approx(20.0)
    assert c.loc[(50.0, 2), "fuel_economy_change_pct"] == pytest.approx(10.0)
    assert c.loc[(50.0, 1), "travel_time_change_pct"] == pytest.approx(-10.0)
    assert c.loc[(50.0, 2), "travel_time_change_pct"] == pytest.approx(20.0)
    assert c.loc[(50.0, 1), "average_speed_change_pct"] == pytest.approx(10.0)
    assert c.loc[(0.0, 2), "fuel_economy_change_pct"] == pytest.approx(0.0)
    s = summarise(changes_against_baseline(per_run), "fuel_economy_change_pct")
    row = s[s["penetration"] == 50.0].iloc[0]
    assert row["mean"] == pytest.approx(15.0) and row["seeds"] == 2


def test_runs_without_a_baseline_have_no_change():
    per_run = pd.DataFrame(
        {
            "volume": ["low"],
            "penetration": [50.0],
            "seed": [3],
            "kind": ["all"],
            "fuel_economy_km_per_l": [12.0],
            "travel_time_mean_s": [40.0],
            "average_speed_mps": [20.0],
        }
    )
    assert changes_against_baseline(per_run)["fuel_economy_change_pct"].isna().all()


def test_t_interval_against_hand_values():
    mean, sd, low, high, n = t_interval([1.0, 2.0, 3.0, np.nan])
    half = 4.302652729911275 / np.sqrt(3)  # t(0.975, 2) * sd / sqrt(n), sd = 1
    assert (mean, sd, n) == (pytest.approx(2.0), pytest.approx(1.0), 3)
    assert (low, high) == (pytest.approx(2.0 - half), pytest.approx(2.0 + half))
    mean, sd, low, high, n = t_interval([4.0])
    assert mean == 4.0 and n == 1 and np.isnan(sd) and np.isnan(low)


def test_stop_and_go_counts_halts_speed_spread_and_the_traction_share():
    from cavcoord.metrics import stop_and_go

    vehicles = pd.DataFrame(
        {
            "vehicle_id": ["a", "b", "c"],
            "route": ["main", "main", "main"],
            "kind": ["hdv"] * 3,
            "scheduled_s": [10.0, 20.0, 0.0],  # c is in the warm-up
            "status": ["arrived"] * 3,
            "fuel_ml": [100.0, 50.0, 10.0],
            "fuel_traction_ml": [30.0, 10.0, 10.0],
        }
    )
    # a halts twice (at 2 s, and again at 4-5 s); b never; c would halt but is left out
    speeds = {"a": [5, 1, 0.05, 2, 0.0, 0.0, 3], "b": [8, 8, 8, 8], "c": [0, 0, 0]}
    trajectories = pd.DataFrame(
        [
            {"vehicle_id": v, "time_s": float(t), "speed_mps": float(x)}
            for v, xs in speeds.items()
            for t, x in enumerate(xs)
        ]
    ).sample(frac=1.0, random_state=1)  # the order of the rows must not matter
    measures = stop_and_go(vehicles, trajectories, warmup_s=5.0)
    assert measures["stops_per_vehicle"] == 1.0  # two halts over two vehicles
    expected_sd = (np.std(speeds["a"], ddof=1) + 0.0) / 2
    assert measures["speed_sd_mps"] == pytest.approx(expected_sd)
    assert measures["traction_share"] == pytest.approx(40 / 150)


def test_queues_count_the_vehicles_due_but_not_yet_inserted_exactly():
    nan = float("nan")
    vehicles = pd.DataFrame(
        {
            "route": ["a", "a", "a", "a", "b"],
            "scheduled_s": [0.0, 1.0, 2.0, 3.0, 4.0],
            "depart_s": [0.0, 5.0, 5.5, nan, 4.0],  # a vehicle inserted at once never waited
            "unserved": [False, False, False, True, False],
        }
    )
    vehicles["insertion_delay_s"] = vehicles["depart_s"] - vehicles["scheduled_s"]
    standing = pa.table(
        {
            "route": pa.array(["a", "a", "a", "b", "a"]).dictionary_encode(),
            "time_s": [1.0, 1.0, 2.0, 2.0, 2.0],
            "speed_mps": [0.0, 0.05, 0.0, 3.0, 1.0],  # 'b' and the last 'a' are moving
        }
    )
    found = queues(vehicles, standing)
    # due at 1, 2, 3 and not inserted before 5: three wait from t = 3 on
    assert found["a"] == {
        "waiting_max": 3,
        "waiting_max_at_s": 3.0,
        "waiting_at_end": 1,
        "insertion_delay_max_s": 4.0,  # due at 1, inserted at 5
        "halted_max": 2,
    }
    assert found["b"]["waiting_max"] == 0 and found["b"]["waiting_at_end"] == 0
    assert found["b"]["halted_max"] == 0
    assert "halted_max" not in queues(vehicles)["a"]  # without trajectories
