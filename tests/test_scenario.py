"""Scenario model: the built-in corridor, round trips through TOML, and every kind of bad input."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from pydantic import ValidationError

from cavcoord.scenario import (
    Scenario,
    ScenarioError,
    builtin_scenarios,
    field_docs,
    load_scenario,
    scenario_from_dict,
    scenario_to_toml,
)


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cavcoord.cli", *args], capture_output=True, text=True, cwd=cwd
    )


def test_builtin_mcity_has_the_study_layout(scenario):
    assert "mcity" in builtin_scenarios()
    zones = scenario.intervals()
    assert [z.name for z in zones] == ["merge", "speed_reduction", "roundabout"]
    assert all(z.control_length_m == 150.0 for z in zones)
    assert zones[0].control_start_m >= 250 and zones[0].merge_start_m <= 450
    assert 950 <= zones[2].merge_start_m <= 1050
    assert scenario.zone("speed_reduction").speed_limit_mps == 18.6
    assert scenario.zone("merge").speed_limit_mps == 40.0
    assert scenario.zone("roundabout").speed_limit_mps == 25.0
    assert scenario.vehicles.phi_s == 1.2
    assert scenario.vehicles.w99.cc1_s == 0.9 and scenario.vehicles.w99.cc6 == 11.44
    assert scenario.simulation.step_s == 0.1
    assert {k: tuple(scenario.road_rates_vph(k).values()) for k in scenario.demand.volumes} == {
        "high": (500, 400, 400),
        "medium": (400, 300, 300),
        "low": (300, 200, 200),
    }
    # in the three-section form: the adjacent volume and its split
    sections = scenario.sections()
    assert {k: v.adjacent_vph for k, v in sections.demand.volumes.items()} == {
        "high": 800, "medium": 600, "low": 400,
    }  # fmt: skip
    assert sections.demand.ramp_share == 0.5
    assert 1150 <= scenario.test_route_length_m <= 1250


def test_scenario_is_frozen(scenario):
    with pytest.raises(ValidationError, match="frozen"):
        scenario.zones[0].merge_position_m = 1.0  # type: ignore[misc]


def test_every_field_is_documented_with_a_unit_where_it_has_one():
    docs = field_docs(Scenario)
    assert len(docs) > 40
    for key, text in docs.items():
        assert text, f"{key} has no description"
        suffix = key.rsplit(".", 1)[-1]
        if suffix.endswith(("_m", "_s", "_mps", "_mps2", "_vph", "_deg")):
            assert "[" in text and "]" in text, f"{key} has no unit in its description"


def test_show_output_loads_back_equal(scenario, tmp_path):
    result = cli("scenario", "show")
    assert result.returncode == 0, result.stderr
    path = tmp_path / "shown.toml"
    path.write_text(result.stdout)
    assert load_scenario(path) == scenario
    # and the TOML writer round-trips a modified scenario too
    changed = scenario.model_copy(update={"name": "other"})
    assert scenario_from_dict(tomllib.loads(scenario_to_toml(changed)), "x") == changed


def test_scenario_plot_draws_the_corridor_and_refuses_what_it_cannot_write(tmp_path):
    """`cavcoord scenario plot` writes figure F1 (a real image, not an empty canvas, with
    the corridor drawn in several colours); an unknown format or scenario is one sentence."""
    import matplotlib.image
    import numpy as np

    out = tmp_path / "deep" / "F1.png"
    result = cli("scenario", "plot", "--out", str(out))
    assert result.returncode == 0, result.stderr
    image = matplotlib.image.imread(out)
    assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 600
    colours = {tuple(px) for px in np.round(image[..., :3].reshape(-1, 3), 1)}
    assert len(colours) > 10  # roads, zones and labels, not a blank canvas
    for args, words in (
        (("--out", str(tmp_path / "F1.txt")), "a figure file ends in one of"),
        (("nowhere", "--out", str(tmp_path / "F1.png")), "nowhere"),
    ):
        bad = cli("scenario", "plot", *args)
        assert bad.returncode == 2 and "Traceback" not in bad.stderr
        lines = bad.stderr.strip().splitlines()
        assert len(lines) == 1 and words in lines[0], lines


def test_content_hash_changes_with_content(scenario):
    other = scenario_from_dict(
        {**scenario.sections().model_dump(mode="json"), "roundabout": {"radius_m": 21.0}}, "x"
    )
    assert other.content_hash() != scenario.content_hash()
    assert load_scenario("mcity").content_hash() == scenario.content_hash()


BAD_FILES = {
    "unknown key": ("[merge]\nmerge_positon_m = 400\n", ["merge.merge_positon_m", "unknown"]),
    "wrong type": ("[roundabout]\nradius_m = 'big'\n", ["roundabout.radius_m", "'big'"]),
    "negative length": (
        "[merge]\nramp_length_m = -5.0\n",
        ["merge.ramp_length_m", "-5.0", "greater than 0"],
    ),
    "bad literal": (
        "[demand]\ndepart_speed = 'fast'\n",
        ["demand.depart_speed", "'fast'", "'max'"],
    ),
    "out of range share": ("[demand]\nramp_share = 1.5\n", ["demand.ramp_share", "at most 1"]),
    "overlapping zones": (
        "[speed_reduction]\nstart_position_m = 450.0\n",
        ["SRZ control zone"],
    ),
    "malformed toml": ("[merge\nx = 1\n", ["not valid TOML"]),
    "negative crossing speed": (
        "[coordination]\ncrossing_speed_mps = -1.0\n",
        ["coordination.crossing_speed_mps", "-1.0", "at least 0"],
    ),
    "unknown SUMO emission model": (
        "[fuel]\nsumo_emission_class = 'HBEFA9/PC'\n",
        ["fuel.sumo_emission_class", "HBEFA4/PC_petrol_Euro-4"],
    ),
    "SRZ approach harsher than u_min": (
        "[vehicles]\ncav_decel_mps2 = 3.5\n",
        ["vehicles", "cav_decel_mps2 = 3.5", "|u_min_mps2| = 3"],
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_scenario_file_is_one_sentence_and_exit_2(case, tmp_path):
    text, expected = BAD_FILES[case]
    path = tmp_path / "bad.toml"
    path.write_text('name = "bad"\n' + text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in expected:
        assert fragment in message
    result = cli("scenario", "show", str(path))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0, result.stderr
    assert str(path) in result.stderr


def test_missing_file_and_unknown_name(tmp_path):
    missing = tmp_path / "nope.toml"
    result = cli("scenario", "show", str(missing))
    assert result.returncode == 2 and "does not exist" in result.stderr
    assert str(missing) in result.stderr
    result = cli("scenario", "show", "atlantis")
    assert result.returncode == 2
    assert "unknown scenario 'atlantis'" in result.stderr and "mcity" in result.stderr
    assert "Traceback" not in result.stderr


def test_missing_name_key_is_reported(tmp_path):
    path = tmp_path / "noname.toml"
    path.write_text("[merge]\nmerge_position_m = 400.0\n")
    with pytest.raises(ScenarioError, match="missing key 'name'"):
        load_scenario(path)


def test_adjacent_road_must_pass_the_entry(scenario):
    data = scenario.sections().model_dump(mode="json")
    data["roundabout"]["adjacent_entry_arm"] = "south"
    with pytest.raises(ScenarioError, match="circulating past the west entry"):
        scenario_from_dict(data, "test")
    data = scenario.model_dump(mode="json")
    data["zones"][2]["adjacent_entry_arm"] = "south"
    with pytest.raises(
        ScenarioError, match=r"'zones\[roundabout\]': an adjacent road entering at 'south'"
    ):
        scenario_from_dict(data, "test")


def test_settings_change_fields_and_are_validated_like_the_file(scenario):
    from cavcoord.scenario import with_settings

    changed = with_settings(
        scenario,
        [
            "coordination.crossing_speed_mps=15",
            "vehicles.w99.cc1_s=1.2",
            "demand.depart_speed=desired",  # a bare word is a string
            "fuel.sumo_emission_class=''",
        ],
    )
    assert changed.coordination.crossing_speed_mps == 15.0
    assert changed.vehicles.w99.cc1_s == 1.2
    assert changed.demand.depart_speed == "desired"
    assert changed.fuel.sumo_emission_class == ""
    assert changed.zones == scenario.zones  # the rest is untouched
    assert with_settings(scenario, []) is scenario
    # setting a field to its value changes nothing, not even the content hash
    same = with_settings(scenario, [f"vehicles.w99.cc1_s={scenario.vehicles.w99.cc1_s}"])
    assert same.content_hash() == scenario.content_hash()


@pytest.mark.parametrize(
    ("setting", "fragment"),
    [
        ("coordination.crossing_speed_mps=-3", "'coordination.crossing_speed_mps' is -3"),
        ("coordination.nope=1", "unknown key 'coordination.nope'"),
        ("nosection.x=1", "'nosection' is not a section or zone of the scenario"),
        ("justtext", "must be SECTION.KEY=VALUE"),
        ("vehicles.w99.cc1_s=fast", "'vehicles.w99.cc1_s' is 'fast'"),
        ("vehicles.w99={cc1_s=1.2}", "set one field at a time"),
    ],
)
def test_a_bad_setting_is_one_sentence_and_exit_2(setting, fragment):
    from cavcoord.scenario import with_settings

    with pytest.raises(ScenarioError, match=re.escape(fragment)):
        with_settings(load_scenario("mcity"), [setting])
    result = cli("run", "--out", "never-written", "--duration", "10", "--set", setting)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0, result.stderr
    assert fragment in result.stderr


@pytest.mark.parametrize(
    ("settings", "fragment"),
    [
        (["vehicles.hdv_model=GIPPS"], "'vehicles.hdv_model' is 'GIPPS' but must be one of"),
        (["vehicles.idm.decel_mps2=4"], "idm.decel_mps2 = 4 must not exceed |u_min_mps2| = 3"),
        (["vehicles.krauss.sigma=2"], "'vehicles.krauss.sigma' is 2 but must be at most 1"),
        (
            ["vehicles.imperfection.action_step_s=0.25"],
            "action_step_s = 0.25 must be a whole number of simulation steps (0.1 s)",
        ),
        (["vehicles.imperfection.awareness=0"], "must be greater than 0"),
        (["vehicles.eidm.speed=3"], "unknown key 'vehicles.eidm.speed'"),
        (
            ["roundabout.control_zone_length_m=99.9"],
            "roundabout.control_zone_length_m = 99.9 is shorter than the 100 m",
        ),
        (
            ["vehicles.v_min_mps=8", "roundabout.control_zone_length_m=92"],
            "shorter than the 93.5 m",
        ),
        (
            ["merge.control_zone_length_m=88"],
            "merge.control_zone_length_m = 88 is shorter than the 88.89 m in which a driver",
        ),
        (
            ["vehicles.emergency_decel_mps2=7", "merge.control_zone_length_m=100"],
            "shorter than the 114.3 m",
        ),
    ],
)
def test_hdv_model_and_imperfection_values_are_checked(settings, fragment):
    from cavcoord.scenario import with_settings

    with pytest.raises(ScenarioError) as caught:
        with_settings(load_scenario("mcity"), settings)
    assert fragment in str(caught.value)


def test_an_override_table_may_be_dotted_or_nested_and_names_its_source():
    from cavcoord.scenario import with_overrides_table

    base = load_scenario("mcity")
    dotted = with_overrides_table(base, {"vehicles.w99.cc1_s": 1.5, "demand.ramp_share": 0.3}, "v")
    nested = with_overrides_table(
        base, {"vehicles": {"w99": {"cc1_s": 1.5}}, "demand.ramp_share": 0.3}, "v"
    )
    assert dotted == nested and dotted.vehicles.w99.cc1_s == 1.5
    assert dotted.sections().demand.ramp_share == 0.3 and dotted != base
    assert dotted.road_rates_vph("high") == {
        "main": 500,
        "ramp": 800 * 0.3,
        "roundabout": 800 * 0.7,
    }
    assert with_overrides_table(base, {}, "v") == base
    with pytest.raises(ScenarioError, match="^variant 'x': unknown key 'vehicles.w99.cc99'"):
        with_overrides_table(base, {"vehicles.w99.cc99": 1}, "variant 'x'")
    with pytest.raises(ScenarioError, match="'vehicles' must be SECTION.KEY"):
        with_overrides_table(base, {"vehicles": 1}, "variant 'x'")
    with pytest.raises(ScenarioError, match="'merge.x' is not a section or zone"):
        with_overrides_table(base, {"merge.x.y": 1}, "variant 'x'")
