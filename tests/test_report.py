"""Report tables and the F5 rule on hand-made changes (no SUMO)."""

from __future__ import annotations

from types import SimpleNamespace

import pandas as pd

from cavcoord.report import critical_penetration, table_t1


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
