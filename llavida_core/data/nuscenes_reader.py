"""Reading a nuScenes dataroot through the devkit, with one-line errors and per-scene arrays.

Every failure the user can cause (missing dataroot, table, map mask, version folder; broken JSON; a scene in no
official split) becomes a :class:`UserError` naming the file, never a devkit traceback.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from llavida_core.data.ego import CanPoses, PoseTrack
from llavida_core.errors import UserError
from llavida_core.geometry import Rigid, lidar2global, yaw_from_quat
from llavida_core.guard import MAX_COORD_M, MAX_SPEED_MPS, check_numbers, check_text, is_inside, is_int
from llavida_core.prompts import CAMERA_ORDER

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
# The paper's camera order: rear, rear-left, rear-right, front, front-left, front-right.
CAMERAS = CAMERA_ORDER  # the six nuScenes cameras, in the one order prompts and records use
SPLIT_LISTS = {"v1.0-mini": {"train": "mini_train", "val": "mini_val"},
               "v1.0-trainval": {"train": "train", "val": "val"}}
MAX_VELOCITY_DT_S = 1.5  # the devkit's box_velocity limit (doubled for centred differences)


@dataclass
class Keyframe:
    token: str
    timestamp: int  # microseconds
    lidar2global: Rigid
    ego_pose: dict
    lidar_calib: dict
    cameras: dict  # channel -> {"path", "intrinsics", "sensor2ego_*", "ego2global_*"}


@dataclass
class AnnotationTable:
    """All annotations of one scene's keyframes as arrays."""

    kf: np.ndarray  # (N,) keyframe index within the scene
    instance: list  # (N,) instance tokens
    category: list  # (N,) category names
    translation: np.ndarray  # (N, 3) global
    rotation: np.ndarray  # (N, 4) global, wxyz
    size: np.ndarray  # (N, 3) width, length, height
    velocity: np.ndarray  # (N, 3) global, NaN where the devkit rule gives none
    by_kf: list = field(default_factory=list)  # keyframe -> row indices
    lookup: dict = field(default_factory=dict)  # (instance, kf) -> row
    category_masks: dict = field(default_factory=dict)  # prefixes -> (N,) bool, filled on use
    instance_index: np.ndarray | None = None  # (N,) row of the instance in ``track``
    track: np.ndarray | None = None  # (instances, keyframes) annotation row, -1 where not annotated


@dataclass
class SceneData:
    token: str
    name: str
    split: str
    description: str
    location: str
    keyframes: list
    poses: PoseTrack
    can: CanPoses | None
    anns: AnnotationTable

    @property
    def lidar2global(self) -> list:
        return [k.lidar2global for k in self.keyframes]

    def index_of(self, sample_token: str) -> int:
        for i, k in enumerate(self.keyframes):
            if k.token == sample_token:
                return i
        raise KeyError(sample_token)


def _check_layout(dataroot: Path, version: str) -> None:
    if not dataroot.is_dir():
        raise UserError(f"dataroot not found: {dataroot}")
    if version not in SPLIT_LISTS:
        raise UserError(f"unsupported nuScenes version {version!r} (supported: {', '.join(SPLIT_LISTS)})")
    table_root = dataroot / version
    if not table_root.is_dir():
        present = sorted(p.name for p in dataroot.glob("v1.0-*") if p.is_dir())
        raise UserError(f"nuScenes version folder not found: {table_root} (present: {', '.join(present) or 'none'})")
    for t in TABLES:
        if not (table_root / f"{t}.json").is_file():
            raise UserError(f"nuScenes table missing: {table_root / f'{t}.json'}")


def _load_devkit(dataroot: Path, version: str):
    from nuscenes.nuscenes import NuScenes

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except json.JSONDecodeError as err:
        raise UserError(f"a nuScenes table under {dataroot / version} is not valid JSON ({err.msg})") from None
    except AssertionError as err:  # e.g. "map mask <file> does not exist"
        raise UserError(f"nuScenes: {err} (dataroot {dataroot})") from None
    except (KeyError, IndexError, TypeError) as err:
        raise UserError(f"nuScenes tables under {dataroot / version} are inconsistent: {err!r}") from None
    except Exception as err:  # noqa: BLE001  (the devkit raises bare Exception for some layout errors)
        raise UserError(f"nuScenes: {str(err).splitlines()[0]} (dataroot {dataroot})") from None


class NuScenesReader:
    """The devkit handle plus what the builder needs per scene."""

    def __init__(self, dataroot, version: str):
        self.dataroot = Path(dataroot).resolve()
        self.version = version
        _check_layout(self.dataroot, version)
        self.nusc = _load_devkit(self.dataroot, version)
        for cat in self.nusc.category:  # category names reach the prompts and answers (object classes)
            check_text(cat.get("name"), f"{self._table('category')}: category {cat.get('token')} name")
        self._can = self._open_can_bus()

    def _open_can_bus(self):
        if not (self.dataroot / "can_bus").is_dir():
            return None
        from nuscenes.can_bus.can_bus_api import NuScenesCanBus

        try:
            return NuScenesCanBus(dataroot=str(self.dataroot))
        except Exception as err:  # noqa: BLE001  (the devkit raises bare Exception)
            import sys

            print(f"warning: {self.dataroot / 'can_bus'} is unusable ({type(err).__name__}: {err}); ego states "
                  f"come from the poses (counted as state_from_poses in metadata.json)", file=sys.stderr)
            return None

    # ---------------------------------------------------------------- splits
    def scene_splits(self) -> dict[str, list[dict]]:
        """``{"train": [scene records], "val": [...]}`` from the devkit's official split lists, sorted by name."""
        from nuscenes.utils.splits import create_splits_scenes

        lists = create_splits_scenes()
        names = {ours: set(lists[theirs]) for ours, theirs in SPLIT_LISTS[self.version].items()}
        out: dict[str, list[dict]] = {"train": [], "val": []}
        seen: set[str] = set()
        for scene in sorted(self.nusc.scene, key=lambda s: s["name"]):
            if scene["name"] in seen:  # scene outputs are keyed by name: the second would overwrite the first
                raise UserError(f"{self.dataroot / self.version / 'scene.json'}: scene name {scene['name']!r} is "
                                f"used twice")
            seen.add(scene["name"])
            split = next((s for s, members in names.items() if scene["name"] in members), None)
            if split is None:
                raise UserError(f"{self.dataroot / self.version / 'scene.json'}: scene {scene['name']!r} is in no "
                                f"official {self.version} split")
            out[split].append(scene)
        return out

    # ---------------------------------------------------------------- per scene
    def scene_data(self, scene: dict, split: str) -> SceneData:
        nusc = self.nusc
        try:
            keyframes = self._keyframes(scene)
            poses = self._pose_track(keyframes)
            anns = self._annotations(keyframes)
            log = nusc.get("log", scene["log_token"])
        except KeyError as err:
            raise UserError(f"nuScenes tables under {self.dataroot / self.version} reference a missing token "
                            f"{err} (scene {scene['name']})") from None
        # free text that reaches the reasoning (the gold answer): no answer markup
        description = check_text(scene.get("description", ""), f"{self._table('scene')}: scene {scene['token']} "
                                                                f"description")
        location = check_text(log.get("location", ""), f"{self._table('log')}: log {log.get('token')} location")
        return SceneData(scene["token"], scene["name"], split, description, location, keyframes, poses,
                         self._can_poses(scene["name"]), anns)

    def scene_poses(self, scene: dict, split: str) -> SceneData:
        """The keyframes (without cameras) and pose track of a scene, no CAN bus or annotations: what the
        meta-action labelers read (``labeler train`` reads every scene; ``scene_data`` costs ~10x more)."""
        try:
            keyframes = self._keyframes(scene, cameras=False)
            poses = self._pose_track(keyframes)
        except KeyError as err:
            raise UserError(f"nuScenes tables under {self.dataroot / self.version} reference a missing token "
                            f"{err} (scene {scene['name']})") from None
        return SceneData(scene["token"], scene["name"], split, "", "", keyframes, poses, None, None)

    def _table(self, name: str) -> Path:
        return self.dataroot / self.version / f"{name}.json"

    def _keyframes(self, scene: dict, cameras: bool = True) -> list[Keyframe]:
        nusc = self.nusc
        out, seen = [], set()
        token = scene["first_sample_token"]
        while token:
            if token in seen:
                raise UserError(f"{self._table('sample')}: the sample.next chain of scene {scene['name']} loops "
                                f"back to sample {token}")
            seen.add(token)
            sample = nusc.get("sample", token)
            if "LIDAR_TOP" not in sample["data"]:
                raise UserError(f"{self._table('sample_data')}: sample {token} has no LIDAR_TOP keyframe")
            lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            pose = nusc.get("ego_pose", lidar["ego_pose_token"])
            self._check_finite(pose, "ego_pose")
            calib = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])
            self._check_finite(calib, "calibrated_sensor")
            cams = {ch: self._camera(sample, ch) for ch in CAMERAS} if cameras else {}
            kf = Keyframe(token, sample["timestamp"], lidar2global(pose, calib), pose, calib, cams)
            self._check_step(out[-1] if out else None, kf, scene)
            out.append(kf)
            token = sample["next"]
        return out

    def _camera(self, sample: dict, ch: str) -> dict:
        """One camera of a keyframe: image path (inside the dataroot), intrinsics, sensor and ego poses."""
        nusc = self.nusc
        if ch not in sample["data"]:
            raise UserError(f"{self._table('sample_data')}: sample {sample['token']} has no {ch} keyframe")
        sd = nusc.get("sample_data", sample["data"][ch])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        self._check_finite(ep, "ego_pose")
        self._check_finite(cs, "calibrated_sensor", intrinsic=True)
        self._check_inside(sd)
        return {"path": sd["filename"], "intrinsics": cs["camera_intrinsic"],
                "sensor2ego_translation": cs["translation"], "sensor2ego_rotation": cs["rotation"],
                "ego2global_translation": ep["translation"], "ego2global_rotation": ep["rotation"]}

    def _check_step(self, prev: Keyframe | None, kf: Keyframe, scene: dict) -> None:
        """Keyframe timestamps are integers that increase along the chain, and the ego moves between two
        keyframes at most MAX_SPEED_MPS: a repeated timestamp divided by zero, a teleport became the GT."""
        where = f"{self._table('sample')}: sample {kf.token} (scene {scene['name']})"
        if not is_int(kf.timestamp):
            raise UserError(f"{where} timestamp {kf.timestamp!r} is not an integer (microseconds)")
        if prev is None:
            return
        dt = (kf.timestamp - prev.timestamp) * 1e-6
        if dt <= 0:
            raise UserError(f"{where} timestamp {kf.timestamp} is not after the previous keyframe's "
                            f"({prev.timestamp}, sample {prev.token}): keyframe times must increase")
        speed = math.dist(kf.ego_pose["translation"][:2], prev.ego_pose["translation"][:2]) / dt
        if speed > MAX_SPEED_MPS:
            raise UserError(f"{where}: the ego_pose moves {speed:.4g} m/s since sample {prev.token}, beyond the "
                            f"physical bound of {MAX_SPEED_MPS:g} m/s")

    def _check_inside(self, sd: dict) -> None:
        """A sample_data filename must stay inside the dataroot: ``../../tmp/secret`` was accepted, and the
        OpenAI annotator then uploaded that file as a camera image."""
        name = sd.get("filename")
        if not is_inside(self.dataroot, name):
            raise UserError(f"{self._table('sample_data')}: sample_data {sd.get('token')} filename {name!r} is not "
                            f"a path inside the dataroot")

    def _check_finite(self, record: dict, table: str, intrinsic: bool = False) -> None:
        """A pose with a NaN or an infinity built a dataset whose GT held NaN (and an evaluation of NaN); text
        where a number belongs (``"1.5"``) was read as a number; a camera's intrinsics are a 3x3 matrix."""
        where = f"{self._table(table)}: {table} {record.get('token')}"
        check_numbers(record.get("translation"), (3,), f"{where} translation", bound=MAX_COORD_M)
        check_numbers(record.get("rotation"), (4,), f"{where} rotation")
        if intrinsic:
            check_numbers(record.get("camera_intrinsic"), (3, 3), f"{where} camera_intrinsic")

    def _pose_track(self, keyframes: list[Keyframe]) -> PoseTrack:
        """Every LIDAR_TOP sample_data pose of the scene (keyframes and sweeps), time-sorted."""
        nusc = self.nusc
        in_scene = {k.token for k in keyframes}
        sd = nusc.get("sample_data", nusc.get("sample", keyframes[0].token)["data"]["LIDAR_TOP"])
        seen = {sd["token"]}
        while sd["prev"] and sd["prev"] not in seen:  # a prev/next cycle in sample_data must not loop forever
            prev = nusc.get("sample_data", sd["prev"])
            if prev["sample_token"] not in in_scene:
                break
            sd = prev
            seen.add(sd["token"])
        rows, seen = [], set()
        while sd["sample_token"] in in_scene and sd["token"] not in seen:
            seen.add(sd["token"])
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            self._check_finite(pose, "ego_pose")
            if not is_int(sd["timestamp"]):
                raise UserError(f"{self._table('sample_data')}: sample_data {sd['token']} timestamp "
                                f"{sd['timestamp']!r} is not an integer (microseconds)")
            rows.append((sd["timestamp"], pose["translation"][0], pose["translation"][1], pose["rotation"], sd))
            if not sd["next"]:
                break
            sd = nusc.get("sample_data", sd["next"])
        rows.sort(key=lambda r: r[0])
        for a, b in zip(rows, rows[1:]):  # two poses at one instant made speeds of 0 / 0
            if a[0] == b[0]:
                raise UserError(f"{self._table('sample_data')}: LIDAR_TOP sample_data {a[4]['token']} and "
                                f"{b[4]['token']} have the same timestamp {a[0]}")
        t = np.array([r[0] for r in rows], dtype=np.float64) * 1e-6
        pos = np.array([[r[1], r[2]] for r in rows], dtype=np.float64)
        yaw = yaw_from_quat(np.array([r[3] for r in rows], dtype=np.float64))
        return PoseTrack(t, pos, yaw)

    def _annotations(self, keyframes: list[Keyframe]) -> AnnotationTable:
        nusc = self.nusc
        recs = []
        for i, k in enumerate(keyframes):
            for ann_token in nusc.get("sample", k.token)["anns"]:
                recs.append((i, self._checked_annotation(nusc.get("sample_annotation", ann_token))))
        n = len(recs)
        table = AnnotationTable(
            kf=np.array([i for i, _ in recs], dtype=np.int64),
            instance=[r["instance_token"] for _, r in recs],
            category=[r["category_name"] for _, r in recs],
            translation=np.array([r["translation"] for _, r in recs], dtype=np.float64).reshape(n, 3),
            rotation=np.array([r["rotation"] for _, r in recs], dtype=np.float64).reshape(n, 4),
            size=np.array([r["size"] for _, r in recs], dtype=np.float64).reshape(n, 3),
            velocity=np.full((n, 3), np.nan),
        )
        bad = np.flatnonzero(~(np.isfinite(table.size).all(axis=1) & (table.size > 0).all(axis=1)
                               & (table.size < 1000).all(axis=1) & np.isfinite(table.translation).all(axis=1)))
        if len(bad):  # a negative or absurd box size asked the occupancy rasteriser for a 39 GiB map
            rec = recs[int(bad[0])][1]
            raise UserError(f"{self.dataroot / self.version / 'sample_annotation.json'}: sample_annotation "
                            f"{rec['token']} has size {rec['size']} / translation {rec['translation']} "
                            f"(sizes must be positive metres under 1000, positions finite)")
        row_of = {r["token"]: j for j, (_, r) in enumerate(recs)}
        times = np.array([k.timestamp for k in keyframes], dtype=np.float64) * 1e-6
        for j, (i, r) in enumerate(recs):
            # the devkit's box_velocity rule, on the rows of this scene
            first = row_of.get(r["prev"], j) if r["prev"] else j
            last = row_of.get(r["next"], j) if r["next"] else j
            if first == last:
                continue
            dt = times[recs[last][0]] - times[recs[first][0]]
            limit = MAX_VELOCITY_DT_S * (2 if (r["prev"] and r["next"]) else 1)
            if 0 < dt <= limit:
                table.velocity[j] = (table.translation[last] - table.translation[first]) / dt
        table.by_kf = [np.flatnonzero(table.kf == i) for i in range(len(keyframes))]
        table.lookup = {(table.instance[j], int(table.kf[j])): j for j in range(n)}
        names = sorted(set(table.instance))
        number = {name: i for i, name in enumerate(names)}
        table.instance_index = np.array([number[t] for t in table.instance], dtype=np.int64)
        table.track = np.full((len(names), len(keyframes)), -1, dtype=np.int64)
        table.track[table.instance_index, table.kf] = np.arange(n)
        return table

    def _checked_annotation(self, rec: dict) -> dict:
        """Numbers that are numbers: numpy read ``"1.5"`` as one, and ``"abc"`` was a traceback."""
        where = f"{self._table('sample_annotation')}: sample_annotation {rec.get('token')}"
        for name, shape in (("translation", (3,)), ("rotation", (4,)), ("size", (3,))):
            check_numbers(rec.get(name), shape, f"{where} {name}")
        return rec

    def _can_poses(self, scene_name: str) -> CanPoses | None:
        if self._can is None:
            return None
        path = self.dataroot / "can_bus" / f"{scene_name}_pose.json"
        if path.is_file():  # a broken file is an error; a missing one means no CAN data for this scene
            try:
                json.loads(path.read_text(encoding="utf-8"))
            except (ValueError, UnicodeDecodeError):
                raise UserError(f"{path}: not valid JSON (a broken CAN-bus file; delete it to use the poses)") \
                    from None
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                msgs = self._can.get_messages(scene_name, "pose", print_warnings=False)
        except Exception:  # noqa: BLE001  (scene without CAN data, a name the CAN API refuses, a missing file)
            return None
        return CanPoses.from_messages(msgs, str(path))  # outside the try: broken messages are an error

    # ---------------------------------------------------------------- files
    def check_image(self, relative_path: str) -> None:
        """Cheap (header, size, mode, ``verify``): a bad image is found now, not mid-training."""
        from llavida_core.images import check_image_file

        check_image_file(self.dataroot / relative_path)

