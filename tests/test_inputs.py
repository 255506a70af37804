"""Inputs nobody planned for (issue 14, item 4): generated scenario and study files.

A generated file is either refused with one sentence (a `UserError`, exit code 2 on the command
line) or it is a scenario that builds a network and runs without error and without collisions.
Never another exception, never a traceback, never a half-written directory.
"""

from __future__ import annotations

import copy as copy_module
import math
import subprocess
import sys
from pathlib import Path

import pytest
import tomli_w
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from cavcoord.errors import UserError
from cavcoord.scenario import ScenarioError, load_scenario, scenario_from_dict
from cavcoord.study import load_study, resolve_study

MCITY_ZONES = load_scenario("mcity").model_dump(mode="json", exclude_none=True)
# the same corridor in the three-section form (still read, and what its variants change)
MCITY = load_scenario("mcity").sections().model_dump(mode="json", exclude_none=True)


def _leaves(data: dict | list, prefix: tuple = ()) -> list[tuple]:
    found = []
    items = data.items() if isinstance(data, dict) else enumerate(data)
    for key, value in items:
        if isinstance(value, dict) or (
            value and isinstance(value, list) and isinstance(value[0], dict)
        ):
            found += _leaves(value, (*prefix, key))
        else:
            found.append((*prefix, key))
    return found


LEAVES = [(MCITY, leaf) for leaf in _leaves(MCITY)] + [
    (MCITY_ZONES, leaf) for leaf in _leaves(MCITY_ZONES)
]


def _with(data: dict, path: tuple, value) -> dict:
    copy = copy_module.deepcopy(data)
    node = copy
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return copy


ODD_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, -1.0, 1e300, -1e300, 1e-300, 2**63, -(2**63)]),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.text(max_size=8),
    st.booleans(),
    st.lists(st.integers(-3, 3), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(LEAVES), ODD_VALUES)
def test_any_value_in_any_field_is_either_valid_or_one_sentence(leaf, value):
    base, path = leaf
    data = _with(base, path, value)
    try:
        scenario = scenario_from_dict(data, "generated.toml")
    except ScenarioError as exc:
        message = str(exc)
        assert "\n" not in message.strip() and message.startswith("generated.toml")
        return
    # accepted: every number in it is finite (NaN and infinities are refused everywhere)
    dumped = scenario.model_dump(mode="json")
    for leaf in _leaves(dumped):
        node = dumped
        for key in leaf:
            node = node[key]
        if isinstance(node, float):
            assert math.isfinite(node), (leaf, node)


PAPER = {
    "name": "paper",
    "scenario": "mcity",
    "volumes": ["high", "medium", "low"],
    "penetrations_pct": [0, 50, 100],
    "seeds": 2,
    "first_seed": 11,
    "duration_s": 3600.0,
    "warmup_s": 300.0,
    "record_interval_s": 1.0,
}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(PAPER)), ODD_VALUES)
def test_any_value_in_any_study_field_is_either_valid_or_one_sentence(tmp_path_factory, key, value):
    path = tmp_path_factory.mktemp("study") / "generated.toml"
    path.write_text(tomli_w.dumps({**PAPER, key: value}))
    try:
        study = resolve_study(load_study(path))
    except UserError as exc:
        message = str(exc)
        assert "\n" not in message.strip(), message
        assert str(path) in message or "study 'paper'" in message, message  # where it is
        return
    assert study.grid()  # accepted: a grid to run


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=64))
def test_any_bytes_as_a_scenario_or_study_file_are_one_sentence(tmp_path_factory, raw):
    folder = tmp_path_factory.mktemp("bytes")
    path = folder / "generated.toml"
    path.write_bytes(raw)
    for load in (load_scenario, load_study):
        try:
            load(path)
        except UserError as exc:
            assert "\n" not in str(exc).strip()
            assert str(path) in str(exc)


GEOMETRY = [
    ("merge", "merge_position_m"),
    ("merge", "control_zone_length_m"),
    ("merge", "merging_zone_length_m"),
    ("merge", "ramp_length_m"),
    ("speed_reduction", "start_position_m"),
    ("speed_reduction", "length_m"),
    ("speed_reduction", "control_zone_length_m"),
    ("roundabout", "entry_position_m"),
    ("roundabout", "radius_m"),
    ("roundabout", "merging_zone_length_m"),
    ("roundabout", "control_zone_length_m"),
    ("roundabout", "exit_length_m"),
]


@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(st.lists(st.tuples(st.sampled_from(GEOMETRY), st.floats(0.2, 2.5)), min_size=1, max_size=3))
# found by this test: an 18.75 m control zone at the roundabout ran, with four collisions in two
# minutes; such a zone is refused now (the roundabout check of Scenario._ordered_layout)
@example(
    changes=[
        (("roundabout", "control_zone_length_m"), 0.5),
        (("roundabout", "control_zone_length_m"), 0.25),
    ]
)
# and a 39.8 m control zone at the merge, with two collisions in two minutes at 50 % (a main-road
# driver seen only 1 s before the merge could not stop for a committed ramp CAV); refused now
@example(changes=[(("merge", "control_zone_length_m"), 0.265625)])
def test_a_generated_corridor_is_refused_in_one_sentence_or_runs_without_collision(
    tmp_path_factory, changes
):
    from cavcoord.simulation import RunConfig, simulate

    data = copy_module.deepcopy(MCITY)
    for (section, key), factor in changes:
        data[section][key] = round(data[section][key] * factor, 3)
    folder = tmp_path_factory.mktemp("corridor")
    path = folder / "generated.toml"
    path.write_text(tomli_w.dumps(data))
    try:
        scenario = load_scenario(path)
    except ScenarioError as exc:
        assert "\n" not in str(exc).strip() and str(path) in str(exc)
        event("refused")
        return
    event("simulated")
    result = simulate(RunConfig(scenario, "high", 50, 1, 120.0), folder / "sumo")
    assert result.meta["collisions"] == 0
    assert len(result.vehicles) > 0 and (result.vehicles["status"] == "arrived").any()


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cavcoord.cli", *args], capture_output=True, text=True
    )


@pytest.mark.parametrize("command", ["scenario", "run", "study"])
def test_a_file_of_non_utf8_bytes_is_one_sentence_and_exit_2(tmp_path, command):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'name = "x"\n\xff\xfe\x00 broken')
    out = tmp_path / "out"
    args = {
        "scenario": ("scenario", "show", str(bad)),
        "run": ("run", "--scenario", str(bad), "--out", str(out), "--duration", "10"),
        "study": ("study", "--study", str(bad), "--out", str(out)),
    }[command]
    result = _cli(*args)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0, result.stderr
    assert str(bad) in result.stderr and "not UTF-8" in result.stderr and "0xff" in result.stderr
    assert not out.exists()
    assert not list(Path(tmp_path).glob(".out*"))  # no staging directory left behind


def test_a_directory_a_long_name_and_deep_nesting_are_one_sentence(tmp_path):
    folder = tmp_path / "looks.toml"
    folder.mkdir()
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    cases = {
        str(folder): "is not a regular file",
        str(tmp_path / ("n" * 300 + ".toml")): "cannot be read",
        str(deep): "nests its tables or arrays too deeply",
    }
    for spec, fragment in cases.items():
        for load in (load_scenario, load_study):
            with pytest.raises(UserError) as info:
                load(spec)
            message = str(info.value)
            assert fragment in message and "\n" not in message.strip(), message
    result = _cli("scenario", "show", str(folder))
    assert result.returncode == 2 and "Traceback" not in result.stderr
