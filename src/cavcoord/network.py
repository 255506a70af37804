"""Scenario -> SUMO network, and the corridor's geometry in the built network.

The scenario becomes SUMO plain XML (nodes, edges with shapes, connections, an explicit
roundabout) and then a ``.net.xml`` through the ``netconvert`` of the eclipse-sumo wheel. The
network is cached under the hash of its plain XML and netconvert options.

netconvert shortens edges where they meet a junction and adds internal lanes inside it, so a
network built from node coordinates alone would put every junction a few metres away from the
scenario's positions. We build twice: the first build measures the internal lanes on the test
route, the second gives each test-route edge an explicit ``length`` so that every junction
starts exactly at its scenario position and the route is exactly as long as the scenario says.

`Corridor` maps (lane, lane position) on the test route to a corridor position [m] and knows
each zone as an interval of it.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sumolib

from cavcoord.errors import UserError
from cavcoord.scenario import ARMS, Scenario, Zone

ROUTE_MAIN = "main"
ROUTE_RAMP = "ramp"
ROUTE_ROUNDABOUT = "roundabout"

# Edge ids of the test route in driving order, and of the adjacent roads.
MAIN_EDGES = ("main_in", "main_mid", "srz", "approach", "rb_w_s", "rb_s_e", "exit")
RAMP_EDGE = "ramp"
ADJ_IN_EDGE = "adj_in"
ADJ_OUT_EDGE = "adj_out"

NETWORK_FORMAT_VERSION = "1"


class NetworkError(UserError):
    """netconvert failed on a scenario; the message says why in one sentence."""


def cache_root() -> Path:
    """Folder of cached networks: ``$CAVCOORD_CACHE`` or ``~/.cache/cavcoord``."""
    root = os.environ.get("CAVCOORD_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "cavcoord"


def netconvert_binary() -> str:
    """Path of the netconvert shipped with the eclipse-sumo wheel."""
    import sumo

    candidate = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
    if candidate.exists():
        return str(candidate)
    found = shutil.which("netconvert")
    if found is None:
        raise NetworkError("netconvert was not found; install the 'eclipse-sumo' package.")
    return found


def sumo_binary(gui: bool = False) -> str:
    """Path of the sumo (or sumo-gui) binary shipped with the eclipse-sumo wheel."""
    import sumo

    name = "sumo-gui" if gui else "sumo"
    candidate = Path(sumo.SUMO_HOME) / "bin" / name
    return str(candidate) if candidate.exists() else (shutil.which(name) or name)


# ----------------------------------------------------------------------------- plain XML


def _arm_angle(arm: str) -> float:
    return {"east": 0.0, "north": math.pi / 2, "west": math.pi, "south": 3 * math.pi / 2}[arm]


def _arm_direction(arm: str) -> tuple[float, float]:
    angle = _arm_angle(arm)
    return math.cos(angle), math.sin(angle)


@dataclass(frozen=True)
class _Layout:
    """Node coordinates and edge shapes derived from the scenario (nominal geometry)."""

    nodes: dict[str, tuple[float, float]]
    edges: dict[str, dict]  # id -> {from, to, speed, priority, shape(optional)}
    routes: dict[str, tuple[str, ...]]


def _layout(scenario: Scenario) -> _Layout:
    m, s, r = scenario.merge, scenario.speed_reduction, scenario.roundabout
    radius = r.radius_m
    centre = (r.entry_position_m + radius, 0.0)

    def arm_point(arm: str, distance: float = 0.0) -> tuple[float, float]:
        dx, dy = _arm_direction(arm)
        return centre[0] + dx * (radius + distance), centre[1] + dy * (radius + distance)

    angle = math.radians(m.ramp_angle_deg)
    nodes = {
        "start": (0.0, 0.0),
        "merge": (m.merge_position_m, 0.0),
        "ramp_start": (
            m.merge_position_m - m.ramp_length_m * math.cos(angle),
            -m.ramp_length_m * math.sin(angle),
        ),
        "srz_start": (s.start_position_m, 0.0),
        "srz_end": (s.start_position_m + s.length_m, 0.0),
        "end": arm_point("east", r.exit_length_m),
        "adj_start": arm_point(r.adjacent_entry_arm, r.adjacent_approach_length_m),
    }
    for arm in ARMS:
        nodes[f"rb_{arm[0]}"] = arm_point(arm)

    circulating_speed = r.speed_limit_mps
    if r.curvature_caps_speed:
        circulating_speed = min(circulating_speed, math.sqrt(r.max_lateral_accel_mps2 * radius))

    def arc(from_arm: str, to_arm: str) -> list[tuple[float, float]]:
        a0 = _arm_angle(from_arm)
        a1 = _arm_angle(to_arm)
        while a1 <= a0:
            a1 += 2 * math.pi
        count = 12
        return [
            (
                centre[0] + radius * math.cos(a0 + (a1 - a0) * k / count),
                centre[1] + radius * math.sin(a0 + (a1 - a0) * k / count),
            )
            for k in range(count + 1)
        ]

    edges: dict[str, dict] = {
        "main_in": dict(frm="start", to="merge", speed=m.speed_limit_mps, priority=3),
        RAMP_EDGE: dict(frm="ramp_start", to="merge", speed=m.ramp_speed_limit_mps, priority=1),
        "main_mid": dict(frm="merge", to="srz_start", speed=m.speed_limit_mps, priority=3),
        "srz": dict(frm="srz_start", to="srz_end", speed=s.speed_limit_mps, priority=3),
        "approach": dict(frm="srz_end", to="rb_w", speed=r.speed_limit_mps, priority=2),
        "exit": dict(frm="rb_e", to="end", speed=r.speed_limit_mps, priority=2),
        ADJ_IN_EDGE: dict(
            frm="adj_start",
            to=f"rb_{r.adjacent_entry_arm[0]}",
            speed=r.speed_limit_mps,
            priority=2,
        ),
    }
    ring = list(ARMS) + [ARMS[0]]
    for a, b in zip(ring[:-1], ring[1:], strict=True):
        edges[f"rb_{a[0]}_{b[0]}"] = dict(
            frm=f"rb_{a[0]}",
            to=f"rb_{b[0]}",
            speed=circulating_speed,
            priority=4,
            shape=arc(a, b),
        )
    adjacent = [ADJ_IN_EDGE]
    position = ARMS.index(r.adjacent_entry_arm)
    target = ARMS.index(r.adjacent_exit_arm)
    arms_cycle = list(ARMS) * 2
    k = position
    while True:
        a, b = arms_cycle[k], arms_cycle[k + 1]
        adjacent.append(f"rb_{a[0]}_{b[0]}")
        k += 1
        if ARMS.index(b) == target:
            break
    if r.adjacent_exit_arm == "east":
        adjacent.append("exit")
    else:
        nodes["adj_end"] = arm_point(r.adjacent_exit_arm, r.adjacent_exit_length_m)
        edges[ADJ_OUT_EDGE] = dict(
            frm=f"rb_{r.adjacent_exit_arm[0]}",
            to="adj_end",
            speed=r.speed_limit_mps,
            priority=2,
        )
        adjacent.append(ADJ_OUT_EDGE)
    # the ramp's route ends with the SRZ when its traffic leaves before the roundabout
    ramp_end = 3 if scenario.demand.ramp_leaves_before_roundabout else len(MAIN_EDGES)
    routes = {
        ROUTE_MAIN: MAIN_EDGES,
        ROUTE_RAMP: (RAMP_EDGE,) + MAIN_EDGES[1:ramp_end],
        ROUTE_ROUNDABOUT: tuple(adjacent),
    }
    return _Layout(nodes=nodes, edges=edges, routes=routes)


def _main_edge_targets(scenario: Scenario) -> dict[str, float]:
    """Corridor position at which each test-route edge must end (junction start) [m]."""
    s, r = scenario.speed_reduction, scenario.roundabout
    quarter = math.pi * r.radius_m / 2
    return {
        "main_in": scenario.merge.merge_position_m,
        "main_mid": s.start_position_m,
        "srz": s.start_position_m + s.length_m,
        "approach": r.entry_position_m,
        "rb_w_s": r.entry_position_m + quarter,
        "rb_s_e": r.entry_position_m + 2 * quarter,
        "exit": scenario.test_route_length_m,
    }


def _write_plain_xml(
    layout: _Layout, scenario: Scenario, folder: Path, lengths: dict[str, float] | None
) -> dict[str, Path]:
    nodes = ET.Element("nodes")
    for node_id, (x, y) in layout.nodes.items():
        ET.SubElement(nodes, "node", id=node_id, x=f"{x:.3f}", y=f"{y:.3f}", type="priority")
    edges = ET.Element("edges")
    for edge_id, spec in layout.edges.items():
        attrs = {
            "id": edge_id,
            "from": spec["frm"],
            "to": spec["to"],
            "numLanes": "1",
            "speed": f"{spec['speed']:.4f}",
            "priority": str(spec["priority"]),
        }
        if "shape" in spec:
            attrs["shape"] = " ".join(f"{x:.3f},{y:.3f}" for x, y in spec["shape"])
        if lengths and edge_id in lengths:
            attrs["length"] = f"{lengths[edge_id]:.4f}"
        ET.SubElement(edges, "edge", attrs)
    ring_nodes = " ".join(f"rb_{a[0]}" for a in ARMS)
    ring_edges = " ".join(
        f"rb_{a[0]}_{b[0]}" for a, b in zip(ARMS, ARMS[1:] + ARMS[:1], strict=True)
    )
    ET.SubElement(edges, "roundabout", nodes=ring_nodes, edges=ring_edges)
    connections = ET.Element("connections")
    visibility = f"{scenario.merge.ramp_visibility_m:.2f}"
    ET.SubElement(
        connections,
        "connection",
        {
            "from": RAMP_EDGE,
            "to": "main_mid",
            "fromLane": "0",
            "toLane": "0",
            "visibility": visibility,
        },
    )
    ET.SubElement(
        connections,
        "connection",
        {"from": "main_in", "to": "main_mid", "fromLane": "0", "toLane": "0"},
    )
    r = scenario.roundabout
    entry_arm = ARMS.index(r.adjacent_entry_arm)
    adjacent_ring = f"rb_{ARMS[entry_arm][0]}_{ARMS[(entry_arm + 1) % len(ARMS)][0]}"
    for from_edge, to_edge in (("approach", "rb_w_s"), (ADJ_IN_EDGE, adjacent_ring)):
        ET.SubElement(
            connections,
            "connection",
            {
                "from": from_edge,
                "to": to_edge,
                "fromLane": "0",
                "toLane": "0",
                "visibility": f"{r.entry_visibility_m:.2f}",
            },
        )
    paths = {}
    for name, root in (("nod", nodes), ("edg", edges), ("con", connections)):
        ET.indent(root)
        path = folder / f"corridor.{name}.xml"
        ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
        paths[name] = path
    return paths


def _netconvert_options(scenario: Scenario) -> list[str]:
    r = scenario.roundabout
    turn_limit = f"{r.max_lateral_accel_mps2:g}" if r.curvature_caps_speed else "-1"
    return [
        "--no-turnarounds",
        "true",
        "--offset.disable-normalization",
        "true",
        "--roundabouts.guess",
        "false",
        "--junctions.limit-turn-speed",
        turn_limit,
        "--no-warnings",
        "true",
    ]


def _run_netconvert(paths: dict[str, Path], options: list[str], output: Path) -> None:
    command = [
        netconvert_binary(),
        "--node-files",
        str(paths["nod"]),
        "--edge-files",
        str(paths["edg"]),
        "--connection-files",
        str(paths["con"]),
        "--output-file",
        str(output),
        *options,
    ]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0 or not output.exists():
        detail = (result.stderr or result.stdout).strip().splitlines()
        raise NetworkError(
            "netconvert could not build the scenario's network: "
            + (detail[-1] if detail else f"exit code {result.returncode}")
        )


def _internal_lengths(net_path: Path, route: tuple[str, ...]) -> dict[str, float]:
    """Length of the internal lanes after each test-route edge (before the next one) [m]."""
    net = sumolib.net.readNet(str(net_path), withInternal=True)
    lengths = {}
    for edge_id, next_id in zip(route[:-1], route[1:], strict=True):
        lengths[edge_id] = sum(lane.getLength() for lane in _via_lanes(net, edge_id, next_id))
    return lengths


def _via_lanes(net, edge_id: str, next_id: str) -> list:
    edge = net.getEdge(edge_id)
    target = net.getEdge(next_id)
    connections = edge.getConnections(target)
    if not connections:
        raise NetworkError(f"the built network does not connect edge {edge_id} to {next_id}.")
    lanes = []
    via = connections[0].getViaLaneID()
    while via:
        lane = net.getLane(via)
        lanes.append(lane)
        onward = lane.getOutgoing()
        via = onward[0].getViaLaneID() if onward else ""
    return lanes


@dataclass(frozen=True)
class NetworkFiles:
    """A built network in the cache and the routes through it."""

    folder: Path
    net_file: Path
    routes: dict[str, tuple[str, ...]]
    key: str


def build_network(scenario: Scenario, cache: Path | None = None) -> NetworkFiles:
    """Build (or fetch from the cache) the SUMO network of a scenario."""
    layout = _layout(scenario)
    options = _netconvert_options(scenario)
    from cavcoord import sumo_version

    with tempfile.TemporaryDirectory(prefix="cavcoord-net-") as tmp:
        tmp_path = Path(tmp)
        first = _write_plain_xml(layout, scenario, tmp_path, lengths=None)
        digest = hashlib.sha256()
        for path in first.values():
            digest.update(path.read_bytes())
        digest.update(" ".join(options).encode())
        digest.update(f"{sumo_version()}|{NETWORK_FORMAT_VERSION}".encode())
        key = digest.hexdigest()[:16]
        folder = (cache or cache_root()) / "networks" / key
        net_file = folder / "corridor.net.xml"
        if net_file.exists():
            return NetworkFiles(folder, net_file, layout.routes, key)
        probe = tmp_path / "probe.net.xml"
        _run_netconvert(first, options, probe)
        internal = _internal_lengths(probe, MAIN_EDGES)
        targets = _main_edge_targets(scenario)
        # The internal lanes push each later junction downstream; shorten the edge after them.
        lengths = {}
        position = 0.0
        for edge_id in MAIN_EDGES:
            lengths[edge_id] = targets[edge_id] - position
            position = targets[edge_id] + internal.get(edge_id, 0.0)
            if lengths[edge_id] <= 1.0:
                raise NetworkError(
                    f"the scenario leaves edge {edge_id} only {lengths[edge_id]:.1f} m long; "
                    "spread the zones further apart."
                )
        final = _write_plain_xml(layout, scenario, tmp_path, lengths=lengths)
        folder.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=folder.parent))
        try:
            for path in final.values():
                shutil.copy(path, staging / path.name)
            _run_netconvert(final, options, staging / "corridor.net.xml")
            try:
                staging.rename(folder)
            except OSError:
                # Another process built the same network at the same time; keep theirs.
                shutil.rmtree(staging, ignore_errors=True)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return NetworkFiles(folder, net_file, layout.routes, key)


# ----------------------------------------------------------------------------- corridor


@dataclass(frozen=True)
class LaneSpan:
    """One lane of the test route: its corridor interval [m]."""

    lane_id: str
    edge_id: str
    start_m: float
    length_m: float
    speed_limit_mps: float

    @property
    def end_m(self) -> float:
        return self.start_m + self.length_m


@dataclass
class Corridor:
    """The test route's geometry in the built network, and who meets whom in each zone."""

    spans: list[LaneSpan]
    zones: list[Zone]
    route_spans: dict[str, list[LaneSpan]]
    route_zones: dict[str, list[Zone]]
    # per (route, zone name): the approach (lane) the route arrives on at the zone, the name
    # the events' and encroachments' ``approach`` columns carry
    approaches: dict[tuple[str, str], str]
    # per zone name: the approach with the right of way (SUMO's junction gives it too: the
    # main road at a merge, the ring at a roundabout), None where only one approach arrives
    right_of_way: dict[str, str | None]
    _by_lane: dict[str, LaneSpan] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._by_lane = {span.lane_id: span for span in self.spans}
        for span in self.spans:
            # Edges are also addressable by id (lane 0), as SUMO's getRoadID reports them.
            self._by_lane.setdefault(span.edge_id, span)

    @property
    def length_m(self) -> float:
        """Length of the test route [m]."""
        return self.spans[-1].end_m

    @property
    def route_lengths_m(self) -> dict[str, float]:
        """Length of every route, from the start of its first edge to its end [m]."""
        return {name: spans[-1].end_m for name, spans in self.route_spans.items()}

    def edges_at(self, route: str, positions_m: np.ndarray) -> np.ndarray:
        """Edge id (internal edges included) at each distance along a route (vectorised)."""
        spans = self.route_spans[route]
        starts = np.array([span.start_m for span in spans])
        names = np.array([span.edge_id for span in spans], dtype=object)
        index = np.clip(np.searchsorted(starts, positions_m, side="right") - 1, 0, len(spans) - 1)
        return names[index]

    def lane_offset(self, lane_or_edge: str) -> float | None:
        """Corridor position of the start of a lane or edge, None if not on the test route."""
        span = self._by_lane.get(lane_or_edge)
        return None if span is None else span.start_m

    def position(self, lane_or_edge: str, lane_position_m: float) -> float:
        """Corridor position of a point given by lane (or edge) and position on it [m]."""
        span = self._by_lane.get(lane_or_edge)
        if span is None:
            raise KeyError(f"{lane_or_edge} is not on the test route")
        return span.start_m + lane_position_m

    def span_at(self, position_m: float) -> LaneSpan:
        """The lane that holds a corridor position."""
        for span in self.spans:
            if position_m < span.end_m:
                return span
        return self.spans[-1]

    def join_offsets(self) -> dict[tuple[str, str], float]:
        """Per (route, zone): how far past its merging-zone entry the route reaches the first
        lane it shares with every other route through the zone [m]. At the roundabout the
        entry's junction lane is 8.9 m long and the circulating one 10.8 m, so gaps between
        the two approaches compare positions past this point, not past the merging-zone
        entries."""
        routes_of: dict[str, list[str]] = {}
        for route, zones in self.route_zones.items():
            for zone in zones:
                routes_of.setdefault(zone.name, []).append(route)
        offsets: dict[tuple[str, str], float] = {}
        for name, routes in routes_of.items():
            after: dict[str, dict[str, float]] = {}
            for route in routes:
                start = next(z for z in self.route_zones[route] if z.name == name).merge_start_m
                after[route] = {}
                for span in self.route_spans[route]:
                    if span.start_m >= start - 1e-6:
                        after[route].setdefault(span.edge_id, span.start_m - start)
            common = next((e for e in after[routes[0]] if all(e in after[r] for r in routes)), None)
            if common is None:  # the coordination assumes the approaches end on one lane
                raise ValueError(f"the routes through zone {name} never share a lane after it")
            for route in routes:
                offsets[(route, name)] = after[route][common]
        return offsets

    def conflicts(self, zone: str) -> frozenset[frozenset[str]]:
        """The pairs of approaches that meet in a zone's merging zone (none for an SRZ)."""
        arriving = sorted({a for (_, name), a in self.approaches.items() if name == zone})
        return frozenset(
            frozenset((a, b)) for i, a in enumerate(arriving) for b in arriving[i + 1 :]
        )

    def zone_of(self, position_m: float, route: str = ROUTE_MAIN) -> tuple[Zone, str] | None:
        """(zone, 'control'|'merging') holding a position along ``route`` (the test route: a
        corridor position), or None."""
        for zone in self.route_zones.get(route, []):
            if zone.control_start_m <= position_m < zone.merge_start_m:
                return zone, "control"
            if zone.merge_start_m <= position_m < zone.merge_end_m:
                return zone, "merging"
        return None


def _cut(shape: list[tuple[float, float]], start: float, end: float) -> list[tuple[float, float]]:
    """The part of a polyline between two distances along it."""
    out = []
    travelled = 0.0
    for (x0, y0), (x1, y1) in zip(shape[:-1], shape[1:], strict=True):
        seg = ((x1 - x0) ** 2 + (y1 - y0) ** 2) ** 0.5
        if seg == 0:
            continue
        a = max(start, travelled)
        b = min(end, travelled + seg)
        if a < b:
            fa = (a - travelled) / seg
            fb = (b - travelled) / seg
            point_a = (x0 + fa * (x1 - x0), y0 + fa * (y1 - y0))
            point_b = (x0 + fb * (x1 - x0), y0 + fb * (y1 - y0))
            if not out or out[-1] != point_a:
                out.append(point_a)
            out.append(point_b)
        travelled += seg
    return out


def zone_shapes(net, corridor: Corridor) -> list[tuple[str, str, str, list[tuple[float, float]]]]:
    """Every route's control and merging zones as pieces of lane centre lines: (route, zone,
    'control'|'merging', polyline [m, network coordinates]), one piece per lane they cover.
    ``net`` is the sumolib network read with its internal lanes."""
    pieces = []
    for route, zones in corridor.route_zones.items():
        spans = corridor.route_spans[route]
        for zone in zones:
            for part, (a, b) in (
                ("control", (zone.control_start_m, zone.merge_start_m)),
                ("merging", (zone.merge_start_m, zone.merge_end_m)),
            ):
                for span in spans:
                    lo, hi = max(a, span.start_m), min(b, span.end_m)
                    if lo >= hi:
                        continue
                    shape = net.getLane(span.lane_id).getShape()
                    # Lane shapes can differ slightly from the lane's length; scale to it.
                    geometric = sum(
                        ((x1 - x0) ** 2 + (y1 - y0) ** 2) ** 0.5
                        for (x0, y0), (x1, y1) in zip(shape[:-1], shape[1:], strict=True)
                    )
                    scale = geometric / span.length_m if span.length_m else 1.0
                    piece = _cut(shape, (lo - span.start_m) * scale, (hi - span.start_m) * scale)
                    if len(piece) >= 2:
                        pieces.append((route, zone.name, part, piece))
    return pieces


def _route_spans(net, edges: tuple[str, ...]) -> list[LaneSpan]:
    spans: list[LaneSpan] = []
    position = 0.0
    for k, edge_id in enumerate(edges):
        lane = net.getEdge(edge_id).getLane(0)
        spans.append(LaneSpan(lane.getID(), edge_id, position, lane.getLength(), lane.getSpeed()))
        position += lane.getLength()
        if k + 1 < len(edges):
            for via in _via_lanes(net, edge_id, edges[k + 1]):
                spans.append(
                    LaneSpan(
                        via.getID(),
                        via.getEdge().getID(),
                        position,
                        via.getLength(),
                        via.getSpeed(),
                    )
                )
                position += via.getLength()
    return spans


def _edge_end(spans: list[LaneSpan], edge_id: str) -> float | None:
    for span in spans:
        if span.edge_id == edge_id:
            return span.end_m
    return None


def _route_zones(
    scenario: Scenario, route_spans: dict[str, list[LaneSpan]]
) -> dict[str, list[Zone]]:
    """Each route's zones in its own coordinates (distance along the route) [m].

    A zone's merging zone starts where the route enters the zone's junction (for the SRZ:
    where the reduced limit starts); the control zone is the L_z before it on the same route.
    """
    main_zones = scenario.zones()
    out: dict[str, list[Zone]] = {ROUTE_MAIN: main_zones}
    merge_at = scenario.merge.merge_position_m
    for route, spans in route_spans.items():
        if route == ROUTE_MAIN:
            continue
        zones = []
        if spans[0].edge_id == RAMP_EDGE:
            ramp_end = _edge_end(spans, RAMP_EDGE)
            shift = ramp_end - merge_at  # ramp coordinates = corridor coordinates + shift
            zones = [
                z.model_copy(
                    update={
                        "control_start_m": z.control_start_m + shift,
                        "merge_start_m": z.merge_start_m + shift,
                        "merge_end_m": z.merge_end_m + shift,
                    }
                )
                for z in main_zones
                # (a route that ends before a zone's merging zone does not pass the zone)
                if z.merge_start_m + shift < spans[-1].end_m
            ]
        else:
            # The adjacent roundabout road meets the test route's entry inside junction rb_w:
            # its merging zone starts where it enters that junction.
            ring_edge = next(
                (
                    sp.edge_id
                    for sp in spans
                    if sp.edge_id.startswith("rb_") and sp.edge_id.endswith("_w")
                ),
                None,
            )
            if ring_edge is not None:
                entry = _edge_end(spans, ring_edge)
                z3 = main_zones[2]
                zones = [
                    z3.model_copy(
                        update={
                            "control_start_m": max(0.0, entry - z3.control_length_m),
                            "merge_start_m": entry,
                            "merge_end_m": entry + z3.merging_length_m,
                        }
                    )
                ]
        out[route] = zones
    return out


def load_corridor(scenario: Scenario, files: NetworkFiles) -> Corridor:
    """Measure every route in the built network and attach the scenario's zones."""
    net = sumolib.net.readNet(str(files.net_file), withInternal=True)
    route_spans = {name: _route_spans(net, edges) for name, edges in files.routes.items()}
    route_zones = _route_zones(scenario, route_spans)
    approaches = {
        (route, zone.name): _approach(zone.kind, route)
        for route, zones in route_zones.items()
        for zone in zones
    }
    return Corridor(
        spans=route_spans[ROUTE_MAIN],
        zones=scenario.zones(),
        route_spans=route_spans,
        route_zones=route_zones,
        approaches=approaches,
        right_of_way={zone.name: _RIGHT_OF_WAY[zone.kind] for zone in scenario.zones()},
    )


# The mcity layout's approach names and right of way, by kind of zone (one zone of each kind).
_RIGHT_OF_WAY = {"merge": ROUTE_MAIN, "roundabout": "circulating", "speed_reduction": None}


def _approach(zone_kind: str, route: str) -> str:
    """The approach (lane) a route arrives on at a zone of the mcity layout: at the merge the
    main road or the ramp, at the roundabout the entry or the ring (the adjacent road)."""
    if zone_kind == "merge":
        return route
    if zone_kind == "roundabout":
        return "circulating" if route == ROUTE_ROUNDABOUT else "entry"
    return ROUTE_MAIN
