"""The map expansion of a synthetic dataroot: ``ROOT/maps/expansion/<location>.json`` in the devkit's
version-1.3 schema, which ``nuscenes.map_expansion.map_api.NuScenesMap`` loads (docs/data-format.md).

Each scene's road is the Frenet layout of ``road.py`` along its reference line over the stretch the cameras
draw (the ego's arc lengths +- 110 m), cut into pieces of constant curvature (at most 100 m): per piece a
``road_segment`` over the asphalt, and outside turns two ``road_block`` (one per direction), five ``lane``
(three with the ego, two oncoming) with their centre lines (``arcline_path_3``) and ``connectivity``, the
lane and road dividers and the parking strip as a ``carpark_area``. A 90-degree turn is an intersection
``road_segment`` holding five ``lane_connector``, with a ``ped_crossing`` on each side and a ``stop_line``
before the entry. Sidewalks are ``walkway``; ``drivable_area`` is the union of the asphalt.

Scenes at one location share its file: the drivable area is the union of their roads, and a walkway is cut
where another scene's road crosses it; the road records of two crossing scenes overlap there, as lane
connectors overlap inside an intersection.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from llavida_core.data.synth import road as road_mod
from llavida_core.data.synth.tables import token

MARGIN_M = 110.0  # the road the cameras draw around the ego's arc lengths (writer.py)
PIECE_MAX_M = 100.0
ARC_SAMPLE_STEPS = 4  # one sample every metre of reference line in curves
INTERSECTION_MAX_RADIUS_M = 25.0  # turns (R 12-19 m) are intersections, bends (R >= 33 m) are road
STRAIGHT_RADIUS_M = 999.0  # the radius a straight arcline path carries (its curved parts have length 0)
EDGE_SOLID_D = -5.25  # the white edge line between the right lane and the parking strip
DASHED_D = (-1.75, 1.75, 8.75)
CENTRE_D = 5.25  # the double yellow line: the road divider
LANES = ((-5.25, -1.75, +1), (-1.75, 1.75, +1), (1.75, 5.25, +1), (5.25, 8.75, -1), (8.75, 12.25, -1))
CROSSING_GRID = (4, 16)  # a crosswalk 1..4 m outside the intersection (grid steps of 0.25 m)
STOP_GRID = (18, 22)  # the stop line 4.5..5.5 m before the entry
VERSION = "1.3"
ROUND = 4


@dataclass
class RoadGeometry:
    """What the map needs of one scene (kept instead of the scene: samples of its reference line)."""

    name: str
    grid: np.ndarray  # (S,) grid indices of the samples along the reference line
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    pieces: list  # [(first sample, last sample, curvature, is_intersection)]

    def xy(self, d: float, sl: slice = slice(None)) -> np.ndarray:
        h = self.heading[sl]
        return np.stack([self.x[sl] - d * np.sin(h), self.y[sl] + d * np.cos(h)], axis=1)

    def pose(self, d: float, i: int, turn: float = 0.0) -> list[float]:
        """[x, y, yaw] at offset ``d`` of sample ``i``, the yaw turned by ``turn`` (pi: against the road)."""
        h = float(self.heading[i])
        x, y = float(self.x[i]) - d * math.sin(h), float(self.y[i]) + d * math.cos(h)
        return [round(x, ROUND), round(y, ROUND), round(_yaw(h + turn), 6)]

    def at(self, grid_index: int) -> int:
        return int(np.searchsorted(self.grid, grid_index))


def road_geometry(name: str, road, ego_s: np.ndarray) -> RoadGeometry:
    """The samples and constant-curvature pieces of a scene's road over the drawn stretch (``ego_s``: the
    ego's arc lengths)."""
    to_grid = lambda s: int(round((s - road.s0) / road_mod.STEP_M))  # noqa: E731
    lo = max(0, to_grid(float(ego_s.min()) - MARGIN_M))
    hi = min(len(road.x) - 1, to_grid(float(ego_s.max()) + MARGIN_M))
    k = road.curvature
    runs, i = [], lo
    while i < hi:
        j = i + 1
        while j < hi and k[j] == k[i]:
            j += 1
        n = math.ceil((j - i) * road_mod.STEP_M / PIECE_MAX_M)
        cuts = [i + round(m * (j - i) / n) for m in range(n + 1)]
        runs.extend((a, b, float(k[i])) for a, b in zip(cuts, cuts[1:]))
        i = j
    marks = {lo, hi}
    for a, b, kappa in runs:
        marks.update((a, b))
        if kappa != 0.0:
            marks.update(range(a, b, ARC_SAMPLE_STEPS))
        if _is_intersection(kappa):
            marks.update(g for g in (a - CROSSING_GRID[1], a - CROSSING_GRID[0], a - STOP_GRID[1], a - STOP_GRID[0],
                                     b + CROSSING_GRID[0], b + CROSSING_GRID[1]) if lo <= g <= hi)
    grid = np.array(sorted(marks), dtype=np.int64)
    geo = RoadGeometry(name, grid, road.x[grid], road.y[grid], road.heading[grid], [])
    geo.pieces = [(geo.at(a), geo.at(b), kappa, _is_intersection(kappa)) for a, b, kappa in runs]
    return geo


def _is_intersection(kappa: float) -> bool:
    return abs(kappa) * INTERSECTION_MAX_RADIUS_M > 1.0


def _band(geo: RoadGeometry, d0: float, d1: float, a: int, b: int) -> np.ndarray:
    """Exterior ring (open, counter-clockwise) of the strip d0 < d < d1 between samples a and b."""
    sl = slice(a, b + 1)
    return np.concatenate([geo.xy(d0, sl), geo.xy(d1, sl)[::-1]])


def _yaw(h: float) -> float:
    return math.atan2(math.sin(h), math.cos(h))


class _Map:
    """The records of one location's file; nodes at equal (rounded) coordinates are one node."""

    LAYERS = ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
              "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
              "lane_connector")

    def __init__(self, location: str):
        self.location = location
        self.layers = {name: [] for name in self.LAYERS}
        self.arcline_path_3: dict = {}
        self.connectivity: dict = {}
        self._nodes: dict = {}
        # geometric records are numbered (cheaper than a digest each): 24 hex digits of the kind, 8 of the count
        self._prefix = {kind: token("map", location, kind)[:24] for kind in ("node", "polygon", "line")}

    def token(self, *parts) -> str:
        return token("map", self.location, *parts)

    def _next(self, kind: str) -> str:
        return f"{self._prefix[kind]}{len(self.layers[kind]):08x}"

    def nodes(self, xy: np.ndarray) -> list[str]:
        out = []
        for x, y in np.round(np.asarray(xy, dtype=np.float64), ROUND).tolist():
            key = (x + 0.0, y + 0.0)  # -0.0 is 0.0
            tok = self._nodes.get(key)
            if tok is None:
                tok = self._nodes[key] = self._next("node")
                self.layers["node"].append({"token": tok, "x": key[0], "y": key[1]})
            out.append(tok)
        return out

    def polygon(self, exterior: list[str], holes=()) -> str:
        tok = self._next("polygon")
        self.layers["polygon"].append({"token": tok, "exterior_node_tokens": exterior,
                                       "holes": [{"node_tokens": h} for h in holes]})
        return tok

    def shape(self, polygon) -> str:
        """A shapely polygon's record (its rings open, as the devkit's)."""
        ring = lambda r: self.nodes(np.asarray(r.coords)[:-1])  # noqa: E731
        return self.polygon(ring(polygon.exterior), [ring(h) for h in polygon.interiors])

    def line(self, nodes: list[str]) -> str:
        tok = self._next("line")
        self.layers["line"].append({"token": tok, "node_tokens": nodes})
        return tok

    def add(self, layer: str, key: tuple, **fields) -> str:
        tok = self.token(layer, *key)
        self.layers[layer].append({"token": tok, **fields})
        return tok

    def document(self) -> dict:
        xy = np.array([[n["x"], n["y"]] for n in self.layers["node"]] or [[0.0, 0.0]])
        canvas = [round(max(float(xy[:, 0].max()), 0.0) + 100.0, 1), round(max(float(xy[:, 1].max()), 0.0) + 100.0, 1)]
        return {"version": VERSION, "canvas_edge": canvas, **self.layers, "arcline_path_3": self.arcline_path_3,
                "connectivity": self.connectivity}


class _Columns:
    """The node tokens of a scene's samples at each lateral offset, made once and shared by its records."""

    def __init__(self, m: _Map, geo: RoadGeometry):
        self.m, self.geo, self._tokens = m, geo, {}

    def __call__(self, d: float, a: int, b: int, reverse: bool = False) -> list[str]:
        if d not in self._tokens:
            self._tokens[d] = self.m.nodes(self.geo.xy(d))
        col = self._tokens[d][a:b + 1]
        return col[::-1] if reverse else col

    def band(self, d0: float, d1: float, a: int, b: int) -> list[str]:
        """The open exterior ring of the strip d0 < d < d1 between samples a and b (counter-clockwise)."""
        return self(d0, a, b) + self(d1, a, b, reverse=True)

    def edge(self, d0: float, d1: float, i: int) -> list[str]:
        return [self(d0, i, i)[0], self(d1, i, i)[0]]


def _arcline(geo: RoadGeometry, a: int, b: int, d: float, kappa: float, direction: int) -> dict:
    """The centre line at offset ``d`` over samples a..b as one arcline path, in the travel direction."""
    ds = float(geo.grid[b] - geo.grid[a]) * road_mod.STEP_M
    stretch = 1.0 - kappa * d  # > 0: no offset reaches a turn's centre
    curvature = direction * kappa / stretch  # left positive along the travel direction
    start, end = (a, b) if direction > 0 else (b, a)
    flip = 0.0 if direction > 0 else math.pi
    length = round(ds * stretch, 6)
    if curvature == 0.0:
        shape, radius, lengths = "LSL", STRAIGHT_RADIUS_M, [0.0, length, 0.0]
    else:
        shape, radius, lengths = ("LSL" if curvature > 0 else "RSR"), round(1.0 / abs(curvature), 6), [length, 0.0, 0.0]
    return {"start_pose": geo.pose(d, start, flip), "end_pose": geo.pose(d, end, flip), "shape": shape,
            "radius": radius, "segment_length": lengths}


def _divider_type(d: float) -> str | None:
    if d == EDGE_SOLID_D:
        return "SINGLE_SOLID_WHITE"
    return "SINGLE_DASHED_WHITE" if d in DASHED_D else None


def _segments(c: _Columns, d: float, a: int, b: int, direction: int) -> list[dict]:
    """The divider nodes along one side of a lane, in its travel direction ([] where no divider is drawn)."""
    kind = _divider_type(d)
    return [] if kind is None else [{"node_token": t, "segment_type": kind} for t in c(d, a, b, direction < 0)]


def _lanes(c: _Columns, p: int, a: int, b: int, kappa: float, inter: bool) -> list[str]:
    """The five lanes (or lane connectors, in an intersection) of piece ``p`` with their centre lines."""
    m, name, out = c.m, c.geo.name, []
    for j, (d0, d1, direction) in enumerate(LANES):
        polygon = m.polygon(c.band(d0, d1, a, b))
        if inter:
            tok = m.add("lane_connector", (name, p, j), polygon_token=polygon)
        else:
            start, end = (a, b) if direction > 0 else (b, a)
            right, left = (d0, d1) if direction > 0 else (d1, d0)
            tok = m.add("lane", (name, p, j), polygon_token=polygon, lane_type="CAR",
                        from_edge_line_token=m.line(c.edge(right, left, start)),
                        to_edge_line_token=m.line(c.edge(right, left, end)),
                        left_lane_divider_segments=_segments(c, left, a, b, direction),
                        right_lane_divider_segments=_segments(c, right, a, b, direction))
        m.arcline_path_3[tok] = [_arcline(c.geo, a, b, (d0 + d1) / 2, kappa, direction)]
        m.connectivity[tok] = {"incoming": [], "outgoing": []}
        out.append(tok)
    return out


def _connect(m: _Map, before: list[str] | None, after: list[str]) -> None:
    """Lane j of a piece continues lane j of the previous one (oncoming lanes the other way)."""
    if before is None:
        return
    for (_, _, direction), u, v in zip(LANES, before, after):
        src, dst = (u, v) if direction > 0 else (v, u)
        m.connectivity[src]["outgoing"].append(dst)
        m.connectivity[dst]["incoming"].append(src)


def _road_parts(c: _Columns, p: int, a: int, b: int, segment: str) -> str:
    """Road blocks, parking, dividers of a piece outside intersections; returns the ego-direction block."""
    m, name, blocks = c.m, c.geo.name, []
    for side, (d0, d1, direction) in enumerate(((LANES[0][0], CENTRE_D, +1), (CENTRE_D, LANES[-1][1], -1))):
        start, end = (a, b) if direction > 0 else (b, a)
        blocks.append(m.add("road_block", (name, p, side), polygon_token=m.polygon(c.band(d0, d1, a, b)),
                            from_edge_line_token=m.line(c.edge(d0, d1, start)),
                            to_edge_line_token=m.line(c.edge(d0, d1, end)), road_segment_token=segment))
    m.add("carpark_area", (name, p), polygon_token=m.polygon(c.band(road_mod.ROAD_EDGES[0], EDGE_SOLID_D, a, b)),
          orientation=round(_yaw(c.geo.heading[(a + b) // 2]), 6), road_block_token=blocks[0])
    for d in (EDGE_SOLID_D, *DASHED_D):
        nodes = c(d, a, b)
        m.add("lane_divider", (name, p, d), line_token=m.line(nodes),
              lane_divider_segments=[{"node_token": t, "segment_type": _divider_type(d)} for t in nodes])
    m.add("road_divider", (name, p), line_token=m.line(c(CENTRE_D, a, b)), road_segment_token=segment)
    return blocks[0]


def _piece_of(geo: RoadGeometry, i: int) -> int:
    return next((p for p, (_, b, _, _) in enumerate(geo.pieces) if i < b), len(geo.pieces) - 1)


def _crossings(c: _Columns, p: int, segments: list[str], blocks: dict) -> None:
    """A crosswalk on each side of intersection piece ``p`` and a stop line before its entry."""
    m, geo = c.m, c.geo
    a, b = geo.grid[geo.pieces[p][0]], geo.grid[geo.pieces[p][1]]
    spans = {"entry": (a - CROSSING_GRID[1], a - CROSSING_GRID[0]), "exit": (b + CROSSING_GRID[0], b + CROSSING_GRID[1])}
    crossing = {}
    for which, (g0, g1) in spans.items():
        if g0 >= geo.grid[0] and g1 <= geo.grid[-1]:
            i0, i1 = geo.at(g0), geo.at(g1)
            crossing[which] = m.add("ped_crossing", (geo.name, p, which), road_segment_token=segments[_piece_of(geo, i0)],
                                    polygon_token=m.polygon(c.band(*road_mod.ROAD_EDGES, i0, i1)))
    g0, g1 = a - STOP_GRID[1], a - STOP_GRID[0]
    if "entry" in crossing and g0 >= geo.grid[0]:
        i0, i1 = geo.at(g0), geo.at(g1)
        m.add("stop_line", (geo.name, p), stop_line_type="PED_CROSSING", ped_crossing_tokens=[crossing["entry"]],
              traffic_light_tokens=[], road_block_token=blocks.get(_piece_of(geo, i0), ""),
              polygon_token=m.polygon(c.band(LANES[0][0], CENTRE_D, i0, i1)))


def _scene_records(m: _Map, geo: RoadGeometry, drivable_area: str) -> None:
    c = _Columns(m, geo)
    segments, blocks, before = [], {}, None
    for p, (a, b, kappa, inter) in enumerate(geo.pieces):
        seg = m.add("road_segment", (geo.name, p), polygon_token=m.polygon(c.band(*road_mod.ROAD_EDGES, a, b)),
                    is_intersection=inter, drivable_area_token=drivable_area)
        segments.append(seg)
        lanes = _lanes(c, p, a, b, kappa, inter)
        if not inter:
            blocks[p] = _road_parts(c, p, a, b, seg)
        _connect(m, before, lanes)
        before = lanes
    for p, piece in enumerate(geo.pieces):
        if piece[3]:
            _crossings(c, p, segments, blocks)


def _parts(geom, min_area: float = 0.05) -> list:
    """The polygons of a (multi)polygon result, slivers dropped."""
    polys = getattr(geom, "geoms", [geom])
    return [g for g in polys if g.geom_type == "Polygon" and g.area >= min_area]


def _location_map(location: str, geos: list[RoadGeometry]) -> dict:
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    m = _Map(location)
    last = [len(g.grid) - 1 for g in geos]
    asphalt = [Polygon(_band(g, *road_mod.ROAD_EDGES, 0, n)) for g, n in zip(geos, last)]
    area = [m.shape(p) for p in _parts(unary_union(asphalt))]
    drivable_area = m.add("drivable_area", ("all",), polygon_tokens=area)
    for i, (geo, n) in enumerate(zip(geos, last)):
        _scene_records(m, geo, drivable_area)
        for side, band in enumerate((road_mod.SIDEWALK_RIGHT, road_mod.SIDEWALK_LEFT)):
            walk = Polygon(_band(geo, *band, 0, n))
            crossing = [a for j, a in enumerate(asphalt) if j != i and a.intersects(walk)]
            pieces = _parts(walk.difference(unary_union(crossing))) if crossing else [walk]
            for q, piece in enumerate(pieces):
                m.add("walkway", (geo.name, side, q), polygon_token=m.shape(piece))
    return m.document()


def write_expansion(root: Path, geometries: list[tuple[str, RoadGeometry]]) -> list[Path]:
    """Write ``root/maps/expansion/<location>.json`` for every location of ``geometries`` ((location, road))."""
    by_location: dict[str, list[RoadGeometry]] = {}
    for location, geo in geometries:
        by_location.setdefault(location, []).append(geo)
    paths = []
    for location in sorted(by_location):
        path = Path(root) / "maps" / "expansion" / f"{location}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = _location_map(location, by_location[location])
        path.write_text(json.dumps(doc, separators=(",", ":"), allow_nan=False) + "\n", encoding="utf-8")
        paths.append(path)
    return paths


def earlier_geometries(root: Path, version: str, seed: int) -> list[tuple[str, RoadGeometry]]:
    """(location, road) of the scenes of another version already in ``root`` (one map file serves every
    version of a dataroot, as nuScenes' does): rebuilt from their names, order and the seed."""
    from llavida_core.data.synth import scenario

    out = []
    marker = Path(root) / version / "llavida_scripts.json"
    scenes = json.loads(marker.read_text(encoding="utf-8"))["scenes"]
    for index, (name, entry) in enumerate(scenes.items()):
        _, _, road, ego, _, _ = scenario.make_drive(name, index, seed)
        out.append((entry["location"], road_geometry(name, road, ego.s)))
    return out
