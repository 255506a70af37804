"""Imperfect communication (issue 14, item 2): the channel's delay, noise and loss against
their declared bounds, and the margins that keep CAVs safe under them (a mutation check)."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from cavcoord.control.communication import Channel
from cavcoord.scenario import Communication, with_settings
from cavcoord.simulation import RunConfig, run_to_directory

STEP = 0.1


def _drive(spec: Communication, steps: int = 2000, seed: int = 3):
    """Three HDVs and a CAV at known states through a channel: per step, the true and the
    heard positions and speeds, and each step's true states kept to look ages up."""
    is_hdv = np.array([True, True, True, False])
    channel = Channel(spec, is_hdv, STEP, seed)
    index = np.arange(4)
    rng = np.random.default_rng(0)
    speeds = np.array([10.0, 20.0, 30.0, 15.0])
    positions = np.zeros(4)
    truth, heard = [], []
    for step in range(steps):
        speeds = np.clip(speeds + rng.normal(0.0, 0.1, 4), 0.0, 40.0)
        positions = positions + speeds * STEP
        p, v = channel.view(step * STEP, index, positions, speeds)
        truth.append((positions.copy(), speeds.copy()))
        heard.append((p, v))
    return channel, truth, heard


def _age(truth, heard, step: int, k: int) -> int | None:
    """How many steps old the heard position of vehicle k at ``step`` is (None: no exact
    match, or nothing heard yet)."""
    p = heard[step][0][k]
    for age in range(step + 1):
        if truth[step - age][0][k] == p:
            return age
    return None


def test_a_fixed_delay_reports_the_state_of_that_many_steps_before():
    spec = Communication(delay_s=0.5)
    channel, truth, heard = _drive(spec)
    ages = {_age(truth, heard, s, k) for s in range(100, 2000, 7) for k in range(3)}
    assert ages == {5} and channel.staleness_s == pytest.approx(0.5)  # no losses: no more
    assert all(heard[s][0][3] == truth[s][0][3] for s in range(2000))  # the CAV's own state


def test_jitter_and_losses_stay_within_the_staleness_bound():
    spec = Communication(delay_s=0.3, delay_jitter_s=0.4, loss=0.4, max_losses_in_a_row=5)
    channel, truth, heard = _drive(spec)
    bound = round(channel.staleness_s / STEP)
    assert bound == 3 + 4 + 5
    ages = [_age(truth, heard, s, 0) for s in range(200, 2000)]
    assert None not in ages and max(ages) <= bound
    assert min(ages) == 4 and max(ages) > 7  # (delays are rounded up to whole steps)


def test_losses_never_exceed_the_declared_run():
    spec = Communication(loss=0.9, max_losses_in_a_row=4)
    channel, truth, heard = _drive(spec)
    ages = [_age(truth, heard, s, 1) for s in range(100, 2000)]
    assert max(ages) == 4  # at a 90 % loss rate the longest run is reached, never passed


def test_noise_is_gaussian_and_cut_off_at_its_bound():
    spec = Communication(position_noise_m=2.0, speed_noise_mps=0.5, noise_bound_sigmas=2.0)
    _, truth, heard = _drive(spec, steps=4000)
    error_p = np.array([heard[s][0][:3] - truth[s][0][:3] for s in range(4000)]).ravel()
    error_v = np.array([heard[s][1][:3] - truth[s][1][:3] for s in range(4000)]).ravel()
    assert np.abs(error_p).max() <= 4.0 + 1e-12
    assert np.abs(error_v).max() <= 1.0 + 1e-12
    assert abs(error_p.mean()) < 0.1 and 1.6 < error_p.std() < 2.0  # cut off at 2 sigma
    assert (np.abs(error_p) > 3.9).any()  # the cut-off is reached


def test_the_margins_cover_every_heard_state():
    """The true position is never further along than the margins say (`Margins.ahead_m`),
    nor further back than the noise bound, at the largest faults the bounds allow."""
    spec = Communication(
        delay_s=0.5, delay_jitter_s=0.5, position_noise_m=1.0, speed_noise_mps=0.5, loss=0.5
    )
    channel, truth, heard = _drive(spec, steps=3000)
    margins = channel.margins(accel_mps2=1.0, decel_mps2=1.0)  # speeds change by <= 0.4/step
    for s in range(300, 3000):
        p, v = heard[s]
        true_p, true_v = truth[s]
        for k in range(3):
            assert true_p[k] <= p[k] + margins.ahead_m(v[k]) + 1e-9
            assert true_p[k] >= p[k] - margins.position_m - 1e-9
            assert margins.slowest_mps(v[k]) - 1e-9 <= true_v[k] <= margins.fastest_mps(v[k])


def test_perfect_communication_keeps_every_scenario_hash():
    from cavcoord.scenario import Coordination, load_scenario

    scenario = load_scenario("mcity")
    assert scenario.communication.perfect
    stored = "47267409e946a1b656b8ebc674ee4a55701a3e8450b7ebe20e8cb091c56cf779"
    # the hash before the section existed, with the coordination rules that came after it
    # at the values that reproduce the behaviour before them (`Coordination.BEFORE`); at
    # their defaults the runs differ, and so does the hash
    before = [f"coordination.{k}={str(v).lower()}" for k, v in Coordination.BEFORE.items()]
    assert with_settings(scenario, before).content_hash() == stored
    assert scenario.content_hash() != stored
    for name, value in Coordination.BEFORE.items():  # each rule that changed counts
        if getattr(scenario.coordination, name) == value:
            continue  # (the slack: the same, and it acts only with the metering)
        rest = [b for b in before if not b.startswith(f"coordination.{name}=")]
        assert with_settings(scenario, rest).content_hash() != stored
    scenario = with_settings(scenario, before)
    faulty = with_settings(scenario, ["communication.delay_s=0.5"])
    assert not faulty.communication.perfect and faulty.content_hash() != stored


FAULTS = [
    "communication.delay_s=2",
    "communication.delay_jitter_s=1",
    "communication.position_noise_m=5",
    "communication.speed_noise_mps=2",
    "communication.loss=0.5",
]


def _violations(out) -> dict:
    """Collisions, and negative post-encroachment times at a merging zone that a CAV on its
    plan took part in."""
    events = pq.read_table(out / "events.parquet").to_pandas()
    coordinated = events[events.coordinated]
    on_plan = set(zip(coordinated.vehicle_id, coordinated.zone, strict=True))
    pets = pq.read_table(out / "encroachments.parquet").to_pandas()
    overlap = pets[pets.pet_s < 0]
    later = sum((v, z) in on_plan for v, z in zip(overlap.vehicle_id, overlap.zone, strict=True))
    return {"collisions": json.loads((out / "run.json").read_text())["collisions"], "later": later}


@pytest.mark.sumo
def test_margins_keep_cavs_safe_under_bounded_faults_and_without_them_they_collide(
    scenario, tmp_path
):
    """An hour at the high volume, 50 % CAVs, with 2-3 s old, noisy reports of the HDVs and
    half of the messages lost: with the margins no collision and no CAV on its plan entering
    a merging zone that a vehicle of another approach is still in; with them removed (the
    mutation check) CAVs trust stale reports and collide."""
    results = {}
    for margins in (True, False):
        faulty = with_settings(scenario, [*FAULTS, f"communication.margins={str(margins).lower()}"])
        out = tmp_path / f"margins-{margins}"
        run_to_directory(RunConfig(faulty, "high", 50.0, 1, 3600.0, record_interval_s=10.0), out)
        results[margins] = _violations(out)
    assert results[True] == {"collisions": 0, "later": 0}, results
    assert results[False]["collisions"] > 0, results


@pytest.mark.sumo
def test_the_same_faults_on_the_same_seed_give_the_same_run(scenario, tmp_path):
    faulty = with_settings(scenario, FAULTS)
    tables = []
    for name in ("a", "b"):
        out = tmp_path / name
        run_to_directory(RunConfig(faulty, "high", 50.0, 4, 600.0), out)
        tables.append(pq.read_table(out / "trajectories.parquet"))
    assert tables[0].equals(tables[1])
    perfect = tmp_path / "perfect"
    run_to_directory(RunConfig(scenario, "high", 50.0, 4, 600.0), perfect)
    assert not pq.read_table(perfect / "trajectories.parquet").equals(tables[0])  # it acts


@pytest.mark.sumo
def test_without_human_drivers_the_faults_reach_the_cavs_through_their_answers_only(
    scenario, tmp_path
):
    """At 100 % CAVs over half an hour: with the coordinator's answers exact
    (``coordinator_messages = false``) the faulty run is the perfect one (the HDVs' reports
    reach nobody, and the margins apply to HDVs only); with them delayed (2-3 s and half of
    the requests lost: CAVs plan for 4 s before they hear) the run differs and stays safe:
    no collision, and no CAV on its plan entered a merging zone a vehicle of another approach
    was still in (beyond the 2 ms of round-off the perfect runs show too)."""
    tables, runs = [], {}
    cases = (
        ("perfect", []),
        ("exact-answers", [*FAULTS, "communication.coordinator_messages=false"]),
        ("late-answers", FAULTS),
    )
    for name, settings in cases:
        out = tmp_path / name
        chosen = with_settings(scenario, settings)
        run_to_directory(RunConfig(chosen, "high", 100.0, 11, 1800.0, record_interval_s=1.0), out)
        tables.append(pq.read_table(out / "trajectories.parquet"))
        runs[name] = out
    assert tables[0].equals(tables[1])
    assert not tables[2].equals(tables[0])
    events = pq.read_table(runs["late-answers"] / "events.parquet").to_pandas()
    cav = events[(events.kind == "cav") & (events.lost_reason != "unfinished")]
    assert len(cav) > 500 and cav.coordinated.mean() > 0.6  # it still coordinates (0.80)
    late = pq.read_table(runs["late-answers"] / "encroachments.parquet").to_pandas()
    on_plan = set(zip(cav[cav.coordinated].vehicle_id, cav[cav.coordinated].zone, strict=True))
    overlap = late[[(v, z) in on_plan for v, z in zip(late.vehicle_id, late.zone, strict=True)]]
    assert (overlap.pet_s > -0.002).all(), overlap.pet_s.min()
    assert json.loads((runs["late-answers"] / "run.json").read_text())["collisions"] == 0
    # until a CAV can have heard its first plan (4 s), it holds its speed or brakes at u_min
    # (no trajectory to fly before its first zone); heard at once, plans act at once
    assert _waiting_share(runs["late-answers"], 4.0) > 0.95
    assert _waiting_share(runs["perfect"], 4.0) < 0.8


def _waiting_share(out, lead: float) -> float:
    """The share of CAVs coordinated in their first zone whose recorded accelerations over
    the lead after their entry are all 0 or u_min (-3 m/s^2)."""
    events = pq.read_table(out / "events.parquet").to_pandas()
    trajectories = pq.read_table(out / "trajectories.parquet").to_pandas()
    first = events[events.kind == "cav"].sort_values("t0_s").groupby("vehicle_id").head(1)
    first = first[first.coordinated]
    by_vehicle = dict(tuple(trajectories.groupby("vehicle_id")))
    waiting = counted = 0
    for row in first.itertuples():
        t = by_vehicle[row.vehicle_id]
        window = t[(t.time_s > row.t0_s + 0.15) & (t.time_s < row.t0_s + lead - 0.15)]
        if len(window) < 2:
            continue
        a = window.accel_mps2.to_numpy()
        counted += 1
        waiting += bool(np.all((np.abs(a) < 0.02) | (np.abs(a + 3.0) < 0.02)))
    assert counted > 300
    return waiting / counted
