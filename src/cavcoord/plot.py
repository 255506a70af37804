"""Figure F1: the corridor map with its control zones and merging zones."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import sumolib  # noqa: E402
from sumolib import geomhelper  # noqa: E402

from cavcoord.network import Corridor, NetworkFiles, zone_shapes  # noqa: E402
from cavcoord.scenario import Scenario  # noqa: E402

_ZONE_COLOURS = {"control": "#f4a261", "merging": "#e63946"}


def plot_corridor(scenario: Scenario, files: NetworkFiles, corridor: Corridor, out: Path) -> None:
    """Draw the network, the test route, and every route's control and merging zones."""
    net = sumolib.net.readNet(str(files.net_file), withInternal=True)
    xmin, ymin, xmax, ymax = net.getBBoxXY()[0] + net.getBBoxXY()[1]
    # as tall as the network at 13 in wide, with room for the labels and the legend
    height = min(8.0, max(4.0, 13 * (ymax - ymin) / max(xmax - xmin, 1.0) + 2.5))
    fig, ax = plt.subplots(figsize=(13, height))
    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            xs, ys = zip(*lane.getShape(), strict=True)
            ax.plot(xs, ys, color="#9aa0a6", lw=3.5, solid_capstyle="round", zorder=1)
    for _route, _zone, part, piece in zone_shapes(net, corridor):
        xs, ys = zip(*piece, strict=True)
        ax.plot(
            xs,
            ys,
            color=_ZONE_COLOURS[part],
            lw=6,
            alpha=0.85,
            zorder=2,
            solid_capstyle="butt",
        )
    for zone in scenario.intervals():
        span = corridor.span_at(zone.merge_start_m + 0.1)
        shape = net.getLane(span.lane_id).getShape()
        x, y = geomhelper.positionAtShapeOffset(shape, max(0.0, zone.merge_start_m - span.start_m))
        ax.annotate(
            f"z={zone.index} {zone.name.replace('_', ' ')}\n"
            f"{zone.control_start_m:.0f}-{zone.merge_start_m:.0f} m control, "
            f"S={zone.merging_length_m:.0f} m",
            (x, y),
            # every other label higher, so that neighbours on a long corridor do not overlap
            xytext=(0, 28 if zone.index % 2 else 56),
            textcoords="offset points",
            ha="center",
            fontsize=8,
            arrowprops=dict(arrowstyle="-", color="#555"),
        )
    start = net.getEdge(files.routes["main"][0]).getLane(0).getShape()[0]
    ax.annotate(
        "test route start (0 m)",
        start,
        xytext=(0, -22),
        textcoords="offset points",
        fontsize=8,
        ha="left",
    )
    from matplotlib.lines import Line2D

    ax.legend(
        handles=[
            Line2D([], [], color="#9aa0a6", lw=3.5, label="roads (SUMO lanes)"),
            Line2D([], [], color=_ZONE_COLOURS["control"], lw=6, label="control zone (L_z)"),
            Line2D([], [], color=_ZONE_COLOURS["merging"], lw=6, label="merging zone (S_z)"),
        ],
        loc="upper left",
        fontsize=8,
        frameon=False,
    )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"F1: corridor '{scenario.name}', test route {corridor.length_m:.0f} m")
    ax.grid(alpha=0.2)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=150)
    plt.close(fig)
