"""`build-dataset --perception bevformer --detections F`: the evaluation variant from detections."""

import json

from typer.testing import CliRunner

from llavida_core.cli import make_app
from llavida_core.data.synth import synthesize
from llavida_core.errors import UserError


def test_bevformer_variant_records_its_source_and_missing_samples(tmp_path):
    from nuscenes.nuscenes import NuScenes

    from llavida_plugins.perception_bevformer.noisy import NoiseConfig, make_noisy_detections

    root = tmp_path / "nusc"
    synthesize(root, scenes=2, version="v1.0-mini", seed=0)
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    results = make_noisy_detections(nusc, config=NoiseConfig(missing_samples=2), seed=0)
    missing = {s["token"] for s in nusc.sample} - set(results["results"])
    assert len(missing) == 2
    det = tmp_path / "results_nusc.json"
    det.write_text(json.dumps(results))
    runner = CliRunner()
    base = ["build-dataset", "--dataroot", str(root), "--version", "v1.0-mini", "--split", "all",
            "--perception", "bevformer", "--detections", str(det), "--set", "check_images=false"]
    out = runner.invoke(make_app(), [*base, "--output", str(tmp_path / "strict")])
    assert isinstance(out.exception, UserError) and any(t in str(out.exception) for t in missing)
    out = runner.invoke(make_app(), [*base, "--set", "perception_options.allow_missing=true",
                                     "--set", "perception_options.score_threshold=0.4", "--output", str(tmp_path / "ds")])
    assert out.exit_code == 0, out.output
    meta = json.loads((tmp_path / "ds" / "metadata.json").read_text())
    assert meta["options"]["perception"] == meta["perception"]["source"] == f"bevformer:{det.resolve()}"
    details = meta["perception"]["details"]
    assert details["score_threshold"] == 0.4 and details["allow_missing"] is True
    assert len(details["sha256"]) == 64


def test_detections_twice_is_refused(tmp_path):
    out = CliRunner().invoke(make_app(), ["build-dataset", "--dataroot", str(tmp_path), "--version", "v1.0-mini",
                                          "--output", str(tmp_path / "d"), "--perception", "bevformer:a.json",
                                          "--detections", str(tmp_path / "b.json")])
    assert isinstance(out.exception, UserError) and "not both" in str(out.exception)
