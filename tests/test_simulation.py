"""Real SUMO runs: physics, agreement with SUMO's tripinfo, determinism, congestion, outputs."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import sumolib
from helpers import deterministic_drivers, lone_vehicle

from cavcoord.api import RUN_TABLES
from cavcoord.network import ROUTE_MAIN, build_network, load_corridor, sumo_binary
from cavcoord.scenario import scenario_from_dict
from cavcoord.simulation import (
    RunConfig,
    RunError,
    check_output_dir,
    run_to_directory,
    simulate,
)

pytestmark = pytest.mark.sumo


def envelope_travel_time(spans, start_m, v0, accel, decel, dx=0.05):
    """Minimum time over the route given piecewise limits and accel/decel limits [s]."""
    end = spans[-1].end_m
    x = np.arange(start_m, end + dx, dx)
    starts = np.array([s.start_m for s in spans])
    limits = np.array([s.speed_limit_mps for s in spans])
    # SUMO lanes shorter than a metre (the straight-through junctions) take the
    # neighbouring edges' limits into account; drop them from the envelope.
    short = np.array([s.length_m < 1.0 for s in spans])
    limit = limits[np.clip(np.searchsorted(starts, x, side="right") - 1, 0, len(spans) - 1)]
    for k in np.flatnonzero(short):
        inside = (x >= spans[k].start_m) & (x < spans[k].end_m)
        limit[inside] = min(limits[k - 1], limits[k + 1])
    v = limit.copy()
    v[0] = min(v0, limit[0])
    for i in range(1, len(x)):  # forward: accelerate at most at `accel`
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * accel * dx))
    for i in range(len(x) - 2, -1, -1):  # backward: brake at most at `decel`
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * decel * dx))
    return float(np.sum(dx / (0.5 * (v[1:] + v[:-1])))), v


def test_lone_vehicle_takes_the_time_limits_imply(scenario, tmp_path):
    scenario = deterministic_drivers(scenario)
    corridor = load_corridor(scenario, build_network(scenario))
    result = simulate(RunConfig(scenario, "high", 0, 1, 200), tmp_path, demand=lone_vehicle())
    row = result.vehicles.iloc[0]
    assert row["status"] == "arrived"
    trajectory = result.trajectories.to_pandas()
    start = trajectory["position_m"].iloc[0]
    v0 = trajectory["speed_mps"].iloc[0]
    v = scenario.vehicles
    expected, _ = envelope_travel_time(corridor.spans, start, v0, v.u_max_mps2, -v.u_min_mps2)
    assert row["travel_time_s"] == pytest.approx(expected, rel=0.01, abs=0.3)
    # the limits themselves: never above the local speed limit, never beyond u_max / u_min
    limits = np.array([corridor.span_at(p).speed_limit_mps for p in trajectory["position_m"]])
    assert (trajectory["speed_mps"] <= limits + 0.05).all()
    assert trajectory["accel_mps2"].max() <= v.u_max_mps2 + 1e-6
    assert trajectory["accel_mps2"].min() >= v.u_min_mps2 - 1e-6
    # at the SRZ the reduced limit is reached exactly
    srz = trajectory[(trajectory.position_m > 701) & (trajectory.position_m < 819)]
    assert srz["speed_mps"].max() == pytest.approx(scenario.zone("speed_reduction").speed_limit_mps)


def test_lone_vehicle_free_flow_on_the_exit_matches_length_over_speed(scenario, tmp_path):
    scenario = deterministic_drivers(scenario)
    corridor = load_corridor(scenario, build_network(scenario))
    result = simulate(RunConfig(scenario, "low", 0, 1, 200), tmp_path, demand=lone_vehicle())
    t = result.trajectories.to_pandas()
    exit_span = [s for s in corridor.spans if s.edge_id == "exit"][0]
    on_exit = t[(t.position_m >= exit_span.start_m) & (t.position_m <= exit_span.end_m)]
    assert on_exit["speed_mps"].min() == pytest.approx(25.0, abs=0.01)
    measured = result.vehicles.iloc[0]["arrival_s"] - on_exit["time_s"].iloc[0]
    remaining = exit_span.end_m - on_exit["position_m"].iloc[0]
    assert measured == pytest.approx(remaining / 25.0, abs=0.11)


def _tripinfo(path):
    rows = {
        t.id: (float(t.depart), float(t.arrival), float(t.duration), float(t.routeLength))
        for t in sumolib.xml.parse(str(path), "tripinfo")
    }
    return pd.DataFrame(rows, index=["depart", "arrival", "duration", "length"]).T


def test_travel_times_agree_with_sumo_tripinfo(high_run):
    out, result = high_run
    trips = _tripinfo(out / "sumo" / "tripinfo.xml")
    ours = result.vehicles.set_index("vehicle_id")
    arrived = ours[ours["status"] == "arrived"]
    assert len(arrived) == len(trips) > 1000
    joined = arrived.join(trips, how="inner")
    assert len(joined) == len(trips)
    np.testing.assert_allclose(joined["depart_s"], joined["depart"], atol=1e-6)
    np.testing.assert_allclose(joined["arrival_s"], joined["arrival"], atol=1e-6)
    np.testing.assert_allclose(joined["travel_time_s"], joined["duration"], atol=1e-6)
    np.testing.assert_allclose(joined["distance_m"], joined["length"], atol=0.01)


def replay(run_dir, *options: str) -> None:
    """Run bare `sumo -c` on a run directory's replay configuration."""
    config = str(run_dir / "sumo" / "replay.sumocfg")
    subprocess.run([sumo_binary(), "-c", config, *options], check=True, capture_output=True)


def test_trajectory_positions_agree_with_sumo_lane_positions(scenario, plain_w99_run, tmp_path):
    """Our corridor positions against SUMO's own FCD (lane, position) of the replayed run."""
    out, result = plain_w99_run
    fcd = tmp_path / "fcd.xml"
    replay(
        out,
        "--end",
        "200",
        "--fcd-output",
        str(fcd),
        "--fcd-output.attributes",
        "lane,pos,speed,acceleration",
    )
    corridor = load_corridor(scenario, build_network(scenario))
    rows = []
    for step in sumolib.xml.parse(str(fcd), "timestep"):
        for veh in step.vehicle or []:
            if veh.id.startswith("main."):
                rows.append(
                    (
                        veh.id,
                        round(float(step.time), 1),
                        veh.lane,
                        float(veh.pos),
                        float(veh.speed),
                        float(veh.acceleration),
                    )
                )
    fcd_table = pd.DataFrame(
        rows, columns=["vehicle_id", "time_s", "lane", "pos", "speed", "acceleration"]
    )
    assert len(fcd_table) > 500
    fcd_table["corridor_m"] = [
        corridor.position(lane, pos)
        for lane, pos in zip(fcd_table.lane, fcd_table.pos, strict=True)
    ]
    ours = result.trajectories.to_pandas()
    ours["vehicle_id"] = ours["vehicle_id"].astype(str)
    ours["time_s"] = ours["time_s"].round(1)
    joined = fcd_table.merge(ours, on=["vehicle_id", "time_s"])
    assert len(joined) == len(fcd_table)
    np.testing.assert_allclose(joined["position_m"], joined["corridor_m"], atol=0.01)
    np.testing.assert_allclose(joined["speed_mps"], joined["speed"], atol=0.01)
    # accelerations are derived from the speeds in the loop: they must be SUMO's
    np.testing.assert_allclose(joined["accel_mps2"], joined["acceleration"], atol=0.01)


def test_same_configuration_and_seed_give_identical_tables(scenario, tmp_path):
    config = RunConfig(scenario, "high", 50, seed=3, duration_s=300)
    a = simulate(config, tmp_path / "a")
    b = simulate(config, tmp_path / "b")
    pd.testing.assert_frame_equal(a.vehicles, b.vehicles)
    assert a.trajectories.equals(b.trajectories)
    other = simulate(RunConfig(scenario, "high", 50, seed=4, duration_s=300), tmp_path / "c")
    assert not other.vehicles["scheduled_s"].equals(a.vehicles["scheduled_s"])


def _approach(result, lo=850.0, hi=1000.0):
    t = result.trajectories.to_pandas()
    t = t[(t.route == ROUTE_MAIN) & (t.position_m >= lo) & (t.position_m < hi)]
    return t["speed_mps"].mean(), (t["speed_mps"] < 0.5).mean()


def test_congestion_is_real_at_high_volume_and_much_less_at_low(high_run, low_run, scenario):
    high_speed, high_stopped = _approach(high_run[1])
    low_speed, low_stopped = _approach(low_run[1])
    limit = scenario.zone("roundabout").speed_limit_mps
    assert high_speed < 0.5 * limit
    assert high_stopped > 0.05
    assert low_speed > 1.6 * high_speed
    assert low_stopped < 0.3 * high_stopped
    # under capacity over the hour: at most a few percent unserved
    for _, result in (high_run, low_run):
        assert result.vehicles["unserved"].mean() < 0.03
        assert result.meta["collisions"] == 0


def test_unserved_vehicles_are_counted_not_dropped(scenario, tmp_path):
    data = scenario.sections().model_dump(mode="json")  # (the volumes' three-section form)
    data["demand"]["volumes"]["jam"] = {"main_vph": 6000, "adjacent_vph": 0}
    jammed = scenario_from_dict(data, "test")
    result = simulate(RunConfig(jammed, "jam", 0, 1, 300), tmp_path)
    v = result.vehicles
    assert v["unserved"].sum() > 50
    assert len(v) == len(v["vehicle_id"].unique())
    assert v.loc[v["unserved"], "depart_s"].isna().all()
    assert (v.loc[v["unserved"], "status"] == "unserved").all()
    assert result.meta["vehicles_unserved"] == v["unserved"].sum()
    assert result.meta["vehicles_scheduled"] == len(v)


def test_run_directory_follows_the_output_contract(high_run, scenario):
    out, result = high_run
    vehicles = pq.read_table(out / "vehicles.parquet")
    for column in (
        "vehicle_id",
        "kind",
        "route",
        "depart_s",
        "arrival_s",
        "unserved",
        "travel_time_s",
        "distance_m",
    ):
        assert column in vehicles.column_names
    trajectories = pq.read_table(out / "trajectories.parquet")
    assert trajectories.column_names == [
        "vehicle_id",
        "kind",
        "route",
        "time_s",
        "position_m",
        "speed_mps",
        "accel_mps2",
        "edge",
    ]
    times = np.unique(trajectories.column("time_s").to_numpy())
    assert np.allclose(np.diff(times[:100]), scenario.simulation.step_s)
    assert set(pq.read_table(out / "events.parquet").column_names) >= {
        "vehicle_id",
        "zone",
        "t0_s",
        "planned_tm_s",
        "realised_tm_s",
        "switched",
    }
    assert set(pq.read_table(out / "collisions.parquet").column_names) >= {
        "time_s",
        "collider",
        "victim",
        "collider_kind",
        "victim_kind",
        "type",
        "lane",
        "position_m",
    }
    meta = json.loads((out / "run.json").read_text())
    assert meta["scenario_hash"] == scenario.content_hash()
    assert scenario_from_dict(meta["scenario"], "run.json") == scenario
    assert meta["seed"] == 1 and meta["sumo_version"].startswith("1.")
    assert meta["simulated_s"] == pytest.approx(3600.0)
    assert meta["wall_s"] > 0
    # the cost figures of the benchmarks: SUMO's own share of the wall time, and the traffic
    # it simulated, which equals the vehicles' time in the network step by step
    assert 0 < meta["sumo_step_wall_s"] < meta["wall_s"]
    # the stages up to SUMO's shutdown partition wall_s; the tables and their writing follow
    stages = meta["stage_wall_s"]
    assert stages["sumo_step"] == meta["sumo_step_wall_s"]
    assert stages["control"] == meta["control_wall_s"]
    assert min(stages.values()) >= 0 and stages["tables"] > 0 and stages["write"] > 0
    inside = ("prepare", "start", "sumo_step", "read", "measures", "control", "loop_other")
    assert sum(stages[k] for k in (*inside, "close")) == pytest.approx(meta["wall_s"], abs=1e-6)
    v = result.vehicles
    served = v[~v["unserved"]]
    end = np.where(served["status"] == "arrived", served["arrival_s"], meta["simulated_s"])
    in_network = np.round((end - served["depart_s"]) / scenario.simulation.step_s)
    assert meta["vehicle_steps"] == int(in_network.sum()) > 0
    for name in ("replay.sumocfg", "corridor.net.xml", "replay.rou.xml"):
        assert (out / "sumo" / name).is_file()
    # the coverage is over CAV passages: none in this all-human baseline
    assert meta["coordination_policy"] == "full"
    assert meta["coverage"]["passages"] == 0 and meta["coverage"]["zones"] == {}
    assert meta["coverage"]["coordinated_share"] is None


def _documented_columns(name: str, first_only: bool = False) -> set[str]:
    """The names in backticks of one file's row of the output contract (docs/outputs.md),
    after the file's own name; ``first_only``: those of the first such group."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "docs" / "outputs.md").read_text()
    start = text.index(f"| `{name}` |")
    end = text.find("\n| `", start + 1)
    row = text[start : end if end > 0 else None]
    names = set()
    groups = re.findall(r"`([^`]*)`", row)[1:]
    for group in groups[:1] if first_only else groups:
        for item in group.split(","):
            word = re.match(r"\s*([a-z][a-z0-9_]*)", item)
            if word:
                names.add(word.group(1))
    return names


@pytest.mark.parametrize("name", RUN_TABLES)  # every table a run writes (`cavcoord.api`)
def test_every_column_of_every_table_is_in_the_output_contract(high_run, name):
    """docs/outputs.md names every column each table has (a new column must be documented),
    and for the tables listed in one group, exactly those."""
    out, _ = high_run
    columns = set(pq.read_table(out / f"{name}.parquet").column_names)
    documented = _documented_columns(f"{name}.parquet")
    assert columns - documented == set()
    if name in ("vehicles", "trajectories", "collisions"):
        assert _documented_columns(f"{name}.parquet", first_only=True) == columns


def test_every_key_of_run_json_is_in_the_output_contract(high_run):
    out, _ = high_run
    meta = json.loads((out / "run.json").read_text())
    documented = _documented_columns("run.json")
    assert set(meta) - documented == set()
    for nested in ("coverage", "queues", "safety"):
        assert nested in documented
    queue = next(iter(meta["queues"].values()))
    assert set(queue) - documented == set()
    assert set(meta["safety"]["hdv"]["merge"]) - documented == set()


def test_replay_configuration_reproduces_the_baseline_traffic(plain_w99_run, tmp_path):
    """Bare SUMO on the replay files gives the same trips, when no creep guard acts."""
    out, result = plain_w99_run
    tripinfo = tmp_path / "replay-tripinfo.xml"
    replay(out, "--tripinfo-output", str(tripinfo))
    replayed = _tripinfo(tripinfo)
    ours = result.vehicles.set_index("vehicle_id")
    ours = ours[ours["status"] == "arrived"]
    # at 0 % penetration the replay is the same traffic: the same trips to the step
    assert len(replayed) == len(ours)
    np.testing.assert_allclose(replayed.loc[ours.index, "duration"], ours["travel_time_s"])


def test_record_interval_thins_trajectories(low_run, scenario):
    _, result = low_run
    times = np.unique(result.trajectories.column("time_s").to_numpy())
    assert np.allclose(np.diff(times), 1.0)


def test_output_dir_holding_another_run_is_refused(scenario, high_run, tmp_path):
    out, _ = high_run
    other = RunConfig(scenario, "low", 0, 1, 3600)
    with pytest.raises(RunError, match="already holds a different run"):
        check_output_dir(out, other)
    same = RunConfig(scenario, "high", 0, 1, 3600)
    check_output_dir(out, same)  # the same run may be rewritten
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "notes.txt").write_text("mine")
    with pytest.raises(RunError, match="holds no cavcoord run"):
        check_output_dir(stray, same)


def cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "cavcoord.cli", *args], capture_output=True, text=True
    )


def test_cli_run_end_to_end_and_bad_input(tmp_path):
    out = tmp_path / "run"
    result = cli(
        "run",
        "--volume",
        "low",
        "--penetration",
        "20",
        "--duration",
        "120",
        "--record-interval",
        "0.5",
        "--seed",
        "2",
        "--out",
        str(out),
        "--quiet",
    )
    assert result.returncode == 0, result.stderr
    assert "route main" in result.stdout and "collisions: 0" in result.stdout
    assert "90th percentile" in result.stdout and "km/L" in result.stdout
    vehicles = pd.read_parquet(out / "vehicles.parquet")
    assert set(vehicles["kind"]) <= {"hdv", "cav"} and (vehicles["kind"] == "cav").any()
    before = sorted(p.name for p in tmp_path.iterdir())
    for args, fragment in (
        (["--penetration", "120"], "penetration 120 is out of range"),
        (["--volume", "rush"], "unknown volume 'rush'"),
        (["--scenario", str(tmp_path / "missing.toml")], "does not exist"),
        (["--volume", "high"], "already holds a different run"),
        (["--record-interval", "0.25"], "whole multiple of the simulation step 0.1 s"),
        (["--record-interval", "0.05"], "whole multiple of the simulation step 0.1 s"),
        (["--policy", "greedy"], "unknown coordination policy 'greedy'"),
    ):
        bad = cli("run", "--duration", "120", "--out", str(out), "--quiet", *args)
        assert bad.returncode == 2, bad.stderr
        assert fragment in bad.stderr
        assert "Traceback" not in bad.stderr
    # nothing half-written left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_creep_guard_removes_w99_standstill_contacts(scenario, plain_w99_run, tmp_path):
    """SUMO's W99 lets a driver within CC0 of a stopped leader creep into it at constant speed.

    The HDV baseline of seed 2 at the high volume has such contacts without the guard and none
    with it (the default)."""
    _, without = plain_w99_run
    with_guard = simulate(RunConfig(scenario, "high", 0.0, 2, 3600.0, 1.0), tmp_path / "a")
    assert len(without.collisions) > 0
    assert len(with_guard.collisions) == 0

    # The guard acts only at standstill: the hour's mean travel time moves by under 5 %.
    def mean_time(result):
        v = result.vehicles
        return v.loc[(v.route == "main") & (v.status == "arrived"), "travel_time_s"].mean()

    assert mean_time(with_guard) == pytest.approx(mean_time(without), rel=0.05)


def test_collision_rows_name_the_kinds_of_the_demand_not_sumo_types():
    """A CAV whose decel the loop changed has SUMO type "cav@<id>"; it is still a CAV."""
    from types import SimpleNamespace

    from cavcoord.simulation import collision_row

    sumo_record = SimpleNamespace(
        collider="main.7",
        victim="main.6",
        colliderType="cav@main.7",
        victimType="hdv",
        type="collision",
        lane="main_mid_0",
        pos=55.0,
    )
    row = collision_row(sumo_record, 12.5, {"main.7": "cav", "main.6": "hdv"})
    assert row["collider_kind"] == "cav" and row["victim_kind"] == "hdv"
    assert (row["time_s"], row["lane"], row["position_m"]) == (12.5, "main_mid_0", 55.0)


@pytest.mark.sumo
def test_an_emission_class_sumo_does_not_know_is_one_sentence_and_exit_2(tmp_path):
    # the scenario accepts any class of a SUMO emission model; SUMO itself knows which exist
    scenario = tmp_path / "odd.toml"
    scenario.write_text('name = "odd"\n[fuel]\nsumo_emission_class = "HBEFA4/NotAClass"\n')
    out = tmp_path / "run"
    result = cli("run", "--scenario", str(scenario), "--duration", "30", "--out", str(out))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0, result.stderr
    assert "HBEFA4/NotAClass" in result.stderr and "SUMO could not start" in result.stderr
    assert not out.exists()


@pytest.mark.sumo
def test_a_setting_reaches_the_simulation_and_one_that_changes_nothing_changes_nothing(tmp_path):
    def run(name, *settings):
        out = tmp_path / name
        args = ["run", "--volume", "high", "--duration", "300", "--quiet", "--out", str(out)]
        for setting in settings:
            args += ["--set", setting]
        result = cli(*args)
        assert result.returncode == 0, result.stderr
        return pd.read_parquet(out / "vehicles.parquet"), json.loads((out / "run.json").read_text())

    base, _ = run("base")
    same, _ = run("same", "vehicles.w99.cc1_s=0.9")  # W99's default
    slow, meta = run("slow", "vehicles.w99.cc1_s=1.8")
    assert meta["scenario"]["vehicles"]["w99"]["cc1_s"] == 1.8
    pd.testing.assert_frame_equal(base, same)
    arrived = base["status"] == "arrived"
    assert not base.loc[arrived, "travel_time_s"].equals(slow.loc[arrived, "travel_time_s"])


@pytest.mark.parametrize("penetration", [0.0, 100.0])
def test_twice_the_high_volume_runs_to_the_end_and_reports_its_queues(
    scenario, tmp_path, penetration
):
    """Overload (issue 14, item 3): twice the high volume on every road. The run ends, no
    vehicle collides, and the queues are reported per road; at 0 % (creep guard off: the very
    run the replay repeats) the vehicles still waiting for insertion at the end are the ones
    SUMO's own statistics count as waiting."""
    data = scenario.sections().model_dump(mode="json")  # (the volumes' three-section form)
    high = data["demand"]["volumes"]["high"]
    data["demand"]["volumes"]["double"] = {k: 2 * v for k, v in high.items()}
    data["vehicles"]["hdv_creep_guard"] = False
    overloaded = scenario_from_dict(data, "test")
    duration = 900.0
    config = RunConfig(overloaded, "double", penetration, 1, duration, record_interval_s=1.0)
    result = run_to_directory(config, tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert meta["simulated_s"] == pytest.approx(duration)
    assert meta["collisions"] == 0
    v = result.vehicles
    queues = meta["queues"]
    assert set(queues) == set(v["route"])
    for road, group in v.groupby("route"):
        queue = queues[road]
        assert queue["waiting_at_end"] == group["unserved"].sum()
        assert queue["waiting_max"] >= queue["waiting_at_end"]
        delays = group["insertion_delay_s"].dropna()
        assert queue["insertion_delay_max_s"] == pytest.approx(delays.max())
    # the test route's start is blocked: hundreds wait, and a long queue stands on the road
    assert queues[ROUTE_MAIN]["waiting_at_end"] > 20
    assert queues[ROUTE_MAIN]["halted_max"] > 20
    if penetration == 0.0:
        stats = tmp_path / "stats.xml"
        replay = tmp_path / "run" / "sumo" / "replay.sumocfg"
        subprocess.run(
            [sumo_binary(), "-c", str(replay), "--statistic-output", str(stats)],
            check=True,
            capture_output=True,
        )
        counts = next(sumolib.xml.parse(str(stats), "vehicles"))
        assert int(counts.waiting) == sum(q["waiting_at_end"] for q in queues.values())


def test_ctrl_c_during_a_run_writes_nothing_and_exits_130(tmp_path):
    """SIGINT while `cavcoord run` simulates: exit code 130, one sentence, and neither the
    run directory nor its hidden staging folder is left behind."""
    import signal
    import time

    out = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "cavcoord.cli", "run", "--out", str(out), "--quiet"]
        + ["--penetration", "100", "--duration", "3600"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 120.0
    while not list(tmp_path.glob(".run.partial-*/sumo/run.rou.xml")):  # SUMO's inputs written
        assert process.poll() is None and time.monotonic() < deadline, "the run never started"
        time.sleep(0.1)
    time.sleep(1.0)  # inside the simulation loop
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130
    assert err.strip().splitlines() == ["interrupted: nothing was written."]
    assert list(tmp_path.iterdir()) == []


def test_a_sumo_output_cut_short_on_a_full_disk_says_so(tmp_path, monkeypatch):
    """SUMO does not report a full disk: its tripinfo is cut short. On a nearly full disk that
    is the system's 'No space left on device'; otherwise one sentence about the file."""
    import errno
    import shutil
    from collections import namedtuple

    from cavcoord.simulation import RunError, sumo_fuel_ml

    cut = tmp_path / "tripinfo.xml"
    cut.write_text('<tripinfos>\n  <tripinfo id="main.0" duration="4')
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(1 << 20, 1 << 20, 512))
    with pytest.raises(OSError) as full:
        sumo_fuel_ml(cut)
    assert full.value.errno == errno.ENOSPC and "No space left on device" in str(full.value)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(1 << 40, 0, 1 << 40))
    with pytest.raises(RunError, match="is not well-formed XML"):
        sumo_fuel_ml(cut)


def test_trajectory_table_matches_strings_per_row_in_any_chunking(high_run, scenario, corridor):
    """The trajectory table is built from integer codes over the recorder's chunks; it must
    equal the table of one string per row, dictionary-encoded (each dictionary in the order
    of first appearance), whatever the chunk size, and the file the run wrote."""
    import pyarrow as pa

    from cavcoord.demand import generate_demand
    from cavcoord.recorder import TrajectoryBuffer
    from cavcoord.simulation import _trajectory_table

    out, _ = high_run
    written = pq.read_table(out / "trajectories.parquet")
    demand = generate_demand(scenario, "high", 0.0, 1, 3600.0)
    vehicle = written.column("vehicle_id").combine_chunks().indices.to_numpy()
    assert len(vehicle) > 2 * 100_003  # several chunks below
    columns = {
        name: written.column(name).to_numpy()
        for name in ("time_s", "position_m", "speed_mps", "accel_mps2")
    }
    routes = demand["route"].to_numpy()[vehicle]
    edges = np.empty(len(vehicle), dtype=object)
    for route in np.unique(routes):
        rows = routes == route
        edges[rows] = corridor.edges_at(route, columns["position_m"][rows])

    def encoded(values) -> pa.DictionaryArray:
        return pa.array(values, type=pa.string()).dictionary_encode()

    reference = pa.table(
        {
            "vehicle_id": pa.DictionaryArray.from_arrays(
                pa.array(vehicle, pa.int32()), pa.array(demand["vehicle_id"], pa.string())
            ),
            "kind": encoded(demand["kind"].to_numpy()[vehicle]),
            "route": encoded(routes),
            **columns,
            "edge": encoded(edges),
        }
    )
    for chunk_rows in (100_003, 1 << 18):
        buffer = TrajectoryBuffer(chunk_rows=chunk_rows)
        step = 977  # appended in uneven pieces, as steps are
        for start in range(0, len(vehicle), step):
            rows = slice(start, start + step)
            buffer.append(
                vehicle[rows].astype(np.int32),
                0.0,
                columns["position_m"][rows],
                columns["speed_mps"][rows],
                columns["accel_mps2"][rows],
            )
        table = _trajectory_table(buffer, demand, corridor)
        table = table.set_column(3, "time_s", pa.array(columns["time_s"]))  # (appended as 0)
        assert table.schema == reference.schema
        assert table.equals(reference)
        for name in ("kind", "route", "edge"):
            got = table.column(name).combine_chunks().dictionary
            assert got.equals(reference.column(name).chunk(0).dictionary)
    assert written.equals(reference)
