"""Study variants and the human-driver models: definition, the store, resume, the report's
sensitivity section, and an hour of every HDV model at the high volume with SUMO."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cavcoord.cli import app
from cavcoord.study import (
    DEFAULT_VARIANT,
    GridPoint,
    StudyError,
    execute_study,
    load_study,
    open_study,
    resolve_study,
)

VARIANTS = [
    {"name": "hdv-idm", "set": {"vehicles.hdv_model": "IDM"}},
    {"name": "hdv-eidm", "set": {"vehicles.hdv_model": "EIDM"}},
    {"name": "hdv-krauss", "set": {"vehicles.hdv_model": "Krauss"}},
    {
        "name": "imperfect",
        "set": {"vehicles.imperfection": {"action_step_s": 1.0, "awareness": 0.4}},
    },
    # the scenario's own value: the same runs as the default
    {"name": "same", "set": {"vehicles.speed_factor_sd": 0.1}},
]
HOUR = {
    "volumes": ["high"],
    "penetrations_pct": [0.0, 50.0, 100.0],
    "seeds": 1,
    "first_seed": 2,
    "duration_s": 3600.0,
    "warmup_s": 300.0,
    "variants": VARIANTS,
}


def _study(**changes):
    return resolve_study(load_study("paper", {**HOUR, **changes}))


# ------------------------------------------------------------------------------ definition


def test_every_variant_runs_the_whole_grid_on_the_same_seeds():
    resolved = _study()
    names = [DEFAULT_VARIANT, *(v["name"] for v in VARIANTS)]
    assert list(resolved.variants) == names
    grid = resolved.grid()
    assert len(grid) == len(names) * 3
    for name in names:
        points = [(p.volume, p.penetration, p.seed) for p in grid if p.variant == name]
        assert points == [("high", 0.0, 2), ("high", 50.0, 2), ("high", 100.0, 2)]
    idm = resolved.run_config(GridPoint("high", 0.0, 2, "hdv-idm"))
    assert idm.scenario.vehicles.hdv_model == "IDM"
    assert resolved.run_config(GridPoint("high", 0.0, 2)).scenario == resolved.scenario
    assert resolved.variants["same"] == resolved.scenario
    assert GridPoint("high", 50.0, 2, "hdv-idm").name == "hdv-idm__high-p050-s2"
    assert GridPoint("high", 50.0, 2).name == "high-p050-s2"  # as before variants


@pytest.mark.parametrize(
    ("variants", "fragment"),
    [
        ([{"name": "default"}], "variant name 'default' is reserved"),
        ([{"name": "a"}, {"name": "a"}], "variant name 'a' is used twice"),
        ([{"name": "a b"}], "'variants.0.name'"),
        ([{"name": "a", "sets": {}}], "unknown key 'variants.0.sets'"),
    ],
)
def test_bad_variants_are_one_sentence(variants, fragment):
    with pytest.raises(StudyError, match=fragment):
        load_study("paper", {"variants": variants})


def test_a_variant_with_a_bad_override_names_the_variant_and_exits_2(tmp_path):
    study = tmp_path / "s.toml"
    study.write_text(
        'name = "s"\n[[variants]]\nname = "fast"\nset = { "vehicles.u_max_mps2" = -1 }\n'
    )
    with pytest.raises(StudyError, match="study 's', variant 'fast': 'vehicles.u_max_mps2'"):
        resolve_study(load_study(study))
    result = CliRunner().invoke(app, ["study", "--study", str(study), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "variant 'fast'" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "o").exists()


def test_a_variant_is_checked_for_run_settings_before_any_run():
    """A record interval of 1 s is no whole number of a variant's 0.3 s steps."""
    with pytest.raises(Exception, match="record interval 1 s must be a whole multiple"):
        _study(variants=[{"name": "coarse", "set": {"simulation.step_s": 0.3}}])
    _study(variants=[{"name": "fine", "set": {"simulation.step_s": 0.05}}])  # fits


def test_the_builtin_sensitivity_study_resolves_every_variant():
    resolved = resolve_study(load_study("sensitivity"))
    assert len(resolved.variants) == 22
    hashes = {s.content_hash() for s in resolved.variants.values()}
    assert len(hashes) == 22  # every variant changes something
    assert resolved.variants["hdv-krauss"].vehicles.hdv_model == "Krauss"


# ------------------------------------------------------------------------------ with SUMO


@pytest.fixture(scope="module")
def hour_study(tmp_path_factory):
    """An hour at the high volume, 0 / 50 / 100 % CAVs, for W99 and each variant, with its
    report."""
    from cavcoord.report import write_report

    out = tmp_path_factory.mktemp("variants") / "hour"
    store, resolved = open_study(out, _study(), resume=False)
    manifest = execute_study(store, resolved, workers=2)
    write_report(out)
    return out, manifest


def _vehicles(out: Path, name: str) -> pd.DataFrame:
    return pq.read_table(out / "runs" / name / "vehicles.parquet").to_pandas()


def test_every_hdv_model_runs_an_hour_at_the_high_volume_without_collisions(hour_study):
    out, manifest = hour_study
    assert (manifest["status"] == "ok").all() and len(manifest) == 18
    assert set(manifest["variant"]) == {DEFAULT_VARIANT, *(v["name"] for v in VARIANTS)}
    for run_dir in manifest["run_dir"]:
        assert pq.read_metadata(out / run_dir / "collisions.parquet").num_rows == 0, run_dir
        vehicles = pq.read_table(out / run_dir / "vehicles.parquet").to_pandas()
        # (SUMO's EIDM queues back from the roundabout at this volume: 63 % arrive)
        assert (vehicles["status"] == "arrived").mean() > 0.5, run_dir


def test_a_variant_that_changes_the_model_changes_the_baseline_and_one_that_does_not_not(
    hour_study,
):
    out, _ = hour_study
    default = _vehicles(out, "high-p000-s2")
    pd.testing.assert_frame_equal(default, _vehicles(out, "same__high-p000-s2"))
    for variant in ("hdv-idm", "hdv-eidm", "hdv-krauss", "imperfect"):
        other = _vehicles(out, f"{variant}__high-p000-s2")
        # common random numbers: the same vehicles, scheduled alike; driven differently
        assert other["vehicle_id"].tolist() == default["vehicle_id"].tolist()
        assert other["scheduled_s"].equals(default["scheduled_s"])
        assert not other["fuel_ml"].equals(default["fuel_ml"]), variant


def test_the_report_compares_the_variants(hour_study):
    out, _ = hour_study
    long = pd.read_csv(out / "tables" / "sensitivity.csv")
    assert long["variant"].tolist() == [DEFAULT_VARIANT, *(v["name"] for v in VARIANTS)]
    same = long.set_index("variant").loc[["default", "same"]].drop(columns="volume")
    pd.testing.assert_series_equal(
        same.iloc[0], same.iloc[1], check_names=False, obj="same as default"
    )
    idm = long.set_index("variant").loc["hdv-idm"]
    assert (
        idm["fuel_economy_change_pct_100_mean"] != same.iloc[0]["fuel_economy_change_pct_100_mean"]
    )
    assert 0 < idm["coverage_share"] <= 1 and idm["baseline_traction_share"] > 0
    # the default's figures are those of the main tables
    main = pd.read_csv(out / "tables" / "fuel_economy_change.csv")
    at100 = main[(main["penetration"] == 100) & (main["volume"] == "high")]["mean"].iloc[0]
    assert same.iloc[0]["fuel_economy_change_pct_100_mean"] == pytest.approx(at100)
    assert (out / "figures" / "F8.png").stat().st_size > 10_000
    html = (out / "report.html").read_text()
    assert "F8" in html and "hdv-idm" in html and "Sensitivity" in html


def test_resume_reruns_only_the_missing_run_of_a_variant(hour_study, tmp_path):
    out, manifest = hour_study
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shutil.rmtree(copy / "runs" / "hdv-krauss__high-p050-s2")
    store, resolved = open_study(copy, None, resume=True)
    finished = []
    execute_study(store, resolved, workers=1, on_result=lambda row, *_: finished.append(row))
    assert [(r["variant"], r["penetration"]) for r in finished] == [("hdv-krauss", 50.0)]
    pd.testing.assert_frame_equal(
        _vehicles(copy, "hdv-krauss__high-p050-s2"), _vehicles(out, "hdv-krauss__high-p050-s2")
    )
    # a changed variant is a different study
    changed = _study(variants=[{**VARIANTS[0], "set": {"vehicles.hdv_model": "Krauss"}}])
    with pytest.raises(StudyError, match="holds a different study"):
        open_study(copy, changed, resume=True)
