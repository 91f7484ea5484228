"""The nuScenes map expansion of a dataroot (``ROOT/maps/expansion/<location>.json``, version 1.3), read
through the devkit's ``NuScenesMap``, checked first, and the per-keyframe map GT made from it.

A dataroot without ``maps/expansion`` builds without map GT (one line says so; the map metrics then report
"no map"). With it, every location a log names must have a file that is the format: a file that is not is a
one-line :class:`UserError` naming it and the record (docs/guarantees.md). ``NuScenesMap`` answers a patch
query by testing every record of a layer; :class:`IndexedMap` answers the same queries from an R-tree built
once, so :func:`llavida_core.data.map_patch.map_patch` costs milliseconds per keyframe on a city map.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import math
import sys
from pathlib import Path

import numpy as np

from llavida_core.errors import UserError

EXPANSION_DIR = Path("maps") / "expansion"
MAX_FILE_BYTES = 512 * 2 ** 20  # nuScenes' largest map file is well under this
MAX_COORD_M = 1.0e5  # a node beyond 100 km of the map origin is not a city map
MIN_VERSION = "1.3"  # the devkit refuses older files (and compares versions as text, as here)
POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line",
                  "carpark_area")
LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")
LIST_LAYERS = ("node", "line", "polygon", *POLYGON_LAYERS, *LINE_LAYERS, "lane_connector")
DICT_LAYERS = ("arcline_path_3", "connectivity")
ARC_SHAPES = ("LSL", "LSR", "RSL", "RSR", "LRL", "RLR")
REPAIR_TOLERANCE_M2 = 0.01  # an invalid polygon whose repair keeps its area (a spike, a touching ring)


def _gt_layers() -> tuple[str, ...]:
    from llavida_core.data.map_patch import BOUNDARY_LAYERS, DRIVABLE_LAYERS

    return (*BOUNDARY_LAYERS, *DRIVABLE_LAYERS)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _records(path: Path, doc: dict, layer: str) -> list:
    recs = doc.get(layer)
    if not isinstance(recs, list):
        raise UserError(f"{path}: layer {layer!r} is missing or not a list (not a map expansion v{MIN_VERSION} file)")
    for i, r in enumerate(recs):
        if not isinstance(r, dict) or "token" not in r:
            raise UserError(f"{path}: {layer}[{i}] is not a record with a token")
    return recs


def read_expansion(path: Path) -> dict:
    """The parsed file, its size, JSON, version, canvas and layers checked."""
    from llavida_core.io import read_json

    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise UserError(f"{path}: {size / 2 ** 20:.0f} MiB, over the {MAX_FILE_BYTES // 2 ** 20} MiB a map "
                        f"expansion file may have")
    doc = read_json(path, "map expansion file")
    if not isinstance(doc, dict):
        raise UserError(f"{path}: not a map expansion file (a JSON object of layers)")
    version = doc.get("version")
    if not isinstance(version, str) or version < MIN_VERSION:
        raise UserError(f"{path}: map version {version!r}; the devkit needs {MIN_VERSION} or later (download "
                        f"the map expansion v{MIN_VERSION})")
    canvas = doc.get("canvas_edge")
    if not (isinstance(canvas, list) and len(canvas) == 2 and all(_is_number(v) and v > 0 for v in canvas)):
        raise UserError(f"{path}: canvas_edge {canvas!r} is not two positive numbers")
    for layer in LIST_LAYERS:
        _records(path, doc, layer)
    for layer in DICT_LAYERS:
        if not isinstance(doc.get(layer), dict):
            raise UserError(f"{path}: layer {layer!r} is missing or not an object")
    return doc


def _check_nodes(path: Path, doc: dict) -> dict:
    nodes = {}
    for n in doc["node"]:
        x, y = n.get("x"), n.get("y")
        if not (_is_number(x) and _is_number(y) and abs(x) <= MAX_COORD_M and abs(y) <= MAX_COORD_M):
            raise UserError(f"{path}: node {n['token']} at ({x!r}, {y!r}): not finite coordinates within "
                            f"{MAX_COORD_M / 1000:g} km")
        nodes[n["token"]] = (float(x), float(y))
    return nodes


def _token_list(path: Path, where: str, value, known, kind: str) -> list:
    if not isinstance(value, list):
        raise UserError(f"{path}: {where} is not a list of {kind} tokens")
    for t in value:
        if not isinstance(t, (str, type(None))) or t not in known:
            raise UserError(f"{path}: {where} names {kind} {t!r}, which the file does not hold")
    return value


def _check_geometry(path: Path, doc: dict, nodes: dict) -> None:
    """Polygons and lines name existing nodes."""
    for p in doc["polygon"]:
        _token_list(path, f"polygon {p['token']} exterior_node_tokens", p.get("exterior_node_tokens"), nodes, "node")
        holes = p.get("holes")
        if not isinstance(holes, list) or not all(isinstance(h, dict) for h in holes):
            raise UserError(f"{path}: polygon {p['token']} holes is not a list of {{node_tokens}}")
        for h in holes:
            _token_list(path, f"polygon {p['token']} hole", h.get("node_tokens"), nodes, "node")
    for line in doc["line"]:
        _token_list(path, f"line {line['token']} node_tokens", line.get("node_tokens"), nodes, "node")


def _check_references(path: Path, doc: dict, nodes: dict) -> None:
    """What ``NuScenesMap`` resolves when it loads: each record's polygon or line, divider nodes, stop cues."""
    polygons = {p["token"] for p in doc["polygon"]}
    lines = {line["token"] for line in doc["line"]}
    for layer in POLYGON_LAYERS:
        for r in doc[layer]:
            if layer == "drivable_area":
                _token_list(path, f"drivable_area {r['token']} polygon_tokens", r.get("polygon_tokens"), polygons,
                            "polygon")
            else:
                _token_list(path, f"{layer} {r['token']} polygon_token", [r.get("polygon_token")], polygons, "polygon")
    for layer in LINE_LAYERS:
        for r in doc[layer]:
            _token_list(path, f"{layer} {r['token']} line_token", [r.get("line_token")], lines, "line")
    for r in doc["lane"]:
        for side in ("left_lane_divider_segments", "right_lane_divider_segments"):
            segs = r.get(side)
            if not isinstance(segs, list) or not all(isinstance(s, dict) for s in segs):
                raise UserError(f"{path}: lane {r['token']} {side} is not a list of {{node_token, segment_type}}")
            _token_list(path, f"lane {r['token']} {side}", [s.get("node_token") for s in segs], nodes, "node")
    cues = {"PED_CROSSING": "ped_crossing", "TURN_STOP": "ped_crossing", "TRAFFIC_LIGHT": "traffic_light"}
    for r in doc["stop_line"]:
        layer = cues.get(r.get("stop_line_type"))
        if layer is None and r.get("stop_line_type") not in ("STOP_SIGN", "YIELD"):
            raise UserError(f"{path}: stop_line {r['token']} stop_line_type {r.get('stop_line_type')!r} is not "
                            f"one of PED_CROSSING, TURN_STOP, STOP_SIGN, YIELD, TRAFFIC_LIGHT")
        if layer is not None:
            _token_list(path, f"stop_line {r['token']} {layer}_tokens", r.get(f"{layer}_tokens"),
                        {c["token"] for c in doc[layer]}, layer)


def _check_arclines(path: Path, doc: dict) -> None:
    """Lane centre lines (``NuScenesMap.discretize_lanes``): finite poses, a known shape, lengths >= 0."""
    for tok, paths in doc["arcline_path_3"].items():
        if not isinstance(paths, list) or not all(isinstance(a, dict) for a in paths):
            raise UserError(f"{path}: arcline_path_3 {tok} is not a list of arcline paths")
        for a in paths:
            poses = [a.get("start_pose"), a.get("end_pose")]
            lengths = a.get("segment_length")
            ok = (all(isinstance(p, list) and len(p) == 3 and all(_is_number(v) and abs(v) <= MAX_COORD_M for v in p)
                      for p in poses)
                  and a.get("shape") in ARC_SHAPES and _is_number(a.get("radius")) and a["radius"] > 0
                  and isinstance(lengths, list) and len(lengths) == 3 and all(_is_number(v) and v >= 0 for v in lengths))
            if not ok:
                raise UserError(f"{path}: arcline_path_3 {tok}: {a!r} is not an arcline path (finite poses within "
                                f"{MAX_COORD_M / 1000:g} km, shape one of {', '.join(ARC_SHAPES)}, radius > 0, three "
                                f"lengths >= 0)")


def _check_polygons(path: Path, doc: dict, nodes: dict) -> tuple[dict, int]:
    """The polygons of the layers the GT reads must be polygons: at least 3 nodes, and not self-intersecting.

    An invalid polygon whose repair (``buffer(0)``) keeps its area is a spike or a touching ring, not a
    self-intersection: a boundary polygon of that kind is skipped, as the reference skips invalid ones, a
    drivable one is used repaired. Returns ({polygon token: repaired}, how many were skipped)."""
    import shapely
    from shapely.geometry import Polygon

    from llavida_core.data.map_patch import DRIVABLE_LAYERS

    polygons = {p["token"]: p for p in doc["polygon"]}
    repaired, skipped = {}, 0
    for layer in _gt_layers():
        for r in doc[layer]:
            for tok in (r["polygon_tokens"] if layer == "drivable_area" else [r["polygon_token"]]):
                rec = polygons[tok]
                shell = [nodes[t] for t in rec["exterior_node_tokens"]]
                holes = [[nodes[t] for t in h["node_tokens"]] for h in rec["holes"] if h["node_tokens"]]
                if len(set(shell)) < 3 or any(len(set(h)) < 3 for h in holes):
                    raise UserError(f"{path}: {layer} {r['token']}: polygon {tok} has a ring of fewer than 3 "
                                    f"distinct nodes")
                poly = Polygon(shell, holes)
                if poly.is_valid:
                    continue
                fixed = poly.buffer(0)
                if abs(fixed.area - poly.area) > max(REPAIR_TOLERANCE_M2, 1e-6 * fixed.area):
                    raise UserError(f"{path}: {layer} {r['token']}: polygon {tok} is not a valid polygon "
                                    f"({shapely.is_valid_reason(poly)})")
                if layer in DRIVABLE_LAYERS:
                    repaired[tok] = fixed
                else:
                    skipped += 1
    return repaired, skipped


class IndexedMap:
    """``get_records_in_patch`` / ``get`` / ``extract_polygon`` of a ``NuScenesMap`` for the layers the map GT
    reads, answered from an R-tree of the polygons extracted once: the same records in the same (layer) order
    as the devkit, which tests every record of the layer per query."""

    def __init__(self, nusc_map, repaired: dict, layers):
        from shapely import STRtree

        self.map = nusc_map
        self._repaired = repaired
        self._polygons: dict = {}
        self._trees = {}
        for layer in layers:
            records = getattr(nusc_map, layer)
            geoms, owner = [], []
            for i, rec in enumerate(records):
                for tok in (rec["polygon_tokens"] if layer == "drivable_area" else [rec["polygon_token"]]):
                    geoms.append(self.extract_polygon(tok))
                    owner.append(i)
            self._trees[layer] = (STRtree(geoms), np.asarray(owner, dtype=np.int64), records)

    def extract_polygon(self, token: str):
        poly = self._polygons.get(token)
        if poly is None:
            poly = self._polygons[token] = self._repaired.get(token) or self.map.extract_polygon(token)
        return poly

    def get(self, layer: str, token: str) -> dict:
        return self.map.get(layer, token)

    def get_records_in_patch(self, box_coords, layer_names, mode: str = "intersect") -> dict:
        from shapely.geometry import box

        out = {}
        for layer in layer_names:
            if layer not in self._trees or mode != "intersect":
                out.update(self.map.get_records_in_patch(box_coords, [layer], mode=mode))
                continue
            tree, owner, records = self._trees[layer]
            hits = owner[tree.query(box(*box_coords), predicate="intersects")]
            out[layer] = [records[i]["token"] for i in np.unique(hits).tolist()]
        return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_location(dataroot: Path, location: str) -> tuple[IndexedMap, dict]:
    """One location's map: checked, loaded by ``NuScenesMap``, indexed; and what metadata says of it."""
    path = dataroot / EXPANSION_DIR / f"{location}.json"
    doc = read_expansion(path)
    nodes = _check_nodes(path, doc)
    _check_geometry(path, doc, nodes)
    _check_references(path, doc, nodes)
    _check_arclines(path, doc)
    repaired, skipped = _check_polygons(path, doc, nodes)
    del doc, nodes
    from nuscenes.map_expansion.map_api import NuScenesMap

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            nusc_map = NuScenesMap(dataroot=str(dataroot), map_name=location)
    except Exception as err:  # noqa: BLE001  (the devkit raises bare Exception and KeyError)
        raise UserError(f"{path}: the devkit cannot load it ({type(err).__name__}: "
                        f"{str(err).splitlines()[0] if str(err) else ''})") from None
    info = {"file": str(EXPANSION_DIR / f"{location}.json"), "sha256": _sha256(path), "version": nusc_map.version,
            "repaired_polygons": len(repaired), "skipped_invalid_polygons": skipped}
    return IndexedMap(nusc_map, repaired, _gt_layers()), info


class MapSet:
    """The maps of the locations a dataroot's logs name."""

    def __init__(self, maps: dict[str, IndexedMap], info: dict):
        self.maps, self.info = maps, info

    def __getitem__(self, location: str) -> IndexedMap:
        return self.maps[location]

    def describe(self) -> dict:
        """``metadata.json`` ``map``: what the GT was made from and how (docs/data-format.md "Map GT")."""
        from llavida_core.data import map_patch

        return {"source": str(EXPANSION_DIR), "locations": self.info,
                "boundary_layers": list(map_patch.BOUNDARY_LAYERS), "drivable_layers": list(map_patch.DRIVABLE_LAYERS),
                "patch_m": [map_patch.PATCH_WIDTH_M, map_patch.PATCH_HEIGHT_M]}


def open_maps(dataroot, logs: list[dict], log_table: Path) -> MapSet | None:
    """The map of every location ``logs`` name; None (with one line on stderr) without ``maps/expansion``."""
    from nuscenes.map_expansion.map_api import locations as known

    dataroot = Path(dataroot)
    folder = dataroot / EXPANSION_DIR
    if not folder.is_dir():
        print(f"note: {folder} not found: no map GT, the map metrics will report \"no map\" (download the nuScenes "
              f"map expansion v{MIN_VERSION} there for them)", file=sys.stderr)
        return None
    named: dict[str, str] = {}
    for log in logs:
        named.setdefault(log.get("location"), log.get("token"))
    maps, info = {}, {}
    for location, log_token in sorted(named.items(), key=lambda kv: str(kv[0])):
        if location not in known:
            raise UserError(f"{log_table}: log {log_token} names location {location!r}, which is no map of the "
                            f"expansion (known: {', '.join(known)})")
        if not (folder / f"{location}.json").is_file():
            present = sorted(p.stem for p in folder.glob("*.json"))
            raise UserError(f"{folder / (location + '.json')}: missing, but log {log_token} is recorded at "
                            f"{location} (the folder holds: {', '.join(present) or 'nothing'})")
        maps[location], info[location] = load_location(dataroot, location)
    return MapSet(maps, info)


# ---------------------------------------------------------------- the map GT of a build
# offsets members of llavida_core.evaluation.map_gt's file -> (the member they index, the member with one
# entry per interval: the offsets have one more)
OFFSETS = {"boundary_offsets": ("boundary", "tokens"), "ring_offsets": ("ring_points", "ring_is_hole"),
           "sample_rings": ("ring_is_hole", "tokens")}


def keyframe_patch(index: IndexedMap, lidar2global) -> tuple:
    """(boundary lines, drivable polygons) in the keyframe's BEV frame: the patch centred on LIDAR_TOP,
    turned to its forward (+y) axis."""
    from llavida_core.data.map_patch import map_patch

    forward = lidar2global.rotation[:, 1]
    x, y = float(lidar2global.translation[0]), float(lidar2global.translation[1])
    return map_patch(index, x, y, math.atan2(float(forward[1]), float(forward[0])))


def save_scene_part(path: Path, index: IndexedMap, scene, tokens) -> None:
    """One scene's map GT (the samples ``tokens``, GT order) in the map file's layout."""
    from llavida_core.data.npz import save_arrays
    from llavida_core.evaluation.map_gt import pack

    tokens = [str(t) for t in tokens]
    patches = [keyframe_patch(index, scene.keyframes[scene.index_of(t)].lidar2global) for t in tokens]
    save_arrays(path, pack(tokens, patches))


def assemble(path: Path, parts: list[Path], gt_file: Path) -> None:
    """Stream the scene parts into one map file, offsets shifted; its samples are those of ``gt_file``."""
    from llavida_core.data.npz import write_npz
    from llavida_core.evaluation.map_gt import pack

    template = pack([], [])
    small = []
    for f in parts:
        with np.load(f) as z:
            small.append({k: z[k] for k in ("tokens", *OFFSETS)})
    got = [str(t) for s in small for t in s["tokens"]]
    with np.load(gt_file) as z:
        expected = [str(t) for t in z["tokens"]]
    if got != expected:
        raise UserError(f"{path.parent.parent / '.cache'}: the scene map parts do not match the GT samples; rebuild "
                        f"with --overwrite")
    count = {indexed: [int(s[off][-1]) for s in small] for off, (indexed, _) in OFFSETS.items()}
    count["tokens"] = count["has_map"] = [len(s["tokens"]) for s in small]
    width = max([1] + [int(s["tokens"].dtype.itemsize // 4) for s in small if len(s["tokens"])])

    def plain(name: str):
        for f in parts:
            with np.load(f) as z:
                yield z[name]

    def shifted(name: str):
        base = np.cumsum([0] + count[OFFSETS[name][0]])
        yield np.zeros(1, dtype=np.int64)
        for j, s in enumerate(small):
            yield s[name][1:] + base[j]

    members = []
    for name, arr in template.items():
        dtype = f"<U{width}" if name == "tokens" else arr.dtype
        if name in OFFSETS:
            members.append((name, dtype, (sum(count[OFFSETS[name][1]]) + 1,), shifted(name)))
        else:
            members.append((name, dtype, (sum(count[name]), *arr.shape[1:]), plain(name)))
    write_npz(path, members)
