"""Helpers shared by the benchmark scripts."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq
import sumolib

REPO = Path(__file__).resolve().parent.parent


def worktree(revision: str, where: Path) -> Path:
    """A detached git worktree of this repository at ``revision``, in ``where``."""
    subprocess.run(
        ["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(where), revision],
        check=True,
    )
    return where


def remove_worktree(where: Path) -> None:
    command = ["git", "-C", str(REPO), "worktree", "remove", "--force", str(where)]
    subprocess.run(command, check=False)


def timed(command: list[str], env: dict[str, str] | None = None) -> tuple[float, float]:
    """Wall time [s] and peak resident memory [MB] of a child process (``env``: its
    environment, default ours).

    The child's stderr goes to a file, not a pipe, so that a run printing many SUMO warnings
    cannot block on a full pipe while we wait for it.
    """
    with tempfile.TemporaryFile() as errors:
        start = time.perf_counter()
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=errors, env=env)
        _, status, usage = os.wait4(process.pid, 0)
        wall = time.perf_counter() - start
        if os.waitstatus_to_exitcode(status) != 0:
            errors.seek(0)
            raise SystemExit(f"command failed: {' '.join(command)}: {errors.read().decode()}")
    return wall, usage.ru_maxrss / 1024.0


def finished_manifest(out: Path):
    """The manifest of the study in ``out`` as a DataFrame; exits if any run failed."""
    manifest = pq.read_table(Path(out) / "manifest.parquet").to_pandas()
    if not (manifest["status"] == "ok").all():
        raise SystemExit(f"failed runs in {out}: {manifest['error'].tolist()}")
    return manifest


def timed_study(command: list[str], out: Path):
    """Run a `cavcoord study` command writing to ``out``: its wall time [s] and its finished
    manifest (exits if any run failed)."""
    wall, _ = timed(command)
    return wall, finished_manifest(out)


def vehicle_steps(tripinfo: Path, step_s: float) -> int:
    """Vehicle-steps of a SUMO run from its tripinfo (unfinished trips included)."""
    trips = sumolib.xml.parse_fast(str(tripinfo), "tripinfo", ["id", "duration"])
    return int(round(sum(float(t.duration) / step_s for t in trips)))
