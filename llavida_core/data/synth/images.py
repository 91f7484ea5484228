"""Camera images and LIDAR_TOP point clouds of a synthetic keyframe.

Images are drawn through the real projection (global -> ego_pose -> calibrated_sensor -> intrinsics):
sky, ground, the road (asphalt, sidewalks, lane markings) and every agent as a shaded cuboid, far to near.
"""

from __future__ import annotations

import io
import math

import numpy as np
from PIL import Image, ImageDraw

from llavida_core.data.synth import road as road_mod

NEAR_M = 0.2
SKY = (150, 180, 215)
GROUND = (96, 110, 80)
ASPHALT = (80, 80, 84)
PARKING = (92, 92, 96)
SIDEWALK = (160, 158, 150)
WHITE = (235, 235, 235)
YELLOW = (225, 190, 40)
DRAW_RANGE_M = 90.0
# Corner order of a box in its own frame (x forward along length, y left, z up); faces by corner indices.
_CORNERS = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                     [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]], dtype=float) / 2.0
_FACES = ((4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (0, 4, 7, 3), (1, 2, 6, 5))  # top, front, back, left, right
_FACE_NORMALS = np.array([[0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float)
_FACE_SHADE = (1.0, 0.85, 0.7, 0.78, 0.62)


def box_corners(center, size, yaw: float) -> np.ndarray:
    """(8, 3) global corners of a box; ``size`` is nuScenes (w, l, h)."""
    w, l, h = size
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (_CORNERS * np.array([l, w, h])) @ rot.T + np.asarray(center, dtype=float)


class RoadMesh:
    """Ground-plane quads of a scene's road, built once and culled per keyframe by arc length."""

    def __init__(self, road, s_lo: float, s_hi: float, script_turns):
        step = 4.0
        s = np.arange(s_lo, s_hi, step)
        bands = [(road_mod.SIDEWALK_RIGHT, SIDEWALK), ((road_mod.ROAD_EDGES[0], -5.25), PARKING),
                 ((-5.25, road_mod.ROAD_EDGES[1]), ASPHALT), (road_mod.SIDEWALK_LEFT, SIDEWALK)]
        limit_l = min([0.8 * r for _, side, r in script_turns if side > 0] or [1e9])
        limit_r = min([0.8 * r for _, side, r in script_turns if side < 0] or [1e9])
        quads, colors, centres = [], [], []

        def add(d0, d1, s_a, s_b, color):
            d0, d1 = max(d0, -limit_r), min(d1, limit_l)
            if d1 <= d0:
                return
            xa0, ya0, _ = road.pose(s_a, d0)
            xa1, ya1, _ = road.pose(s_a, d1)
            xb1, yb1, _ = road.pose(s_b, d1)
            xb0, yb0, _ = road.pose(s_b, d0)
            q = np.stack([np.stack([xa0, ya0]), np.stack([xa1, ya1]), np.stack([xb1, yb1]), np.stack([xb0, yb0])])
            quads.append(np.moveaxis(q, -1, 0))
            colors.extend([color] * len(s_a))
            centres.append((s_a + s_b) / 2)

        for (d0, d1), color in bands:
            add(d0, d1, s, s + step, color)
        # Markings: lane lines dashed 3 m of every 9 m, edge lines solid, a double yellow centre line.
        dash_s = s[(np.floor(s / step).astype(int) % 2) == 0]
        for d in (-1.75, 1.75, 8.75):
            add(d - 0.08, d + 0.08, dash_s, dash_s + 2.0, WHITE)
        add(-5.33, -5.17, s, s + step, WHITE)
        add(5.05, 5.17, s, s + step, YELLOW)
        add(5.33, 5.45, s, s + step, YELLOW)
        q = np.concatenate(quads)
        self.quads = np.concatenate([q, np.zeros(q.shape[:2] + (1,))], axis=2)  # z = 0
        self.colors = colors
        self.centres = np.concatenate(centres)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against z >= NEAR_M of a convex polygon in camera coordinates."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        a_in, b_in = a[2] >= NEAR_M, b[2] >= NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            f = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + f * (b - a))
    return np.array(out)


def _draw(draw, polys_cam: np.ndarray, colors, K, width: int, height: int) -> None:
    """Draw (P, V, 3) camera-frame polygons in order, with near-plane clipping and frustum culling."""
    if len(polys_cam) == 0:
        return
    z = polys_cam[..., 2]
    front = (z >= NEAR_M).all(axis=1)
    keep = (z >= NEAR_M).any(axis=1)
    zc = np.maximum(z, NEAR_M)
    u = K[0, 0] * polys_cam[..., 0] / zc + K[0, 2]
    v = K[1, 1] * polys_cam[..., 1] / zc + K[1, 2]
    out = front & ((u < 0).all(1) | (u > width).all(1) | (v < 0).all(1) | (v > height).all(1))
    keep &= ~out
    for i in np.flatnonzero(keep):
        if front[i]:
            pts = list(zip(u[i].tolist(), v[i].tolist()))
        else:
            clipped = _clip_near(polys_cam[i])
            if len(clipped) < 3:
                continue
            pu = K[0, 0] * clipped[:, 0] / clipped[:, 2] + K[0, 2]
            pv = K[1, 1] * clipped[:, 1] / clipped[:, 2] + K[1, 2]
            pts = list(zip(pu.tolist(), pv.tolist()))
        draw.polygon(pts, fill=colors[i])


def render_camera(sensor2global_rot: np.ndarray, sensor2global_t: np.ndarray, K: np.ndarray, width: int,
                  height: int, ground_quad: np.ndarray, road_quads: np.ndarray, road_colors, boxes) -> Image.Image:
    """One camera image. ``boxes``: [(corners (8, 3) global, yaw, colour)] in any order."""
    img = Image.new("RGB", (width, height), SKY)
    draw = ImageDraw.Draw(img)
    to_cam = sensor2global_rot.T

    def cam(points):
        return (points - sensor2global_t) @ to_cam.T

    _draw(draw, cam(ground_quad[None]), [GROUND], K, width, height)
    _draw(draw, cam(road_quads), road_colors, K, width, height)
    if boxes:
        dists = [float(np.linalg.norm(c.mean(axis=0) - sensor2global_t)) for c, _, _ in boxes]
        polys, colors = [], []
        for i in np.argsort(dists)[::-1]:
            corners, yaw, color = boxes[i]
            c, s = math.cos(yaw), math.sin(yaw)
            normals = _FACE_NORMALS @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
            for face, normal, shade in zip(_FACES, normals, _FACE_SHADE):
                centre = corners[list(face)].mean(axis=0)
                if float(np.dot(normal, sensor2global_t - centre)) <= 0:
                    continue  # back face
                polys.append(corners[list(face)])
                colors.append(tuple(int(ch * shade) for ch in color))
        if polys:
            _draw(draw, cam(np.stack(polys)), colors, K, width, height)
    return img


def jpeg_bytes(img: Image.Image, quality: int) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality, optimize=False)
    return buf.getvalue()


def lidar_points(boxes_sensor, counts, rng) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, ring in the LIDAR_TOP frame: ground rings + points in the boxes.

    ``boxes_sensor``: [(corners (8, 3) in the lidar frame)], ``counts``: points to draw inside each.
    """
    az = np.linspace(-math.pi, math.pi, 32, endpoint=False)
    rings = []
    for ring, radius in enumerate((4.0, 7.0, 12.0)):
        rings.append(np.stack([radius * np.cos(az), radius * np.sin(az), np.full_like(az, -1.84),
                               np.full_like(az, 20.0), np.full_like(az, float(ring))], axis=1))
    pts = [np.concatenate(rings)]
    for corners, n in zip(boxes_sensor, counts):
        if n <= 0:
            continue
        # Trilinear mix of the corners with uniform weights: points inside the box.
        a, b, c = rng.random((3, n))
        p000, p100 = corners[2], corners[1]  # back-right-bottom, front-right-bottom
        p010, p001 = corners[3], corners[6]
        inside = p000 + a[:, None] * (p100 - p000) + b[:, None] * (p010 - p000) + c[:, None] * (p001 - p000)
        pts.append(np.concatenate([inside, np.full((n, 1), 60.0), np.full((n, 1), 16.0)], axis=1))
    return np.concatenate(pts).astype(np.float32)
