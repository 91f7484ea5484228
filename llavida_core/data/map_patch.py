"""A keyframe's map patch from ``NuScenesMap``: the road boundary lines (as BEV-Planner extracts them) and
the drivable area, both in the keyframe's BEV frame (docs/data-format.md "Map GT").

The boundary is a transcription of BEV-Planner's ``VectorizedLocalMap`` (``get_contour_line`` and
``poly_geoms_to_instances``, docs/metrics.md "Curb collisions"): the valid ``road_segment`` and ``lane``
polygons met by a 50 x 102.4 m patch (102.4 m along the heading) turned by the heading, each clipped to it,
moved into the patch frame (x forward, y left); the rings of their union, exteriors clockwise and holes
counter-clockwise, clipped to the patch shrunk by 0.2 m and merged into lines. The patch is centred on the
LIDAR_TOP sensor (the origin of our BEV frame; BEV-Planner centres it on the ego origin 0.99 m behind).
"""

from __future__ import annotations

import math

import numpy as np

PATCH_HEIGHT_M = 50.0  # across the heading: min(102.4, 50)
PATCH_WIDTH_M = 102.4  # along the heading
CLIP_MARGIN_M = 0.2
BOUNDARY_LAYERS = ("road_segment", "lane")
DRIVABLE_LAYERS = ("drivable_area", "carpark_area")


def _patch(x: float, y: float, yaw_deg: float):
    from shapely import affinity
    from shapely.geometry import box

    half_w, half_h = PATCH_WIDTH_M / 2, PATCH_HEIGHT_M / 2
    patch = box(x - half_w, y - half_h, x + half_w, y + half_h)
    return affinity.rotate(patch, yaw_deg, origin=(x, y), use_radians=False)


def _local(geom, x: float, y: float, yaw_deg: float):
    from shapely import affinity

    geom = affinity.rotate(geom, -yaw_deg, origin=(x, y), use_radians=False)
    return affinity.affine_transform(geom, [1.0, 0.0, 0.0, 1.0, -x, -y])


def _layer_polygons(nusc_map, layer: str, patch, x: float, y: float, yaw_deg: float) -> list:
    """The layer's valid polygons met by the patch, clipped to it, in the patch frame.

    The reference's loop, one polygon at a time, done as one GEOS call per step over all of them (validity,
    clipping) and one transform of their collection: the same operations on the same coordinates, so the same
    result (tests/test_maps.py), at a fraction of the per-call cost.
    """
    import shapely
    from shapely.geometry import GeometryCollection

    minx, miny, maxx, maxy = patch.bounds
    tokens = nusc_map.get_records_in_patch((minx, miny, maxx, maxy), [layer], mode="intersect")[layer]
    polygons = []
    for token in tokens:
        record = nusc_map.get(layer, token)
        polygon_tokens = record["polygon_tokens"] if layer == "drivable_area" else [record["polygon_token"]]
        polygons.extend(nusc_map.extract_polygon(polygon_token) for polygon_token in polygon_tokens)
    geoms = np.array(polygons, dtype=object)
    if layer != "drivable_area" and len(geoms):
        geoms = geoms[shapely.is_valid(geoms)]  # the reference skips invalid lane / road_segment polygons
    clipped = shapely.intersection(geoms, patch)
    clipped = clipped[~shapely.is_empty(clipped)]
    if not len(clipped):
        return []
    return list(_local(GeometryCollection(list(clipped)), x, y, yaw_deg).geoms)


def _lines(geom) -> list:
    from shapely.geometry import GeometryCollection, LineString, MultiLineString

    if geom.is_empty:
        return []
    if isinstance(geom, LineString):
        return [geom]
    if isinstance(geom, (MultiLineString, GeometryCollection)):
        return [g for part in geom.geoms for g in _lines(part)]
    return []  # a point where a ring only touches the patch edge


def _rings_in_patch(union) -> list:
    from shapely import ops
    from shapely.geometry import LinearRing, MultiLineString, MultiPolygon, box

    half_w, half_h = PATCH_WIDTH_M / 2, PATCH_HEIGHT_M / 2
    local = box(-half_w + CLIP_MARGIN_M, -half_h + CLIP_MARGIN_M, half_w - CLIP_MARGIN_M, half_h - CLIP_MARGIN_M)
    polygons = list(union.geoms) if isinstance(union, MultiPolygon) else [union]
    rings = []
    for poly in polygons:
        if poly.is_empty or poly.geom_type != "Polygon":
            continue
        ext = poly.exterior
        rings.append(LinearRing(list(ext.coords)[::-1]) if ext.is_ccw else ext)
        for hole in poly.interiors:
            rings.append(hole if hole.is_ccw else LinearRing(list(hole.coords)[::-1]))
    out = []
    for ring in rings:
        lines = ring.intersection(local)
        if isinstance(lines, MultiLineString):
            lines = ops.linemerge(lines)
        out.extend(_lines(lines))
    return out


def _to_bev(coords) -> np.ndarray:
    """Patch frame (x forward, y left) -> BEV (x right, y forward)."""
    c = np.asarray(coords, dtype=np.float64)[:, :2]
    return np.stack([-c[:, 1], c[:, 0]], axis=-1)


def map_patch(nusc_map, x: float, y: float, heading_rad: float) -> tuple[list[np.ndarray], list[tuple]]:
    """(boundary lines, drivable polygons) in the BEV frame of a sensor at global (x, y) heading
    ``heading_rad`` (its forward axis, counter-clockwise from global +x). A drivable polygon is
    ``(exterior, [holes])`` of the union of :data:`DRIVABLE_LAYERS` within the patch, rings closed, float64."""
    from shapely import ops
    from shapely.geometry import MultiPolygon

    yaw_deg = math.degrees(heading_rad)
    patch = _patch(x, y, yaw_deg)
    roads, lanes = (_layer_polygons(nusc_map, layer, patch, x, y, yaw_deg) for layer in BOUNDARY_LAYERS)
    union = ops.unary_union([ops.unary_union(roads), ops.unary_union(lanes)])
    boundary = [_to_bev(line.coords) for line in _rings_in_patch(union)]
    parts = [p for layer in DRIVABLE_LAYERS for p in _layer_polygons(nusc_map, layer, patch, x, y, yaw_deg)]
    area = ops.unary_union(parts) if parts else MultiPolygon()
    polygons = list(area.geoms) if isinstance(area, MultiPolygon) or area.geom_type == "GeometryCollection" \
        else [area]
    drivable = [(_to_bev(p.exterior.coords), [_to_bev(h.coords) for h in p.interiors])
                for p in polygons if p.geom_type == "Polygon" and not p.is_empty]
    return boundary, drivable
