"""cavcoord run --gui: sumo-gui on an Xvfb display, checked on its own screenshot."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from cavcoord.control.layer import Mode
from cavcoord.gui import COLOURS, state_of
from cavcoord.network import sumo_binary
from cavcoord.simulation import RunConfig, simulate

ROAD = (0, 0, 0)  # the standard scheme's lanes


def cli(*args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "cavcoord.cli", *args], capture_output=True, text=True, env=env
    )


def test_every_mode_has_a_colour_and_hdvs_keep_theirs():
    for mode in [*Mode, None]:
        assert state_of("cav", mode) in COLOURS
        assert state_of("hdv", mode) == "hdv"
    assert state_of("cav", Mode.HOLDING) == state_of("cav", Mode.PLANNED) == "planned"
    assert state_of("cav", Mode.YIELDING) == "off_plan" != state_of("cav", None)
    assert len(set(COLOURS.values())) == len(COLOURS)


def test_gui_without_a_display_is_one_sentence_and_exit_2(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = tmp_path / "run"
    result = cli("run", "--out", str(out), "--gui", "--duration", "10", env=env)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "DISPLAY is not set" in result.stderr
    assert "Traceback" not in result.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []
    shot = cli("run", "--out", str(out), "--screenshot", str(tmp_path / "a.png"), env=env)
    assert shot.returncode == 2 and "add --gui" in shot.stderr and not out.exists()


@pytest.fixture(scope="module")
def xvfb_display():
    """A private Xvfb display (its number chosen by Xvfb), or a skip where none can run."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (Debian: apt-get install xvfb)")
    server = subprocess.Popen(
        ["Xvfb", "-displayfd", "1", "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    number = server.stdout.readline().strip()
    if not number.isdigit():
        server.kill()
        pytest.skip("Xvfb could not start a display here")
    display = f":{number}"
    check = subprocess.run(
        [sumo_binary(gui=True), "--version"],
        env={**os.environ, "DISPLAY": display},
        capture_output=True,
        text=True,
    )
    if check.returncode != 0:
        server.kill()
        pytest.skip(f"sumo-gui cannot run here: {check.stderr.strip()[:200]}")
    yield display
    server.terminate()
    server.wait(timeout=10)


def _near(image: np.ndarray, colour, tolerance: int = 12) -> int:
    """How many pixels are within ``tolerance`` of an RGB colour in every channel."""
    return int((np.abs(image - np.array(colour[:3])) <= tolerance).all(axis=2).sum())


@pytest.mark.sumo
def test_gui_run_draws_the_network_and_coloured_vehicles(xvfb_display, scenario, tmp_path):
    import matplotlib.image

    out, shot = tmp_path / "run", tmp_path / "view.png"
    env = {**os.environ, "DISPLAY": xvfb_display}
    args = ["run", "--out", str(out), "--duration", "90", "--penetration", "50", "--seed", "1"]
    result = cli(*args, "--gui", "--gui-delay", "0", "--screenshot", str(shot), "-q", env=env)
    assert result.returncode == 0, result.stderr
    # the run directory is the usual one, and the run is the libsumo run
    assert {p.name for p in out.iterdir()} >= {"vehicles.parquet", "events.parquet", "run.json"}
    assert (out / "sumo" / "tripinfo.xml").is_file()
    gui = pd.read_parquet(out / "vehicles.parquet")
    plain = simulate(RunConfig(scenario, "high", 50, seed=1, duration_s=90), tmp_path / "plain")
    pd.testing.assert_frame_equal(gui, plain.vehicles, check_exact=True)

    image = np.rint(matplotlib.image.imread(shot)[..., :3] * 255).astype(int)
    assert image.shape[0] > 300 and image.shape[1] > 600
    assert _near(image, ROAD, 8) > 3000  # the corridor's lanes, in quantity
    # vehicles are drawn about 30 px long when zoomed out: 100 px is a few of them (this run
    # shows all four colours, 400-2000 px each)
    counts = {state: _near(image, colour) for state, colour in COLOURS.items()}
    seen = {state for state, n in counts.items() if n >= 100}
    assert "hdv" in seen and len(seen) >= 2, counts  # HDVs and CAVs in one of their states
