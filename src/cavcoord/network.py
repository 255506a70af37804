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
from cavcoord.scenario import (
    ARMS,
    SIDE_ARMS,
    IntersectionZone,
    MergeZone,
    RoundaboutZone,
    Scenario,
    SpeedReduction,
    Zone,
    zone_exit_m,
)

ROUTE_MAIN = "main"
"""The test route's name (its vehicles are main.<k>); each zone's road has its own
(`MergeZone.road_name`, `RoundaboutZone.road_name`)."""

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
    edges: dict[str, dict]  # id -> {frm, to, speed, priority, shape(optional)}
    routes: dict[str, tuple[str, ...]]
    # per test-route edge: the corridor position at which it must end (its junction's start)
    targets: dict[str, float]
    # per road: (the zone where it joins the test route, its edge into that zone's junction)
    joins: dict[str, tuple[str, str]]
    connections: list[dict]
    roundabouts: list[tuple[list[str], list[str]]]  # (ring nodes, ring edges) per roundabout
    # per zone: whether its approaches continue on one lane after it (not at a crossing)
    joins_lane: dict[str, bool]
    node_types: dict[str, str]  # nodes that are not SUMO priority junctions
    # per zone: the test-route edge that ends where the test route enters its junction
    entries: dict[str, str]
    # per node: the zone it belongs to (the start and the end belong to none)
    owners: dict[str, str]

    def zone_of_edge(self, edge_id: str) -> str:
        """The zone an edge leads into (or, for the last edge, leaves), for messages."""
        spec = self.edges[edge_id]
        return self.owners.get(spec["to"]) or self.owners.get(spec["frm"], "?")


def _ids(scenario: Scenario, sections: bool) -> list[dict[str, str]]:
    """The node and edge ids of each zone, and of the test-route road before it ('link').

    A corridor the three-section form expresses keeps the ids its network had before the zone
    sequence (main_in, main_mid, srz, approach, rb_*, adj_in, ...), so that its network, its
    cache key and every run on it stay as they were; other corridors take their ids from the
    zone and road names."""
    out = []
    fixed_links = ("main_in", "main_mid", "approach")
    for i, zone in enumerate(scenario.zones):
        n = zone.name
        ids = {"link": fixed_links[i] if sections else f"to_{n}"}
        if isinstance(zone, MergeZone):
            ids |= {"node": "merge" if sections else n, "ramp": zone.road_name}
            ids["ramp_start"] = "ramp_start" if sections else f"{n}_ramp_start"
        elif isinstance(zone, SpeedReduction):
            ids |= {"edge": "srz" if sections else f"{n}_reduced"}
            ids |= {"start": "srz_start" if sections else f"{n}_start"}
            ids |= {"end": "srz_end" if sections else f"{n}_end"}
        elif isinstance(zone, IntersectionZone):
            ids |= {"node": n}
            for arm in SIDE_ARMS:
                road = zone.road_of(arm)
                ids |= {f"{arm}_end": f"{n}_{arm}", f"{arm}_in": f"{road}_in"}
                ids |= {f"{arm}_out": f"{road}_out"}
        else:
            road = zone.road_name
            ids |= {"ring": "rb" if sections else n}
            ids |= {"adj_in": "adj_in" if sections else f"{road}_in"}
            ids |= {"adj_out": "adj_out" if sections else f"{road}_out"}
            ids |= {"adj_start": "adj_start" if sections else f"{road}_start"}
            ids |= {"adj_end": "adj_end" if sections else f"{road}_end"}
        out.append(ids)
    return out


def _connection(frm: str, to: str, visibility: float | None = None) -> dict[str, str]:
    attrs = {"from": frm, "to": to, "fromLane": "0", "toLane": "0"}
    if visibility is not None:
        attrs["visibility"] = f"{visibility:.2f}"
    return attrs


def _arm_point(
    centre: tuple[float, float], radius: float, arm: str, distance: float = 0.0
) -> tuple[float, float]:
    dx, dy = _arm_direction(arm)
    return centre[0] + dx * (radius + distance), centre[1] + dy * (radius + distance)


def _arc(centre: tuple[float, float], radius: float, from_arm: str, to_arm: str) -> list:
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


class _Unique(dict):
    """A table of node or edge ids that refuses a second entry of one id."""

    def __setitem__(self, key: str, value) -> None:
        if key in self:
            raise NetworkError(
                f"two nodes or two edges of the corridor would be named '{key}': rename a zone "
                "or a road."
            )
        super().__setitem__(key, value)


def _ring_edge(ring: str, a: str, b: str) -> str:
    return f"{ring}_{a[0]}_{b[0]}"


def _layout(scenario: Scenario) -> _Layout:
    """The corridor's nodes and edges: the test route runs along the x axis (after each
    roundabout's half turn what follows is shifted back by (pi - 2) r), each ramp joins it from
    below at its angle, each roundabout's adjacent road enters and leaves by its arms. The
    nodes, edges and connections are written in the order the three-section layout wrote them
    (the test route's, then each roundabout's ring and road)."""
    zones = scenario.zones
    n = len(zones)
    ids = _ids(scenario, scenario.sections() is not None)
    road_limits = scenario.road_limits_mps()
    nodes: dict[str, tuple[float, float]] = _Unique({"start": (0.0, 0.0)})
    edges: dict[str, dict] = _Unique()
    targets: dict[str, float] = {}
    main: list[str] = []
    joins: dict[str, tuple[str, str]] = {}
    connections: list[dict] = []
    rings: list[tuple[int, RoundaboutZone, tuple[float, float]]] = []
    after_entry: dict[int, int] = {}  # zone -> index in ``main`` of its first edge past its entry
    state: dict = {"previous": "start", "into_next": []}
    node_types: dict[str, str] = {}
    side_routes: dict[str, tuple[str, ...]] = {}  # crossing side roads: their edges
    offset = 0.0  # corridor position - x, on the test route

    def add_link(i: int, to: str, target: float) -> str:
        """The test-route road into zone i (i = n: the exit after the last zone)."""
        link = ids[i]["link"] if i < n else "exit"
        by_roundabout = (i < n and isinstance(zones[i], RoundaboutZone)) or (
            i > 0 and isinstance(zones[i - 1], RoundaboutZone)
        )
        edges[link] = dict(
            frm=state["previous"], to=to, speed=road_limits[i], priority=2 if by_roundabout else 3
        )
        targets[link] = target
        # the road after a merge (an intersection) takes the ramp (a turning side road) and
        # the main road
        for frm, visibility in state["into_next"]:
            connections.append(_connection(frm, link, visibility))
        state["into_next"] = []
        main.append(link)
        return link

    owners: dict[str, str] = {}
    known: set[str] = set(nodes)

    def own(name: str) -> None:
        """The nodes added since the last call belong to zone ``name``."""
        for node in nodes:
            if node not in known:
                owners[node] = name
                known.add(node)

    for i, zone in enumerate(zones):
        own(zones[i - 1].name if i else "")
        z = ids[i]
        if isinstance(zone, MergeZone):
            p = zone.merge_position_m
            angle = math.radians(zone.ramp_angle_deg)
            nodes[z["node"]] = (p - offset, 0.0)
            nodes[z["ramp_start"]] = (
                p - offset - zone.ramp_length_m * math.cos(angle),
                -zone.ramp_length_m * math.sin(angle),
            )
            link = add_link(i, z["node"], p)
            edges[z["ramp"]] = dict(
                frm=z["ramp_start"], to=z["node"], speed=zone.ramp_speed_limit_mps, priority=1
            )
            joins[zone.road_name] = (zone.name, z["ramp"])
            state["into_next"] = [(z["ramp"], zone.ramp_visibility_m), (link, None)]
            after_entry[i] = len(main)
            state["previous"] = z["node"]
        elif isinstance(zone, IntersectionZone):
            p = zone.position_m
            centre = (p - offset, 0.0)
            nodes[z["node"]] = centre
            if zone.right_of_way == "all_way":
                node_types[z["node"]] = "allway_stop"
            link = add_link(i, z["node"], p)
            state["into_next"] = [(link, None)]
            length, speed = zone.side_length_m, zone.speed_limit_mps
            side = 1 if zone.right_of_way == "main" else 3
            for arm in SIDE_ARMS:
                if getattr(zone, arm) != "none" or any(
                    getattr(zone, other) == "cross" for other in SIDE_ARMS if other != arm
                ):
                    dy = length if arm == "north" else -length
                    nodes[z[f"{arm}_end"]] = (centre[0], dy)
            for arm in zone.arms:
                opposite = "south" if arm == "north" else "north"
                road = zone.road_of(arm)
                edges[z[f"{arm}_in"]] = dict(
                    frm=z[f"{arm}_end"], to=z["node"], speed=speed, priority=side
                )
                joins[road] = (zone.name, z[f"{arm}_in"])
                if getattr(zone, arm) == "cross":
                    edges[z[f"{arm}_out"]] = dict(
                        frm=z["node"], to=z[f"{opposite}_end"], speed=speed, priority=side
                    )
                    connections.append(
                        _connection(z[f"{arm}_in"], z[f"{arm}_out"], zone.side_visibility_m)
                    )
                    side_routes[road] = (z[f"{arm}_in"], z[f"{arm}_out"])
                else:
                    state["into_next"].append((z[f"{arm}_in"], zone.side_visibility_m))
            after_entry[i] = len(main)
            state["previous"] = z["node"]
        elif isinstance(zone, SpeedReduction):
            start, end = zone.start_position_m, zone.start_position_m + zone.length_m
            nodes[z["start"]] = (start - offset, 0.0)
            nodes[z["end"]] = (end - offset, 0.0)
            add_link(i, z["start"], start)
            edges[z["edge"]] = dict(
                frm=z["start"], to=z["end"], speed=zone.speed_limit_mps, priority=3
            )
            targets[z["edge"]] = end
            after_entry[i] = len(main)
            main.append(z["edge"])
            state["previous"] = z["end"]
        else:
            ring, r = z["ring"], zone.radius_m
            centre = (zone.entry_position_m - offset + r, 0.0)
            link = add_link(i, f"{ring}_w", zone.entry_position_m)
            quarter = math.pi * r / 2
            after_entry[i] = len(main)
            for k, (a, b) in enumerate((("west", "south"), ("south", "east"))):
                main.append(_ring_edge(ring, a, b))
                targets[main[-1]] = zone.entry_position_m + (k + 1) * quarter
            entry_arm = ARMS.index(zone.adjacent_entry_arm)
            adjacent_ring = _ring_edge(ring, ARMS[entry_arm], ARMS[(entry_arm + 1) % len(ARMS)])
            for frm, to in ((link, main[-2]), (z["adj_in"], adjacent_ring)):
                connections.append(_connection(frm, to, zone.entry_visibility_m))
            rings.append((i, zone, centre))
            state["previous"] = f"{ring}_e"
            offset = zone_exit_m(zone) - (centre[0] + r)
    own(zones[-1].name)
    last = zones[-1]
    if isinstance(last, RoundaboutZone):
        nodes["end"] = _arm_point(rings[-1][2], last.radius_m, "east", scenario.exit_length_m)
    else:
        nodes["end"] = (zone_exit_m(last) - offset + scenario.exit_length_m, 0.0)
    add_link(n, "end", scenario.test_route_length_m)

    adjacent_routes: dict[int, tuple[str, ...]] = {}
    roundabouts = []
    for i, zone, centre in rings:
        z, ring, r = ids[i], ids[i]["ring"], zone.radius_m
        nodes[z["adj_start"]] = _arm_point(
            centre, r, zone.adjacent_entry_arm, zone.adjacent_approach_length_m
        )
        for arm in ARMS:
            nodes[f"{ring}_{arm[0]}"] = _arm_point(centre, r, arm)
        speed = zone.speed_limit_mps
        circulating = speed
        if zone.curvature_caps_speed:
            circulating = min(speed, math.sqrt(zone.max_lateral_accel_mps2 * r))
        edges[z["adj_in"]] = dict(
            frm=z["adj_start"], to=f"{ring}_{zone.adjacent_entry_arm[0]}", speed=speed, priority=2
        )
        ring_edges = []
        for a, b in zip(ARMS, ARMS[1:] + ARMS[:1], strict=True):
            ring_edges.append(_ring_edge(ring, a, b))
            edges[ring_edges[-1]] = dict(
                frm=f"{ring}_{a[0]}",
                to=f"{ring}_{b[0]}",
                speed=circulating,
                priority=4,
                shape=_arc(centre, r, a, b),
            )
        roundabouts.append(([f"{ring}_{a[0]}" for a in ARMS], ring_edges))
        own(zone.name)
        route = [z["adj_in"]]
        k = ARMS.index(zone.adjacent_entry_arm)
        while True:
            a, b = ARMS[k % len(ARMS)], ARMS[(k + 1) % len(ARMS)]
            route.append(_ring_edge(ring, a, b))
            k += 1
            if b == zone.adjacent_exit_arm:
                break
        if zone.adjacent_exit_arm == "east":  # onto the test route, to its end
            route += main[after_entry[i] + 2 :]
        else:
            nodes[z["adj_end"]] = _arm_point(
                centre, r, zone.adjacent_exit_arm, zone.adjacent_exit_length_m
            )
            edges[z["adj_out"]] = dict(
                frm=f"{ring}_{zone.adjacent_exit_arm[0]}", to=z["adj_end"], speed=speed, priority=2
            )
            route.append(z["adj_out"])
        joins[zone.road_name] = (zone.name, route[route.index(main[after_entry[i]]) - 1])
        adjacent_routes[i] = tuple(route)

    routes: dict[str, tuple[str, ...]] = {ROUTE_MAIN: tuple(main)}
    for i, zone in enumerate(zones):
        if isinstance(zone, MergeZone):
            end = len(main)
            if zone.ramp_leaves_after is not None:
                j = [z.name for z in zones].index(zone.ramp_leaves_after)
                end = after_entry[j] + (2 if isinstance(zones[j], RoundaboutZone) else 1)
            routes[zone.road_name] = (ids[i]["ramp"], *main[after_entry[i] : end])
        elif isinstance(zone, RoundaboutZone):
            routes[zone.road_name] = adjacent_routes[i]
        elif isinstance(zone, IntersectionZone):
            for arm in zone.arms:
                road = zone.road_of(arm)
                if road in side_routes:
                    routes[road] = side_routes[road]
                else:  # (a T) onto the test route, to its end
                    routes[road] = (ids[i][f"{arm}_in"], *main[after_entry[i] :])
    joins_lane = {zone.name: not isinstance(zone, IntersectionZone) or zone.turns for zone in zones}
    entries = {zone.name: ids[i]["link"] for i, zone in enumerate(zones)}
    owners.pop("start", None)
    owners.pop("end", None)
    return _Layout(
        nodes,
        edges,
        routes,
        targets,
        joins,
        connections,
        roundabouts,
        joins_lane,
        node_types,
        entries,
        owners,
    )


def _write_plain_xml(
    layout: _Layout, scenario: Scenario, folder: Path, lengths: dict[str, float] | None
) -> dict[str, Path]:
    nodes = ET.Element("nodes")
    for node_id, (x, y) in layout.nodes.items():
        kind = layout.node_types.get(node_id, "priority")
        ET.SubElement(nodes, "node", id=node_id, x=f"{x:.3f}", y=f"{y:.3f}", type=kind)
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
    for ring_nodes, ring_edges in layout.roundabouts:
        ET.SubElement(edges, "roundabout", nodes=" ".join(ring_nodes), edges=" ".join(ring_edges))
    connections = ET.Element("connections")
    for attrs in layout.connections:
        ET.SubElement(connections, "connection", attrs)
    paths = {}
    for name, root in (("nod", nodes), ("edg", edges), ("con", connections)):
        ET.indent(root)
        path = folder / f"corridor.{name}.xml"
        ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
        paths[name] = path
    return paths


def _netconvert_options(scenario: Scenario) -> list[str]:
    capping = [r for r in scenario.roundabouts if r.curvature_caps_speed]
    turn_limit = f"{capping[0].max_lateral_accel_mps2:g}" if capping else "-1"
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


def _check_connected(net_path: Path, layout: _Layout) -> None:
    """Every route's consecutive edges are connected in the built network; else the zone
    where they meet is named."""
    net = sumolib.net.readNet(str(net_path))
    for route, edges in layout.routes.items():
        for edge_id, next_id in zip(edges[:-1], edges[1:], strict=True):
            if not net.getEdge(edge_id).getConnections(net.getEdge(next_id)):
                raise NetworkError(
                    f"zone '{layout.zone_of_edge(edge_id)}': netconvert did not connect road "
                    f"'{route}' from edge {edge_id} to {next_id}; change the zone's geometry."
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
        _check_connected(probe, layout)
        main = layout.routes[ROUTE_MAIN]
        internal = _internal_lengths(probe, main)
        targets = layout.targets
        # The internal lanes push each later junction downstream; shorten the edge after them.
        lengths = {}
        position = 0.0
        for edge_id in main:
            lengths[edge_id] = targets[edge_id] - position
            position = targets[edge_id] + internal.get(edge_id, 0.0)
            if lengths[edge_id] <= 1.0:
                raise NetworkError(
                    f"zone '{layout.zone_of_edge(edge_id)}': the scenario leaves the test "
                    f"route's edge {edge_id} next to it only {lengths[edge_id]:.1f} m long; "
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
    # per zone name: whether its approaches continue on one lane past it (all but a crossing)
    joins_lane: dict[str, bool] = field(default_factory=dict)
    # per zone name: the approach whose lane goes on through the zone (the main road, the
    # ring), None for an SRZ
    through: dict[str, str | None] = field(default_factory=dict)
    # per zone name: pairs of approaches whose paths do not meet (the two side roads of a
    # four-leg crossing pass each other); the coordination still schedules them as conflicting,
    # the post-encroachment times leave them out
    compatible: dict[str, frozenset[frozenset[str]]] = field(default_factory=dict)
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
            if not self.joins_lane.get(name, True):  # a crossing: the approaches never join
                offsets.update({(route, name): 0.0 for route in routes})
                continue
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
    scenario: Scenario, layout: _Layout, route_spans: dict[str, list[LaneSpan]]
) -> dict[str, list[Zone]]:
    """Each route's zones in its own coordinates (distance along the route) [m].

    A zone's merging zone starts where the route enters the zone's junction (for the SRZ:
    where the reduced limit starts); the control zone is the L_z before it on the same route.
    A road's zones are the one where it joins the test route and those after it whose
    test-route edge into the junction it drives on (a crossing side road has none, a ramp
    that leaves the corridor none past where it leaves). A roundabout's road enters the ring
    upstream: its zone is measured from where it enters the test route's entry junction, the
    control zone cut at its start.
    """
    main_zones = scenario.intervals()
    out: dict[str, list[Zone]] = {ROUTE_MAIN: main_zones}
    names = [z.name for z in main_zones]
    for route, spans in route_spans.items():
        if route == ROUTE_MAIN:
            continue
        zone_name, edge = layout.joins[route]
        joined = names.index(zone_name)
        entry = _edge_end(spans, edge)
        edges = {span.edge_id for span in spans}
        zones = []
        for z in main_zones[joined:]:
            if z.name != zone_name:
                if layout.entries[z.name] not in edges:
                    continue
                entry = _edge_end(spans, layout.entries[z.name])
            if entry >= spans[-1].end_m:
                continue  # (a route that ends where a zone's merging zone starts)
            start = entry - z.control_length_m
            if z.name == zone_name and z.kind == "roundabout":
                start = max(0.0, start)
            elif start < 0:
                raise NetworkError(
                    f"zone '{z.name}': its control zone ({z.control_length_m:g} m) is longer "
                    f"than road '{route}' before it ({entry:.1f} m in the built network)"
                )
            update = {
                "control_start_m": start,
                "merge_start_m": entry,
                "merge_end_m": entry + z.merging_length_m,
            }
            zones.append(z.model_copy(update=update))
        out[route] = zones
    return out


def _inside_junction(spans: list[LaneSpan], entry_m: float) -> float:
    """Length of the junction's internal lanes that begin where a route enters it [m]."""
    inside = 0.0
    for span in spans:
        if span.edge_id.startswith(":") and abs(span.start_m - (entry_m + inside)) < 0.05:
            inside += span.length_m
    return inside


def _check_conflict_area(
    route_zones: dict[str, list[Zone]], route_spans: dict[str, list[LaneSpan]], length_m: float
) -> None:
    """An intersection's merging zone must cover its conflict area: the coordinator lets a
    conflicting vehicle enter once its predecessor has left the merging zone, so the
    predecessor's rear must be out of the junction by then, on every route through it."""
    for route, zones in route_zones.items():
        for zone in zones:
            if zone.kind != "intersection":
                continue
            needed = _inside_junction(route_spans[route], zone.merge_start_m) + length_m
            if zone.merging_length_m < needed - 0.05:
                raise NetworkError(
                    f"zone '{zone.name}': its merging zone ({zone.merging_length_m:g} m) does "
                    f"not cover the crossing for road '{route}' ({needed - length_m:.1f} m "
                    f"inside the junction plus a vehicle of {length_m:g} m); make "
                    f"merging_zone_length_m at least {math.ceil(needed * 10) / 10:g} m"
                )


def load_corridor(scenario: Scenario, files: NetworkFiles) -> Corridor:
    """Measure every route in the built network and attach the scenario's zones."""
    net = sumolib.net.readNet(str(files.net_file), withInternal=True)
    layout = _layout(scenario)
    route_spans = {name: _route_spans(net, edges) for name, edges in files.routes.items()}
    route_zones = _route_zones(scenario, layout, route_spans)
    _check_conflict_area(route_zones, route_spans, scenario.vehicles.length_m)
    joins = {route: zone for route, (zone, _) in layout.joins.items()}
    approaches = {
        (route, zone.name): _approach(zone, route, joins.get(route) == zone.name)
        for route, zones in route_zones.items()
        for zone in zones
    }
    compatible = {}
    for zone in scenario.zones:
        if isinstance(zone, IntersectionZone) and not zone.turns and len(zone.arms) == 2:
            compatible[zone.name] = frozenset({frozenset(zone.road_of(a) for a in zone.arms)})
    return Corridor(
        spans=route_spans[ROUTE_MAIN],
        zones=scenario.intervals(),
        route_spans=route_spans,
        route_zones=route_zones,
        approaches=approaches,
        right_of_way={zone.name: _right_of_way(zone) for zone in scenario.zones},
        joins_lane=dict(layout.joins_lane),
        through={zone.name: _through(zone) for zone in scenario.zones},
        compatible=compatible,
    )


def _right_of_way(zone) -> str | None:
    """The approach with the right of way at a zone (SUMO's junction gives it too): the main
    road at a merge and at a priority intersection, the ring at a roundabout; None at an SRZ
    and at an all-way stop."""
    if isinstance(zone, RoundaboutZone):
        return "circulating"
    if isinstance(zone, IntersectionZone) and zone.right_of_way == "all_way":
        return None
    return None if isinstance(zone, SpeedReduction) else ROUTE_MAIN


def _through(zone) -> str | None:
    """The approach whose lane goes on through a zone (the others join it or cross it)."""
    if isinstance(zone, RoundaboutZone):
        return "circulating"
    return None if isinstance(zone, SpeedReduction) else ROUTE_MAIN


def _approach(zone: Zone, route: str, joins_here: bool) -> str:
    """The approach (lane) a route arrives on at a zone: at a merge the main road ('main') or,
    for the road that joins there, the ramp (named as the road); at an intersection the main
    road or a side road (named as the road); at a roundabout the entry or, for its adjacent
    road, the ring ('circulating'); at an SRZ the main road."""
    if zone.kind in ("merge", "intersection"):
        return route if joins_here else ROUTE_MAIN
    if zone.kind == "roundabout":
        return "circulating" if joins_here else "entry"
    return ROUTE_MAIN
