"""Demand: Poisson arrivals and CAV assignment with common random numbers."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import with_vehicles
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from cavcoord.demand import (
    generate_demand,
    poisson_arrivals,
    road_rates_vph,
    vehicle_types,
    write_routes,
)
from cavcoord.scenario import with_overrides_table


def test_arrival_counts_fit_the_poisson_rate():
    rate, hours = 500.0, 200.0
    counts = []
    for seed in range(20):
        times = poisson_arrivals(rate, hours * 3600, np.random.default_rng(seed))
        counts.append(len(times))
        assert np.all(np.diff(times) >= 0)
    expected = rate * hours
    # each count is Poisson(expected): 4 standard deviations is a 1-in-15,000 event
    for count in counts:
        assert abs(count - expected) < 4 * np.sqrt(expected)
    # hourly counts of one long stream: dispersion index ~1 for a Poisson process
    times = poisson_arrivals(rate, hours * 3600, np.random.default_rng(99))
    hourly = np.bincount((times // 3600).astype(int), minlength=int(hours))
    assert 0.7 < hourly.var() / hourly.mean() < 1.3


def test_gaps_are_exponential():
    times = poisson_arrivals(800.0, 50 * 3600, np.random.default_rng(3))
    gaps = np.diff(times)
    result = stats.kstest(gaps, "expon", args=(0, 3600 / 800))
    assert result.pvalue > 0.001


def test_road_rates_split_the_adjacent_volume(scenario):
    rates = road_rates_vph(scenario, "high")
    assert rates == {"main": 500, "ramp": 400, "roundabout": 400}


def test_demand_rates_per_road(scenario):
    table = generate_demand(scenario, "medium", 0, seed=5, duration_s=100 * 3600)
    counts = table.groupby("route").size()
    for road, rate in road_rates_vph(scenario, "medium").items():
        expected = rate * 100
        assert abs(counts[road] - expected) < 4 * np.sqrt(expected)


@settings(max_examples=25, deadline=None)
@given(
    low=st.integers(0, 100),
    high=st.integers(0, 100),
    seed=st.integers(0, 10_000),
)
def test_raising_penetration_only_turns_hdvs_into_cavs(scenario, low, high, seed):
    low, high = min(low, high), max(low, high)
    a = generate_demand(scenario, "high", low, seed, 1800)
    b = generate_demand(scenario, "high", high, seed, 1800)
    assert a["vehicle_id"].tolist() == b["vehicle_id"].tolist()
    assert np.array_equal(a["scheduled_s"], b["scheduled_s"])
    cav_a = set(a.loc[a["kind"] == "cav", "vehicle_id"])
    cav_b = set(b.loc[b["kind"] == "cav", "vehicle_id"])
    assert cav_a <= cav_b


def test_penetration_share_and_extremes(scenario):
    table = generate_demand(scenario, "high", 30, seed=1, duration_s=20 * 3600)
    share = (table["kind"] == "cav").mean()
    n = len(table)
    assert abs(share - 0.3) < 4 * np.sqrt(0.3 * 0.7 / n)
    assert (generate_demand(scenario, "low", 0, 1, 3600)["kind"] == "hdv").all()
    assert (generate_demand(scenario, "low", 100, 1, 3600)["kind"] == "cav").all()


def test_longer_horizon_extends_shorter_one(scenario):
    short = generate_demand(scenario, "high", 50, seed=7, duration_s=600)
    long = generate_demand(scenario, "high", 50, seed=7, duration_s=7200)
    head = long[long["scheduled_s"] < 600].reset_index(drop=True)
    assert head.equals(short)


def test_seeds_differ_and_repeat(scenario):
    a = generate_demand(scenario, "high", 50, seed=1, duration_s=600)
    again = generate_demand(scenario, "high", 50, seed=1, duration_s=600)
    other = generate_demand(scenario, "high", 50, seed=2, duration_s=600)
    assert a.equals(again)
    assert not a["scheduled_s"].equals(other["scheduled_s"])


def test_unknown_volume_is_refused(scenario):
    with pytest.raises(KeyError):
        generate_demand(scenario, "rush", 0, 1, 60)


def test_cavs_keep_the_study_headway_phi_between_zones_unless_told_otherwise(scenario):
    """W99's desired gap CC0 + CC1 v is then the study's delta = gamma + phi v."""
    v = scenario.vehicles
    types = vehicle_types(scenario)
    assert float(types.cav["cc1"]) == v.phi_s
    assert float(types.hdv["cc1"]) == v.w99.cc1_s
    # CC0 is gamma for CAVs, also where the scenario sets them apart
    apart = vehicle_types(with_vehicles(scenario, gamma_m=2.5))
    assert float(apart.cav["minGap"]) == 2.5 and float(apart.hdv["minGap"]) == v.w99.cc0_m
    # like HDVs, |u_min|; the control layer sets the gentler SRZ approach deceleration
    assert float(types.cav["decel"]) == float(types.hdv["decel"]) == -v.u_min_mps2
    assert float(vehicle_types(with_vehicles(scenario, cav_cc1_s=0.9)).cav["cc1"]) == 0.9


@pytest.mark.parametrize("model", ["IDM", "EIDM", "Krauss"])
def test_other_hdv_models_get_their_parameters_and_cavs_drive_them_without_errors(scenario, model):
    """CAVs between zones drive the HDVs' model with headway phi, gap gamma, |u_min| and no
    human errors."""
    v = scenario.vehicles
    chosen = with_overrides_table(scenario, {"vehicles.hdv_model": model}, "test")
    types = vehicle_types(chosen)
    params = {"IDM": v.idm, "EIDM": v.eidm, "Krauss": v.krauss}[model]
    assert types.hdv["carFollowModel"] == types.cav["carFollowModel"] == model
    assert float(types.hdv["tau"]) == params.tau_s and float(types.cav["tau"]) == v.phi_s
    assert float(types.hdv["minGap"]) == params.min_gap_m == chosen.vehicles.hdv_min_gap_m
    assert float(types.cav["minGap"]) == v.gamma_m
    assert float(types.cav["decel"]) == -v.u_min_mps2
    assert "cc1" not in types.hdv and "cc1" not in types.cav
    if model == "Krauss":
        assert float(types.hdv["sigma"]) == params.sigma > 0 and types.cav["sigma"] == "0"
    if model == "EIDM":
        assert float(types.hdv["sigmagap"]) == params.sigma_gap > 0
        assert types.cav["sigmagap"] == types.cav["sigmaerror"] == types.cav["treaction"] == "0"
    slow = with_overrides_table(chosen, {f"vehicles.{model.lower()}.tau_s": 1.7}, "test")
    assert float(vehicle_types(slow).hdv["tau"]) == 1.7


def test_human_imperfection_reaches_only_the_hdvs_in_the_route_file(scenario, network, tmp_path):
    import xml.etree.ElementTree as ET

    demand = generate_demand(scenario, "low", 50.0, 1, 120)
    plain = tmp_path / "plain.rou.xml"
    write_routes(scenario, network, demand, plain)
    assert "driverstate" not in plain.read_text() and "actionStepLength" not in plain.read_text()
    imperfect = with_overrides_table(
        scenario,
        {"vehicles.imperfection": {"action_step_s": 0.5, "awareness": 0.6}},
        "test",
    )
    path = tmp_path / "imperfect.rou.xml"
    write_routes(imperfect, network, demand, path)
    types = {t.get("id"): t for t in ET.parse(path).getroot().iter("vType")}
    hdv = types["hdv"]
    params = {p.get("key"): p.get("value") for p in hdv.iter("param")}
    assert hdv.get("actionStepLength") == "0.5"
    assert params["has.driverstate.device"] == "true"
    assert params["device.driverstate.initialAwareness"] == "0.6"
    assert params["device.driverstate.minAwareness"] == "0.6"
    for name, cav in types.items():
        if name.startswith("cav"):
            assert cav.get("actionStepLength") is None and not list(cav.iter("param"))
