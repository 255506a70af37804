"""Report tables and the F5 rule on hand-made changes (no SUMO)."""

from __future__ import annotations

from types import SimpleNamespace

import pandas as pd

from cavcoord.report import (
    _shown_absolute,
    absolute_table,
    coverage_table,
    critical_penetration,
    on_plan_encroachments,
    safety_table,
    table_t1,
)


def _results(changes: dict[tuple[str, float], list[float]], volumes=("high",)):
    """Per (volume, penetration), the per-seed fuel-economy changes [%]."""
    rows = [
        {
            "volume": volume,
            "penetration": rate,
            "seed": seed,
            "kind": "all",
            "fuel_economy_change_pct": value,
        }
        for (volume, rate), values in changes.items()
        for seed, value in enumerate(values, start=1)
    ]
    frame = pd.DataFrame(rows)
    return SimpleNamespace(
        changes=frame,
        per_run=frame,
        resolved=SimpleNamespace(study=SimpleNamespace(volumes=list(volumes))),
    )


def test_the_critical_rate_is_the_lowest_from_which_the_gain_lasts():
    results = _results({("high", 30.0): [-1.0], ("high", 60.0): [2.0], ("high", 100.0): [3.0]})
    assert critical_penetration(results, "high") == (
        60.0,
        "lowest rate from which the mean improvement stays positive",
    )


def test_a_loss_at_100_percent_means_no_lasting_gain():
    # 90 % gains, but 100 % loses: the gain does not last, so the worst rate below 100 %
    results = _results({("high", 50.0): [-1.0], ("high", 90.0): [2.0], ("high", 100.0): [-3.0]})
    rate, rule = critical_penetration(results, "high")
    assert rate == 50.0 and rule.startswith("no rate with lasting improvement")


def test_t1_gives_per_volume_mean_and_sd_and_their_mean_and_sd_across_volumes():
    changes = {
        ("high", 60.0): [1.0, 3.0],  # mean 2, sd 1.414
        ("low", 60.0): [4.0, 8.0],  # mean 6, sd 2.828
        ("high", 70.0): [5.0, 5.0],
    }
    shown, long = table_t1(_results(changes, volumes=("high", "low")))
    row = shown.set_index("penetration [%]").loc["60"]
    assert (row["high mean"], row["high sd"]) == ("2.00", "1.41")
    assert (row["low mean"], row["low sd"]) == ("6.00", "2.83")
    assert row["volumes"] == 2
    assert (row["all volumes mean"], row["all volumes sd"]) == ("4.00", "2.83")  # of 2 and 6
    only_high = shown.set_index("penetration [%]").loc["70"]
    assert only_high["low mean"] == "n/a" and only_high["volumes"] == 1
    assert only_high["all volumes sd"] == ""
    assert set(long["penetration"]) == {60.0, 70.0}


def test_absolute_table_keeps_collisions_on_the_all_rows_and_lines_up_by_key():
    # per run (volume, penetration, seed): collisions and arrivals differ, rows shuffled
    runs = {
        ("high", 0.0, 1): (2, 10),
        ("high", 0.0, 2): (1, 20),
        ("high", 50.0, 1): (0, 30),
        ("low", 0.0, 1): (5, 40),
        ("low", 50.0, 1): (3, 50),
        ("low", 50.0, 2): (4, 70),
    }
    rows = []
    for (volume, rate, seed), (collisions, arrived) in runs.items():
        for offset, kind in enumerate(("all", "hdv", "cav")):
            row = {
                "kind": kind,
                "arrived": arrived + offset,
                "running": 0.0,
                "unserved_share": 0.1,
                "switched": 0.0,
                "fuel_economy_km_per_l": 20.0,
                "travel_time_mean_s": 100.0,
                "travel_time_p90_s": 120.0,
                "average_speed_mps": 10.0,
            }
            rows.append(row | {"volume": volume, "penetration": rate, "seed": seed})
            rows[-1]["collisions"] = collisions  # the run's count, on every kind's row
    per_run = pd.DataFrame(rows).sample(frac=1.0, random_state=3)
    table = absolute_table(per_run).set_index(["volume", "penetration", "kind"])
    assert "seed" not in table.columns
    assert table.loc[("high", 0.0, "all"), "collisions"] == 3
    assert table.loc[("low", 50.0, "all"), "collisions"] == 7
    assert table.loc[("low", 0.0, "all"), "collisions"] == 5
    assert table.xs("all", level="kind")["collisions"].notna().all()
    assert table.drop(index="all", level="kind")["collisions"].isna().all()
    assert table.loc[("low", 50.0, "hdv"), "arrived"] == 61  # mean of 51 and 71
    assert table.loc[("high", 0.0, "cav"), "arrived"] == 17  # mean of 12 and 22
    shown = _shown_absolute(absolute_table(per_run)).set_index(["volume", "penetration"])
    assert len(shown) == len({key[:2] for key in runs})  # the all rows only
    assert shown.loc[("low", "50"), "collisions"] == "7"


def test_the_coverage_table_pools_seeds_per_zone_and_names_the_main_causes():
    rows = []
    for seed, (merge_ok, merge_lost) in enumerate([(8, 2), (9, 1)], start=1):
        rows.append(
            {"volume": "high", "penetration": 100.0, "seed": seed, "zone": "merge",
             "passages": merge_ok + merge_lost, "coordinated": merge_ok,
             "lost_infeasible": merge_lost, "lost_yield_to_cav": 0}
        )  # fmt: skip
        rows.append(
            {"volume": "high", "penetration": 100.0, "seed": seed, "zone": "all",
             "passages": 20, "coordinated": 17 if seed == 1 else 19,
             "lost_infeasible": merge_lost, "lost_yield_to_cav": 1 if seed == 1 else 0}
        )  # fmt: skip
    results = _results({("high", 100.0): [1.0, 2.0]})
    results.coverage = pd.DataFrame(rows)
    shown, long = coverage_table(results)
    row = shown.iloc[0]
    assert row["merge"] == "85.0"  # 17 of 20 passages over both seeds
    assert row["all"] == "90.0"  # 36 of 40
    assert row["main causes (passages)"] == "infeasible 3, yield_to_cav 1"
    merge = long[long.zone == "merge"].iloc[0]
    assert merge["passages"] == 20 and merge["lost_infeasible"] == 3


def test_the_safety_table_pools_seeds_with_minima_and_time_shares():
    """Minima over the seeds' runs; times summed over them, as shares of the vehicle-time."""
    rows = []
    for seed, (ratio, below, ttc, pet) in enumerate(
        [(0.8, 10.0, 2.0, 1.5), (0.6, 30.0, 4.0, -0.2)], 1
    ):
        for kind in ("hdv", "cav"):
            for zone in ("merge", "all"):
                rows.append(
                    {"volume": "high", "penetration": 50.0, "seed": seed, "kind": kind,
                     "zone": zone, "vehicle_time_s": 100.0, "following_time_s": 90.0,
                     "min_gap_ratio": ratio if kind == "hdv" else 1.0, "below_delta_s": below,
                     "min_ttc_s": ttc, "ttc_below_1_5_s": 0.0, "ttc_below_3_s": below / 2,
                     "hardest_braking_mps2": -3.0 * seed, "braking_beyond_u_min_s": seed,
                     "pet_pairs": 5, "pet_min_s": pet, "pet_p5_s": pet, "pet_median_s": 3.0,
                     "pet_below_1_s": int(pet < 1)}
                )  # fmt: skip
    for seed in (1, 2):
        for zone in ("merge", "all"):
            rows.append(
                {**rows[0], "seed": seed, "kind": "all", "zone": zone, "pet_min_s": -0.2,
                 "vehicle_time_s": 200.0}
            )  # fmt: skip
    results = _results({("high", 50.0): [1.0, 2.0]})
    results.safety = pd.DataFrame(rows).assign(
        on_plan_encroachments=lambda t: t["seed"] * 2,  # 2 and 4 per run
        on_plan_encroachments_behind_plan=lambda t: t["seed"],
        on_plan_pet_min_s=lambda t: -0.001 * t["seed"],
    )
    shown, long = safety_table(results)
    row = shown.iloc[0]
    assert row["HDV min gap/delta"] == "0.60"  # the smaller seed's
    assert row["CAV min gap/delta"] == "1.00"
    assert row["HDV below delta [%]"] == "20.0"  # 40 s of 200 s
    assert row["HDV min TTC [s]"] == "2.00"
    assert row["HDV TTC < 3 s [%]"] == "10.00"
    assert row["HDV hardest braking [m/s^2]"] == "-6.0"
    assert row["HDV braking beyond u_min [%]"] == "1.500"  # 3 s of 200 s
    assert row["min PET merge [s]"] == "-0.20"
    assert row["on-plan CAV into an occupied merging zone"] == "6"  # counted once per run
    assert row["of them behind a CAV on its plan"] == "3"
    assert row["their min PET [ms]"] == "-2.0"
    cav = long[(long.kind == "cav") & (long.zone == "merge")].iloc[0]
    assert cav["pet_pairs"] == 10 and cav["pet_below_1_s"] == 1


def test_on_plan_encroachments_count_only_cavs_that_crossed_on_their_plans():
    events = pd.DataFrame(
        {"vehicle_id": ["a", "b", "c", "d"], "zone": ["merge"] * 4,
         "kind": ["cav", "cav", "hdv", "cav"], "coordinated": [True, True, False, False]}
    )  # fmt: skip
    pets = pd.DataFrame(
        {"vehicle_id": ["a", "b", "d", "a"], "other_id": ["b", "c", "a", "c"],
         "zone": ["merge", "merge", "merge", "roundabout"], "pet_s": [-0.001, -0.5, -2.0, -1.0]}
    )  # fmt: skip
    found = on_plan_encroachments(events, pets)
    # a behind b and b behind the HDV c count; d followed no plan; a at the roundabout did
    # not cross that zone on a plan
    assert found["on_plan_encroachments"] == 2
    assert found["on_plan_encroachments_behind_plan"] == 1
    assert found["on_plan_pet_min_s"] == -0.5
