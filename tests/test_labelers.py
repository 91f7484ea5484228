"""Meta-action labelers as a plugin kind (issue 25): the hook, the rule labeler behind it byte for byte, the
expert labels file, the synthetic expert labels, the model labeler (learning, saving, loading, refusing bad
files), the labeler recorded in the dataset and refused on mismatch, reasoning verified against the chosen
labeler's cumulative labels, and `ablate --labelers` on the test preset."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import toy_labeler
from data_fixtures import _MEMO, built_ds, run_cli, synth_root  # noqa: F401  (session fixtures)

from llavida_core.data.builder import build_dataset
from llavida_core.data.expert import EXPERT_FILE, EXPERT_LATERAL, EXPERT_LONGITUDINAL, read_expert
from llavida_core.data.meta_actions import MetaActionConfig, meta_actions
from llavida_core.data.options import BuildOptions
from llavida_core.errors import UserError
from llavida_core.labeler import EgoWindow, cumulative_from_intervals, fill_unobserved
from llavida_core.plugins import load_registry

FAST = ["--steps", "40", "--samples", "40", "--batch", "64"]


def _records(ds: Path) -> dict[str, dict]:
    return {r["sample_token"]: r for f in sorted((ds / "records").glob("*/*.jsonl"))
            for r in map(json.loads, f.read_text().splitlines())}


def _toy_registry():
    return load_registry(extra_plugins=[(toy_labeler, "toy_labeler")])


@pytest.fixture(scope="module")
def trained(built_ds, tmp_path_factory):  # noqa: F811
    """A model labeler trained end to end by the CLI on the tiny synthetic dataset (fast settings)."""
    out = tmp_path_factory.mktemp("labeler") / "model"
    assert run_cli(["labeler", "train", "--dataset", str(built_ds), "--output", str(out), *FAST]) == 0
    return out


# ---------------------------------------------------------------- the kind
def test_the_core_registers_rule_and_model_and_plugins_list_shows_their_options(capsys):
    reg = load_registry()
    assert reg.names("labeler") == ["model", "rule"]
    assert {reg.plugin_of("labeler", n) for n in ("rule", "model")} == {"core"}
    assert run_cli(["plugins", "list", "--json"]) == 0
    rows = {(r["kind"], r["name"]): r for r in json.loads(capsys.readouterr().out)}
    assert set(rows[("labeler", "rule")]["options"]["properties"]) == set(MetaActionConfig.model_fields)
    assert rows[("labeler", "model")]["options"]["required"] == ["path"]


def test_labeler_options_are_parsed_by_the_labelers_own_class():
    reg = load_registry()
    assert reg.labeler("rule", {"turn_min_deg": 15}).settings.turn_min_deg == 15
    with pytest.raises(UserError, match=r"labeler\.options\.turn_min_dg: unknown option \(labeler 'rule'\)"):
        reg.labeler("rule", {"turn_min_dg": 15})
    with pytest.raises(UserError, match=r"labeler\.options\.path: Field required \(labeler 'model'\)"):
        reg.labeler("model", {})
    with pytest.raises(UserError, match="unknown labeler 'nope'"):
        reg.labeler("nope")


def test_the_rule_labelers_options_are_the_thresholds_one_spelling():
    given = BuildOptions(labeler={"name": "rule", "options": {"turn_min_deg": 15}})
    assert given.thresholds.turn_min_deg == 15 and given.labeler.options == {}  # stored as thresholds
    assert given == BuildOptions(thresholds={"turn_min_deg": 15})
    with pytest.raises(ValueError, match="given twice"):
        BuildOptions(thresholds={"turn_min_deg": 15}, labeler={"name": "rule", "options": {"turn_min_deg": 12}})
    with pytest.raises(ValueError, match="labeler 'toy' does not read them"):
        BuildOptions(thresholds={"turn_min_deg": 15}, labeler={"name": "toy"})


def test_cumulative_labels_composed_from_intervals_and_unobserved_intervals_filled():
    per = [["VEER_LEFT", "ACCELERATE"], ["TURN_RIGHT", "MAINTAIN"], ["VEER_RIGHT", "BRAKE_TO_STOP"]]
    assert cumulative_from_intervals(per) == [["VEER_LEFT", "ACCELERATE"], ["TURN_RIGHT", "ACCELERATE"],
                                              ["TURN_RIGHT", "BRAKE_TO_STOP"]]
    window = EgoWindow(np.zeros(7), np.zeros(7), np.zeros((7, 2)), np.zeros(7), n_valid=3)  # poses 0, 1, 2
    assert window.mask() == [1, 0, 0]
    assert fill_unobserved(per, window) == [per[0], per[0], per[0]]  # intervals 1, 2 have no pose after start


# ---------------------------------------------------------------- rule behind the interface, byte for byte
def test_default_records_are_the_rule_labelers_called_the_old_way(synth_root, built_ds):  # noqa: F811
    """The builder's pre-plugin lines, verbatim, against the records the labeler kind wrote."""
    from llavida_core.data.nuscenes_reader import NuScenesReader
    from llavida_core.geometry import yaw_from_quat

    records = _records(built_ds)
    reader = NuScenesReader(synth_root, "v1.0-mini")
    checked = 0
    for split, scenes in reader.scene_splits().items():
        for scene in scenes:
            sd = reader.scene_data(scene, split)
            kfs = sd.keyframes
            n_kf = len(kfs)
            t_kf = np.array([k.timestamp for k in kfs], dtype=np.float64) * 1e-6
            yaw_kf = yaw_from_quat(np.array([k.ego_pose["rotation"] for k in kfs], dtype=np.float64))
            pos_kf = np.array([k.ego_pose["translation"][:2] for k in kfs], dtype=np.float64)
            speed_kf = np.array([sd.poses.speed(t) for t in t_kf])
            for i, kf in enumerate(kfs):
                if kf.token not in records:
                    continue
                n_valid = min(7, n_kf - i)
                pad = np.arange(i, i + 7).clip(max=n_kf - 1)
                want = meta_actions(yaw_kf[pad], speed_kf[pad], pos_kf[pad], n_valid, MetaActionConfig())
                rec = records[kf.token]
                assert (rec["meta_actions"], rec["meta_actions_cumulative"], rec["meta_actions_mask"]) == want
                checked += 1
    assert checked == len(records) > 100


def test_explicit_default_rule_options_build_the_same_bytes_and_fingerprint(synth_root, built_ds, tmp_path):  # noqa: F811
    ds = tmp_path / "DS"
    explicit = BuildOptions(labeler={"name": "rule", "options": MetaActionConfig().model_dump()})
    build_dataset(synth_root, "v1.0-mini", ds, options=explicit, progress=False)
    for rel in sorted(p.relative_to(built_ds) for p in (built_ds / "records").rglob("*.jsonl")):
        assert (ds / rel).read_bytes() == (built_ds / rel).read_bytes(), rel
    for split in ("train", "val"):
        assert (ds / "gt" / f"{split}.npz").read_bytes() == (built_ds / "gt" / f"{split}.npz").read_bytes()
    state = json.loads((ds / ".cache" / "build.json").read_text())
    assert state["fingerprint"] == json.loads((built_ds / ".cache" / "build.json").read_text())["fingerprint"]
    # the fingerprint builds made before labelers were plugins wrote: a rebuild into them needs no --overwrite
    old = {"schema": 2, "dataroot": str(Path(synth_root).resolve()), "version": "v1.0-mini", "split": "all",
           "options": {k: v for k, v in BuildOptions().model_dump(mode="json").items() if k != "labeler"},
           "perception": None}
    assert state["fingerprint"] == hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()
    meta = json.loads((ds / "metadata.json").read_text())
    assert meta["labeler"] == {"name": "rule", "options": MetaActionConfig().model_dump(), "plugin": "core"}


# ---------------------------------------------------------------- a third-party labeler drives a build
def test_a_third_party_labeler_drives_a_build_and_is_recorded(synth_root, tmp_path):  # noqa: F811
    ds = tmp_path / "DS"
    options = BuildOptions(labeler={"name": "toy", "options": {"lateral": "TURN_LEFT"}})
    summary = build_dataset(synth_root, "v1.0-mini", ds, split="val", options=options, registry=_toy_registry(),
                            progress=False)
    records = _records(ds)
    assert records and all(r["meta_actions"] == [["TURN_LEFT", "ACCELERATE"]] * 3 for r in records.values())
    assert all(r["meta_actions_cumulative"] == [["STRAIGHT", "ACCELERATE"]] * 3 for r in records.values())
    assert all("TL" in r["conversations"][-1]["content"][0]["text"] or "TURN_LEFT" in
               r["conversations"][-1]["content"][0]["text"] for r in records.values())  # the gold answer too
    meta = json.loads((ds / "metadata.json").read_text())
    assert meta["labeler"]["name"] == "toy" and meta["labeler"]["plugin"] == "toy_labeler"
    assert meta["labeler"]["options"]["lateral"] == "TURN_LEFT"
    assert meta["options"]["labeler"] == {"name": "toy", "options": {"lateral": "TURN_LEFT"}}
    assert summary["reasoning_acceptance"]["labeler"] == "toy"


def test_a_labeler_answering_outside_the_label_sets_stops_the_build_in_one_line(synth_root, tmp_path):  # noqa: F811
    options = BuildOptions(labeler={"name": "toy", "options": {"broken": True}})
    with pytest.raises(UserError) as err:
        build_dataset(synth_root, "v1.0-mini", tmp_path / "DS", split="val", options=options,
                      registry=_toy_registry(), progress=False)
    assert "labeler 'toy': scene scene-" in str(err.value) and "WOBBLE" in str(err.value)
    assert "\n" not in str(err.value)


def test_a_build_by_another_labeler_is_refused_naming_both(synth_root, tmp_path):  # noqa: F811
    ds = tmp_path / "DS"
    registry = _toy_registry()
    build_dataset(synth_root, "v1.0-mini", ds, split="val", registry=registry, progress=False)
    with pytest.raises(UserError) as err:
        build_dataset(synth_root, "v1.0-mini", ds, split="val", options=BuildOptions(labeler={"name": "toy"}),
                      registry=registry, progress=False)
    assert "meta-actions of labeler 'rule' (this build: labeler 'toy')" in str(err.value)
    assert "--overwrite" in str(err.value)


def test_a_run_directory_refuses_another_labeler_by_its_key(tmp_path):
    """The training stages' must-match check (RUN/config.yaml compared whole) names the labeler key."""
    from llavida_core.config import resolve
    from llavida_core.errors import UserError as Err
    from llavida_core.training.pipeline import Pipeline

    run = tmp_path / "run"
    base = resolve(overrides={"backbone": "qwen25vl", "preset": "test"}, profile="test")
    Pipeline(run, base, {}).write_config()
    other = resolve(overrides={"backbone": "qwen25vl", "preset": "test",
                               "data": {"options": {"labeler": {"name": "toy"}}}}, profile="test")
    with pytest.raises(Err, match=r"data\.options\.labeler\.name"):
        Pipeline(run, other, {}).write_config()


# ---------------------------------------------------------------- reasoning verification
def test_reasoning_is_verified_against_the_chosen_labelers_cumulative_labels(synth_root, tmp_path, monkeypatch):  # noqa: F811
    """A verifier that always answers STRAIGHT / ACCELERATE: the toy labeler's cumulative label (never a
    per-interval one), so every reasoning is accepted, and the summary names the labeler."""
    from llavida_core.data import reasoning

    calls = []

    def complete(self, messages):
        calls.append(1)
        return "The lane ahead is clear." if len(calls) % 2 else "(['STRAIGHT', 'ACCELERATE'], 4)"

    monkeypatch.setenv(reasoning.API_KEY_ENV, "test-key")
    monkeypatch.setattr(reasoning.ChatClient, "complete", complete)
    options = BuildOptions(labeler={"name": "toy"}, annotator="openai", on_rejected="keep",
                           openai={"add_images": False})
    summary = build_dataset(synth_root, "v1.0-mini", tmp_path / "DS", split="val", options=options,
                            registry=_toy_registry(), progress=False)
    acc = summary["reasoning_acceptance"]
    assert acc["labeler"] == "toy" and acc["val"]["annotated"] == 40 and acc["val"]["rate"] == 1.0
    # the rule labeler's cumulative labels of the same scenes are not that action everywhere: some rejected
    calls.clear()
    rule = build_dataset(synth_root, "v1.0-mini", tmp_path / "DS2", split="val", options=options.model_copy(
        update={"labeler": BuildOptions().labeler}), progress=False)["reasoning_acceptance"]
    assert rule["labeler"] == "rule" and rule["val"]["rate"] < 1.0
    meta = json.loads((tmp_path / "DS" / "metadata.json").read_text())
    assert meta["labeler"]["name"] == "toy" and meta["annotator"]["splits"]["val"]["accepted"] == 40


# ---------------------------------------------------------------- expert labels file
GOOD = '{"sample_token": "t1", "lateral": ["STRAIGHT", "VEER_LEFT", "TURN_LEFT"], ' \
       '"longitudinal": ["MAINTAIN", "DECELERATE", "BRAKE_TO_STOP"]}'


@pytest.mark.parametrize("line, needle", [
    ('{"sample_token": "t2", "lateral": ["STRAIGHT"', "not valid JSON"),
    ('["t2"]', "expected a JSON object"),
    (GOOD.replace('"longitudinal"', '"longitude"'), "missing key 'longitudinal'"),
    (GOOD.replace("}", ', "note": 1}').replace("t1", "t2"), "unknown key 'note'"),
    (GOOD.replace('"t1"', "7"), "sample_token is 7, not a sample token"),
    (GOOD.replace('"STRAIGHT", ', "").replace("t1", "t2"), "lateral is ['VEER_LEFT', 'TURN_LEFT'], not a list of 3"),
    (GOOD.replace("TURN_LEFT", "U_TURN").replace("t1", "t2"), "lateral label 'U_TURN' is not one of"),
    (GOOD.replace("BRAKE_TO_STOP", "REVERSE").replace("t1", "t2"), "longitudinal label 'REVERSE' is not one of"),
    (GOOD, "sample_token t1 is given twice (first at line 1)"),
    (GOOD.replace("t1", "t9"), "sample_token t9 is not a keyframe of the test set"),
])
def test_a_bad_expert_line_is_one_line_naming_file_and_line(tmp_path, line, needle):
    path = tmp_path / "expert.jsonl"
    path.write_text(GOOD + "\n\n" + line + "\n")
    with pytest.raises(UserError) as err:
        read_expert(path, known={"t1", "t2"}, known_what="the test set")
    assert str(err.value).startswith(f"{path}:3: ") and needle in str(err.value) and "\n" not in str(err.value)


def test_expert_file_reads_back_and_empty_or_binary_files_are_refused(tmp_path):
    path = tmp_path / "expert.jsonl"
    path.write_text(GOOD + "\n")
    labels = read_expert(path)
    assert labels["t1"].pairs()[2] == ["TURN_LEFT", "BRAKE_TO_STOP"]
    path.write_text("\n")
    with pytest.raises(UserError, match="no expert labels"):
        read_expert(path)
    path.write_bytes(b"\xff\xfe")
    with pytest.raises(UserError, match="not UTF-8"):
        read_expert(path)
    with pytest.raises(UserError, match="expert labels file not found"):
        read_expert(tmp_path / "none.jsonl")


# ---------------------------------------------------------------- synthetic expert labels
def test_the_synthetic_expert_labels_are_the_scripts_intent_for_every_keyframe(synth_root):  # noqa: F811
    from llavida_core.data.synth import expert

    root = Path(synth_root) / "v1.0-mini"
    labels = read_expert(root / EXPERT_FILE)
    samples = json.loads((root / "sample.json").read_text())
    assert set(labels) == {s["token"] for s in samples}  # every train and val keyframe
    scripts = json.loads((root / "llavida_scripts.json").read_text())["scenes"]
    by_scene = {}
    for s in samples:
        by_scene.setdefault(s["scene_token"], []).append(s)
    seen = set()
    for entry in scripts.values():
        kfs = sorted(by_scene[entry["token"]], key=lambda s: s["timestamp"])
        for p in entry["phases"]:
            k = math.ceil(p["t_start"] * 2) + 1  # an interval starting inside the phase
            if k * 0.5 + 1.0 > p["t_end"] or k >= len(kfs):
                continue
            lab = labels[kfs[k]["token"]]
            if p["axis"] == "lateral":
                assert lab.lateral[0] == expert.LATERAL_OF[p["manoeuvre"]], (p, k)
            elif p["manoeuvre"] != "brake_to_stop":
                assert lab.longitudinal[0] == expert.LONGITUDINAL_OF[p["manoeuvre"]], (p, k)
            seen.add(p["manoeuvre"])
            if p["manoeuvre"] == "brake_to_stop":  # the intervals ending at and holding the stop
                stop_k = round(p["t_end"] * 2)
                assert labels[kfs[stop_k - 2]["token"]].longitudinal[0] == "BRAKE_TO_STOP"
                assert labels[kfs[stop_k - 1]["token"]].longitudinal[0] == "BRAKE_TO_STOP"
                assert labels[kfs[stop_k]["token"]].longitudinal[0] == "MAINTAIN"  # standing still
    assert {"turn_left", "lane_change_right", "brake_to_stop"} <= seen


def test_the_expert_file_changes_no_other_synthetic_byte(tmp_path):
    from llavida_core.data.synth import synthesize

    for name, on in (("with", True), ("without", False)):
        synthesize(tmp_path / name, scenes=3, version="v1.0-mini", seed=1, images=False, expert_labels=on)
    files = {p.relative_to(tmp_path / "with") for p in (tmp_path / "with").rglob("*") if p.is_file()}
    other = {p.relative_to(tmp_path / "without") for p in (tmp_path / "without").rglob("*") if p.is_file()}
    assert files - other == {Path("v1.0-mini") / EXPERT_FILE}
    assert other <= files and len(other) > 20
    for rel in sorted(other):
        assert (tmp_path / "with" / rel).read_bytes() == (tmp_path / "without" / rel).read_bytes(), rel


# ---------------------------------------------------------------- the model labeler
LAT_YAW_DEG = {"STRAIGHT": 0.0, "VEER_LEFT": 12.0, "VEER_RIGHT": -12.0, "TURN_LEFT": 40.0, "TURN_RIGHT": -40.0}
LON_DV = {"MAINTAIN": 0.0, "ACCELERATE": 2.0, "DECELERATE": -2.0}


def _toy_windows(rng, n: int):
    """Windows whose intervals turn and change speed by class amounts: separable by construction."""
    from llavida_core.data.expert import ExpertLabels

    windows, labels = [], []
    for _ in range(n):
        lats = [str(rng.choice(list(LAT_YAW_DEG))) for _ in range(3)]
        lons = [str(rng.choice(list(LON_DV))) for _ in range(3)]
        yaw, v, pos = [float(rng.uniform(-3, 3))], [float(rng.uniform(7, 10))], [np.zeros(2)]
        for j in range(6):  # two half-second steps per interval
            yaw.append(yaw[-1] + math.radians(LAT_YAW_DEG[lats[j // 2]]) / 2)
            v.append(v[-1] + LON_DV[lons[j // 2]] / 2)
            mid = (yaw[-1] + yaw[-2]) / 2
            pos.append(pos[-1] + 0.25 * (v[-1] + v[-2]) * np.array([math.cos(mid), math.sin(mid)]))
        rate = np.gradient(np.array(yaw), 0.5)
        windows.append(EgoWindow(np.array(yaw), np.array(v), np.array(pos), rate, 7))
        labels.append(ExpertLabels(tuple(lats), tuple(lons)))
    return windows, labels


def test_the_model_labeler_learns_a_separable_toy_set_in_seconds():
    import time

    from llavida_core.data.labeler_net import predict
    from llavida_core.data.labeler_train import Split, TrainSettings, fit

    rng = np.random.default_rng(0)
    train, test = Split(*_toy_windows(rng, 300)), Split(*_toy_windows(rng, 200))
    t0 = time.perf_counter()
    x, missing, y_lat, y_lon, _ = train.intervals()
    net, _ = fit(x, missing, y_lat, y_lon, TrainSettings(steps=150, batch=64, seed=0))
    x, missing, y_lat, y_lon, _ = test.intervals()
    lat, lon = predict(net, x, missing)
    assert (lat == y_lat).mean() >= 0.95 and (lon == y_lon).mean() >= 0.95
    assert time.perf_counter() - t0 < 60


def test_labeler_train_end_to_end_writes_the_model_and_both_labelers_accuracy(trained, built_ds, capsys):  # noqa: F811
    config = json.loads((trained / "config.json").read_text())
    weights = (trained / "model.safetensors").read_bytes()
    assert config["weights_sha256"] == hashlib.sha256(weights).hexdigest()
    assert config["lateral_labels"] == list(EXPERT_LATERAL) and config["longitudinal_labels"] == list(EXPERT_LONGITUDINAL)
    acc = json.loads((trained / "accuracy.json").read_text())
    assert acc["trained"]["heldout_from"] == "val" and acc["trained"]["train_samples"] == 40
    held = acc["heldout"]
    assert held["intervals"] > 0
    for who in ("model", "rule"):
        for head in ("lateral", "longitudinal"):
            block = held[who][head]
            assert block["n"] == held["intervals"] and 0 <= block["accuracy"] <= 100
            assert sum(c["n"] for c in block["per_class"].values()) == block["n"]
    # the rule labeler's column is the rule's agreement: recomputed from the dataset's own val labels
    labels = read_expert(Path(_MEMO["root"]) / "v1.0-mini" / EXPERT_FILE)
    agree = n = 0
    for rec in _records(built_ds).values():
        if rec["split"] == "val":
            for k, m in enumerate(rec["meta_actions_mask"]):
                if m:
                    n += 1
                    agree += rec["meta_actions"][k][0] == labels[rec["sample_token"]].lateral[k]
    assert n == held["intervals"] and held["rule"]["lateral"]["accuracy"] == round(100 * agree / n, 2)


def test_a_build_with_the_model_labeler_records_it_and_uses_its_labels(synth_root, trained, tmp_path):  # noqa: F811
    from llavida_core.data.labelers import scene_kinematics
    from llavida_core.data.nuscenes_reader import NuScenesReader

    ds = tmp_path / "DS"
    options = BuildOptions(labeler={"name": "model", "options": {"path": str(trained)}})
    build_dataset(synth_root, "v1.0-mini", ds, split="val", options=options, progress=False)
    meta = json.loads((ds / "metadata.json").read_text())
    config = json.loads((trained / "config.json").read_text())
    assert meta["labeler"]["name"] == "model" and meta["labeler"]["weights_sha256"] == config["weights_sha256"]
    labeler = load_registry().labeler("model", {"path": str(trained)})
    reader = NuScenesReader(synth_root, "v1.0-mini")
    records = _records(ds)
    sd = reader.scene_data(reader.scene_splits()["val"][0], "val")
    kin = scene_kinematics(sd, "poses")
    got = labeler.label_many(kin.windows())
    assert len(records) == len(got) == 40
    for window, labels in zip(kin.windows(), got):
        rec = records[window.sample_token]
        assert rec["meta_actions"] == labels.per_interval and rec["meta_actions_mask"] == labels.mask
        assert rec["meta_actions_cumulative"] == cumulative_from_intervals(labels.per_interval)


@pytest.mark.parametrize("damage, needle", [
    (lambda d: shutil.rmtree(d), "labeler model folder not found"),
    (lambda d: (d / "config.json").write_text("{not json"), "config.json: not valid JSON"),
    (lambda d: (d / "config.json").write_text('{"format": "other"}'), "format is not 'llavida-meta-action-labeler'"),
    (lambda d: (d / "model.safetensors").unlink(), "labeler model weights not found"),
    (lambda d: (d / "model.safetensors").write_bytes(b"garbage"), "is not the weights_sha256 of"),
])
def test_missing_or_garbled_model_files_are_one_line(trained, tmp_path, damage, needle, capsys):
    copy = tmp_path / "model"
    shutil.copytree(trained, copy)
    damage(copy)
    with pytest.raises(UserError) as err:
        load_registry().labeler("model", {"path": str(copy)})
    assert needle in str(err.value) and "\n" not in str(err.value)
    code = run_cli(["build-dataset", "--dataroot", str(tmp_path), "--version", "v1.0-mini", "--output",
                    str(tmp_path / "DS"), "--set", "labeler.name=model", "--set", f"labeler.options.path={copy}"])
    assert code == 2 and needle in capsys.readouterr().err


def test_weights_of_other_shapes_are_refused_when_loading(trained, tmp_path):
    import torch
    from safetensors.torch import save_file

    copy = tmp_path / "model"
    shutil.copytree(trained, copy)
    save_file({"embed.weight": torch.zeros(3, 3)}, str(copy / "model.safetensors"))
    config = json.loads((copy / "config.json").read_text())
    config["weights_sha256"] = hashlib.sha256((copy / "model.safetensors").read_bytes()).hexdigest()
    (copy / "config.json").write_text(json.dumps(config))
    labeler = load_registry().labeler("model", {"path": str(copy)})  # the files are consistent ...
    window = EgoWindow(np.zeros(7), np.ones(7), np.zeros((7, 2)), np.zeros(7), 7)
    with pytest.raises(UserError, match="not this labeler's weights"):  # ... the tensors are not its
        labeler.label(window)


def test_labeler_train_refuses_a_bad_expert_file_in_one_line(built_ds, tmp_path, capsys):  # noqa: F811
    bad = tmp_path / "expert.jsonl"
    bad.write_text(GOOD.replace("t1", "not-a-sample") + "\n")
    code = run_cli(["labeler", "train", "--dataset", str(built_ds), "--expert", str(bad), "--output",
                    str(tmp_path / "out"), *FAST])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and f"{bad}:1: sample_token not-a-sample is not a keyframe" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("foreign", [{"model.safetensors": b"a user's weights"},
                                     {"config.json": b'{"model_type": "qwen2"}', "model.safetensors": b"w"},
                                     {"accuracy.json": b"{}"}])
def test_labeler_train_never_overwrites_files_it_did_not_write(built_ds, tmp_path, capsys, foreign):  # noqa: F811
    out = tmp_path / "user-model"
    out.mkdir()
    for name, data in foreign.items():
        (out / name).write_bytes(data)
    code = run_cli(["labeler", "train", "--dataset", str(built_ds), "--output", str(out), *FAST])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and "was not written by `llavida labeler train`" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == foreign


def test_labeler_train_reruns_into_its_own_folder(trained, built_ds, tmp_path, capsys):  # noqa: F811
    import shutil

    again = tmp_path / "again"
    shutil.copytree(trained, again)
    assert run_cli(["labeler", "train", "--dataset", str(built_ds), "--output", str(again), *FAST]) == 0
    assert (again / "model.safetensors").read_bytes() == (trained / "model.safetensors").read_bytes()  # seeded


# ---------------------------------------------------------------- ablate --labelers
@pytest.mark.slow
def test_ablate_labelers_trains_the_recipe_on_each_labelers_dataset(trained, tmp_path, capsys):
    out = tmp_path / "exp"
    code = run_cli(["ablate", "--backbone", "qwen25vl", "--preset", "test", "--labelers", "rule,model",
                    "--labeler-model", str(trained), "--stages", "build,sft,eval", "--output", str(out),
                    "--latency-samples", "0"])
    assert code == 0, capsys.readouterr().err
    result = json.loads((out / "ablation.json").read_text())
    rows = result["ablations"]
    assert list(rows) == ["rule", "model"] and result["settings"]["labelers"] == ["rule", "model"]
    assert (out / "runs" / "rule" / "dataset").is_symlink()  # the default labeler's row shares the dataset
    assert (out / "runs" / "model" / "synthetic").is_symlink()  # the model's: the same scenes, its own labels
    for name, row in rows.items():
        assert row["labeler"] == name
        lab = row["labels_vs_expert"]
        assert lab["intervals"] > 0 and 0 <= lab["lateral"] <= 100 and 0 <= lab["longitudinal"] <= 100
        if not row.get("same_data_as"):  # the test preset's model parses little: unparsed answers count as wrong
            answered = len((out / row["run"] / "eval" / "sft_answers.jsonl").read_text().splitlines())
            assert row["stage"] == "sft" and 0 < row["answers_vs_expert"]["intervals"] <= 3 * answered
    md = (out / "ablation.md").read_text()
    assert "## Meta-action labelers (paper Table 7" in md and "| model |" in md and "| rule |" in md


@pytest.mark.parametrize("argv, needle", [
    (["--labelers", "rule,model"], "--labelers model needs --labeler-model DIR"),
    (["--labelers", "rule,nope"], "unknown labeler 'nope'"),
    (["--labelers", "rule", "--ablations", "full"], "give either --ablations or --labelers"),
    (["--labeler-model", "x"], "--labeler-model goes with --labelers"),
    (["--labelers", "rule", "--labeler-model", "x"], "--labeler-model goes with --labelers ...,model"),
    (["--labelers", "rule,model", "--labeler-model", "/nonexistent"], "labeler model folder not found"),
])
def test_ablate_labeler_flags_are_checked_before_anything_runs(argv, needle, tmp_path, capsys):
    code = run_cli(["ablate", "--backbone", "qwen25vl", "--preset", "test", "--output", str(tmp_path / "exp"),
                    *argv])
    assert code == 2 and needle in capsys.readouterr().err
    assert not (tmp_path / "exp").exists()
