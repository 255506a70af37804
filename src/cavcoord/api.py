"""Reading runs and studies back in Python, for notebooks: `open_run` and `open_study`.

    import cavcoord
    run = cavcoord.open_run("r100")
    run.vehicles.groupby("kind")["fuel_economy_km_per_l"].mean()
    study = cavcoord.open_study("study-paper")
    study.changes.query("kind == 'all' and penetration == 100")

Every table is a pandas DataFrame, read from the directory the first time it is asked for and
kept. A study's per-run figures and changes are those of the report (`cavcoord.metrics`, the
study's warm-up left out), computed from the finished runs' vehicles and events only.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import pandas as pd

from cavcoord.errors import UserError
from cavcoord.scenario import Scenario, scenario_from_dict

RUN_TABLES = (
    "vehicles",
    "trajectories",
    "events",
    "collisions",
    "fuel_segments",
    "safety",
    "encroachments",
)


class ApiError(UserError):
    """A run or study directory that cannot be read; the message is one sentence."""


def _read_parquet(path: Path) -> pd.DataFrame:
    import pyarrow.parquet as pq

    if not path.is_file():
        raise ApiError(f"{path} is missing: the directory holds no finished run.")
    return pq.read_table(path).to_pandas()


class Run:
    """A run directory (``cavcoord run --out DIR``, or one of a study's ``runs/``)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        if not (self.folder / "run.json").is_file():
            raise ApiError(f"{self.folder} holds no finished run (no run.json).")

    def __repr__(self) -> str:
        m = self.meta
        return (
            f"Run({str(self.folder)!r}: {m.get('volume')}, {m.get('penetration_pct')} %, "
            f"seed {m.get('seed')})"
        )

    @cached_property
    def meta(self) -> dict:
        """run.json: settings, versions, timings, counts and the coverage."""
        return json.loads((self.folder / "run.json").read_text())

    @cached_property
    def scenario(self) -> Scenario:
        """The resolved scenario the run used."""
        return scenario_from_dict(self.meta["scenario"], str(self.folder / "run.json"))

    @cached_property
    def vehicles(self) -> pd.DataFrame:
        """One row per scheduled vehicle (docs/outputs.md)."""
        return _read_parquet(self.folder / "vehicles.parquet")

    @cached_property
    def trajectories(self) -> pd.DataFrame:
        """Every vehicle's position, speed and acceleration at the record interval."""
        return _read_parquet(self.folder / "trajectories.parquet")

    @cached_property
    def events(self) -> pd.DataFrame:
        """One row per vehicle and zone it entered: plans, switches, coordination."""
        return _read_parquet(self.folder / "events.parquet")

    @cached_property
    def collisions(self) -> pd.DataFrame:
        """One row per colliding pair."""
        return _read_parquet(self.folder / "collisions.parquet")

    @cached_property
    def fuel_segments(self) -> pd.DataFrame:
        """Where each vehicle used its fuel: cruise and traction per piece of its route."""
        return _read_parquet(self.folder / "fuel_segments.parquet")

    @cached_property
    def safety(self) -> pd.DataFrame:
        """The surrogate safety measures per vehicle kind and zone (`cavcoord.safety`)."""
        return _read_parquet(self.folder / "safety.parquet")

    @cached_property
    def encroachments(self) -> pd.DataFrame:
        """The post-encroachment time of every vehicle that entered a shared merging zone
        after a vehicle of another approach."""
        return _read_parquet(self.folder / "encroachments.parquet")

    def metrics(self, warmup_s: float = 0.0) -> pd.DataFrame:
        """The run's figures per vehicle kind (`cavcoord.metrics.run_metrics`) for the test
        route's vehicles scheduled from ``warmup_s`` on."""
        from cavcoord.metrics import run_metrics

        return run_metrics(self.vehicles, self.events, warmup_s)

    @cached_property
    def coverage(self) -> pd.DataFrame:
        """The coordination coverage per zone (`cavcoord.metrics.coverage`)."""
        from cavcoord.metrics import coverage

        return coverage(self.events)


class Study:
    """A study directory (``cavcoord study --out DIR``)."""

    def __init__(self, folder: str | Path):
        from cavcoord.study import StudyStore

        self.folder = Path(folder)
        self._store = StudyStore(self.folder)
        if not self._store.exists():
            raise ApiError(f"{self.folder} holds no study (no study.json).")

    def __repr__(self) -> str:
        ok = int((self.manifest["status"] == "ok").sum())
        return f"Study({str(self.folder)!r}: '{self.definition.study.name}', {ok} runs finished)"

    @cached_property
    def definition(self):
        """The stored study and scenario (`cavcoord.study.ResolvedStudy`)."""
        return self._store.load_definition()

    @property
    def scenario(self) -> Scenario:
        """The study's scenario (that of its 'default' variant)."""
        return self.definition.scenario

    @cached_property
    def manifest(self) -> pd.DataFrame:
        """One row per grid point: variant, volume, penetration, seed, status, run_dir, ..."""
        return self._store.read_manifest()

    def run(self, volume: str, penetration: float, seed: int, variant: str | None = None) -> Run:
        """One finished run of the study."""
        from cavcoord.study import DEFAULT_VARIANT

        variant = DEFAULT_VARIANT if variant is None else variant
        m = self.manifest
        hit = m[
            (m["variant"] == variant)
            & (m["volume"] == volume)
            & (m["penetration"] == float(penetration))
            & (m["seed"] == int(seed))
            & (m["status"] == "ok")
        ]
        if hit.empty:
            raise ApiError(
                f"{self.folder} has no finished run of variant '{variant}', volume '{volume}', "
                f"{penetration:g} %, seed {seed}."
            )
        return Run(self._store.resolve(hit["run_dir"].iloc[0]))

    def runs(self) -> list[Run]:
        """Every finished run, in the manifest's order."""
        ok = self.manifest[self.manifest["status"] == "ok"]
        return [Run(self._store.resolve(d)) for d in ok["run_dir"]]

    @cached_property
    def per_run(self) -> pd.DataFrame:
        """Every finished run's figures per vehicle kind, with its variant, volume,
        penetration and seed, and its number of collisions (as the report's per_run.csv)."""
        from cavcoord.metrics import run_metrics

        warmup = self.definition.study.warmup_s
        frames = []
        for row in self.manifest[self.manifest["status"] == "ok"].itertuples(index=False):
            vehicles, events, collisions = self._store.read_run(row.run_dir)
            frames.append(
                run_metrics(vehicles, events, warmup).assign(
                    variant=row.variant,
                    volume=row.volume,
                    penetration=row.penetration,
                    seed=row.seed,
                    collisions=collisions,
                )
            )
        if not frames:
            raise ApiError(f"{self.folder} has no finished run.")
        return pd.concat(frames, ignore_index=True)

    @cached_property
    def changes(self) -> pd.DataFrame:
        """Every run's % changes against its baseline of the same variant, volume and seed
        (`cavcoord.metrics.changes_against_baseline`)."""
        from cavcoord.metrics import changes_against_baseline

        return changes_against_baseline(self.per_run)

    def summary(self, column: str = "fuel_economy_change_pct", kind: str = "all") -> pd.DataFrame:
        """Mean, sd and 95 % interval over seeds of a change column per variant, volume and
        penetration, for one vehicle kind."""
        from cavcoord.metrics import summarise

        part = self.changes[self.changes["kind"] == kind]
        return summarise(part, column, by=("variant", "volume", "penetration"))


def open_run(folder: str | Path) -> Run:
    """A run directory's tables and settings as a `Run`."""
    return Run(folder)


def open_study(folder: str | Path) -> Study:
    """A study directory's manifest, runs, figures and changes as a `Study`."""
    return Study(folder)
