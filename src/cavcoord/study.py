"""The penetration study: a grid of runs, executed in parallel, stored so that nothing is lost.

A study file (TOML) names a scenario and the grid: volumes x penetration rates x seeds, plus
the duration, the warm-up time excluded from the metrics, and the trajectory record interval.
`execute_study` runs every grid point as one run directory (`cavcoord.simulation`) under
``DIR/runs/``, in a local process pool or on a Dask cluster through the same
`concurrent.futures` interface, and keeps ``DIR/manifest.parquet`` with one row per grid
point, rewritten atomically after every finished run. ``resume`` runs only what is missing.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
import multiprocessing
import os
import resource
import shutil
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import Field, field_validator, model_validator

from cavcoord.children import ChildDied, Children
from cavcoord.errors import UserError
from cavcoord.scenario import (
    Scenario,
    ScenarioError,
    _Frozen,
    load_scenario,
    read_toml_spec,
    scenario_from_dict,
    validate_model,
    with_overrides_table,
    with_policy,
    with_settings,
)
from cavcoord.simulation import MAX_SEED, RunConfig, RunError, finished_run_meta

STUDY_FORMAT_VERSION = "1"
DEFAULT_VARIANT = "default"
"""The variant every study has: its scenario as it is, without overrides."""
MANIFEST_COLUMNS = {
    "variant": pa.string(),
    "volume": pa.string(),
    "penetration": pa.float64(),
    "seed": pa.int64(),
    "status": pa.string(),
    "run_dir": pa.string(),
    "wall_s": pa.float64(),
    "error": pa.string(),
    "worker_peak_rss_mb": pa.float64(),
}


class StudyError(UserError):
    """A study file, option or directory that cannot be used; the message is one sentence."""


class Variant(_Frozen):
    """A variant of a study's scenario: a name and a table of overrides (``set``)."""

    name: str = Field(
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
        max_length=60,
        description="short name (letters, digits, '_', '.', '-'); 'default' is the scenario itself",
    )
    description: str = Field("", description="what the variant changes")
    set: dict[str, Any] = Field(
        default_factory=dict,
        description='scenario overrides: "SECTION.KEY" = value, validated like the file',
    )


class Study(_Frozen):
    """A penetration-rate sweep: scenario, grid and run settings, and optional variants.

    Every variant runs the whole grid on the same seeds (common random numbers: a seed draws
    the same arrivals and CAV assignments in every variant, unless the variant changes the
    demand). The scenario itself always runs too, as the variant 'default'.
    """

    name: str = Field(min_length=1, description="short name of the study")
    description: str = Field("", description="what the study is for")
    scenario: str = Field(
        "mcity",
        min_length=1,
        description="built-in scenario name, or a TOML file (relative to the study file)",
    )
    volumes: list[str] = Field(
        ["high", "medium", "low"], min_length=1, description="volume levels of the scenario"
    )
    penetrations_pct: list[float] = Field(
        [float(p) for p in range(0, 101, 10)],
        min_length=1,
        description="CAV penetration rates [%]; the baseline 0 is always added",
    )
    seeds: int = Field(5, ge=1, description="number of seeds per grid point")
    first_seed: int = Field(1, ge=0, description="the seeds are first_seed, first_seed + 1, ...")
    duration_s: float = Field(3600.0, gt=0, description="simulated time per run [s]")
    warmup_s: float = Field(
        300.0, ge=0, description="vehicles scheduled before this time are left out of metrics [s]"
    )
    record_interval_s: float = Field(
        1.0, gt=0, description="trajectory sampling interval kept on disk [s]"
    )
    run_timeout_s: float | None = Field(
        None,
        gt=0,
        description="wall time after which a run is stopped and recorded as failed [s]; "
        "none if unset (not part of the study's identity: a resume may change it)",
    )
    variants: list[Variant] = Field(
        default_factory=list,
        description="variants of the scenario, each run on the whole grid besides 'default'",
    )

    @field_validator("variants")
    @classmethod
    def _variant_names(cls, values: list[Variant]) -> list[Variant]:
        seen: set[str] = {DEFAULT_VARIANT}
        for variant in values:
            if variant.name in seen:
                raise ValueError(
                    f"variant name '{variant.name}' is "
                    + ("reserved" if variant.name == DEFAULT_VARIANT else "used twice")
                )
            seen.add(variant.name)
        return values

    @field_validator("penetrations_pct")
    @classmethod
    def _penetrations(cls, values: list[float]) -> list[float]:
        for value in values:
            if not 0 <= value <= 100:
                raise ValueError(f"penetration {value:g} is outside 0-100")
        return sorted({0.0, *(float(v) for v in values)})

    @field_validator("volumes")
    @classmethod
    def _volumes(cls, values: list[str]) -> list[str]:
        return list(dict.fromkeys(values))  # without repeats, in the given order

    @model_validator(mode="after")
    def _consistent(self) -> Study:
        if self.warmup_s >= self.duration_s:
            raise ValueError(
                f"warmup_s ({self.warmup_s:g} s) must be shorter than duration_s "
                f"({self.duration_s:g} s)"
            )
        if self.first_seed + self.seeds - 1 > MAX_SEED:
            raise ValueError(f"seeds must stay below {MAX_SEED + 1} (SUMO's seed range)")
        return self


@dataclass(frozen=True)
class GridPoint:
    """One run of a study."""

    volume: str
    penetration: float
    seed: int
    variant: str = DEFAULT_VARIANT

    @property
    def name(self) -> str:
        """The run directory's name, e.g. ``high-p050-s1`` or ``high-p012.5-s1``, and
        ``idm__high-p050-s1`` for the variant ``idm``.

        The rate is written exactly (the shortest repr of the float), so two different rates
        never share a directory.
        """
        whole, _, fraction = repr(float(self.penetration)).partition(".")
        rate = whole.zfill(3) + ("" if fraction in ("", "0") else f".{fraction}")
        prefix = "" if self.variant == DEFAULT_VARIANT else f"{self.variant}__"
        return f"{prefix}{self.volume}-p{rate}-s{self.seed}"


@dataclass(frozen=True)
class ResolvedStudy:
    """A study with its scenario loaded and checked against it."""

    study: Study
    scenario: Scenario

    @cached_property
    def variants(self) -> dict[str, Scenario]:
        """The scenario of every variant, 'default' (the scenario itself) first."""
        out = {DEFAULT_VARIANT: self.scenario}
        for variant in self.study.variants:
            source = f"study '{self.study.name}', variant '{variant.name}'"
            try:
                out[variant.name] = with_overrides_table(self.scenario, variant.set, source)
            except ScenarioError as exc:
                raise StudyError(str(exc)) from None
        return out

    def grid(self) -> list[GridPoint]:
        """Every grid point, in the study's order (variant, volume, penetration, seed)."""
        s = self.study
        return [
            GridPoint(volume, penetration, seed, variant)
            for variant in self.variants
            for volume in s.volumes
            for penetration in s.penetrations_pct
            for seed in range(s.first_seed, s.first_seed + s.seeds)
        ]

    def run_config(self, point: GridPoint) -> RunConfig:
        """The `cavcoord.simulation.RunConfig` of one grid point."""
        return RunConfig(
            scenario=self.variants[point.variant],
            volume=point.volume,
            penetration_pct=point.penetration,
            seed=point.seed,
            duration_s=self.study.duration_s,
            record_interval_s=self.study.record_interval_s,
        )

    def identity(self) -> dict:
        """What a resumed study must share with the stored one."""
        data = self.study.model_dump(mode="json")
        data.pop("scenario")  # a name or path; the content is what counts
        data.pop("description")
        data.pop("run_timeout_s")  # how long a run may take changes no result
        data["scenario_hash"] = self.scenario.content_hash()
        return data


def load_study(spec: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Study:
    """Load a built-in study by name or a TOML file, with command-line ``overrides`` applied."""
    data, source, base = read_toml_spec(
        "paper" if spec is None else spec, "studies", "study", StudyError
    )
    scenario = data.get("scenario")
    if base is not None and isinstance(scenario, str) and Path(scenario).suffix:
        data["scenario"] = str(base / scenario)
    if overrides:
        data.update({k: v for k, v in overrides.items() if v is not None})
        source = f"{source} with the command-line options"
    return validate_model(Study, data, source, StudyError)


def with_overrides(
    stored: ResolvedStudy,
    overrides: dict[str, Any],
    policy: str | None = None,
    settings: Sequence[str] | None = None,
) -> ResolvedStudy:
    """A stored study with command-line ``overrides`` applied (for ``--resume`` with options)."""
    given = {k: v for k, v in overrides.items() if v is not None}
    data = {**stored.study.model_dump(mode="json"), **given}
    source = "the stored study with the command-line options"
    study = validate_model(Study, data, source, StudyError)
    scenario = None if "scenario" in given else stored.scenario
    return resolve_study(study, scenario, policy, settings)


def resolve_study(
    study: Study,
    scenario: Scenario | None = None,
    policy: str | None = None,
    settings: Sequence[str] | None = None,
) -> ResolvedStudy:
    """Load the study's scenario (unless given), with the coordination ``policy`` and the
    scenario ``settings`` (``--set``) if given, and check the volumes exist in it."""
    if scenario is None:
        try:
            scenario = load_scenario(study.scenario)
        except ScenarioError as exc:
            raise StudyError(f"study '{study.name}': {exc}") from None
    scenario = with_policy(with_settings(scenario, settings), policy)
    resolved = ResolvedStudy(study, scenario)
    for name, variant in resolved.variants.items():
        missing = [v for v in study.volumes if v not in variant.demand.volumes]
        if missing:
            where = "" if name == DEFAULT_VARIANT else f" in variant '{name}'"
            raise StudyError(
                f"study '{study.name}': volume '{missing[0]}' is not defined by scenario "
                f"'{variant.name}'{where} (it has {', '.join(variant.demand.volumes)})."
            )
    # the run settings (e.g. a record interval that is no whole multiple of the step) are
    # checked before any run starts, by the same test every run makes, in every variant (one
    # may change the step)
    first = resolved.grid()[0]
    for name in resolved.variants:
        try:
            resolved.run_config(replace(first, variant=name))
        except RunError as exc:
            where = "" if name == DEFAULT_VARIANT else f", variant '{name}'"
            raise StudyError(f"study '{study.name}'{where}: {exc}") from None
    return resolved


# --------------------------------------------------------------------------- one grid point


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs to produce one grid point's run directory."""

    config: RunConfig
    run_dir: str  # absolute; a cluster needs a file system that every worker shares
    log_file: str = ""  # where a failed run's traceback goes (absolute), if anywhere
    variant: str = DEFAULT_VARIANT  # the study variant the run belongs to

    @property
    def point(self) -> GridPoint:
        """The grid point the run stands for."""
        c = self.config
        return GridPoint(c.volume, c.penetration_pct, c.seed, self.variant)


def manifest_row(
    point: GridPoint,
    run_dir: str,
    status: str,
    wall_s: float = math.nan,
    error: str = "",
    worker_peak_rss_mb: float = math.nan,
) -> dict:
    """One row of manifest.parquet."""
    return {
        "variant": point.variant,
        "volume": point.volume,
        "penetration": float(point.penetration),
        "seed": int(point.seed),
        "status": status,
        "run_dir": run_dir,
        "wall_s": wall_s,
        "error": error,
        "worker_peak_rss_mb": worker_peak_rss_mb,
    }


def _error_text(exc: BaseException) -> str:
    """An exception as one line for the manifest."""
    return (" ".join(f"{type(exc).__name__}: {exc}".split()) or type(exc).__name__)[:1000]


Runner = Callable[[RunTask], dict]


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


LOG_WRITTEN = "log_written"  # a runner's row says it wrote this attempt's log (not kept)


def run_task(task: RunTask) -> dict:
    """Run one grid point into its directory; return its manifest row (never raises), with
    `LOG_WRITTEN` true if it wrote a traceback to the task's log file."""
    from cavcoord.simulation import run_to_directory

    started = time.perf_counter()
    wrote = False
    try:
        run_to_directory(task.config, Path(task.run_dir))
    except Exception as exc:  # a failed run is recorded, and must not stop the others
        if task.log_file:
            wrote = _write_log(Path(task.log_file), traceback.format_exc())
        status, error = "failed", _error_text(exc)
    else:
        status, error = "ok", ""
    wall_s = time.perf_counter() - started
    row = manifest_row(task.point, task.run_dir, status, wall_s, error, _peak_rss_mb())
    return {**row, LOG_WRITTEN: wrote}


def _write_log(path: Path, text: str) -> bool:
    """Write a log; False if it could not be (the manifest still holds the error)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError:
        return False
    return True


# ------------------------------------------------------------------------------ the store


class StudyStore:
    """A study directory: study.json, manifest.parquet, runs/, logs/ (see the README)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.runs = self.folder / "runs"
        self.manifest_path = self.folder / "manifest.parquet"
        self.definition_path = self.folder / "study.json"

    def run_dir(self, point: GridPoint) -> Path:
        """The absolute run directory of a grid point."""
        return (self.runs / point.name).resolve()

    def relative_run_dir(self, point: GridPoint) -> str:
        """The run directory as the manifest keeps it: relative to the study directory."""
        return f"{self.runs.name}/{point.name}"

    def resolve(self, run_dir: str) -> Path:
        """A manifest's run directory (relative to the study directory) as a path."""
        return self.folder / run_dir

    def read_run(self, run_dir: str) -> tuple[pd.DataFrame, pd.DataFrame, int]:
        """A finished run's vehicles and events, and its number of collisions; a missing or
        damaged run directory is one sentence."""
        folder = self.resolve(run_dir)
        try:
            vehicles = pq.read_table(folder / "vehicles.parquet").to_pandas()
            events = pq.read_table(folder / "events.parquet").to_pandas()
            collisions = pq.read_metadata(folder / "collisions.parquet").num_rows
        except OSError:
            raise damaged_run(folder) from None
        return vehicles, events, collisions

    def log_path(self, point: GridPoint) -> Path:
        """Where a failed run's traceback (or a crashed worker's error) is kept."""
        return (self.folder / "logs" / f"{point.name}.txt").resolve()

    def task(self, resolved: ResolvedStudy, point: GridPoint) -> RunTask:
        """A grid point's task, with its run directory and log file in this store."""
        return RunTask(
            resolved.run_config(point),
            str(self.run_dir(point)),
            str(self.log_path(point)),
            point.variant,
        )

    def exists(self) -> bool:
        return self.definition_path.is_file()

    def save_definition(self, resolved: ResolvedStudy) -> None:
        data = {
            "format_version": STUDY_FORMAT_VERSION,
            "study": resolved.study.model_dump(mode="json"),
            "scenario": resolved.scenario.stored_data(),
        }
        _write_atomic(self.definition_path, json.dumps(data, indent=2, sort_keys=True) + "\n")

    def load_definition(self) -> ResolvedStudy:
        try:
            data = json.loads(self.definition_path.read_text())
            version = data["format_version"]
            study = Study.model_validate(data["study"])
            scenario = scenario_from_dict(data["scenario"], str(self.definition_path))
        except (OSError, ValueError, KeyError) as exc:
            raise StudyError(
                f"{self.definition_path} cannot be read ({type(exc).__name__}): "
                "the study directory is damaged."
            ) from None
        if version != STUDY_FORMAT_VERSION:
            raise StudyError(
                f"{self.definition_path} is in study format {version}, this cavcoord writes "
                f"format {STUDY_FORMAT_VERSION}: start the study afresh in another --out."
            )
        return ResolvedStudy(study, scenario)

    def read_manifest(self) -> pd.DataFrame:
        if not self.manifest_path.is_file():
            return _empty_manifest()
        try:
            manifest = pq.read_table(self.manifest_path).to_pandas()
        except (pa.ArrowException, OSError) as exc:
            raise StudyError(
                f"{self.manifest_path} cannot be read ({type(exc).__name__}): remove it and "
                "resume the study with --resume, which takes the finished runs over from their "
                "directories."
            ) from None
        if "variant" not in manifest:  # written before studies had variants
            manifest.insert(0, "variant", DEFAULT_VARIANT)
        return manifest

    def write_manifest(self, rows: list[dict]) -> None:
        table = pa.Table.from_pylist(rows, schema=pa.schema(MANIFEST_COLUMNS))
        staging = self.manifest_path.with_name(f".{self.manifest_path.name}.partial")
        pq.write_table(table, staging)
        os.replace(staging, self.manifest_path)

    def finished_run(self, point: GridPoint, resolved: ResolvedStudy) -> dict | None:
        """The manifest row of a run directory that already holds this grid point's run."""
        meta = finished_run_meta(self.run_dir(point), resolved.run_config(point))
        if meta is None:
            return None
        return manifest_row(point, self.relative_run_dir(point), "ok", meta.get("wall_s", math.nan))

    def remove_stale_staging(self) -> None:
        """Half-written runs of an interrupted study (hidden staging folders)."""
        if not self.runs.is_dir():
            return
        for path in self.runs.iterdir():
            if path.name.startswith(".") and ".partial-" in path.name:
                shutil.rmtree(path, ignore_errors=True)


def damaged_run(folder: Path) -> StudyError:
    """The error for a manifest's run directory that cannot be read."""
    return StudyError(
        f"run directory {folder} of the manifest is missing or damaged: remove it and finish "
        "the study with --resume."
    )


def _empty_manifest() -> pd.DataFrame:
    return pa.table({k: pa.array([], type=t) for k, t in MANIFEST_COLUMNS.items()}).to_pandas()


def _write_atomic(path: Path, text: str) -> None:
    staging = path.with_name(f".{path.name}.partial")
    staging.write_text(text)
    os.replace(staging, path)


# ---------------------------------------------------------------------------- execution


def prepare_study(
    out: Path,
    spec: str | Path | None,
    overrides: dict[str, Any],
    resume: bool,
    policy: str | None = None,
    settings: Sequence[str] | None = None,
) -> tuple[StudyStore, ResolvedStudy]:
    """What ``cavcoord study`` runs: a new study from ``spec`` (a built-in name or file, with
    the command-line ``overrides``, the coordination ``policy`` and the scenario ``settings``),
    or on ``resume`` the stored one. Options given with ``--resume`` apply to the stored
    study, so only real changes make it a different one."""
    store = StudyStore(out)
    if resume and spec is None:
        stored = store.load_definition() if store.exists() else None
        resolved = None
        given = any(v is not None for v in overrides.values()) or policy is not None
        if stored is not None and (given or settings):
            resolved = with_overrides(stored, overrides, policy, settings)
        return _open_store(store, resolved, resume, stored)
    study = load_study(spec, overrides)
    return _open_store(store, resolve_study(study, policy=policy, settings=settings), resume)


def open_study(
    out: Path, resolved: ResolvedStudy | None, resume: bool
) -> tuple[StudyStore, ResolvedStudy]:
    """Prepare the study directory; on resume, check the study matches the stored one."""
    return _open_store(StudyStore(out), resolved, resume)


def _open_store(
    store: StudyStore,
    resolved: ResolvedStudy | None,
    resume: bool,
    stored: ResolvedStudy | None = None,
) -> tuple[StudyStore, ResolvedStudy]:
    """`open_study` on a store, with its definition if the caller has read it already."""
    out = store.folder
    if store.exists():
        if not resume:
            raise StudyError(
                f"{out} already holds a study: add --resume to finish it, or choose another --out."
            )
        if stored is None:
            stored = store.load_definition()
        if resolved is None:
            return store, stored
        mine, theirs = resolved.identity(), stored.identity()
        if mine != theirs:
            differing = ", ".join(k for k in mine if mine[k] != theirs.get(k))
            raise StudyError(
                f"{out} holds a different study ({differing} differ): resume it without "
                "options that change it, or choose another --out."
            )
        return store, resolved  # the same study; fields outside its identity as given
    if resume:
        raise StudyError(f"{out} holds no study to resume: leave out --resume to start one.")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise StudyError(f"{out} exists and is not an empty directory: choose another --out.")
    assert resolved is not None
    out.mkdir(parents=True, exist_ok=True)
    store.save_definition(resolved)
    return store, resolved


def _longest_first(points: Iterable[GridPoint], resolved: ResolvedStudy) -> list[GridPoint]:
    """Order the runs so the slow ones (heavy traffic, many CAVs) start first."""

    def load(point: GridPoint) -> tuple[float, float]:
        rates = resolved.variants[point.variant].road_rates_vph(point.volume)
        return (-sum(rates.values()), -point.penetration)

    return sorted(points, key=load)


ProgressHook = Callable[[dict, int, int], None]


def execute_study(
    store: StudyStore,
    resolved: ResolvedStudy,
    workers: int = 1,
    dask_address: str | None = None,
    runner: Runner = run_task,
    on_result: ProgressHook | None = None,
    on_start: Callable[[int, int], None] | None = None,
) -> pd.DataFrame:
    """Run every missing grid point; return the manifest (one row per grid point).

    Runs go to a local process pool of ``workers`` processes, or to the Dask scheduler at
    ``dask_address``; either way through a `concurrent.futures` executor with at most as
    many runs in flight as there are workers, so the store always knows what is running.
    A finished run is written to the manifest at once; an interruption (KeyboardInterrupt)
    cancels what has not started and keeps every finished run.
    """
    with _StudyLock(store):
        sweep = _Sweep(store, resolved)
        if on_start is not None:
            on_start(len(sweep.grid) - len(sweep.todo), len(sweep.grid))
        if sweep.todo:
            sweep.run(_Pool(workers, dask_address), runner, on_result)
        return store.read_manifest()


class _Sweep:
    """The rows of one study's manifest while its missing runs execute."""

    def __init__(self, store: StudyStore, resolved: ResolvedStudy):
        self.store = store
        self.grid = resolved.grid()
        self.rows: dict[GridPoint, dict] = {}
        previous = store.read_manifest()
        by_point = {
            GridPoint(r.volume, float(r.penetration), int(r.seed), r.variant): r._asdict()
            for r in previous.itertuples(index=False)
        }
        for point in self.grid:
            # A finished run is one whose directory holds this grid point's run, whether or
            # not the manifest got to record it before the study stopped.
            finished = store.finished_run(point, resolved)
            row = by_point.get(point)
            if finished is not None:
                self.rows[point] = row if row is not None and row["status"] == "ok" else finished
            elif row is not None and row["status"] == "failed":
                self.rows[point] = row  # kept in the manifest until its rerun replaces it
            if self.rows.get(point, {}).get("status") == "ok":
                # an older failure's log: the rerun succeeded, the study stopped before recording it
                store.log_path(point).unlink(missing_ok=True)
        store.remove_stale_staging()
        store.runs.mkdir(parents=True, exist_ok=True)
        self.todo = _longest_first(
            [p for p in self.grid if self.rows.get(p, {}).get("status") != "ok"], resolved
        )
        self.tasks = {point: store.task(resolved, point) for point in self.todo}
        self.timeout_s = resolved.study.run_timeout_s
        self.write()

    def write(self) -> None:
        self.store.write_manifest([self.rows[p] for p in self.grid if p in self.rows])

    def record(self, point: GridPoint, future: cf.Future) -> None:
        """Keep a finished attempt's row, and make logs/ describe that latest attempt.

        A failed attempt's log is the traceback the worker wrote over any older log; when
        the worker wrote none (it died, the runner raised outside the run or is one that
        writes no logs, or the write failed), the error, written here over an earlier
        attempt's log. An attempt that succeeds removes the log of an earlier failure, so
        logs/ holds a log only for runs that failed last.
        """
        row = dict(_row_of(future, self.tasks[point]))
        wrote = row.pop(LOG_WRITTEN, False)
        log = self.store.log_path(point)
        if row["status"] == "ok":
            log.unlink(missing_ok=True)
        elif not wrote:
            _write_log(log, row["error"] + "\n")
        self.rows[point] = {**row, "run_dir": self.store.relative_run_dir(point)}

    def _stop_overdue(self, pool, in_flight, started) -> list[GridPoint]:
        """Record every run in flight longer than the study's run_timeout_s as failed and
        stop it. A local pool's workers are killed (all of them: a process pool cannot stop
        one task), and the other runs in flight go back to the front of the queue, as they
        would after any restart; a Dask worker's run is cancelled if it has not started (a
        running one finishes in its worker, and its result is ignored)."""
        now = time.monotonic()
        stopped = []
        for future, point in list(in_flight.items()):
            if now - started[future] < self.timeout_s:
                continue
            del in_flight[future]
            future.cancel()
            error = (
                f"stopped after {self.timeout_s:g} s of wall time (the study's run_timeout_s); "
                "raise it (cavcoord study --run-timeout) and resume the study to rerun it"
            )
            task = self.tasks[point]
            row = manifest_row(point, task.run_dir, "failed", now - started[future], error)
            _write_log(self.store.log_path(point), error + "\n")
            self.rows[point] = {**row, "run_dir": self.store.relative_run_dir(point)}
            stopped.append(point)
        if stopped and pool.local:
            pool.kill()
            self.store.remove_stale_staging()  # what the killed runs had half written
        return stopped

    def run(self, pool: _Pool, runner: Runner, on_result: ProgressHook | None) -> None:
        """Fill the workers, record each result as it comes."""
        pending = list(self.todo)
        broken: dict[GridPoint, int] = {}
        in_flight: dict[cf.Future, GridPoint] = {}
        started: dict[cf.Future, float] = {}  # when each run was handed to a free worker
        try:
            while pending or in_flight:
                while pending and len(in_flight) < pool.slots:
                    if any(p in broken for p in in_flight.values()):
                        break  # a crash suspect runs alone
                    if pending[0] in broken and in_flight:
                        break
                    try:
                        future = pool.submit(runner, self.tasks[pending[0]])
                    except BrokenProcessPool:
                        break  # a worker died just now; the runs in flight report it below
                    in_flight[future] = pending.pop(0)
                    started[future] = time.monotonic()
                if not in_flight:
                    pool.restart()  # broken before anything could be submitted
                    continue
                wait_s = None
                if self.timeout_s is not None:
                    first_deadline = min(started[f] for f in in_flight) + self.timeout_s
                    wait_s = max(first_deadline - time.monotonic(), 0.0)
                done, _ = cf.wait(in_flight, timeout=wait_s, return_when=cf.FIRST_COMPLETED)
                finished_now = []
                restart = False
                if not done:  # a run is past the study's run_timeout_s (or about to be)
                    finished_now = self._stop_overdue(pool, in_flight, started)
                    restart = pool.local and bool(finished_now)
                for future in done:
                    point = in_flight.pop(future)
                    if isinstance(future.exception(), BrokenProcessPool):
                        # A local worker died (killed, out of memory, a crash in SUMO); the
                        # pool fails every run in flight with it. Each of them is tried once
                        # more, alone, so a second crash is its own and only then recorded.
                        restart = True
                        broken[point] = broken.get(point, 0) + 1
                        if broken[point] < 2:
                            pending.insert(0, point)
                            continue
                    self.record(point, future)
                    finished_now.append(point)
                if restart:
                    for future, point in list(in_flight.items()):
                        pending.insert(0, point)
                        del in_flight[future]
                    pool.restart()
                for future in [f for f in started if f not in in_flight]:
                    del started[future]
                self.write()
                if on_result is not None:
                    finished = len(self.grid) - len(pending) - len(in_flight)
                    for point in finished_now:
                        on_result(self.rows[point], finished, len(self.grid))
        except BaseException:
            for future in in_flight:
                future.cancel()
            # Wait for the runs already running (a local pool cannot stop them; on Ctrl-C
            # they stop themselves), then keep every one that finished.
            pool.close(cancel=True)
            for future, point in in_flight.items():
                if future.done() and not future.cancelled() and future.exception() is None:
                    self.record(point, future)
            self.write()
            raise
        pool.close()


class _StudyLock:
    """One study process per directory: an exclusive lock on DIR/.lock while runs execute."""

    def __init__(self, store: StudyStore):
        self._path = store.folder / ".lock"
        self._file = None

    def __enter__(self) -> _StudyLock:
        import fcntl

        self._file = open(self._path, "w")  # noqa: SIM115 - held until __exit__
        try:
            fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._file.close()
            raise StudyError(
                f"{self._path.parent} is in use by another cavcoord study process: wait for it "
                "or stop it first."
            ) from None
        return self

    def __exit__(self, *exc) -> None:
        assert self._file is not None
        self._file.close()


def _end_with_parent() -> None:
    """In a local worker: die with the study process (Linux), so that a killed study leaves
    no orphan simulation writing into its directory while it is resumed."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: orphans finish their run and exit
        pass


class _Pool:
    """A local process pool or a Dask cluster, both as a `concurrent.futures.Executor`."""

    def __init__(self, workers: int, dask_address: str | None):
        self._workers = workers
        self._client = None
        self.local = dask_address is None
        if dask_address is None:
            self.slots = workers
            self._executor = self._local()
            return
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - a dependency
            raise StudyError("--dask needs the 'distributed' package.") from None
        try:
            self._client = Client(dask_address, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise StudyError(
                f"cannot reach the Dask scheduler at {dask_address} ({type(exc).__name__})."
            ) from None
        threads = self._client.nthreads()
        if not threads:
            self._client.close()
            raise StudyError(f"the Dask scheduler at {dask_address} has no workers.")
        self.slots = sum(threads.values())  # one run per thread (`_on_dask_worker`)
        self._executor = self._client.get_executor(pure=False)

    def _local(self) -> cf.Executor:
        # spawn: a fresh interpreter per worker; forking a parent with threads (the progress
        # bar, Arrow's pools) can deadlock.
        return cf.ProcessPoolExecutor(
            max_workers=self._workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_end_with_parent,
        )

    def submit(self, fn: Runner, task: RunTask) -> cf.Future:
        if self._client is not None:
            return self._executor.submit(_on_dask_worker, fn, task)
        return self._executor.submit(fn, task)

    def kill(self) -> None:
        """Kill the local pool's worker processes (a run past its timeout cannot be stopped
        any other way); the runs in flight then fail with BrokenProcessPool."""
        # (ProcessPoolExecutor keeps its processes in a private mapping; there is no public
        # way to stop one task)
        for process in list(getattr(self._executor, "_processes", {}).values()):
            process.kill()

    def restart(self) -> None:
        """A fresh local pool after a worker died (a Dask executor never breaks this way)."""
        assert self._client is None, "only a local pool is restarted"
        self._executor.shutdown(wait=False, cancel_futures=True)
        self._executor = self._local()

    def close(self, cancel: bool = False) -> None:
        if self._client is not None:
            # Dask's executor cancels everything when not waiting.
            self._executor.shutdown(wait=not cancel)
            self._client.close()
        else:
            self._executor.shutdown(wait=True, cancel_futures=cancel)


def _on_dask_worker(runner: Runner, task: RunTask) -> dict:
    """One run as a Dask worker executes it: in the worker's own process if the worker has
    one thread (as a local pool's worker does), else in a child process of the worker
    (`cavcoord.children`), one per thread, since libsumo holds one simulation per process."""
    from distributed import get_worker

    try:
        threads = get_worker().state.nthreads
    except ValueError:  # called outside a worker (a direct call): run it here
        threads = 1
    if threads == 1:
        return runner(task)
    try:
        return _WORKER_CHILDREN.call(runner, task)
    except ChildDied as exc:
        return manifest_row(task.point, task.run_dir, "failed", error=str(exc))


_WORKER_CHILDREN = Children()  # a Dask worker's child processes (none until it needs one)


def _row_of(future: cf.Future, task: RunTask) -> dict:
    """The manifest row a finished future stands for; a crashed worker is a failed run."""
    try:
        return future.result()
    except BaseException as exc:  # the worker died, was interrupted, or the cluster lost it
        return manifest_row(task.point, task.run_dir, "failed", error=_error_text(exc))
