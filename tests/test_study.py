"""The study: definition, execution (process pool and Dask), the store, resume, the report."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cavcoord.cli import app
from cavcoord.study import (
    StudyError,
    execute_study,
    load_study,
    open_study,
    resolve_study,
)

TINY = {
    "volumes": ["high", "low"],
    "penetrations_pct": [0.0, 50.0, 100.0],
    "seeds": 1,
    "first_seed": 1,
    "duration_s": 600.0,
    "warmup_s": 60.0,
}
TINY_CLI = [
    "--volumes",
    "high,low",
    "--penetrations",
    "0,50,100",
    "--seeds",
    "1",
    "--first-seed",
    "1",
    "--duration",
    "600",
    "--warmup",
    "60",
]
TABLES = [
    "T1",
    "T2",
    "fuel_economy_change",
    "travel_time_change",
    "average_speed_change",
    "fuel_places",
    "safety",
    "fuel_economy_sumo_change",
]
FIGURES = ["F1", "F2", "F3", "F4", "F5", "F6", "F7", "travel_time_distribution"]


def _tiny():
    return resolve_study(load_study("paper", TINY))


def _run_study(out: Path, workers: int = 2, **kwargs):
    store, resolved = open_study(out, _tiny(), resume=False)
    return execute_study(store, resolved, workers=workers, **kwargs)


def _tables_of(run_dir: Path) -> dict[str, pd.DataFrame]:
    return {
        name: pq.read_table(run_dir / f"{name}.parquet").to_pandas()
        for name in ("vehicles", "events", "trajectories", "collisions", "fuel_segments")
    }


def _assert_same_results(a: Path, b: Path) -> None:
    runs_a = sorted(p.name for p in (a / "runs").iterdir())
    runs_b = sorted(p.name for p in (b / "runs").iterdir())
    assert runs_a == runs_b
    for name in runs_a:
        ta, tb = _tables_of(a / "runs" / name), _tables_of(b / "runs" / name)
        for table in ta:
            pd.testing.assert_frame_equal(ta[table], tb[table], obj=f"{name}/{table}")


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    """The tiny study (2 volumes x 3 rates x 1 seed, 10 min) with its report."""
    from cavcoord.report import write_report

    out = tmp_path_factory.mktemp("study") / "tiny"
    manifest = _run_study(out)
    write_report(out)
    return out, manifest


# ------------------------------------------------------------------------------ definition


def test_paper_study_is_the_original_grid():
    resolved = resolve_study(load_study("paper"))
    study = resolved.study
    assert study.volumes == ["high", "medium", "low"]
    assert study.penetrations_pct == [float(p) for p in range(0, 101, 10)]
    assert (study.seeds, study.first_seed, study.duration_s) == (5, 11, 3600.0)
    grid = resolved.grid()
    assert len(grid) == 165 and len({p.name for p in grid}) == 165
    assert grid[0].name == "high-p000-s11" and grid[-1].name == "low-p100-s15"


def test_overrides_replace_fields_and_the_baseline_is_always_run():
    study = load_study("paper", {"volumes": ["low"], "penetrations_pct": [70, 30], "seeds": 2})
    assert study.volumes == ["low"]
    assert study.penetrations_pct == [0.0, 30.0, 70.0]
    assert study.seeds == 2
    assert study.duration_s == 3600.0  # untouched fields keep the file's value


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ('name = "x"\nvolumes = ["high"]\nspeed = 3\n', "unknown key 'speed'"),
        ('name = "x"\nseeds = 0\n', "'seeds' is 0 but must be at least 1"),
        ('name = "x"\npenetrations_pct = [0, 120]\n', "penetration 120 is outside 0-100"),
        ('name = "x"\nduration_s = 100\nwarmup_s = 300\n', "must be shorter than duration_s"),
        ('name = "x"\nvolumes = "high"\n', "'volumes'"),
        ('name = "x"\nseeds = [1\n', "is not valid TOML"),
    ],
)
def test_bad_study_file_is_one_sentence_naming_file_and_key(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(StudyError) as caught:
        load_study(path)
    message = str(caught.value)
    assert fragment in message and str(path) in message
    assert message.count(". ") == 0 or "TOML" in message


def test_volume_missing_from_the_scenario_is_reported(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('name = "s"\nvolumes = ["rush"]\n')
    with pytest.raises(StudyError, match="volume 'rush' is not defined by scenario 'mcity'"):
        resolve_study(load_study(path))


def test_study_scenario_path_is_relative_to_the_study_file(tmp_path):
    from cavcoord.scenario import load_scenario, scenario_to_toml

    (tmp_path / "corridor.toml").write_text(scenario_to_toml(load_scenario("mcity")))
    (tmp_path / "s.toml").write_text('name = "s"\nscenario = "corridor.toml"\n')
    study = load_study(tmp_path / "s.toml")
    assert Path(study.scenario) == tmp_path / "corridor.toml"
    assert resolve_study(study).scenario == load_scenario("mcity")


def test_cli_errors_are_one_sentence_and_exit_2(tmp_path):
    runner = CliRunner()
    cases = [
        (["study", "--out", str(tmp_path / "a"), "--study", "nope"], "unknown study 'nope'"),
        (["study", "--out", str(tmp_path / "b"), "--penetrations", "0,x"], "comma-separated"),
        (["study", "--out", str(tmp_path / "c"), "--volumes", "rush"], "volume 'rush'"),
        (["study", "--out", str(tmp_path / "d"), "--resume"], "holds no study to resume"),
        (["report", str(tmp_path)], "holds no study"),
    ]
    (tmp_path / "occupied").mkdir()
    (tmp_path / "occupied" / "x.txt").write_text("mine")
    cases.append(
        (["study", "--out", str(tmp_path / "occupied")] + TINY_CLI, "not an empty directory")
    )
    for args, fragment in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert fragment in result.output, (args, result.output)
        assert "Traceback" not in result.output
    assert not (tmp_path / "a").exists()


def _one_error_sentence(result) -> str:
    """The CLI's error line, checked to be a single sentence without a traceback."""
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and lines[0].endswith("."), lines
    return lines[0]


def test_a_study_directory_of_another_format_version_is_refused(tmp_path):
    import json

    from cavcoord.study import StudyStore

    out = tmp_path / "old"
    store, _ = open_study(out, _tiny(), resume=False)
    data = json.loads(store.definition_path.read_text())
    data["format_version"] = "0"
    store.definition_path.write_text(json.dumps(data))
    fragment = "is in study format 0, this cavcoord writes format 1: start the study afresh"
    with pytest.raises(StudyError, match=fragment):
        StudyStore(out).load_definition()
    with pytest.raises(StudyError, match=fragment):
        open_study(out, None, resume=True)
    runner = CliRunner()
    for args in (
        ["study", "--out", str(out), "--resume"],
        ["study", "--out", str(out), "--resume", "--seeds", "2"],  # options: read, then changed
        ["report", str(out)],
    ):
        line = _one_error_sentence(runner.invoke(app, args))
        assert fragment in line and str(store.definition_path) in line, (args, line)
    assert json.loads(store.definition_path.read_text()) == data  # left as it was
    assert sorted(p.name for p in out.iterdir()) == ["study.json"]


def test_resume_with_options_reads_the_stored_study_once(tmp_path, monkeypatch):
    from cavcoord.study import StudyStore, prepare_study

    out = tmp_path / "stored"
    open_study(out, _tiny(), resume=False)
    reads = []
    load = StudyStore.load_definition
    monkeypatch.setattr(StudyStore, "load_definition", lambda self: reads.append(1) or load(self))
    _, resolved = prepare_study(out, None, {"duration_s": 600.0, "seeds": None}, resume=True)
    assert resolved.identity() == _tiny().identity()
    assert len(reads) == 1
    with pytest.raises(StudyError, match="seeds differ"):
        prepare_study(out, None, {"seeds": 2}, resume=True)
    assert len(reads) == 2


def test_settings_reach_the_stored_study_and_resume_keeps_them(tmp_path):
    from cavcoord.study import prepare_study

    out = tmp_path / "set"
    nothing = dict.fromkeys(TINY)
    settings = ["coordination.crossing_speed_mps=15", "vehicles.w99.cc1_s=1.2"]
    _, resolved = prepare_study(out, "paper", TINY, resume=False, settings=settings)
    assert resolved.scenario.coordination.crossing_speed_mps == 15.0
    task = resolved.run_config(resolved.grid()[0])
    assert task.scenario.vehicles.w99.cc1_s == 1.2  # every run gets the changed scenario
    # resuming without options, or with the same settings, is the same study
    _, again = prepare_study(out, None, nothing, resume=True)
    assert again.identity() == resolved.identity()
    _, again = prepare_study(out, None, nothing, resume=True, settings=settings)
    assert again.identity() == resolved.identity()
    # another setting makes it another study
    with pytest.raises(StudyError, match="scenario"):
        prepare_study(out, None, nothing, resume=True, settings=["vehicles.w99.cc1_s=1.5"])
    result = CliRunner().invoke(
        app, ["study", "--out", str(tmp_path / "bad"), "--set", "vehicles.w99.cc1_s=x"]
    )
    assert result.exit_code == 2 and "vehicles.w99.cc1_s" in result.output


def test_workers_and_dask_together_are_refused(tmp_path):
    out = tmp_path / "both"
    args = ["study", "--out", str(out), "--workers", "2", "--dask", "tcp://127.0.0.1:9"]
    line = _one_error_sentence(CliRunner().invoke(app, [*args, *TINY_CLI]))
    assert "--workers (a local pool) and --dask (a cluster) cannot be combined" in line
    assert not out.exists()  # refused before the study directory or a cluster is touched


# ------------------------------------------------------------------------------ execution


@pytest.mark.sumo
def test_tiny_study_end_to_end(tiny_study):
    out, manifest = tiny_study
    assert len(manifest) == 6
    assert (manifest["status"] == "ok").all(), manifest["error"].tolist()
    keys = set(zip(manifest["volume"], manifest["penetration"], manifest["seed"], strict=True))
    assert keys == {(v, p, 1) for v in ("high", "low") for p in (0.0, 50.0, 100.0)}
    for row in manifest.itertuples():
        assert row.run_dir == f"runs/{row.volume}-p{row.penetration:03g}-s1"
        assert (out / row.run_dir / "vehicles.parquet").is_file()
        assert row.wall_s > 0 and row.worker_peak_rss_mb > 50
    for name in TABLES:
        assert (out / "tables" / f"{name}.csv").is_file(), name
        assert (out / "tables" / f"{name}.md").is_file(), name
    for name in FIGURES:
        for suffix in (".png", ".svg"):
            assert (out / "figures" / f"{name}{suffix}").stat().st_size > 1000, name
    html = (out / "report.html").read_text()
    references = re.findall(r"(?:href|src)='([^']+)'", html)
    local = [r for r in references if not r.startswith(("data:", "#"))]
    assert local, "the report links its tables and figures"
    for ref in local:
        assert (out / ref).is_file(), ref
    assert html.count("data:image/png;base64,") == len(FIGURES)


@pytest.fixture(scope="module")
def sixty_study(tmp_path_factory):
    """A study at 0 and 60 % CAVs (high volume, one seed, 10 min), the rate of T1 and F6's
    second panel that the tiny study lacks; its report is drawn with SVG text kept as text."""
    import matplotlib

    from cavcoord.report import write_report

    out = tmp_path_factory.mktemp("study") / "sixty"
    grid = {**TINY, "volumes": ["high"], "penetrations_pct": [0.0, 60.0]}
    store, resolved = open_study(out, resolve_study(load_study("paper", grid)), resume=False)
    execute_study(store, resolved, workers=2)
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        write_report(out)
    return out


def _economy(out: Path, name: str) -> float:
    """Fuel economy of a run's arrived test-route vehicles after the 60 s warm-up [km/L]."""
    v = pq.read_table(out / "runs" / name / "vehicles.parquet").to_pandas()
    v = v[(v["route"] == "main") & (v["scheduled_s"] >= 60) & (v["status"] == "arrived")]
    return v["distance_m"].sum() / v["fuel_ml"].sum()


@pytest.mark.sumo
def test_t1_and_f6_show_the_60_percent_runs(sixty_study):
    """T1's 60 % row holds the change computed from the two runs; F6's 60 % panel draws the
    HDVs and CAVs of that rate, its 50 % panel says the rate is not in the study."""
    out = sixty_study
    t1 = pd.read_csv(out / "tables" / "T1.csv")
    row = t1[t1["penetration"] == 60].iloc[0]
    expected = 100 * (_economy(out, "high-p060-s1") / _economy(out, "high-p000-s1") - 1)
    assert row["mean"] == pytest.approx(expected, rel=1e-9)
    shown = (out / "tables" / "T1.md").read_text()
    assert f"| 60 | {expected:.2f} |" in shown
    svg = (out / "figures" / "F6.svg").read_text()
    texts = re.findall(r"<text[^>]*>([^<]*)</text>", svg)
    assert "HDVs at 60 %" in texts and "CAVs at 60 %" in texts
    assert "60 % CAVs" in texts and "50 % CAVs (rate not in the study)" in texts
    assert "HDVs at 50 %" not in texts
    # each drawn line is a path with many vertices: baseline, HDVs and CAVs at 60 %
    long_paths = [d for d in re.findall(r'<path d="([^"]*)"', svg) if d.count("L") > 50]
    assert len(long_paths) >= 4  # the baseline in both panels, HDVs and CAVs at 60 %


@pytest.mark.sumo
def test_report_tables_match_the_runs(tiny_study):
    """The fuel-economy change in the table is the one computed from the two run tables."""
    out, _ = tiny_study
    table = pd.read_csv(out / "tables" / "fuel_economy_change.csv")
    row = table[(table["volume"] == "high") & (table["penetration"] == 100)].iloc[0]

    def economy(name: str) -> float:
        v = pq.read_table(out / "runs" / name / "vehicles.parquet").to_pandas()
        v = v[(v["route"] == "main") & (v["scheduled_s"] >= 60) & (v["status"] == "arrived")]
        return v["distance_m"].sum() / v["fuel_ml"].sum()

    expected = 100 * (economy("high-p100-s1") / economy("high-p000-s1") - 1)
    assert row["mean"] == pytest.approx(expected, rel=1e-9)
    assert row["seeds"] == 1


@pytest.mark.sumo
def test_where_the_fuel_goes_adds_up_to_each_runs_fuel_per_vehicle(tiny_study):
    """The per-place means of fuel_places pool the runs' pieces: over the segments (and over
    the zone parts) they add up to the test route's mean fuel per arrived vehicle."""
    out, _ = tiny_study
    places = pd.read_csv(out / "tables" / "fuel_places.csv")
    v = pq.read_table(out / "runs" / "high-p100-s1" / "vehicles.parquet").to_pandas()
    v = v[(v["route"] == "main") & (v["scheduled_s"] >= 60) & (v["status"] == "arrived")]
    mine = places[(places["volume"] == "high") & (places["penetration"] == 100)]
    mine = mine[mine["kind"] == "all"]
    for place in ("segment", "zone"):
        rows = mine[mine["place"] == place]
        total = rows["fuel_cruise_ml_per_vehicle"] + rows["fuel_traction_ml_per_vehicle"]
        assert total.sum() == pytest.approx(v["fuel_ml"].mean(), rel=1e-9)
        traction = rows["fuel_traction_ml_per_vehicle"].sum()
        assert traction == pytest.approx(v["fuel_traction_ml"].mean(), rel=1e-9)
    zones = set(mine.loc[mine["place"] == "zone", "zone"])
    assert zones == {"merge", "speed_reduction", "roundabout", "before", "between", "after"}
    assert sorted(mine.loc[mine["place"] == "segment", "segment_m"])[:2] == [0.0, 50.0]


@pytest.mark.sumo
def test_absolute_table_counts_collisions_on_the_all_rows_only(tiny_study):
    """Collisions are a run's figure: the "all" row holds the run's count, the kinds none."""
    out, _ = tiny_study
    table = pd.read_csv(out / "tables" / "absolute.csv")
    assert len(table) == 18 and set(table["kind"]) == {"all", "hdv", "cav"}
    assert table.loc[table["kind"] != "all", "collisions"].isna().all()
    for row in table[table["kind"] == "all"].itertuples():
        name = f"{row.volume}-p{row.penetration:03g}-s1"
        expected = pq.read_metadata(out / "runs" / name / "collisions.parquet").num_rows
        assert row.collisions == expected, name


@pytest.mark.sumo
def test_a_finished_study_is_not_rerun_and_resume_adds_nothing(tiny_study):
    out, manifest = tiny_study
    before = {p.name: (p / "run.json").stat().st_mtime_ns for p in (out / "runs").iterdir()}
    store, resolved = open_study(out, None, resume=True)
    again = execute_study(store, resolved, workers=2)
    assert len(again) == 6 and (again["status"] == "ok").all()
    after = {p.name: (p / "run.json").stat().st_mtime_ns for p in (out / "runs").iterdir()}
    assert after == before
    with pytest.raises(StudyError, match="already holds a study"):
        open_study(out, _tiny(), resume=False)
    changed = resolve_study(load_study("paper", {**TINY, "seeds": 2}))
    with pytest.raises(StudyError, match="holds a different study \\(seeds differ\\)"):
        open_study(out, changed, resume=True)
    # On the command line, options given with --resume apply to the stored study.
    runner = CliRunner()
    same = runner.invoke(app, ["study", "--out", str(out), "--resume", "--duration", "600"])
    assert same.exit_code == 0, same.output
    assert "6 of 6 runs already finished" in same.output
    other = runner.invoke(app, ["study", "--out", str(out), "--resume", "--seeds", "2"])
    assert other.exit_code == 2 and "seeds differ" in other.output
    after = {p.name: (p / "run.json").stat().st_mtime_ns for p in (out / "runs").iterdir()}
    assert after == before


@pytest.mark.sumo
def test_report_survives_missing_baselines_and_rates(tiny_study, tmp_path):
    """Failed baselines leave changes undefined: the report says so instead of crashing."""
    import shutil

    from cavcoord.report import write_report
    from cavcoord.study import StudyStore

    out = tmp_path / "copy"
    shutil.copytree(tiny_study[0], out, ignore=shutil.ignore_patterns("figures", "tables"))
    store = StudyStore(out)  # the copy reads its own runs: run_dir is relative
    manifest = store.read_manifest()
    manifest.loc[manifest["penetration"] == 0, "status"] = "failed"
    manifest.loc[manifest["penetration"] == 0, "error"] = "RuntimeError: lost"
    store.write_manifest(manifest.to_dict("records"))
    html = write_report(out).read_text()
    assert "2 failed" in html
    assert "no change against a baseline" in html
    assert (out / "tables" / "T1.md").is_file() and (out / "figures" / "F5.png").is_file()


def test_run_directory_names_are_exact():
    from cavcoord.study import GridPoint

    assert GridPoint("high", 50.0, 1).name == "high-p050-s1"
    assert GridPoint("high", 100.0, 2).name == "high-p100-s2"
    assert GridPoint("low", 12.5, 1).name == "low-p012.5-s1"
    assert GridPoint("low", 99.99999, 1).name != GridPoint("low", 100.0, 1).name


def test_one_study_process_per_directory(tmp_path):
    from cavcoord.study import StudyStore, _StudyLock

    store, resolved = open_study(tmp_path / "locked", _tiny(), resume=False)
    with _StudyLock(StudyStore(store.folder)), pytest.raises(StudyError, match="in use"):
        execute_study(store, resolved)


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupted_study(out: Path, sig: int) -> None:
    """Start the CLI study, stop it with ``sig`` after two finished runs, and check that no
    worker outlives it."""
    command = [sys.executable, "-m", "cavcoord.cli", "study", "--out", str(out), "--workers", "1"]
    process = subprocess.Popen(
        [*command, *TINY_CLI, "--quiet", "--no-report"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        env=os.environ.copy(),
        # A shell that runs the tests in the background ignores SIGINT, and children inherit
        # that; Ctrl-C in a terminal reaches a study with the default handler.
        preexec_fn=_default_sigint,
    )
    manifest = out / "manifest.parquet"
    deadline = time.monotonic() + 240
    finished = 0
    while time.monotonic() < deadline and process.poll() is None:
        if manifest.is_file():
            try:
                finished = int((pq.read_table(manifest).to_pandas()["status"] == "ok").sum())
            except OSError:
                finished = 0
            if finished >= 2:
                break
        time.sleep(0.02)
    assert process.poll() is None, process.communicate()
    if sig == signal.SIGINT:
        os.killpg(process.pid, sig)  # Ctrl-C in a terminal reaches the whole group
    else:
        os.kill(process.pid, sig)  # the study process alone: its workers must die with it
    _, stderr = process.communicate(timeout=120)
    if sig == signal.SIGINT:
        assert process.returncode == 130, stderr.decode()
        assert b"--resume" in stderr
    deadline = time.monotonic() + 30
    while _live_members(process.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _live_members(process.pid), "a worker outlived the study process"


def _live_members(group: int) -> list[int]:
    """The processes of a process group that are still running (zombies excluded)."""
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == group and fields[0] != "Z":
            members.append(int(entry.name))
    return members


@pytest.mark.sumo
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["ctrl-c", "killed"])
def test_interrupted_study_resumes_to_the_same_results(tiny_study, tmp_path, sig):
    out = tmp_path / "stopped"
    _interrupted_study(out, sig)
    stopped = pq.read_table(out / "manifest.parquet").to_pandas()
    assert 2 <= (stopped["status"] == "ok").sum() < 6
    kept = {Path(r).name for r in stopped.loc[stopped["status"] == "ok", "run_dir"]}
    mtimes = {name: (out / "runs" / name / "run.json").stat().st_mtime_ns for name in kept}
    result = CliRunner().invoke(app, ["study", "--out", str(out), "--resume", "--no-report"])
    assert result.exit_code == 0, result.output
    manifest = pq.read_table(out / "manifest.parquet").to_pandas()
    keys = list(zip(manifest["volume"], manifest["penetration"], manifest["seed"], strict=True))
    assert len(keys) == 6 and len(set(keys)) == 6
    assert (manifest["status"] == "ok").all()
    for name, mtime in mtimes.items():  # finished runs were kept, not rerun
        assert (out / "runs" / name / "run.json").stat().st_mtime_ns == mtime
    assert not [p for p in (out / "runs").iterdir() if p.name.startswith(".")]
    _assert_same_results(out, tiny_study[0])


@pytest.mark.sumo
def test_a_failing_run_is_recorded_and_the_others_finish(tiny_study, tmp_path):
    out = tmp_path / "blocked"
    store, resolved = open_study(out, _tiny(), resume=False)
    blocked = store.run_dir(next(p for p in resolved.grid() if p.name == "low-p050-s1"))
    blocked.mkdir(parents=True)
    (blocked / "notes.txt").write_text("a user's file where a run must go")
    manifest = execute_study(store, resolved, workers=2).set_index(["volume", "penetration"])
    failed = manifest.loc[("low", 50.0)]
    assert failed["status"] == "failed"
    assert "holds no cavcoord run" in failed["error"]
    assert (out / "logs" / "low-p050-s1.txt").is_file()
    assert (manifest.drop(index=("low", 50.0))["status"] == "ok").all()
    from cavcoord.report import write_report

    html = write_report(out).read_text()
    assert "1 failed" in html and "holds no cavcoord run" in html


@pytest.mark.sumo
def test_the_log_of_a_rerun_describes_its_latest_attempt(tmp_path):
    """A resumed study reruns a failed point: a new failure replaces the old log, even when
    the worker wrote none; a success removes it."""
    import study_runners

    out = tmp_path / "rerun"
    small = {"volumes": ["low"], "penetrations_pct": [50.0], "seeds": 1, "first_seed": 1}
    resolved = resolve_study(load_study("paper", {**small, "duration_s": 300.0, "warmup_s": 60.0}))
    store, resolved = open_study(out, resolved, resume=False)
    point = next(p for p in resolved.grid() if p.name == "low-p050-s1")
    blocked, log = store.run_dir(point), store.log_path(point)
    blocked.mkdir(parents=True)
    (blocked / "notes.txt").write_text("a user's file where a run must go")

    def attempt(runner=None) -> pd.Series:
        store, resolved = open_study(out, None, resume=True)
        kwargs = {} if runner is None else {"runner": runner}
        manifest = execute_study(store, resolved, workers=1, **kwargs)
        return manifest.set_index(["volume", "penetration"]).loc[("low", 50.0)]

    first = attempt()
    assert first["status"] == "failed" and "holds no cavcoord run" in log.read_text()
    second = attempt(study_runners.raising_runner)  # raises in the worker: no log from it
    assert second["status"] == "failed" and "injected failure" in second["error"]
    assert "injected failure" in log.read_text()
    assert "holds no cavcoord run" not in log.read_text()
    # a runner that reports a failure but writes no log: the study writes the error over it
    assert attempt(study_runners.silently_failing_runner)["error"] == "quietly refused"
    assert log.read_text() == "quietly refused\n"
    (blocked / "notes.txt").unlink()
    third = attempt()
    assert third["status"] == "ok"
    assert not log.exists()


@pytest.mark.sumo
@pytest.mark.parametrize(
    "runner, error",
    [("crashing_runner", "BrokenProcessPool"), ("raising_runner", "injected failure")],
    ids=["worker-dies", "worker-raises"],
)
def test_a_crashing_worker_fails_only_its_run(tiny_study, tmp_path, runner, error):
    """A worker that dies, or a runner that raises in the worker outside the run itself:
    that run is failed, with the error in the manifest and in its log; the others finish, and
    --resume completes the study with the results of an undisturbed one."""
    import study_runners

    out = tmp_path / "crash"
    manifest = _run_study(out, runner=getattr(study_runners, runner))
    manifest = manifest.set_index(["volume", "penetration"])
    crashed = manifest.loc[("low", 50.0)]
    assert crashed["status"] == "failed" and error in crashed["error"]
    assert error in (out / "logs" / "low-p050-s1.txt").read_text()
    assert (manifest.drop(index=("low", 50.0))["status"] == "ok").all()
    store, resolved = open_study(out, None, resume=True)
    resumed = execute_study(store, resolved, workers=2)
    assert (resumed["status"] == "ok").all() and len(resumed) == 6
    _assert_same_results(out, tiny_study[0])


@pytest.mark.sumo
def test_a_run_that_hangs_is_stopped_at_the_timeout_and_resume_completes_the_study(
    tiny_study, tmp_path
):
    """A run past the study's run_timeout_s is recorded as failed with a clear error, the
    others finish, nothing half-written stays, and --resume completes the study with the
    results of an undisturbed one."""
    import study_runners

    out = tmp_path / "hang"
    store, resolved = open_study(
        out, resolve_study(load_study("paper", {**TINY, "run_timeout_s": 40.0})), resume=False
    )
    manifest = execute_study(store, resolved, workers=2, runner=study_runners.hanging_runner)
    manifest = manifest.set_index(["volume", "penetration"])
    hung = manifest.loc[("low", 50.0)]
    assert hung["status"] == "failed" and "run_timeout_s" in hung["error"]
    assert "stopped after 40 s" in (out / "logs" / "low-p050-s1.txt").read_text()
    assert (manifest.drop(index=("low", 50.0))["status"] == "ok").all()
    assert not [p for p in (out / "runs").iterdir() if p.name.startswith(".")]
    # the timeout is not part of the study's identity: the resume may lift it
    result = CliRunner().invoke(app, ["study", "--out", str(out), "--resume", "-q"])
    assert result.exit_code == 0, result.output
    resumed = pq.read_table(out / "manifest.parquet").to_pandas()
    assert len(resumed) == 6 and (resumed["status"] == "ok").all()
    assert not (out / "logs" / "low-p050-s1.txt").exists()
    _assert_same_results(out, tiny_study[0])


@pytest.fixture
def small_disk(tmp_path):
    """A 1.5 MB tmpfs (root only; skipped where it cannot be mounted), and how to grow it."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1500k", "tmpfs", str(mount)], capture_output=True
    )
    if made.returncode != 0:
        pytest.skip("no tmpfs can be mounted here (needs root)")

    def grow() -> None:
        subprocess.run(["mount", "-o", "remount,size=200m", str(mount)], check=True)

    yield mount, grow
    subprocess.run(["umount", "-l", str(mount)], check=False)


@pytest.mark.sumo
def test_a_full_disk_fails_runs_in_one_sentence_and_resume_completes_the_study(
    tiny_study, small_disk
):
    """A disk that fills during a study: the runs that cannot be written are failed with the
    system's error, the command ends with one sentence and exit code 1 (no traceback, also
    when the report cannot be written), and once there is space --resume completes the study
    with the results of an undisturbed one."""
    mount, grow = small_disk
    out = mount / "study"
    command = [sys.executable, "-m", "cavcoord.cli", "study", "--out", str(out), *TINY_CLI, "-q"]
    full = subprocess.run(command, capture_output=True, text=True)
    assert full.returncode == 1, full.stderr
    assert "Traceback" not in full.stderr
    assert "No space left on device" in full.stderr.splitlines()[-1]
    manifest = pq.read_table(out / "manifest.parquet").to_pandas()
    failed = manifest[manifest["status"] == "failed"]
    assert len(failed) and failed["error"].str.contains("No space left on device").all()
    grow()
    resumed = subprocess.run([*command[:-1], "--resume", "-q"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    manifest = pq.read_table(out / "manifest.parquet").to_pandas()
    assert len(manifest) == 6 and (manifest["status"] == "ok").all()
    assert not [p for p in (out / "runs").iterdir() if p.name.startswith(".")]
    _assert_same_results(out, tiny_study[0])


@pytest.mark.sumo
@pytest.mark.parametrize(
    "damage, message",
    [
        ("study.json", "study.json cannot be read"),
        ("manifest.parquet", "manifest.parquet cannot be read"),
        ("run", "is missing or damaged"),
    ],
)
def test_a_damaged_study_directory_is_one_sentence_and_says_how_to_mend_it(
    tiny_study, tmp_path, damage, message
):
    """A damaged study.json, manifest or run directory: --resume and report give one
    sentence (exit 2), never a traceback; where the sentence says to remove the damaged
    manifest, --resume then takes every finished run over without running it again."""
    import shutil

    out = tmp_path / "damaged"
    shutil.copytree(tiny_study[0], out)
    if damage == "run":
        (out / "runs" / "low-p050-s1" / "vehicles.parquet").unlink()
    else:
        (out / damage).write_bytes(b"{not what it was")
    for args in (["study", "--out", str(out), "--resume", "-q"], ["report", str(out)]):
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 2 and "Traceback" not in result.output, result.output
        errors = [line for line in result.output.splitlines() if line.startswith("error: ")]
        assert len(errors) == 1 and message in errors[0] and errors[0].endswith(".")
        assert errors[0] == result.output.strip().splitlines()[-1]  # the last word
    if damage == "manifest.parquet":
        (out / damage).unlink()
        written = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/run.json")}
        result = CliRunner().invoke(app, ["study", "--out", str(out), "--resume", "-q"])
        assert result.exit_code == 0, result.output
        assert "6 of 6 runs already finished" in result.output
        assert (pq.read_table(out / "manifest.parquet").to_pandas()["status"] == "ok").all()
        assert {p: p.stat().st_mtime_ns for p in written} == written  # none simulated again


@pytest.mark.sumo
def test_dask_cluster_gives_the_results_of_the_local_pool(tiny_study, tmp_path):
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        manifest = _run_study(tmp_path / "dask", dask_address=cluster.scheduler_address)
    assert len(manifest) == 6 and (manifest["status"] == "ok").all()
    _assert_same_results(tmp_path / "dask", tiny_study[0])


ONE_RUN_CLI = ["--volumes", "low", "--penetrations", "0", "--seeds", "1", "--duration", "120"]
ONE_RUN_CLI += ["--warmup", "10", "-q"]


def _crash_on_dask(out: Path, baseline: Path, threads: int, error: str) -> None:
    """A study on a local Dask cluster whose runner kills its process at one grid point: that
    run is recorded as failed with ``error`` in the manifest and its log, the others finish,
    and a resume on the local pool completes the study with an undisturbed one's results."""
    import study_runners
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2 // threads, threads_per_worker=threads, processes=True, dashboard_address=None
    ) as cluster:
        manifest = _run_study(
            out, dask_address=cluster.scheduler_address, runner=study_runners.crashing_runner
        )
    manifest = manifest.set_index(["volume", "penetration"])
    lost = manifest.loc[("low", 50.0)]
    assert lost["status"] == "failed" and error in lost["error"], lost["error"]
    assert (manifest.drop(index=("low", 50.0))["status"] == "ok").all()
    assert error in (out / "logs" / "low-p050-s1.txt").read_text()
    store, resolved = open_study(out, None, resume=True)
    assert (execute_study(store, resolved, workers=2)["status"] == "ok").all()
    _assert_same_results(out, baseline)


@pytest.mark.sumo
def test_a_dask_worker_that_dies_fails_only_its_run(tiny_study, tmp_path):
    """A run that kills its Dask worker (one thread) every time: the scheduler gives up on it
    (Dask's KilledWorker) and it is recorded as failed; the rest as `_crash_on_dask` says."""
    import dask

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):  # give up at once
        _crash_on_dask(tmp_path / "lost", tiny_study[0], threads=1, error="KilledWorker")


@pytest.mark.sumo
def test_the_cli_runs_a_study_on_a_dask_scheduler_and_names_one_it_cannot_reach(tmp_path):
    """`cavcoord study --dask ADDRESS`: the command line's path to a cluster (a local one
    here), and one sentence (exit 2) for an address where no scheduler answers."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        args = ["study", "--out", str(tmp_path / "dask"), "--dask", cluster.scheduler_address]
        result = CliRunner().invoke(app, [*args, *ONE_RUN_CLI])
    assert result.exit_code == 0, result.output
    manifest = pq.read_table(tmp_path / "dask" / "manifest.parquet").to_pandas()
    assert len(manifest) == 1 and (manifest["status"] == "ok").all()
    args = ["study", "--out", str(tmp_path / "nowhere"), "--dask", "tcp://127.0.0.1:9"]
    result = CliRunner().invoke(app, [*args, *ONE_RUN_CLI])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert result.output.strip().splitlines()[-1] == (
        "error: cannot reach the Dask scheduler at tcp://127.0.0.1:9 (OSError)."
    )


def test_child_processes_run_tasks_reuse_children_and_report_a_death():
    """`cavcoord.children`, which a Dask worker with several threads hands its runs to: a
    task's value and its exception come back, a child is reused by the next task, two
    threads get two children, and a child that dies is replaced once, then reported."""
    import threading

    import study_runners

    from cavcoord.children import ChildDied, Children

    children = Children()
    try:
        first = children.call(study_runners.child_pid, None)
        assert first != os.getpid()
        assert children.call(study_runners.child_pid, None) == first  # reused
        with pytest.raises(ValueError, match="bad input 7"):
            children.call(study_runners.child_raises, "bad input 7")
        assert children.call(study_runners.child_pid, None) == first  # it survived that
        pids, barrier = [], threading.Barrier(2)

        def two_at_once() -> None:
            barrier.wait()
            pids.append(children.call(study_runners.child_pid, None))

        threads = [threading.Thread(target=two_at_once) for _ in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert len(set(pids)) == 2 and children.count() == 2
        with pytest.raises(ChildDied, match=r"died twice \(exit code 5\)"):
            children.call(study_runners.child_dies, None)
        assert children.count() == 1  # the dead ones are gone, the idle one is kept
        assert children.call(study_runners.child_pid, None) in pids
    finally:
        children.close()
    assert children.count() == 0


@pytest.mark.sumo
def test_a_dask_worker_with_two_threads_runs_two_simulations_with_the_local_results(
    tiny_study, tmp_path
):
    """Most clusters start workers with several threads: such a worker takes one run per
    thread, each in a child process of its own (libsumo holds one simulation per process),
    with the results of the local pool."""
    from distributed import Client, LocalCluster

    with LocalCluster(
        n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None
    ) as cluster:
        manifest = _run_study(tmp_path / "threads", dask_address=cluster.scheduler_address)
        with Client(cluster.scheduler_address) as client:  # the children are still there
            children = client.run(lambda: sys.modules["cavcoord.study"]._WORKER_CHILDREN.count())
    assert len(manifest) == 6 and (manifest["status"] == "ok").all()
    _assert_same_results(tmp_path / "threads", tiny_study[0])
    assert list(children.values()) == [2]  # one per thread, reused from run to run


@pytest.mark.sumo
def test_a_crash_on_a_two_thread_dask_worker_fails_only_its_run(tiny_study, tmp_path):
    """A run that kills its simulation process every time, on a worker with two threads: it
    is tried once more in a fresh child, then recorded as failed; the worker goes on, and the
    rest is as `_crash_on_dask` says."""
    _crash_on_dask(tmp_path / "crash", tiny_study[0], threads=2, error="died twice")


# ------------------------------------------------------------------------------ Python API


def test_the_python_api_reads_a_run_and_a_study_as_the_report_does(tiny_study, tmp_path):
    import cavcoord
    from cavcoord.api import ApiError

    out, manifest = tiny_study
    study = cavcoord.open_study(out)
    assert len(study.manifest) == len(manifest) and "runs finished" in repr(study)
    # the same figures and changes as the report's CSVs
    report_runs = pd.read_csv(out / "tables" / "per_run.csv")
    mine = study.per_run.drop(columns="variant")
    key = ["volume", "penetration", "seed", "kind"]
    merged = report_runs.merge(mine, on=key, suffixes=("_report", "_api"))
    assert len(merged) == len(report_runs) == len(mine)
    for column in ("fuel_economy_km_per_l", "travel_time_mean_s", "arrived"):
        assert (merged[f"{column}_report"] - merged[f"{column}_api"]).abs().max() < 1e-9
    report_changes = pd.read_csv(out / "tables" / "changes_per_run.csv")
    merged = report_changes.merge(study.changes, on=key, suffixes=("_report", "_api"))
    diff = merged["fuel_economy_change_pct_report"] - merged["fuel_economy_change_pct_api"]
    assert len(merged) == len(report_changes) and diff.abs().max() < 1e-9
    summary = study.summary("travel_time_change_pct")
    assert set(summary.columns) >= {"variant", "volume", "penetration", "mean", "ci_low"}
    # one run, its tables as stored
    run = study.run("low", 50, 1)
    assert run.folder == out / "runs" / "low-p050-s1"
    stored = pq.read_table(run.folder / "vehicles.parquet").to_pandas()
    pd.testing.assert_frame_equal(run.vehicles, stored)
    assert run.vehicles is run.vehicles  # read once
    assert run.scenario == study.scenario and run.meta["seed"] == 1
    assert len(run.trajectories) and len(run.events) and run.collisions.empty
    fuel = run.fuel_segments.groupby("vehicle_id")[["fuel_cruise_ml", "fuel_traction_ml"]].sum()
    served = run.vehicles.set_index("vehicle_id").loc[fuel.index, "fuel_ml"]
    assert (fuel.sum(axis=1) - served).abs().max() < 1e-6
    figures = run.metrics(study.definition.study.warmup_s).set_index("kind")
    expected = mine[(mine["volume"] == "low") & (mine["penetration"] == 50)].set_index("kind")
    assert figures.loc["all", "fuel_ml"] == pytest.approx(expected.loc["all", "fuel_ml"])
    assert run.coverage["zone"].iloc[-1] == "all"
    # bad directories are one sentence
    with pytest.raises(ApiError, match="holds no finished run"):
        cavcoord.open_run(tmp_path)
    with pytest.raises(ApiError, match="holds no study"):
        cavcoord.open_study(tmp_path)
    with pytest.raises(ApiError, match="no finished run of variant 'default', volume 'low', 30 %"):
        study.run("low", 30, 1)


def _browser() -> str | None:
    import shutil

    return next(
        (b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None
    )


@pytest.mark.skipif(_browser() is None, reason="no Chromium (.ci/run installs Debian's)")
def test_the_report_renders_in_a_real_browser(tiny_study, tmp_path):
    """report.html in headless Chromium at a laptop's width: it renders, it opens with the
    summary and the headline figures, every embedded image decodes, every link resolves."""
    import base64
    import html.parser
    import io

    import matplotlib.image as mpimg

    out, _ = tiny_study
    page = out / "report.html"
    shot = tmp_path / "report.png"
    subprocess.run(
        [
            _browser(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
            "--window-size=1280,2400", f"--screenshot={shot}", page.as_uri(),
        ],
        check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    pixels = mpimg.imread(shot)
    assert pixels.shape[1] == 1280 and pixels.shape[0] >= 2000
    # drawn: the top of the page has text and the figures below it colour
    top = pixels[:600, :, :3]
    assert (top < 0.5).mean() > 0.005 and pixels[..., :3].std() > 0.05

    class Links(html.parser.HTMLParser):
        def __init__(self):
            super().__init__()
            self.images, self.hrefs, self.ids = [], [], set()

        def handle_starttag(self, tag, attrs):
            attrs = dict(attrs)
            if "id" in attrs:
                self.ids.add(attrs["id"])
            if tag == "img":
                self.images.append(attrs["src"])
            if tag == "a" and "href" in attrs:
                self.hrefs.append(attrs["href"])

    text = page.read_text()
    links = Links()
    links.feed(text)
    assert len(links.images) == len(FIGURES)  # every figure once, F2 and F3 among them
    for src in links.images:
        kind, _, data = src.partition(",")
        assert kind == "data:image/png;base64"
        image = mpimg.imread(io.BytesIO(base64.b64decode(data)), format="png")
        assert image.shape[0] > 100 and image.shape[1] > 100
    for href in links.hrefs:
        if href.startswith("#"):
            assert href[1:] in links.ids, href
        else:
            assert (out / href).is_file(), href
    # the summary and the headline figures come before the contents and the tables
    order = [text.index(m) for m in ("id='summary'", "id='f-F2'", "id='contents'", "id='t-T1'")]
    assert order == sorted(order)


@pytest.mark.sumo
def test_the_figures_draw_the_studys_numbers(sixty_study, tmp_path, monkeypatch):
    """F2, F3 and F4 drawn from the study: their lines hold the change table's means and the
    runs' mean speed profiles (the figures are caught before they are saved)."""
    from cavcoord import report

    caught = {}

    def catch(fig, folder, name):
        caught[name] = fig
        return []

    monkeypatch.setattr(report, "_save", catch)
    results = report.gather(sixty_study)
    for draw in (report.figure_f2, report.figure_f3, report.figure_f4):
        draw(results, tmp_path)
    changes = {
        column: pd.read_csv(sixty_study / "tables" / f"{column.removesuffix('_pct')}.csv")
        for column in ("fuel_economy_change_pct", "travel_time_change_pct")
    }
    (line,) = caught["F2"].axes[0].lines[:1]
    at = dict(zip(line.get_xdata(), line.get_ydata(), strict=True))
    expected = changes["fuel_economy_change_pct"].set_index("penetration").loc[60.0, "mean"]
    assert at[60.0] == pytest.approx(expected, rel=1e-9) and expected != 0
    travel = caught["F3"].axes[1].lines[0]
    at = dict(zip(travel.get_xdata(), travel.get_ydata(), strict=True))
    expected = changes["travel_time_change_pct"].set_index("penetration").loc[60.0, "mean"]
    assert at[60.0] == pytest.approx(expected, rel=1e-9)
    lines = {ln.get_label(): ln for ln in caught["F4"].axes[0].lines}
    assert {"0 %", "60 %"} <= set(lines)
    profile = results.profiles
    profile = profile[(profile["penetration"] == 60.0) & (profile["kind"] == "all")]
    mean = profile.groupby("position_m")["speed_mps"].mean()
    drawn = pd.Series(lines["60 %"].get_ydata(), index=lines["60 %"].get_xdata())
    pd.testing.assert_series_equal(drawn, mean, check_names=False, check_index_type=False)
