"""The bevformer provider on the synthetic nuScenes set (real devkit): agreement with GT, tracking under
noise, `perception check` and `build-dataset --perception bevformer:FILE`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from llavida_core.detections import load_submission
from llavida_core.errors import UserError
from llavida_core.io import write_json
from llavida_plugins.perception_bevformer import BEVFormerProvider
from llavida_plugins.perception_bevformer.noisy import NoiseConfig, make_noisy_detections

CLEAN = NoiseConfig(position_sigma_m=0.0, yaw_sigma_rad=0.0, velocity_sigma_mps=0.0, miss_rate=0.0,
                    confusion_rate=0.0, false_positives_per_sample=0.0, missing_samples=0)
# Roughly a camera detector's error (BEVFormer: mATE ~0.65 m, mAVE ~0.4-0.8 m/s), plus clutter.
CAMERA_LIKE = NoiseConfig(position_sigma_m=0.5, velocity_sigma_mps=1.0, miss_rate=0.1, confusion_rate=0.05,
                          false_positives_per_sample=3.0, missing_samples=0)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from llavida_core.data.nuscenes_reader import NuScenesReader
    from llavida_core.data.synth import synthesize

    root = tmp_path_factory.mktemp("synth") / "nuscenes"
    synthesize(root, scenes=2, version="v1.0-mini", seed=0, density=6, images=False)
    reader = NuScenesReader(root, "v1.0-mini")
    splits = reader.scene_splits()
    assert splits["val"] and splits["train"]
    return reader


def _val_tokens(reader):
    from llavida_core.detections import scene_sample_tokens

    return [t for s in reader.scene_splits()["val"] for t in scene_sample_tokens(reader.nusc, s["token"])]


def _provider(tmp_path, sub, **options):
    path = tmp_path / "results_nusc.json"
    write_json(path, sub)
    provider = BEVFormerProvider()
    return provider.configure(provider.parse_options({"detections": path, **options}))


def test_noisy_file_is_deterministic_and_leaves_samples_out(world, tmp_path):
    a = make_noisy_detections(world.nusc, seed=7)
    assert json.dumps(a) == json.dumps(make_noisy_detections(world.nusc, seed=7))
    assert json.dumps(a) != json.dumps(make_noisy_detections(world.nusc, seed=8))
    left_out = a["meta"]["left_out_samples"]
    assert len(left_out) == 2 and not set(left_out) & set(a["results"])
    assert len(a["results"]) == len(world.nusc.sample) - 2
    write_json(tmp_path / "r.json", a)
    sub = load_submission(tmp_path / "r.json")  # the generator writes what the reader accepts
    names = {d.detection_name for dets in sub.results.values() for d in dets}
    assert {"car", "pedestrian"} <= names


def test_clean_detections_reproduce_the_gt_objects(world, tmp_path):
    from llavida_core.data.objects import gt_objects

    provider = _provider(tmp_path, make_noisy_detections(world.nusc, config=CLEAN), score_threshold=0.0)
    track_of_instance: dict[str, set] = {}
    n = 0
    for scene in world.scene_splits()["val"]:
        sd = world.scene_data(scene, "val")
        for i, kf in enumerate(sd.keyframes):
            gts = {tuple(np.round(g.position_bev, 5)): g for g in gt_objects(sd, i)}
            objs = provider.objects(world, kf.token)
            assert len(objs) == len(gts)
            for o in objs:
                g = gts[tuple(np.round(o.position_bev, 5))]
                assert o.cls == g.cls
                np.testing.assert_allclose(o.velocity_bev, g.velocity_bev, atol=1e-6)
                assert np.cos(o.yaw_bev - g.yaw_bev) == pytest.approx(1.0)
                np.testing.assert_allclose(o.size_wlh, g.size_wlh)
                np.testing.assert_array_equal(o.history_mask, g.history_mask)
                np.testing.assert_allclose(o.history_bev, g.history_bev, atol=1e-6)
                assert o.future_bev is None
                track_of_instance.setdefault(g.track_id, set()).add(o.track_id)
                n += 1
    assert n > 100
    assert all(len(t) == 1 for t in track_of_instance.values())  # one track per instance
    assert len({t for ts in track_of_instance.values() for t in ts}) == len(track_of_instance)  # and back


def test_tracks_keep_identity_under_camera_like_noise(world, tmp_path):
    """Identity continuity and track purity, pooled over four noise realisations (one realisation alone
    is a handful of tracks: a single close crossing of three cars decides its purity)."""
    from llavida_core.data.objects import gt_objects

    kept = broken = impure = tracks = 0
    for seed in (1, 2, 3, 4):
        provider = _provider(tmp_path / str(seed), make_noisy_detections(world.nusc, config=CAMERA_LIKE, seed=seed),
                             score_threshold=0.0)
        instances_of_track: dict[str, set] = {}
        for scene in world.scene_splits()["val"] + world.scene_splits()["train"]:
            sd = world.scene_data(scene, "val")
            last: dict[str, tuple[int, str]] = {}
            for i, kf in enumerate(sd.keyframes):
                gts = gt_objects(sd, i)
                if not gts:
                    continue
                gt_xy = np.array([g.position_bev for g in gts])
                for o in provider.objects(world, kf.token):
                    d = np.linalg.norm(gt_xy - o.position_bev, axis=1)
                    j = int(np.argmin(d))
                    if d[j] > 2.0 or gts[j].cls != o.cls:
                        continue  # a false positive or a confused class
                    inst = gts[j].track_id
                    instances_of_track.setdefault(o.track_id, set()).add(inst)
                    if inst in last and last[inst][0] >= i - 2:  # seen within max_age
                        kept += last[inst][1] == o.track_id
                        broken += last[inst][1] != o.track_id
                    last[inst] = (i, o.track_id)
        impure += sum(len(v) > 1 for v in instances_of_track.values())
        tracks += len(instances_of_track)
    assert kept > 1200
    assert broken / (kept + broken) < 0.02
    assert impure / tracks < 0.05


def test_perception_check_on_a_dataroot(world, tmp_path, capsys):
    from llavida_core import cli

    val = _val_tokens(world)
    noisy = make_noisy_detections(world.nusc, val, config=NoiseConfig(missing_samples=2), seed=3)
    write_json(tmp_path / "noisy.json", noisy)
    args = ["perception", "check", "--detections", str(tmp_path / "noisy.json"), "--dataroot",
            str(world.dataroot), "--version", "v1.0-mini"]
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and noisy["meta"]["left_out_samples"][0] in err
    with pytest.raises(SystemExit) as exc:
        cli.main([*args, "--allow-missing", "--json"])
    assert exc.value.code == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["samples"] == len(val) and rep["missing"] == 2
    assert sorted(rep["missing_tokens"]) == noisy["meta"]["left_out_samples"]
    # 10 % misses and 5 % confusions: recall about 0.85; about one low-score false positive per sample.
    assert 0.75 < rep["recall"] < 0.95 and 0.75 < rep["precision"] < 1.0
    write_json(tmp_path / "clean.json", make_noisy_detections(world.nusc, val, config=CLEAN))
    with pytest.raises(SystemExit):
        cli.main([*args[:3], str(tmp_path / "clean.json"), *args[4:], "--json", "--min-score", "0"])
    rep = json.loads(capsys.readouterr().out)
    assert rep["missing"] == 0 and rep["precision"] == 1.0 and rep["recall"] == 1.0


def test_build_dataset_with_bevformer_perception(world, tmp_path):
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.options import BuildOptions
    from llavida_core.io import read_json

    val = _val_tokens(world)
    det_file = tmp_path / "results_nusc.json"
    write_json(det_file, make_noisy_detections(world.nusc, val, config=NoiseConfig(missing_samples=0), seed=2))
    options = BuildOptions(perception=f"bevformer:{det_file}", check_images=False)
    build_dataset(world.dataroot, "v1.0-mini", tmp_path / "ds", split="val", options=options, progress=False)
    meta = read_json(tmp_path / "ds" / "metadata.json")
    assert meta["options"]["perception"] == f"bevformer:{det_file}"
    records = [json.loads(line) for f in sorted((tmp_path / "ds" / "records" / "val").glob("*.jsonl"))
               for line in f.read_text().splitlines()]
    objects = [o for r in records for o in r["objects"]]
    assert len(records) == len(val) and objects
    assert all(o["future"] is None and o["track_id"].startswith(r["scene_name"] + "/")
               for r in records for o in r["objects"])
    assert any(sum(o["history_mask"]) == 4 for o in objects)
    # A sample missing from the file stops the build, naming it.
    gappy = make_noisy_detections(world.nusc, val, config=NoiseConfig(missing_samples=1), seed=2)
    write_json(det_file, gappy)
    with pytest.raises(UserError, match=gappy["meta"]["left_out_samples"][0]):
        build_dataset(world.dataroot, "v1.0-mini", tmp_path / "ds2", split="val",
                      options=BuildOptions(perception=f"bevformer:{det_file}", check_images=False), progress=False)
