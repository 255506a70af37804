"""The Kamal fuel model against hand-computed values, its gate, and its integration in a run."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from helpers import deterministic_drivers, lone_vehicle
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from cavcoord.fuel import (
    FuelMeter,
    RoutePieces,
    cruise_rate,
    fuel_economy_km_per_l,
    fuel_rate,
    km_per_l_to_mpg,
    step_fuel_ml,
    step_fuel_parts_ml,
    traction_rate,
)
from cavcoord.scenario import Fuel

GATED = Fuel()
UNGATED = Fuel(gate_braking=False)


def test_rates_match_the_sanity_values_of_models_md():
    # models.md 3: at v = 15 m/s f_cruise = 0.559 mL/s and, for u = 1, f_accel = 1.766 mL/s.
    assert fuel_rate(15.0, 0.0, GATED) == pytest.approx(0.55921875, abs=1e-12)
    assert fuel_rate(15.0, 1.0, GATED) - fuel_rate(15.0, 0.0, GATED) == pytest.approx(
        0.07224 + 0.09681 * 15 + 1.075e-3 * 225, abs=1e-12
    )
    assert fuel_rate(0.0, 0.0, GATED) == pytest.approx(0.1569)


def test_constant_speed_fuel_is_rate_times_time():
    # 25 m/s for 40 s: b0 + b1 v + b2 v^2 + b3 v^3 by hand.
    rate = 0.1569 + 2.450e-2 * 25 - 7.415e-4 * 625 + 5.975e-5 * 15625
    assert rate == pytest.approx(1.23955625, abs=1e-12)
    speeds = np.full(401, 25.0)
    meter = FuelMeter(1, 0.1, GATED)
    for k in range(400):
        meter.add(np.array([0]), speeds[k : k + 1], speeds[k + 1 : k + 2])
    assert meter.flush()[0] == pytest.approx(rate * 40.0, rel=1e-12)


def test_constant_acceleration_is_integrated_exactly():
    # 10 -> 20 m/s at u = 1 m/s^2: the integral of f over t equals, with dv = u dt,
    # [B(v)] / u + [C(v)] where B and C are the antiderivatives of the two polynomials in v.
    def cruise_antiderivative(v):
        return 0.1569 * v + 2.450e-2 * v**2 / 2 - 7.415e-4 * v**3 / 3 + 5.975e-5 * v**4 / 4

    def accel_antiderivative(v):
        return 0.07224 * v + 9.681e-2 * v**2 / 2 + 1.075e-3 * v**3 / 3

    expected = (cruise_antiderivative(20) - cruise_antiderivative(10)) / 1.0 + (
        accel_antiderivative(20) - accel_antiderivative(10)
    )
    speeds = np.linspace(10.0, 20.0, 101)  # 100 steps of 0.1 s
    total = step_fuel_ml(speeds[:-1], speeds[1:], 0.1, GATED).sum()
    assert total == pytest.approx(expected, rel=1e-12)
    # A single 10 s step is exact too: Simpson's rule integrates cubics exactly.
    assert step_fuel_ml(10.0, 20.0, 10.0, GATED) == pytest.approx(expected, rel=1e-12)


def test_the_gate_drops_the_acceleration_term_only_while_braking():
    braking = fuel_rate(15.0, -3.0, GATED)
    assert braking == pytest.approx(fuel_rate(15.0, 0.0, GATED))
    ungated = fuel_rate(15.0, -3.0, UNGATED)
    assert ungated < 0  # models.md 3: without the gate hard braking gives a negative rate
    assert ungated == pytest.approx(0.55921875 - 3 * 1.766265, abs=1e-9)
    # Accelerating is the same with and without the gate.
    assert fuel_rate(15.0, 1.0, UNGATED) == pytest.approx(fuel_rate(15.0, 1.0, GATED))


def test_meter_batches_sum_like_single_steps():
    rng = np.random.default_rng(3)
    meter = FuelMeter(5, 0.1, GATED, batch_rows=7)  # forces flushes and a growth
    expected = np.zeros(5)
    for _ in range(50):
        index = rng.choice(5, size=rng.integers(1, 5), replace=False)
        v0 = rng.uniform(0, 30, len(index))
        v1 = np.clip(v0 + rng.uniform(-0.3, 0.15, len(index)), 0, None)
        meter.add(index, v0, v1)
        expected[index] += step_fuel_ml(v0, v1, 0.1, GATED)
    many = np.arange(5).repeat(3)[:12]  # more rows than a batch holds
    meter.add(many, np.ones(12), np.ones(12))
    for k in many:
        expected[k] += step_fuel_ml(1.0, 1.0, 0.1, GATED)
    np.testing.assert_allclose(meter.flush(), expected, rtol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 40.0), st.floats(-9.0, 3.0), st.floats(0.05, 5.0), st.booleans())
def test_cruise_and_traction_are_the_exact_integrals_of_their_terms(v0, u, dt, gated):
    model = GATED if gated else UNGATED
    v1 = max(v0 + u * dt, 0.0)
    u = (v1 - v0) / dt
    cruise, traction = step_fuel_parts_ml(v0, v1, dt, model)
    # against a numerical integral of each term along the linear speed
    expected_cruise = quad(lambda t: float(cruise_rate(v0 + u * t, model)), 0.0, dt)[0]
    expected_traction = quad(lambda t: float(traction_rate(v0 + u * t, u, model)), 0.0, dt)[0]
    assert cruise == pytest.approx(expected_cruise, rel=1e-9, abs=1e-12)
    assert traction == pytest.approx(expected_traction, rel=1e-9, abs=1e-12)
    assert cruise + traction == pytest.approx(float(step_fuel_ml(v0, v1, dt, model)), rel=1e-12)
    if gated and u <= 0:
        assert traction == 0.0


def test_the_meter_splits_fuel_into_pieces_that_add_up_to_each_vehicle():
    # two routes: 0 cut at 50 m steps and a zone at 120-150-160 m, 1 at 50 m steps only
    pieces = RoutePieces(
        np.array([0, 1, 0]),
        {0: np.array([0.0, 50.0, 100.0, 120.0, 150.0, 160.0, 200.0]), 1: np.array([0, 50, 100.0])},
    )
    assert pieces.count == 6
    np.testing.assert_array_equal(
        pieces.locate(np.array([0, 0, 0, 1, 1]), np.array([0.0, 49.9, 155.0, 75.0, 130.0])),
        [0, 0, 4, 1, 1],  # past the last cut: the last piece
    )
    meter = FuelMeter(3, 0.1, GATED, batch_rows=5, pieces=pieces)
    rng = np.random.default_rng(7)
    position = np.zeros(3)
    speed = np.array([20.0, 10.0, 30.0])
    for _ in range(60):
        new = np.clip(speed + rng.uniform(-0.3, 0.15, 3), 0, None)
        position += 0.5 * (speed + new) * 0.1
        meter.add(np.arange(3), speed, new, position.copy())
        speed = new
    meter.flush()
    np.testing.assert_allclose(
        meter.piece_cruise_ml.sum(axis=1) + meter.piece_traction_ml.sum(axis=1),
        meter.total_ml,
        rtol=1e-12,
    )
    # vehicle 2 drove about 170 m: its fuel lies in the pieces it passed, none beyond
    used = np.flatnonzero(meter.piece_cruise_ml[2] > 0)
    assert used[0] == 0 and used[-1] == pieces.locate(np.array([2]), position[2:] - 1.0)[0]


def test_fuel_economy_units():
    assert fuel_economy_km_per_l(10_000.0, 1_000.0) == pytest.approx(10.0)  # 10 km on 1 L
    assert np.isnan(fuel_economy_km_per_l(100.0, 0.0))
    assert km_per_l_to_mpg(10.0) == pytest.approx(23.5215, abs=1e-4)


@pytest.mark.sumo
def test_run_fuel_is_the_integral_of_every_step(scenario, tmp_path):
    """A lone vehicle: vehicles.parquet fuel equals the step integral of its trajectory."""
    from cavcoord.simulation import RunConfig, simulate

    calm = deterministic_drivers(scenario)
    config = RunConfig(calm, "low", 0.0, 1, 120.0)
    result = simulate(config, tmp_path / "sumo", demand=lone_vehicle("hdv"))
    row = result.vehicles.iloc[0]
    trace = result.trajectories.to_pandas().sort_values("time_s")
    speeds = trace["speed_mps"].to_numpy()
    # The insertion step counts at the insertion speed; then one step per sample.
    expected = (
        step_fuel_ml(speeds[0], speeds[0], 0.1, calm.fuel)
        + step_fuel_ml(speeds[:-1], speeds[1:], 0.1, calm.fuel).sum()
    )
    assert row["fuel_ml"] == pytest.approx(expected, rel=1e-9)
    assert len(speeds) == pytest.approx(row["travel_time_s"] / 0.1)
    assert row["fuel_economy_km_per_l"] == pytest.approx(row["distance_m"] / row["fuel_ml"])
    # Sanity: between the idle-free bounds of driving the distance at 5 and at 40 m/s.
    assert 5.0 < row["fuel_economy_km_per_l"] < 30.0


@pytest.mark.sumo
def test_high_volume_fuel_columns(high_run):
    _, result = high_run
    v: pd.DataFrame = result.vehicles
    served = v[~v["unserved"]]
    assert (served["fuel_ml"] > 0).all()
    assert v.loc[v["unserved"], "fuel_ml"].isna().all()
    main = served[(served["route"] == "main") & (served["status"] == "arrived")]
    economy = main["distance_m"].sum() / main["fuel_ml"].sum()
    assert 5.0 < economy < 20.0
    # cruise + traction is each vehicle's fuel, and its pieces add up to it
    np.testing.assert_allclose(
        served["fuel_cruise_ml"] + served["fuel_traction_ml"], served["fuel_ml"], rtol=1e-12
    )
    assert (served["fuel_traction_ml"] >= 0).all()
    pieces = result.fuel_segments.to_pandas()
    summed = pieces.groupby("vehicle_id")[["fuel_cruise_ml", "fuel_traction_ml"]].sum()
    per_vehicle = served.set_index("vehicle_id")
    np.testing.assert_allclose(
        summed.sum(axis=1).reindex(per_vehicle.index), per_vehicle["fuel_ml"], rtol=1e-9
    )
    # pieces lie on their routes, within one 50 m segment, and name the zone part they are in
    assert (pieces["start_m"] >= pieces["segment_m"]).all()
    assert (pieces["end_m"] <= pieces["segment_m"] + 50.0 + 1e-9).all()
    merging = pieces[(pieces["zone"] == "merge") & (pieces["part"] == "merging")]
    on_main = merging[merging["route"] == "main"]
    assert not on_main.empty and on_main["start_m"].min() >= 400.0 - 1e-9
    assert on_main["end_m"].max() <= 430.0 + 1e-9


@pytest.mark.sumo
def test_sumo_s_own_fuel_estimate_is_read_for_every_arrived_vehicle(high_run):
    """SUMO's emissions device (HBEFA4, petrol Euro 4) gives a second estimate per vehicle,
    read from its own tripinfo: positive and finite for every arrived vehicle, absent for the
    others, and of the Kamal model's order over the test route."""
    import sumolib

    folder, result = high_run
    v = result.vehicles
    arrived = v[v["status"] == "arrived"]
    assert np.isfinite(arrived["fuel_sumo_ml"]).all() and (arrived["fuel_sumo_ml"] > 0).all()
    assert v.loc[v["status"] != "arrived", "fuel_sumo_ml"].isna().all()
    trips = {t.id: t for t in sumolib.xml.parse(str(folder / "sumo" / "tripinfo.xml"), "tripinfo")}
    one = arrived.iloc[len(arrived) // 2]
    assert one["fuel_sumo_ml"] == float(trips[one["vehicle_id"]].emissions[0].fuel_abs)
    main = arrived[arrived["route"] == "main"]
    ratio = main["fuel_sumo_ml"].sum() / main["fuel_ml"].sum()
    assert 0.7 < ratio < 1.3
