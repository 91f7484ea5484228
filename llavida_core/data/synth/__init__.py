"""A synthetic dataset in the nuScenes table format (`llavida synth-nuscenes`).

`synthesize(output, scenes, version, seed, density)` writes ROOT/<version>/ (the 13 tables and
`llavida_scripts.json`, the scripted manoeuvres per scene), ROOT/samples/ (camera JPEGs, LIDAR_TOP
point files), ROOT/maps/ and ROOT/can_bus/, which `nuscenes.nuscenes.NuScenes` and
`nuscenes.can_bus.can_bus_api.NuScenesCanBus` load. Same arguments, byte-identical files.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from llavida_core.bounds import MAX_SEED
from llavida_core.errors import UserError
from llavida_core.io import exclusive_lock
from llavida_core.paths import remove_own_tree

VERSIONS = ("v1.0-mini", "v1.0-trainval")
SCRIPTS_FILE = "llavida_scripts.json"
# NuScenesCanBus raises for these scene numbers (no CAN data) or warns (419: no vehicle_monitor).
CAN_BLACKLIST = frozenset((161, 162, 163, 164, 165, 166, 167, 168, 170, 171, 172, 173, 174, 175, 176, 309, 310,
                           311, 312, 313, 314, 419))
_STAGE = ".llavida-synth-{version}.tmp"


def _official(version: str) -> tuple[list[str], list[str]]:
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes(verbose=False)
    train, val = (("mini_train", "mini_val") if version == "v1.0-mini" else ("train", "val"))

    def ok(names):
        return sorted(n for n in names if int(n[-4:]) not in CAN_BLACKLIST)

    return ok(splits[train]), ok(splits[val])


def max_scenes(version: str) -> int:
    train, val = _official(version)
    return len(train) + len(val)


def scene_names(version: str, n: int) -> list[tuple[str, str]]:
    """``n`` (name, split) pairs from the devkit's official split lists; a val scene whenever n >= 2.

    Val scenes take the share they have in the official lists and are spread evenly, the first at position 1.
    """
    train, val = _official(version)
    if not 1 <= n <= len(train) + len(val):
        raise UserError(f"--scenes must be between 1 and {len(train) + len(val)} for {version}, got {n}")
    n_val = 0 if n == 1 else min(len(val), max(1, round(n * len(val) / (len(train) + len(val)))))
    n_val = max(n_val, n - len(train))
    val_at = {1 + round(j * (n - 1) / n_val) for j in range(n_val)} if n_val else set()
    while len(val_at) < n_val:  # rounding collisions
        val_at.add(min(set(range(1, n)) - val_at))
    out, ti, vi = [], 0, 0
    for i in range(n):
        if i in val_at:
            out.append((val[vi], "val"))
            vi += 1
        else:
            out.append((train[ti], "train"))
            ti += 1
    return out


def _check_output(root: Path, version: str, options: dict) -> None:
    if root.exists() and not root.is_dir():
        raise UserError(f"--output {root} exists and is not a folder")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"--output {root}: cannot create it ({err.strerror})") from None
    if not os.access(root, os.W_OK | os.X_OK):
        raise UserError(f"--output {root}: not writable")
    table_dir = root / version
    if table_dir.exists() and not (table_dir / SCRIPTS_FILE).is_file():
        raise UserError(f"{table_dir} exists and was not written by synth-nuscenes; refusing to overwrite it")
    # samples/, can_bus/, maps/ of a real dataroot share our file names: write only into an empty folder, one
    # holding a synthetic set (a table folder with its scripts) or our staging folder (a killed run)
    ours = any((root / v / SCRIPTS_FILE).is_file() for v in VERSIONS) or any(root.glob(_STAGE.format(version="*")))
    first = next(iter(sorted(root.iterdir())), None)
    if first is not None and not ours:
        raise UserError(f"--output {root} holds files synth-nuscenes did not write ({first}); refusing to overwrite "
                        f"them; choose an empty folder")
    for other in VERSIONS:
        marker = root / other / SCRIPTS_FILE
        if other != version and marker.is_file():
            try:
                theirs = json.loads(marker.read_text(encoding="utf-8")).get("options", {})
            except (OSError, json.JSONDecodeError):
                theirs = {}
            keys = ("seed", "density", "image_size", "images", "jpeg_quality")
            if {k: theirs.get(k) for k in keys} != {k: options[k] for k in keys}:
                raise UserError(f"{root} already holds {other} made with other options; use another --output")


def _validate(scenes: int, version: str, seed: int, density: int, image_size, jpeg_quality: int) -> None:
    if version not in VERSIONS:
        raise UserError(f"--version must be one of {', '.join(VERSIONS)}, got {version!r}")
    if not isinstance(scenes, int) or scenes < 1:
        raise UserError(f"--scenes must be a positive integer, got {scenes!r}")
    if not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise UserError(f"--seed must be an integer in 0..{MAX_SEED}, got {seed!r}")
    if not isinstance(density, int) or not 0 <= density <= 500:
        raise UserError(f"--density must be an integer in 0..500, got {density!r}")
    w, h = image_size
    if not (16 <= w <= 1600 and 9 <= h <= 900):
        raise UserError(f"--image-size must be within 16x9 .. 1600x900, got {w}x{h}")
    if not 1 <= jpeg_quality <= 95:
        raise UserError(f"--jpeg-quality must be in 1..95, got {jpeg_quality}")


def synthesize(output, scenes: int = 3, version: str = "v1.0-mini", seed: int = 0, density: int = 12, *,
               image_size: tuple[int, int] = (320, 180), images: bool = True, jpeg_quality: int = 50,
               render_cameras: tuple[str, ...] | None = None, progress: bool = False,
               expert_labels: bool = True) -> dict:
    """Write a synthetic nuScenes dataroot at ``output``; returns a summary (per-scene counts, files).

    ``density``: agents near the ego (within 50 m) at any keyframe, about the annotations per keyframe
    (the scene holds more agents in total, spread along the ego's route). ``images=False`` writes the
    tables, CAN bus and map only (no JPEG, no LIDAR_TOP point file): benchmark sets of table size.
    ``render_cameras`` (e.g. ``("CAM_FRONT",)``): draw only these cameras; the others get one blank
    sky-and-ground image each (rendering is most of the time; a front-view dataset never reads them).
    ``expert_labels``: also write ``<version>/expert_meta_actions.jsonl``, the script's intended meta-actions
    (:mod:`llavida_core.data.synth.expert`; no other file depends on it).
    """
    from llavida_core.data.synth import writer
    from llavida_core.data.synth.rig import CAMERA_CHANNELS

    _validate(scenes, version, seed, density, image_size, jpeg_quality)
    root = Path(output)
    options = {"version": version, "scenes": scenes, "seed": seed, "density": density,
               "image_size": [int(image_size[0]), int(image_size[1])], "images": bool(images),
               "jpeg_quality": int(jpeg_quality)}
    if render_cameras is not None:
        unknown = sorted(set(render_cameras) - set(CAMERA_CHANNELS))
        if unknown:
            raise UserError(f"render cameras: unknown camera {unknown[0]!r}; known: {', '.join(CAMERA_CHANNELS)}")
        render_cameras = tuple(c for c in CAMERA_CHANNELS if c in render_cameras)
        options["render_cameras"] = list(render_cameras)
    names = scene_names(version, scenes)
    _check_output(root, version, options)
    opts = writer.Options(version=version, seed=seed, density=density, width=int(image_size[0]),
                          height=int(image_size[1]), images=bool(images), jpeg_quality=int(jpeg_quality),
                          render_cameras=render_cameras)
    real = root.resolve()
    with exclusive_lock(real.parent / f".{real.name}.lock", f"synthetic dataroot {root}", remove=True):
        _check_output(root, version, options)  # again under the lock: another run may have written meanwhile
        return _write_root(root, names, opts, options, progress, expert_labels)


def _write_root(root: Path, names: list[tuple[str, str]], opts, options: dict, progress: bool,
                expert_labels: bool = True) -> dict:
    """Stage the tables, images, CAN bus and maps in ``root/.llavida-synth-<version>.tmp``, then commit them."""
    from llavida_core.data.expert import EXPERT_FILE, write_expert
    from llavida_core.data.synth import expert, maps, scenario, writer
    from llavida_core.data.synth.rig import CAMERA_CHANNELS, LIDAR_CHANNEL
    from llavida_core.data.synth.tables import TableWriter, static_tables

    version, seed, density = opts.version, opts.seed, opts.density
    stage = root / _STAGE.format(version=version)
    remove_own_tree(stage, "synthesis staging folder")
    stage.mkdir()
    committing = False  # a commit cut short keeps the staging folder: it marks root's files as ours
    try:
        tables = TableWriter(stage / version)
        channels = [(c, "camera") for c in CAMERA_CHANNELS] + [(LIDAR_CHANNEL, "lidar")]
        for name, records in static_tables(channels).items():
            tables.extend(name, records)
        entries, expert_rows = {}, []
        iterator = names
        if progress:
            from tqdm import tqdm

            iterator = tqdm(names, desc="synth-nuscenes", unit="scene", disable=None)
        try:
            roads = []
            for index, (name, split) in enumerate(iterator):
                scene = scenario.make_scene(name, index, seed, density)
                entries[name] = writer.write_scene(scene, split, opts, tables, stage)
                expert_rows += expert.scene_rows(scene.phases, writer.sample_tokens(name, opts))
                roads.append((entries[name]["location"], maps.road_geometry(name, scene.road, scene.ego.s)))
        except BaseException:
            tables.abort()
            raise
        _write_maps(tables, stage, entries)
        for other in VERSIONS:  # one expansion serves every version of the root
            if other != version and (root / other / SCRIPTS_FILE).is_file():
                roads += maps.earlier_geometries(root, other, seed)
        maps.write_expansion(stage, roads)
        counts = tables.counts()
        tables.close()
        scripts = {"schema_version": 1, "generator": "llavida synth-nuscenes", "options": options,
                   "keyframe_dt_s": scenario.KEYFRAME_DT, "times": "seconds after the scene's first keyframe",
                   "scenes": entries}
        (stage / version / SCRIPTS_FILE).write_text(json.dumps(scripts, indent=1) + "\n", encoding="utf-8")
        if expert_labels:
            write_expert(stage / version / EXPERT_FILE, expert_rows)
        committing = True
        n_files, n_bytes = _commit(stage, root, version)
        committing = False
    finally:
        if stage.exists() and not committing:
            shutil.rmtree(stage, ignore_errors=True)
    return _summary(root, version, seed, density, entries, counts, n_files, n_bytes)


def _write_maps(tables, stage: Path, entries: dict) -> None:
    """One map per location, listing every log recorded there."""
    from llavida_core.data.synth.tables import token

    by_location: dict[str, list[str]] = {}
    for e in entries.values():
        by_location.setdefault(e["location"], []).append(e["log_token"])
    for location in sorted(by_location):
        map_tok = token("map", location)
        filename = f"maps/{map_tok}.png"
        _write_map_png(stage / filename)
        tables.add("map", {"token": map_tok, "log_tokens": by_location[location], "category": "semantic_prior",
                           "filename": filename})


def _summary(root: Path, version: str, seed: int, density: int, entries: dict, counts: dict, n_files: int,
             n_bytes: int) -> dict:
    per_kf = [e["annotations_per_keyframe"] for e in entries.values()]
    return {
        "root": str(root.resolve()), "version": version, "seed": seed, "density": density,
        "scenes": [{"name": n, "split": e["split"], "template": e["template"], "agents": e["agents"],
                    "instances": e["instances"], "annotations": e["annotations"]} for n, e in entries.items()],
        "splits": {s: sum(1 for e in entries.values() if e["split"] == s) for s in ("train", "val")},
        "tables": counts,
        "annotations_per_keyframe": {"min": min(p["min"] for p in per_kf),
                                     "mean": round(sum(p["mean"] for p in per_kf) / len(per_kf), 2)},
        "files": n_files, "bytes": n_bytes,
    }


def _write_map_png(path: Path) -> None:
    """A small placeholder semantic-prior mask (the devkit only opens it on demand)."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("L", (64, 64), 255).save(path, format="PNG")


def _commit(stage: Path, root: Path, version: str) -> tuple[int, int]:
    """Move the staged files into ``root``; the table folder goes last, so a crash never leaves a
    loadable set that points at missing files."""
    n_files, n_bytes = 0, 0
    for dirpath, dirnames, filenames in os.walk(stage):
        rel = Path(dirpath).relative_to(stage)
        if rel.parts and rel.parts[0] == version:
            continue
        dirnames.sort()
        (root / rel).mkdir(parents=True, exist_ok=True)
        for fn in sorted(filenames):
            src = Path(dirpath) / fn
            n_bytes += src.stat().st_size
            n_files += 1
            os.replace(src, root / rel / fn)
    table_dir = root / version
    for fn in (stage / version).iterdir():
        n_bytes += fn.stat().st_size
        n_files += 1
    old = root / f".{version}.old"
    remove_own_tree(old, "previous table folder")
    if table_dir.exists():
        os.replace(table_dir, old)
    os.replace(stage / version, table_dir)
    remove_own_tree(old, "previous table folder")
    return n_files, n_bytes
