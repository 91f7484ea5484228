"""``build_dataset``: nuScenes -> NuScenes-TP (DS/metadata.json, DS/records/<split>/<scene>.jsonl, DS/gt/<split>.npz).

Per keyframe, only what the ego knows then goes into the prompt (ego state, 2 s history, key objects, cameras);
labels (3 s future with masks, meta-actions, object futures, occupancy) come from the tables.

Reliability: each scene's records and GT arrays are written atomically; a complete scene (its marker under
``DS/.cache/scenes``) is skipped on rerun, so an interrupted build resumes; nothing time- or order-dependent is
written, so two builds of the same input are byte-identical.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from llavida_core.answer import parse_answer
from llavida_core.data import map_expansion
from llavida_core.data import occupancy as occ
from llavida_core.data.ego import CanPoses, check_state, ego_future, ego_history, mission_goal
from llavida_core.data.labelers import build_labeler, label_scene, labeler_summary, scene_kinematics
from llavida_core.data.npz import save_arrays, write_npz
from llavida_core.data.nuscenes_reader import CAMERAS, NuScenesReader, SceneData
from llavida_core.data.objects import object_record, occupancy_boxes, rounded
from llavida_core.data.options import BuildOptions, LabelerSpec
from llavida_core.data.reasoning import (
    Annotator,
    AnnotatorInput,
    AnnotatorStats,
    OpenAIAnnotator,
    TemplateAnnotator,
)
from llavida_core.errors import UserError
from llavida_core.guard import answer_markup
from llavida_core.io import read_json, write_json, write_jsonl
from llavida_core.paths import is_atomic_leftover
from llavida_core.perception import check_objects, select_key_objects, selection_radius
from llavida_core.prompts import PromptOptions, conversation, ego_text, prediction_text, sample_text

# 2: the options nested (data/options.py) and written with model_dump; 1 is still read (data/dataset.py).
SCHEMA_VERSION = 2
SPLITS = ("train", "val")
MAX_WORKERS = 256


def is_direct(sample_token: str, seed: int, ratio: float) -> bool:
    """Deterministic per-sample choice of the direct-output form (hash of token + seed)."""
    if ratio <= 0:
        return False
    digest = hashlib.sha256(f"{seed}:{sample_token}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0 ** 64 < ratio


@dataclass
class PerceptionContext:
    """What a perception provider gets: the scene being built and the build options."""

    scene: SceneData
    reader: NuScenesReader
    options: BuildOptions

    def index_of(self, sample_token: str) -> int:
        return self.scene.index_of(sample_token)

    @property
    def nusc(self):
        """The devkit handle (providers that read the tables themselves, e.g. ``bevformer``)."""
        return self.reader.nusc


@dataclass
class SplitStats:
    keyframes: int = 0
    records: int = 0
    dropped_incomplete: int = 0
    dropped_rejected: int = 0
    rejected_as_direct: int = 0
    rejected_kept: int = 0
    direct: int = 0
    state_from_poses: int = 0  # records whose speed / acceleration / yaw rate came from poses (no CAN data)

    def add(self, other: SplitStats) -> None:
        for k in vars(self):
            setattr(self, k, getattr(self, k) + getattr(other, k))


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, stage: str, t0: float) -> float:
        now = time.perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - t0
        return now


def _make_annotator(options: BuildOptions, output: Path) -> Annotator:
    if options.annotator == "template":
        return TemplateAnnotator()
    return OpenAIAnnotator(options.openai, output / ".cache" / "annotator")


def _perception(options: BuildOptions, registry):
    """The configured provider of ``perception`` (``NAME`` or ``NAME:SOURCE``) and ``perception_options``."""
    name, _, arg = options.perception.partition(":")
    return registry.perception(name, options.perception_options, source=arg or None)


def _source_digest(options: BuildOptions) -> str | None:
    """Hash of a perception source file, so a changed detections file invalidates built scenes."""
    _, _, arg = options.perception.partition(":")
    path = Path(arg) if arg else None
    if path is None or not path.is_file():
        return None
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _fingerprint(dataroot: Path, version: str, split: str, options: BuildOptions, labeler) -> str:
    """The build's inputs. The default labeler (rule; its options are ``thresholds``) adds nothing, so builds
    made before labelers were plugins keep their fingerprint; any other adds what it describes (a model's
    weight digest: retrained weights rebuild the scenes)."""
    dumped = options.model_dump(mode="json")
    fields = {"schema": SCHEMA_VERSION, "dataroot": str(dataroot), "version": version, "split": split,
              "options": dumped, "perception": _source_digest(options)}
    if options.labeler == LabelerSpec():
        dumped.pop("labeler")
    else:
        fields["labeler"] = labeler.describe()
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()


def _state_file(output: Path) -> Path:
    return output / ".cache" / "build.json"


def _check_foreign(output: Path) -> None:
    """An output that holds no build must be empty (a kill may leave a temporary file of the state)."""
    if _state_file(output).is_file() or not output.is_dir():
        return
    for entry in output.iterdir():
        cache = entry.name == ".cache" and entry.is_dir() and not entry.is_symlink()
        if not cache or any(not (f.is_file() and is_atomic_leftover(f.name)) for f in entry.iterdir()):
            raise UserError(f"output folder is not empty and holds no llavida build: {entry} is not llavida's "
                            f"(--overwrite replaces only a build); choose an empty --output")


def _prepare_output(output: Path, fingerprint: str, overwrite: bool, scenes: dict[str, list[str]],
                    labeler: dict) -> None:
    """Record the build's inputs and the scenes whose files it will write (what ``--overwrite`` may remove);
    ``labeler``: what the labeler describes (a build by another labeler is named as such: labels never mix)."""
    state = _state_file(output)
    if state.is_file():
        old = read_json(state, "build state")
        if not isinstance(old, dict):
            raise UserError(f"{state}: not a build state")
        if old.get("fingerprint") != fingerprint:
            if not overwrite:
                theirs, ours = labeler_summary(old.get("labeler")), labeler_summary(labeler)
                what = (f"meta-actions of labeler {theirs} (this build: labeler {ours})" if theirs != ours
                        else "other inputs or options")
                raise UserError(f"{output} holds a build with {what}; pass --overwrite (or choose another --output)")
            _remove_build(output, old)
    write_json(state, {"fingerprint": fingerprint, "scenes": scenes, "labeler": labeler})


def _remove_build(output: Path, state: dict) -> None:
    """Remove the records, GT and scene markers of the build in ``output``; refused (nothing removed) when
    ``records/`` or ``gt/`` hold a file the build did not write."""
    from llavida_core.paths import foreign_entry, remove_own_tree

    planned = state.get("scenes")
    scenes = {(sp, n) for sp, names in planned.items() if isinstance(names, list) for n in names} \
        if isinstance(planned, dict) else set()
    # builds made before the state listed its scenes: the scene markers
    scenes |= {(m.parent.name, m.stem) for m in (output / ".cache" / "scenes").glob("*/*")
               if m.suffix in (".json", ".npz")}
    owned = {f"gt/{sp}.npz" for sp in SPLITS} | {f"gt/map_{sp}.npz" for sp in SPLITS} | \
        {f"records/{sp}/{n}.jsonl" for sp, n in scenes}
    foreign = foreign_entry(output, owned, {"records", "gt", *(f"records/{sp}" for sp in SPLITS)})
    meta = output / "metadata.json"
    if foreign is None and (meta.is_symlink() or meta.is_dir()):
        foreign = meta
    if foreign is not None:
        raise UserError(f"--overwrite: {foreign} was not written by a llavida build; move it away (nothing was "
                        f"removed)")
    for sub in ("records", "gt", ".cache/scenes"):
        remove_own_tree(output / sub, "build folder")
    meta.unlink(missing_ok=True)


# ---------------------------------------------------------------- one scene
def _scene_records(sd: SceneData, reader: NuScenesReader, options: BuildOptions, provider, annotator: Annotator,
                   timer: _Timer, labeler) -> tuple[list[dict], dict[str, np.ndarray], SplitStats]:
    """One scene's records (ego state, meta-actions, key objects), its GT arrays (trajectories, occupancy)
    and the conversations, timed by phase."""
    t0 = time.perf_counter()
    stats = SplitStats(keyframes=len(sd.keyframes))
    records, kept = _extract_records(sd, reader, options, provider, stats, labeler)
    t0 = timer.add("extraction", t0)
    gt = _scene_gt(sd, records, kept)
    t0 = timer.add("occupancy", t0)
    out = _render_records(sd, reader, options, provider, annotator, records, stats)
    if len(out) != len(records):  # rejected samples dropped: keep the GT arrays aligned with the records
        keep_tokens = {r["sample_token"] for r in out}
        sel = np.array([t in keep_tokens for t in gt["tokens"]], dtype=bool)
        gt = {k: v[sel] for k, v in gt.items()}
    stats.records = len(out)
    timer.add("rendering", t0)
    return out, gt, stats


def _extract_records(sd: SceneData, reader: NuScenesReader, options: BuildOptions, provider,
                     stats: SplitStats, labeler) -> tuple[list[dict], list[int]]:
    """The records of the kept keyframes (without reasoning and conversation) and their keyframe indices."""
    ctx = PerceptionContext(sd, reader, options)
    kfs = sd.keyframes
    l2g = sd.lidar2global
    kin = scene_kinematics(sd, reader.dataroot / reader.version / "ego_pose.json")
    t_kf, yaw_kf = kin.t, kin.yaw
    labels = label_scene(labeler, kin, sd.name)  # every keyframe's, from the chosen labeler
    records, kept = [], []
    for i, kf in enumerate(kfs):
        fut, fut_mask = ego_future(l2g, i)
        if sd.split == "train" and options.drop_incomplete_train and fut_mask.min() == 0:
            stats.dropped_incomplete += 1
            continue
        hist, hist_mask = ego_history(l2g, i)
        goal = mission_goal(fut, fut_mask, options.mission_threshold_m)
        speed, acc, yaw_rate, source = _ego_state(sd, reader, kf, t_kf[i])
        stats.state_from_poses += source == "poses"
        per, cum, m_mask = labels[i]
        objs = check_objects(provider.objects(ctx, kf.token),
                             f"perception {provider.name!r}: sample {kf.token}")
        key = select_key_objects(objs, speed, l0=options.l0, kappa=options.kappa, max_objects=options.max_objects)
        if options.check_images:
            for ch in CAMERAS:
                reader.check_image(kf.cameras[ch]["path"])
        records.append({
            "sample_token": kf.token, "scene_token": sd.token, "scene_name": sd.name, "split": sd.split,
            "timestamp": kf.timestamp,
            "ego": {"speed_mps": rounded(speed), "acceleration_mps2": rounded(acc), "yaw_rate_radps": rounded(yaw_rate),
                    "heading_global_rad": rounded(yaw_kf[i]), "mission_goal": goal, "state_source": source},
            "ego_history": rounded(hist), "ego_history_mask": rounded(hist_mask, 1),
            "ego_future": rounded(fut), "ego_future_mask": rounded(fut_mask, 1),
            "meta_actions": per, "meta_actions_cumulative": cum, "meta_actions_mask": m_mask,
            "key_object_radius_m": rounded(selection_radius(speed, options.l0, options.kappa), 4),
            "objects": [object_record(o) for o in key],
            "cameras": {ch: kf.cameras[ch] for ch in CAMERAS},
        })
        kept.append(i)
    return records, kept


def _ego_state(sd: SceneData, reader: NuScenesReader, kf, t: float) -> tuple[float, float, float, str]:
    """(speed, acceleration, yaw rate, source) of a keyframe: CAN bus when the scene has it, else the poses."""
    if isinstance(sd.can, CanPoses):
        speed, acc, yaw_rate = sd.can.state(kf.timestamp)
        source, where = "can_bus", reader.dataroot / "can_bus" / f"{sd.name}_pose.json"
    else:
        speed, acc, yaw_rate = sd.poses.speed(t), sd.poses.acceleration(t), sd.poses.yaw_rate(t)
        source, where = "poses", reader.dataroot / reader.version / "ego_pose.json"
    check_state(speed, acc, yaw_rate, f"{where}: state at sample {kf.token}")
    return speed, acc, yaw_rate, source


def _scene_gt(sd: SceneData, records: list[dict], kept: list[int]) -> dict[str, np.ndarray]:
    """GT arrays of the kept keyframes; occupancy: one rasterisation per map kind for the whole scene."""
    gt = {"tokens": np.array([r["sample_token"] for r in records]),
          "traj": np.array([r["ego_future"] for r in records], dtype=np.float32).reshape(-1, 6, 2),
          "traj_mask": np.array([r["ego_future_mask"] for r in records], dtype=np.float32).reshape(-1, 6, 2),
          "meta_actions": np.array([r["meta_actions"] for r in records], dtype="<U17").reshape(-1, 3, 2),
          "meta_actions_cumulative": np.array([r["meta_actions_cumulative"] for r in records],
                                              dtype="<U17").reshape(-1, 3, 2)}
    for kind, prefixes in (("occ_uniad", occ.UNIAD_PREFIXES), ("occ_stp3", occ.STP3_PREFIXES)):
        parts = [occupancy_boxes(sd, i, prefixes) for i in kept]
        if parts:
            map_index = np.concatenate([n * 6 + p[0] for n, p in enumerate(parts)])
            boxes = [np.concatenate([p[k] for p in parts]) for k in range(1, 5)]
        else:
            map_index, boxes = np.zeros(0, dtype=np.int64), [np.zeros((0, 2))] + [np.zeros(0)] * 3
        maps = occ.rasterise(map_index, *boxes, n_maps=6 * len(kept)).reshape(len(kept), 6, occ.GRID, occ.GRID)
        if kind == "occ_stp3":
            maps = occ.to_stp3_layout(maps)
        gt[kind] = occ.pack(maps)
    return gt


def _render_records(sd: SceneData, reader: NuScenesReader, options: BuildOptions, provider, annotator: Annotator,
                    records: list[dict], stats: SplitStats) -> list[dict]:
    """Reasoning (validated against the meta-actions) and the rendered conversation of each record; a rejected
    reasoning is handled by ``on_rejected``."""
    prompt_opts = options.prompt
    out = []
    for rec in records:
        inp = AnnotatorInput(
            sample_token=rec["sample_token"], ego=rec["ego"], ego_text=ego_text(rec), objects=rec["objects"],
            meta_actions=rec["meta_actions"], meta_actions_cumulative=rec["meta_actions_cumulative"],
            images={v: str(reader.dataroot / rec["cameras"][v]["path"]) for v in CAMERAS},
            scene_description=sd.description, location=sd.location, selection_radius_m=rec["key_object_radius_m"],
            x_right_positive=options.prompt.variant != "paper_verbatim")
        reasoning = annotator.annotate(inp)
        direct = is_direct(rec["sample_token"], options.seed, options.direct_ratio)
        if not reasoning.accepted:
            policy = options.on_rejected
            if policy == "drop" and sd.split == "train":
                stats.dropped_rejected += 1
                continue
            if policy == "keep":
                stats.rejected_kept += 1
            else:  # "direct", or "drop" on val (the evaluation GT keeps every keyframe)
                stats.rejected_as_direct += 1
                direct = True
        prediction = prediction_text(rec["objects"]) if provider.provides_future else None
        rec["reasoning"] = reasoning.as_record(prediction)
        rec["direct"] = direct
        stats.direct += direct
        rec["conversations"] = conversation(rec, prompt_opts)
        _check_rendered(rec, prompt_opts)
        out.append(rec)
    return out


GOLD_TOLERANCE_M = 0.0051  # answers write waypoints to the centimetre


def _check_rendered(rec: dict, options: PromptOptions) -> None:
    """The last guard, whatever a text's source: the per-sample prompt text holds no answer markup, and the gold
    answer parses back to the record's own trajectory and actions (a planted one would be read first)."""
    where = f"sample {rec['sample_token']} (scene {rec['scene_name']})"
    found = answer_markup(sample_text(rec, options))
    if found is not None:
        raise UserError(f"{where}: its prompt text holds answer markup {found!r}")
    parsed = parse_answer(rec["conversations"][-1]["content"][0]["text"])
    want = [list(p) for p in rec["meta_actions"]] if options.ablations.meta_action else None
    got = [list(p) for p in parsed.meta_actions] if parsed.meta_actions else None
    if not parsed.ok or np.abs(parsed.trajectory - np.asarray(rec["ego_future"])).max() > GOLD_TOLERANCE_M \
            or got != want:
        raise UserError(f"{where}: its gold answer does not parse back to its own trajectory and actions "
                        f"({parsed.reason or 'other values'}); a text from the tables, the perception or the "
                        f"annotator holds answer markup")


# ---------------------------------------------------------------- the build
GT_MEMBERS = (("traj", np.float32, (6, 2)), ("traj_mask", np.float32, (6, 2)),
              ("occ_uniad", np.uint8, (6, occ.GRID, occ.GRID // 8)), ("occ_stp3", np.uint8, (6, occ.GRID, occ.GRID // 8)),
              ("meta_actions", "<U17", (3, 2)), ("meta_actions_cumulative", "<U17", (3, 2)))


def _assemble_gt(path: Path, scene_files: list[Path]) -> int:
    """Stream the per-scene GT caches into one ``gt/<split>.npz`` (never all maps in memory)."""
    tokens = [np.load(f)["tokens"] for f in scene_files]
    n = int(sum(len(t) for t in tokens))
    width = max([1] + [int(t.dtype.itemsize // 4) for t in tokens if len(t)])
    members = [("tokens", f"<U{width}", (n,), tokens)]
    def chunks(name: str):
        for f in scene_files:
            with np.load(f) as data:
                yield data[name]

    for name, dtype, shape in GT_MEMBERS:
        members.append((name, dtype, (n, *shape), chunks(name)))
    write_npz(path, members)
    return n


@dataclass
class _Job:
    """Everything a scene build needs (inherited by forked workers)."""

    reader: NuScenesReader
    options: BuildOptions
    provider: object
    annotator: Annotator
    output: Path
    maps: map_expansion.MapSet | None = None  # None: the dataroot has no map expansion
    labeler: object = None  # the configured meta-action labeler


_JOB: _Job | None = None  # set before forking workers


def _paths(output: Path, sp: str, name: str) -> tuple[Path, Path]:
    return output / ".cache" / "scenes" / sp / f"{name}.json", output / "records" / sp / f"{name}.jsonl"


def _map_part(output: Path, sp: str, name: str) -> Path:
    return output / ".cache" / "scenes" / sp / f"{name}.map.npz"


def _build_scene(item: tuple[str, dict]) -> dict:
    """Build and write one scene; returns its per-stage seconds. Runs in the main process or a worker."""
    sp, scene = item
    job = _JOB
    timer = _Timer()
    marker, rec_file = _paths(job.output, sp, scene["name"])
    t1 = time.perf_counter()
    sd = job.reader.scene_data(scene, sp)
    timer.add("extraction", t1)
    before = AnnotatorStats(**vars(job.annotator.stats))
    records, gt, stats = _scene_records(sd, job.reader, job.options, job.provider, job.annotator, timer,
                                        job.labeler)
    t1 = time.perf_counter()
    write_jsonl(rec_file, records)
    save_arrays(marker.with_suffix(".npz"), gt)
    t1 = timer.add("writing", t1)
    if job.maps is not None:
        map_expansion.save_scene_part(_map_part(job.output, sp, scene["name"]), job.maps[sd.location], sd,
                                      gt["tokens"])
        t1 = timer.add("map", t1)
    delta = AnnotatorStats(**{k: getattr(job.annotator.stats, k) - getattr(before, k) for k in vars(before)})
    write_json(marker, {"stats": vars(stats), "annotator": vars(delta)})  # written last: the scene is complete
    timer.add("writing", t1)
    return timer.seconds


def build_dataset(dataroot, version: str, output, *, split: str = "all", options: BuildOptions | None = None,
                  overwrite: bool = False, registry=None, progress: bool = True, workers: int = 1) -> dict:
    """Build NuScenes-TP under ``output``; returns a summary (counts, per-stage seconds, annotator requests).

    ``workers`` > 1 builds scenes in forked processes (the output does not depend on it); stage seconds are then
    summed over workers (CPU-side), ``wall_s`` is the elapsed time. A second build into the same ``output``
    meanwhile is refused (a lock file ``.<output name>.lock`` beside it).
    """
    from llavida_core.io import exclusive_lock

    output = Path(output).resolve()
    if output.exists() and not output.is_dir():
        raise UserError(f"--output {output} is a file, not a dataset directory")
    with exclusive_lock(output.parent / f".{output.name}.lock", f"dataset directory {output}", remove=True):
        return _build_dataset(dataroot, version, output, split=split, options=options, overwrite=overwrite,
                              registry=registry, progress=progress, workers=workers)


def _build_dataset(dataroot, version: str, output: Path, *, split: str, options: BuildOptions | None,
                   overwrite: bool, registry, progress: bool, workers: int) -> dict:
    global _JOB
    options = options or BuildOptions()
    if split not in ("all", *SPLITS):
        raise UserError(f"--split must be train, val or all, not {split!r}")
    if not 1 <= workers <= MAX_WORKERS:  # each is a forked process: 10**6 would fork until the machine gives out
        raise UserError(f"--workers must be in 1..{MAX_WORKERS}, got {workers}")
    timer = _Timer()
    t_start = t0 = time.perf_counter()
    output = Path(output).resolve()
    _check_foreign(output)  # before the tables load
    if registry is None:
        from llavida_core.plugins import load_registry

        registry = load_registry()
    provider, labeler = _perception(options, registry), build_labeler(options, registry)  # before any write
    reader = NuScenesReader(dataroot, version)
    splits = reader.scene_splits()
    timer.add("table_load", t0)
    selected = list(SPLITS) if split == "all" else [split]
    _prepare_output(output, _fingerprint(reader.dataroot, version, split, options, labeler), overwrite,
                    {sp: [sc["name"] for sc in splits[sp]] for sp in selected}, labeler.describe())
    recorded = options
    if options.annotator == "openai" and workers > 1:  # the rate limit is per process: share it out
        options = options.model_copy(update={"openai": options.openai.model_copy(
            update={"requests_per_minute": options.openai.requests_per_minute / workers})})
    annotator = _make_annotator(options, output)
    work = [(sp, scene) for sp in selected for scene in splits[sp]]
    t0 = time.perf_counter()
    maps = map_expansion.open_maps(reader.dataroot, reader.nusc.log, reader.dataroot / version / "log.json")
    timer.add("map_load", t0)
    # a scene built before its map part existed (or before the expansion was downloaded) is built again
    todo = [(sp, sc) for sp, sc in work if not all(p.is_file() for p in _paths(output, sp, sc["name"]))
            or (maps is not None and not _map_part(output, sp, sc["name"]).is_file())]
    _JOB = _Job(reader, options, provider, annotator, output, maps, labeler)
    try:
        _run_scenes(todo, workers, progress, timer)
    finally:
        _JOB = None
    split_stats, annot_stats, run_requests, run_hits = _collect_stats(output, selected, work, todo)
    skipped = len(work) - len(todo)

    t1 = time.perf_counter()
    for sp in selected:
        files = [output / ".cache" / "scenes" / sp / f"{s['name']}.npz" for s in splits[sp]]
        _assemble_gt(output / "gt" / f"{sp}.npz", files)
        map_file = output / "gt" / f"map_{sp}.npz"
        if maps is None:
            if map_file.is_file() or map_file.is_symlink():  # of an earlier build with the expansion (a link:
                map_file.unlink()  # the link goes, never its target)
        else:
            map_expansion.assemble(map_file, [_map_part(output, sp, s["name"]) for s in splits[sp]],
                                   output / "gt" / f"{sp}.npz")
    metadata = {**_metadata(reader, version, recorded, provider, annotator, selected, split_stats, annot_stats),
                "map": maps.describe() if maps is not None else None,
                "labeler": {**labeler.describe(), "plugin": registry.plugin_of("labeler", labeler.name)}}
    write_json(output / "metadata.json", metadata)
    timer.add("writing", t1)
    # requests and cache hits of this run only (a resumed scene cost nothing now)
    return {"output": str(output), "splits": metadata["splits"], "scenes": len(work), "scenes_skipped": skipped,
            "keyframes": sum(s.keyframes for s in split_stats.values()), "seconds": dict(timer.seconds),
            "wall_s": time.perf_counter() - t_start, "workers": workers,
            "annotator_requests": run_requests, "annotator_cache_hits": run_hits,
            "reasoning_acceptance": acceptance(labeler.name, annot_stats)}


def acceptance(labeler_name: str, annot_stats: dict) -> dict:
    """The annotator's acceptance per split, with the labeler whose cumulative meta-actions verified it."""
    out = {"labeler": labeler_name}
    for sp, st in annot_stats.items():
        out[sp] = {"annotated": st.annotated, "accepted": st.accepted,
                   "rate": round(st.accepted / st.annotated, 4) if st.annotated else None}
    return out


def _run_scenes(todo: list, workers: int, progress: bool, timer: _Timer) -> None:
    """Build the scenes of ``todo`` (in a fork pool when ``workers`` > 1), adding their stage seconds."""
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="scenes", unit="scene", disable=None if progress else True)
    pool = None
    try:
        if workers == 1 or len(todo) <= 1:
            results = map(_build_scene, todo)
        else:
            import multiprocessing

            pool = multiprocessing.get_context("fork").Pool(min(workers, len(todo)))
            results = pool.imap_unordered(_build_scene, todo)
        for seconds in results:
            for stage, sec in seconds.items():
                timer.seconds[stage] = timer.seconds.get(stage, 0.0) + sec
            bar.update(1)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        bar.close()


def _collect_stats(output: Path, selected: list[str], work: list, todo: list):
    """Per-split record and annotator counts from every scene marker; requests and cache hits of the scenes
    this run built."""
    split_stats = {sp: SplitStats() for sp in selected}
    annot_stats = {sp: AnnotatorStats() for sp in selected}
    built = {(sp, sc["name"]) for sp, sc in todo}
    run_requests = run_hits = 0
    for sp, scene in work:
        done = read_json(_paths(output, sp, scene["name"])[0], "scene marker")
        split_stats[sp].add(SplitStats(**done["stats"]))
        annot_stats[sp].add(AnnotatorStats(**done["annotator"]))
        if (sp, scene["name"]) in built:
            run_requests += done["annotator"]["requests"]
            run_hits += done["annotator"]["cache_hits"]
    return split_stats, annot_stats, run_requests, run_hits


def _metadata(reader, version: str, options: BuildOptions, provider, annotator, selected, split_stats,
              annot_stats) -> dict:
    """The dataset's ``metadata.json``: the options as given (``model_dump``), what perception resolved them to."""
    return {
        "schema_version": SCHEMA_VERSION, "dataroot": str(reader.dataroot), "version": version,
        "splits": {sp: split_stats[sp].records for sp in selected},
        "options": options.model_dump(mode="json"),
        "perception": {"source": provider.source or options.perception, "details": provider.describe()},
        "annotator": {**annotator.describe(),
                      "splits": {sp: {"annotated": annot_stats[sp].annotated, "accepted": annot_stats[sp].accepted,
                                      "rejected": annot_stats[sp].rejected,
                                      "dropped": split_stats[sp].dropped_rejected,
                                      "as_direct": split_stats[sp].rejected_as_direct,
                                      "kept": split_stats[sp].rejected_kept} for sp in selected}},
        "counts": {sp: vars(split_stats[sp]) for sp in selected},
        "cameras": list(CAMERAS),
    }
