"""Watch a run in sumo-gui: vehicles coloured by what they do, the zones drawn on the map.

`GuiView` is handed to `cavcoord.simulation.simulate` together with a
`cavcoord.backend.TraciBackend` on ``sumo-gui``. It draws every route's control and merging
zones as coloured bands under the lanes (`cavcoord.network.zone_shapes`), zooms the view
on the corridor, and colours each vehicle when it is inserted and then only when its state
changes: the control layer tells it of every mode change and zone exit (its
``mode_listener``), and the view sends a colour only when the colour differs. Without a GUI
nothing of this runs.

Colours (RGBA), by what the vehicle does now:

- HDV: blue;
- CAV on its plan (modes plan, merging, hold): green;
- CAV switched off its plan or yielding (following, yield): red;
- CAV between zones or without a plan in its zone (free): orange.
"""

from __future__ import annotations

import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import sumolib

from cavcoord.control.layer import Mode
from cavcoord.demand import KIND_CAV
from cavcoord.errors import UserError
from cavcoord.network import Corridor, NetworkFiles, zone_shapes

HDV_COLOUR = (40, 110, 255, 255)
PLANNED_COLOUR = (0, 190, 0, 255)
OFF_PLAN_COLOUR = (230, 20, 20, 255)
UNPLANNED_COLOUR = (255, 150, 0, 255)
COLOURS = {
    "hdv": HDV_COLOUR,
    "planned": PLANNED_COLOUR,
    "off_plan": OFF_PLAN_COLOUR,
    "unplanned": UNPLANNED_COLOUR,
}
"""The vehicle colours by state (`state_of`)."""

ZONE_COLOURS = {"control": (0, 190, 210, 255), "merging": (210, 0, 210, 255)}
"""The zones' colours (RGBA): opaque, since a translucent polygon above the lanes showed the
white background through it on some lanes and the black lane on others (sumo-gui 1.28)."""

ZONE_LAYER = -1  # below the road network (layer 0): a zone is a band along the road's sides
ZONE_WIDTH_M = 9.0  # the bands' width; the lanes are 3.2 m, so 2.9 m show on each side [m]
VIEW = "View #0"
VIEW_MARGIN_M = 30.0  # around the corridor's bounding box [m]
DEFAULT_DELAY_MS = 100  # between steps: with the 0.1 s step, about real time
VEHICLE_EXAGGERATION = 1.0  # vehicles drawn this much larger than they are

_STATE_OF_MODE = {
    Mode.PLANNED: "planned",
    Mode.MERGING: "planned",
    Mode.HOLDING: "planned",
    Mode.FOLLOWING: "off_plan",
    Mode.YIELDING: "off_plan",
    Mode.FREE: "unplanned",
    None: "unplanned",  # between zones
}


class GuiError(UserError):
    """The GUI cannot be opened here; the message is one sentence for the user."""


def state_of(kind: str, mode: Mode | None) -> str:
    """The colour state of a vehicle of this kind in this mode (None: outside every zone)."""
    return _STATE_OF_MODE[mode] if kind == KIND_CAV else "hdv"


def check_display() -> None:
    """Refuse to start sumo-gui where there is no display to open its window on."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise GuiError(
            "--gui needs a display, and DISPLAY is not set: run it in a desktop session, "
            "over ssh -X, or under xvfb-run."
        )


class GuiView:
    """sumo-gui's view of one run: zones, zoom, colours, and an optional screenshot.

    ``delay_ms`` is sumo-gui's delay between steps; ``screenshot`` is a PNG written from the
    view at the run's last step (sumo-gui's own screenshot command).
    """

    def __init__(self, delay_ms: float = DEFAULT_DELAY_MS, screenshot: Path | None = None):
        self.delay_ms = delay_ms
        self.screenshot = None if screenshot is None else Path(screenshot).resolve()
        self._folder = tempfile.TemporaryDirectory(prefix="cavcoord-gui-")
        self._changed: dict[int, Mode | None] = {}
        self._shot_at: float | None = None

    def sumo_options(self, window: tuple[int, int] = (1400, 800)) -> list[str]:
        """sumo-gui's options: start running at once, quit at the end, this delay, our
        settings (vehicles in their given colours, visible when zoomed out)."""
        settings = Path(self._folder.name) / "settings.xml"
        root = ET.Element("viewsettings")
        scheme = ET.SubElement(root, "scheme", name="cavcoord")
        ET.SubElement(
            scheme,
            "vehicles",
            vehicleMode="0",  # 'given vehicle/type/route color'
            vehicleQuality="2",
            # drawn at a constant size on screen while zoomed out (the whole corridor), at
            # their own size when zoomed in
            vehicle_constantSize="1",
            vehicle_exaggeration=f"{VEHICLE_EXAGGERATION:g}",
        )
        ET.SubElement(root, "delay", value=f"{self.delay_ms:g}")
        ET.ElementTree(root).write(settings, encoding="utf-8", xml_declaration=True)
        return [
            "--gui-settings-file",
            str(settings),
            "--start",
            "--quit-on-end",
            "--window-size",
            f"{window[0]},{window[1]}",
        ]

    def open(
        self,
        backend,
        network: NetworkFiles,
        corridor: Corridor,
        demand: pd.DataFrame,
        duration_s: float,
        step_s: float,
    ) -> None:
        """Draw the zones and zoom on the corridor (SUMO has started, no step made yet)."""
        self._connection = c = backend.connection
        self._is_cav = (demand["kind"] == KIND_CAV).to_numpy()
        self._kinds = demand["kind"].to_numpy()
        self._ids = demand["vehicle_id"].to_numpy()
        self._index = {vid: k for k, vid in enumerate(self._ids)}
        self._colour = np.full(len(demand), -1, dtype=np.int8)  # index into _PALETTE
        self._set_colour = c.vehicle.setColor
        net = sumolib.net.readNet(str(network.net_file), withInternal=True)
        xs, ys = [], []
        drawn = set()  # routes through one zone share lanes: draw each piece once
        for n, (_route, zone, part, piece) in enumerate(zone_shapes(net, corridor)):
            key = (part, tuple((round(x, 1), round(y, 1)) for x, y in piece))
            if key in drawn:
                continue
            drawn.add(key)
            c.polygon.add(
                f"{zone}.{part}.{n}",
                _band(piece, ZONE_WIDTH_M / 2),
                ZONE_COLOURS[part],
                fill=True,
                polygonType=f"{part} zone",
                layer=ZONE_LAYER,
            )
        for spans in corridor.route_spans.values():
            for span in spans:
                for x, y in net.getLane(span.lane_id).getShape():
                    xs.append(x)
                    ys.append(y)
        c.gui.setSchema(VIEW, "cavcoord")
        c.gui.setBoundary(
            VIEW,
            min(xs) - VIEW_MARGIN_M,
            min(ys) - VIEW_MARGIN_M,
            max(xs) + VIEW_MARGIN_M,
            max(ys) + VIEW_MARGIN_M,
        )
        if self.screenshot is not None:
            # asked one step before the end: sumo-gui saves it when it draws the next step
            self._shot_at = duration_s - 2.5 * step_s

    def mode_changed(self, k: int, mode: Mode | None) -> None:
        """The control layer's listener: vehicle ``k`` is now in ``mode`` (None: it left its
        zone). Only CAVs change colour; the change is sent at the end of the step."""
        if self._is_cav[k]:
            self._changed[k] = mode

    def step(self, now: float, departed: Sequence[str], arrived: Sequence[str]) -> None:
        """End of a step: colour the new vehicles and those whose state changed."""
        index_of = self._index.__getitem__
        for vid in departed:
            k = index_of(vid)
            if k not in self._changed:
                self._paint(k, state_of(self._kinds[k], None))
        for vid in arrived:
            self._changed.pop(index_of(vid), None)
        if self._changed:
            for k, mode in self._changed.items():
                self._paint(k, state_of(self._kinds[k], mode))
            self._changed.clear()
        if self._shot_at is not None and now >= self._shot_at:
            self.screenshot.parent.mkdir(parents=True, exist_ok=True)
            self._connection.gui.screenshot(VIEW, str(self.screenshot))
            self._shot_at = None

    def _paint(self, k: int, state: str) -> None:
        code = _PALETTE.index(state)
        if self._colour[k] != code:
            self._colour[k] = code
            self._set_colour(self._ids[k], COLOURS[state])

    def close(self) -> None:
        self._folder.cleanup()


_PALETTE = tuple(COLOURS)


def _band(line: list[tuple[float, float]], half_width: float) -> list[tuple[float, float]]:
    """A polygon of the given half width [m] around a polyline (its outline, closed).

    Each point moves along the normal of the chord between its neighbours, which keeps the
    band's width on gentle curves and never spikes at a repeated or sharp point (sumolib's
    ``move2side`` does, at the roundabout's junction lanes)."""
    points = np.array([p for i, p in enumerate(line) if i == 0 or p != line[i - 1]], dtype=float)
    ahead = np.vstack([points[1:], points[-1:]])
    behind = np.vstack([points[:1], points[:-1]])
    chord = ahead - behind
    chord /= np.maximum(np.hypot(chord[:, 0], chord[:, 1]), 1e-9)[:, None]
    normal = np.column_stack([-chord[:, 1], chord[:, 0]]) * half_width
    left, right = points + normal, points - normal
    return [tuple(map(float, p)) for p in left] + [tuple(map(float, p)) for p in right[::-1]]
