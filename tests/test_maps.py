"""Maps: the synthetic map expansion read by the real ``NuScenesMap``, the per-sample map GT checked against the
devkit's own answers, a dataroot without the expansion, and map files that are not the format."""

import json
import math
import os
import shutil

import numpy as np
import pytest
from data_fixtures import built_ds, run_cli, synth_root  # noqa: F401  (session fixtures)

from llavida_core.data import map_expansion
from llavida_core.data.synth import road as road_mod
from llavida_core.errors import UserError

VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def nusc(synth_root):  # noqa: F811
    from nuscenes.nuscenes import NuScenes

    return NuScenes(VERSION, str(synth_root), verbose=False)


@pytest.fixture(scope="module")
def devkit_maps(synth_root, nusc):  # noqa: F811
    from nuscenes.map_expansion.map_api import NuScenesMap

    return {log["location"]: NuScenesMap(dataroot=str(synth_root), map_name=log["location"]) for log in nusc.log}


def _keyframes(nusc, scene):
    """(sample token, LIDAR_TOP ego_pose, LIDAR_TOP calibrated_sensor) of each keyframe."""
    out, tok = [], scene["first_sample_token"]
    while tok:
        sample = nusc.get("sample", tok)
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        out.append((tok, nusc.get("ego_pose", sd["ego_pose_token"]), nusc.get("calibrated_sensor",
                                                                               sd["calibrated_sensor_token"])))
        tok = sample["next"]
    return out


def _location(nusc, scene):
    return nusc.get("log", scene["log_token"])["location"]


def _in_lane_connector(m, x, y):
    from shapely.geometry import Point

    hits = m.get_records_in_patch((x - 0.01, y - 0.01, x + 0.01, y + 0.01), ["lane_connector"])["lane_connector"]
    return any(m.extract_polygon(m.get("lane_connector", t)["polygon_token"]).contains(Point(x, y)) for t in hits)


def test_devkit_loads_the_synthetic_maps(nusc, devkit_maps):
    assert set(devkit_maps) == {log["location"] for log in nusc.log}
    for m in devkit_maps.values():
        assert m.version == "1.3"
        for layer in ("drivable_area", "road_segment", "road_block", "lane", "walkway", "carpark_area",
                      "lane_divider", "road_divider"):
            assert getattr(m, layer), layer
        for layer in ("road_segment", "lane", "lane_connector", "walkway", "carpark_area", "ped_crossing"):
            assert all(m.extract_polygon(r["polygon_token"]).is_valid for r in getattr(m, layer)), layer
        assert all(m.extract_polygon(t).is_valid for r in m.drivable_area for t in r["polygon_tokens"])
    turns = [m for m in devkit_maps.values() if m.lane_connector]
    assert turns, "the turn scenes have intersections"
    for m in turns:
        assert any(r["is_intersection"] for r in m.road_segment) and m.ped_crossing and m.stop_line


def test_every_keyframe_pose_is_on_a_lane(nusc, devkit_maps):
    in_intersection = 0
    for scene in nusc.scene:
        m = devkit_maps[_location(nusc, scene)]
        for _, pose, _ in _keyframes(nusc, scene):
            x, y = pose["translation"][:2]
            layers = m.layers_on_point(x, y)
            assert layers["drivable_area"] and layers["road_segment"], (scene["name"], x, y)
            if m.get("road_segment", layers["road_segment"])["is_intersection"]:
                assert _in_lane_connector(m, x, y)
                in_intersection += 1
            else:
                assert layers["lane"], (scene["name"], x, y)
            assert not layers["walkway"]
    assert in_intersection > 0


def _scene_roads(nusc):
    """(scene record, road model, the ego's arc lengths) regenerated from the scripts, as synth-nuscenes did."""
    from llavida_core.data.synth import scenario

    out = []
    for index, scene in enumerate(sorted(nusc.scene, key=lambda s: s["name"])):
        _, _, road, ego, _, _ = scenario.make_drive(scene["name"], index, 0)
        out.append((scene, road, ego.s))
    return out


def test_road_edges_and_sidewalks(nusc, devkit_maps):
    """5 m beyond either asphalt edge is not drivable; sidewalk centres are walkway (points off other roads)."""
    from shapely.geometry import LineString, Point

    roads = _scene_roads(nusc)
    lines = [(_location(nusc, sc), LineString(np.stack(road.pose(np.arange(s.min() - 100, s.max() + 100, 2.0))[:2],
                                                       axis=1))) for sc, road, s in roads]
    checked = {"off": 0, "walk": 0}
    for (scene, road, ego_s), (loc, own) in zip(roads, lines):
        m = devkit_maps[loc]
        s = np.arange(ego_s.min() - 90, ego_s.max() + 90, 12.0)
        straight = np.abs(road.curvature_at(s)) < 1e-9
        for kind, d in (("off", road_mod.ROAD_EDGES[0] - 5), ("off", road_mod.ROAD_EDGES[1] + 5),
                        ("walk", sum(road_mod.SIDEWALK_RIGHT) / 2), ("walk", sum(road_mod.SIDEWALK_LEFT) / 2)):
            x, y, _ = road.pose(s[straight], d)
            for px, py in zip(x, y):
                p = Point(px, py)
                if any(o.distance(p) < 40 for lo, o in lines if lo == loc and o is not own):
                    continue  # another scene's road passes here
                layers = m.layers_on_point(px, py, ["drivable_area", "road_segment", "walkway"])
                if kind == "off":
                    assert not layers["drivable_area"] and not layers["road_segment"] and not layers["walkway"]
                else:
                    assert layers["walkway"] and not layers["drivable_area"]
                checked[kind] += 1
    assert checked["off"] >= 50 and checked["walk"] >= 50, checked


def test_map_mask_and_lane_centre_lines(nusc, devkit_maps):
    from shapely.geometry import Point

    scene = nusc.scene[0]
    m = devkit_maps[_location(nusc, scene)]
    pose = _keyframes(nusc, scene)[0][1]
    x, y = pose["translation"][:2]
    mask = m.get_map_mask((x, y, 100, 100), 0.0, ["drivable_area", "lane", "walkway"], canvas_size=(200, 200))
    assert mask.shape == (3, 200, 200) and (mask.reshape(3, -1).sum(axis=1) > 200).all()
    assert mask[0, 100, 100] == 1  # the ego stands on drivable area
    tokens = [r["token"] for r in m.lane + m.lane_connector]
    lanes = m.discretize_lanes(tokens, 1.0)
    for tok in tokens:
        layer = "lane" if tok in m._token2ind["lane"] else "lane_connector"
        polygon = m.extract_polygon(m.get(layer, tok)["polygon_token"]).buffer(0.02)
        poses = np.array(lanes[tok])
        assert len(poses) >= 2 and all(polygon.contains(Point(px, py)) for px, py, _ in poses)
        step = np.diff(poses[:, :2], axis=0)
        heading = np.arctan2(step[:, 1], step[:, 0])
        mean_yaw = np.angle(np.exp(1j * poses[:-1, 2]) + np.exp(1j * poses[1:, 2]))  # a chord's direction
        assert np.abs(np.angle(np.exp(1j * (heading - mean_yaw)))).max() < 0.01  # poses point along the lane
        for nxt in m.get_outgoing_lane_ids(tok):
            start = np.array(m.discretize_lanes([nxt], 1.0)[nxt][0][:2])
            assert np.hypot(*(start - poses[-1, :2])) < 1e-3


def test_indexed_map_answers_as_the_devkit(synth_root, nusc, devkit_maps):  # noqa: F811
    rng = np.random.default_rng(0)
    layers = ["road_segment", "lane", "drivable_area", "carpark_area"]
    for loc, m in devkit_maps.items():
        index, _ = map_expansion.load_location(synth_root, loc)
        xy = np.array([[n["x"], n["y"]] for n in m.node])
        for _ in range(20):
            cx, cy = xy[rng.integers(len(xy))]
            box = (cx - 60, cy - 40, cx + 50, cy + 70)
            assert index.get_records_in_patch(box, layers) == m.get_records_in_patch(box, layers)


def _bev_to_global(pose, calib, pts):
    from llavida_core.geometry import lidar2global

    pts = np.asarray(pts, dtype=np.float64)
    return lidar2global(pose, calib).apply(np.concatenate([pts, np.zeros((len(pts), 1))], axis=1))[:, :2]


def test_map_gt_agrees_with_the_devkit(built_ds, nusc, devkit_maps):  # noqa: F811
    """Points inside the stored drivable polygons are on drivable_area / carpark_area, points outside are not;
    beside each stored boundary line one side is on road_segment / lane and the other is not."""
    from shapely.geometry import Point, Polygon

    from llavida_core.evaluation.map_gt import load_map_gt

    tokens = [str(t) for t in np.load(built_ds / "gt" / "val.npz")["tokens"]]
    gt = load_map_gt(built_ds, "val", tokens)
    assert gt is not None and gt.has_map.all() and len(gt.boundary) == len(tokens)
    frames = {tok: (pose, calib, _location(nusc, sc)) for sc in nusc.scene for tok, pose, calib in _keyframes(nusc, sc)}
    rng = np.random.default_rng(1)
    counts = {"inside": 0, "outside": 0, "boundary": 0}
    for i in range(0, len(tokens), 5):
        pose, calib, loc = frames[tokens[i]]
        m = devkit_maps[loc]
        area = [Polygon(ext, holes) for ext, holes in gt.drivable[i]]
        pts = rng.uniform([-24, -50], [24, 50], size=(40, 2))
        for (bx, by), (gx, gy) in zip(pts, _bev_to_global(pose, calib, pts)):
            mine = any(a.contains(Point(bx, by)) for a in area)
            if min((a.exterior.distance(Point(bx, by)) for a in area), default=1.0) < 0.05:
                continue  # on an edge: float rounding decides
            layers = m.layers_on_point(gx, gy, ["drivable_area", "carpark_area"])
            assert mine == bool(layers["drivable_area"] or layers["carpark_area"]), (tokens[i], bx, by)
            counts["inside" if mine else "outside"] += 1
        for line in gt.boundary[i]:
            for k in (4, 13):
                a, b = line[k].astype(np.float64), line[k + 1].astype(np.float64)
                if np.hypot(*(b - a)) < 0.5:
                    continue
                mid = (a + b) / 2
                normal = np.array([-(b - a)[1], (b - a)[0]]) / np.hypot(*(b - a))
                on = []
                for x, y in _bev_to_global(pose, calib, [mid + 0.3 * normal, mid - 0.3 * normal]):
                    layers = m.layers_on_point(x, y, ["road_segment", "lane"])
                    on.append(bool(layers["road_segment"] or layers["lane"]))
                assert on[0] != on[1], (tokens[i], mid)
                counts["boundary"] += 1
    assert min(counts.values()) >= 20, counts


def test_map_gt_is_the_reference_patch(built_ds, nusc, devkit_maps):  # noqa: F811
    """The stored GT equals map_patch run on the devkit's own NuScenesMap (no index in between)."""
    from llavida_core.data.map_patch import map_patch
    from llavida_core.evaluation.map_gt import load_map_gt, pack
    from llavida_core.geometry import lidar2global

    tokens = [str(t) for t in np.load(built_ds / "gt" / "val.npz")["tokens"]][::8]
    gt = load_map_gt(built_ds, "val", tokens)
    frames = {tok: (pose, calib, _location(nusc, sc)) for sc in nusc.scene for tok, pose, calib in _keyframes(nusc, sc)}
    patches = []
    for tok in tokens:
        pose, calib, loc = frames[tok]
        l2g = lidar2global(pose, calib)
        fwd = l2g.rotation[:, 1]
        patches.append(map_patch(devkit_maps[loc], l2g.translation[0], l2g.translation[1],
                                 math.atan2(fwd[1], fwd[0])))
    ref = pack(tokens, patches)
    off, rings = ref["boundary_offsets"], ref["ring_offsets"]
    for i in range(len(tokens)):
        np.testing.assert_array_equal(gt.boundary[i], ref["boundary"][off[i]:off[i + 1]])
        mine = [ring for ext, holes in gt.drivable[i] for ring in (ext, *holes)]
        theirs = [ref["ring_points"][rings[r]:rings[r + 1]] for r in range(ref["sample_rings"][i],
                                                                            ref["sample_rings"][i + 1])]
        assert len(mine) == len(theirs) > 0
        for a, b in zip(mine, theirs):
            np.testing.assert_array_equal(a, b)


def _plain_layer_polygons(nusc_map, layer, patch, x, y, yaw_deg):
    """The reference's loop, one polygon at a time (what map_patch's vectorised step must equal)."""
    from shapely import affinity

    minx, miny, maxx, maxy = patch.bounds
    out = []
    for token in nusc_map.get_records_in_patch((minx, miny, maxx, maxy), [layer], mode="intersect")[layer]:
        record = nusc_map.get(layer, token)
        for tok in record["polygon_tokens"] if layer == "drivable_area" else [record["polygon_token"]]:
            polygon = nusc_map.extract_polygon(tok)
            if layer != "drivable_area" and not polygon.is_valid:
                continue
            clipped = polygon.intersection(patch)
            if not clipped.is_empty:
                clipped = affinity.rotate(clipped, -yaw_deg, origin=(x, y), use_radians=False)
                out.append(affinity.affine_transform(clipped, [1.0, 0.0, 0.0, 1.0, -x, -y]))
    return out


def test_vectorised_patch_equals_the_plain_loop(nusc, devkit_maps, monkeypatch):
    from llavida_core.data import map_patch as mp
    from llavida_core.geometry import lidar2global

    frames = [(pose, calib, _location(nusc, sc)) for sc in nusc.scene for _, pose, calib in _keyframes(nusc, sc)[::3]]
    results = []
    for layer_polygons in (mp._layer_polygons, _plain_layer_polygons):
        monkeypatch.setattr(mp, "_layer_polygons", layer_polygons)
        out = []
        for pose, calib, loc in frames:
            l2g = lidar2global(pose, calib)
            fwd = l2g.rotation[:, 1]
            out.append(mp.map_patch(devkit_maps[loc], l2g.translation[0], l2g.translation[1],
                                    math.atan2(fwd[1], fwd[0])))
        results.append(out)
    for (lines_a, area_a), (lines_b, area_b) in zip(*results):
        assert len(lines_a) == len(lines_b) and len(area_a) == len(area_b) > 0
        for a, b in zip(lines_a, lines_b):
            np.testing.assert_array_equal(a, b)
        for (ext_a, holes_a), (ext_b, holes_b) in zip(area_a, area_b):
            np.testing.assert_array_equal(ext_a, ext_b)
            assert len(holes_a) == len(holes_b)
    assert sum(len(lines) for lines, _ in results[0]) > len(frames)


def test_scene_parts_assemble_into_the_split_file(tmp_path):
    """Parts with lines, holes and samples without any concatenate (offsets shifted) to one pack of all."""
    from llavida_core.data.npz import save_arrays
    from llavida_core.evaluation.map_gt import pack

    rng = np.random.default_rng(2)

    def patch(n_lines, n_polys, holes):
        lines = [np.cumsum(rng.normal(size=(int(rng.integers(2, 9)), 2)), axis=0) for _ in range(n_lines)]
        square = lambda c, r: c + r * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], float)  # noqa: E731
        polys = [(square(rng.normal(size=2) * 9, 4.0), [square(rng.normal(size=2) * 0.5, 1.0)] * holes)
                 for _ in range(n_polys)]
        return lines, polys

    scenes = [[patch(2, 1, 1), patch(0, 0, 0)], [patch(3, 2, 0)], [patch(1, 1, 2), patch(4, 3, 1), patch(0, 1, 0)]]
    tokens = [[f"s{i}k{k}" for k in range(len(sc))] for i, sc in enumerate(scenes)]
    parts = []
    for i, (toks, patches) in enumerate(zip(tokens, scenes)):
        parts.append(tmp_path / f"p{i}.npz")
        save_arrays(parts[-1], pack(toks, patches))
    flat = [t for toks in tokens for t in toks]
    save_arrays(tmp_path / "gt.npz", {"tokens": np.array(flat)})
    map_expansion.assemble(tmp_path / "map.npz", parts, tmp_path / "gt.npz")
    whole = pack(flat, [p for sc in scenes for p in sc])
    with np.load(tmp_path / "map.npz") as z:
        assert sorted(z.files) == sorted(whole)
        for name, arr in whole.items():
            np.testing.assert_array_equal(z[name], arr, err_msg=name)
    save_arrays(tmp_path / "gt.npz", {"tokens": np.array(flat[::-1])})
    with pytest.raises(UserError):
        map_expansion.assemble(tmp_path / "map.npz", parts, tmp_path / "gt.npz")


def _tiny_root(tmp_path, scenes=1, version=VERSION):
    from llavida_core.data.synth import synthesize

    root = tmp_path / "root"
    synthesize(root, scenes=scenes, version=version, seed=0, density=2, images=False)
    return root


def _digests(ds):
    import hashlib

    return {p.relative_to(ds).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(ds.rglob("*")) if p.is_file() and p.parts[-2:-1] != (".cache",)
            and (p.suffix == ".jsonl" or p.name in ("train.npz", "val.npz"))}


def test_dataroot_without_expansion_builds(tmp_path, capsys):
    """One line says there is no map; metadata says map null, no map file; the expansion added later is used
    by a rerun, which keeps the records and the occupancy GT as they were."""
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.options import BuildOptions
    from llavida_core.evaluation.map_gt import load_map_gt

    root = _tiny_root(tmp_path)
    shutil.move(root / "maps" / "expansion", tmp_path / "expansion")
    ds = tmp_path / "DS"
    opts = BuildOptions(check_images=False)
    capsys.readouterr()
    build_dataset(root, VERSION, ds, options=opts, progress=False)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "maps/expansion" in err[0] and "no map" in err[0]
    meta = json.loads((ds / "metadata.json").read_text())
    assert meta["map"] is None and not list((ds / "gt").glob("map_*.npz"))
    assert load_map_gt(ds, "train", []) is None
    before = _digests(ds)
    shutil.move(tmp_path / "expansion", root / "maps" / "expansion")
    build_dataset(root, VERSION, ds, options=opts, progress=False)
    assert json.loads((ds / "metadata.json").read_text())["map"]["locations"]
    assert (ds / "gt" / "map_train.npz").is_file() and _digests(ds) == before


def test_one_map_file_serves_both_versions(tmp_path):
    """A second version written into the same root keeps the first version's roads in the shared map."""
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.nuscenes import NuScenes

    root = _tiny_root(tmp_path)
    _tiny_root(tmp_path, version="v1.0-trainval")
    for version in (VERSION, "v1.0-trainval"):
        nusc = NuScenes(version, str(root), verbose=False)
        for scene in nusc.scene:
            m = NuScenesMap(dataroot=str(root), map_name=_location(nusc, scene))
            for _, pose, _ in _keyframes(nusc, scene)[::6]:
                assert m.layers_on_point(*pose["translation"][:2])["drivable_area"]


# ---------------------------------------------------------------- bad map files: one line naming the file
@pytest.fixture
def map_root(synth_root, nusc, tmp_path):  # noqa: F811
    """A dataroot holding one location's expansion file to break (one with a turn: every layer has records),
    and the log naming it."""
    expansion = synth_root / "maps" / "expansion"
    log = next(g for g in nusc.log if json.loads((expansion / f"{g['location']}.json").read_text())["stop_line"])
    (tmp_path / "maps" / "expansion").mkdir(parents=True)
    src = expansion / f"{log['location']}.json"
    path = tmp_path / "maps" / "expansion" / src.name
    shutil.copy(src, path)
    return tmp_path, path, [log]


def _refused(root, logs, *needles):
    with pytest.raises(UserError) as err:
        map_expansion.open_maps(root, logs, root / VERSION / "log.json")
    text = str(err.value)
    assert "\n" not in text and all(n in text for n in needles), text
    return text


def _edit(path, change):
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))
    return doc


def test_bad_map_missing_layer(map_root):
    root, path, logs = map_root
    _edit(path, lambda d: d.pop("lane"))
    _refused(root, logs, str(path), "'lane'")


def test_bad_map_token_of_a_missing_node(map_root):
    root, path, logs = map_root
    doc = _edit(path, lambda d: d["polygon"][3]["exterior_node_tokens"].__setitem__(1, "no-such-node"))
    _refused(root, logs, str(path), doc["polygon"][3]["token"], "no-such-node")


def test_bad_map_record_of_a_missing_polygon(map_root):
    root, path, logs = map_root
    doc = _edit(path, lambda d: d["lane"][0].__setitem__("polygon_token", "no-such-polygon"))
    _refused(root, logs, str(path), doc["lane"][0]["token"], "no-such-polygon")


def test_bad_map_nan_and_huge_coordinates(map_root):
    root, path, logs = map_root
    doc = json.loads(path.read_text())
    node = doc["node"][5]
    node["x"] = 1e12
    path.write_text(json.dumps(doc))
    _refused(root, logs, str(path), node["token"])
    node["x"] = float("nan")
    path.write_text(json.dumps(doc))  # python writes NaN, which is not JSON
    _refused(root, logs, str(path), "NaN")


def test_bad_map_self_intersecting_polygon(map_root):
    root, path, logs = map_root
    doc = json.loads(path.read_text())
    segment = next(r for r in doc["road_segment"])
    polygon = next(p for p in doc["polygon"] if p["token"] == segment["polygon_token"])
    ring = polygon["exterior_node_tokens"]
    ring[0], ring[1] = ring[1], ring[0]  # a bow tie
    path.write_text(json.dumps(doc))
    _refused(root, logs, str(path), segment["token"], "Self-intersection")


def _two_node_segment(d):
    polygon = next(p for p in d["polygon"] if p["token"] == d["road_segment"][0]["polygon_token"])
    polygon["exterior_node_tokens"] = polygon["exterior_node_tokens"][:2]


@pytest.mark.parametrize("change, needle", [
    (lambda d: d.__setitem__("version", "1.2"), "1.2"),
    (lambda d: d["lane_divider"][0].__setitem__("line_token", "no-such-line"), "no-such-line"),
    (lambda d: next(iter(d["arcline_path_3"].values()))[0].__setitem__("radius", -1.0), "arcline_path_3"),
    (lambda d: d["stop_line"][0].__setitem__("ped_crossing_tokens", ["no-such-crossing"]), "no-such-crossing"),
    (_two_node_segment, "fewer than 3"),
])
def test_bad_map_other_records(map_root, change, needle):
    root, path, logs = map_root
    _edit(path, change)
    _refused(root, logs, str(path), needle)


def test_bad_map_huge_file(map_root):
    root, path, logs = map_root
    with open(path, "r+b") as f:
        f.truncate(2 ** 30)  # sparse: 1 GiB without writing it
    _refused(root, logs, str(path), "MiB")


def test_bad_map_names(map_root):
    root, path, logs = map_root
    _refused(root, [{**logs[0], "location": "atlantis"}], "log.json", logs[0]["token"], "atlantis")
    other = next(n for n in ("boston-seaport", "singapore-onenorth") if n != logs[0]["location"])
    _refused(root, [{**logs[0], "location": other}], f"{other}.json", "missing", logs[0]["token"])


def test_bad_map_exits_2_from_the_cli(synth_root, tmp_path, capsys):  # noqa: F811
    root = tmp_path / "root"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns("samples"))
    os.symlink(synth_root / "samples", root / "samples")
    path = sorted((root / "maps" / "expansion").glob("*.json"))[0]
    _edit(path, lambda d: d["road_segment"][0].__setitem__("polygon_token", "gone"))
    code = run_cli(["build-dataset", "--dataroot", str(root), "--version", VERSION, "--output", str(tmp_path / "DS")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "Traceback" not in err and len(err.splitlines()) == 1 and str(path) in err, err
