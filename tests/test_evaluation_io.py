"""Prediction and GT files: the restricted unpickler, the community fixture, formats, the Agent-Driver round trip."""

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from llavida_core.answer import format_answer
from llavida_core.errors import UserError
from llavida_core.evaluation import (
    GroundTruth,
    evaluate,
    export_agentdriver,
    load_gt,
    load_predictions,
    safe_load,
    save_gt_npz,
)

FIXTURE = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "agentdriver" / "pred_trajs_dict.pkl"


def make_gt(n=5, seed=0, actions=False) -> GroundTruth:
    rng = np.random.default_rng(seed)
    traj = np.cumsum(rng.normal([0, 2], 0.5, (n, 6, 2)), axis=1).astype(np.float32)
    mask = np.ones((n, 6, 2), np.float32)
    mask[0, 5] = 0
    occ = {p: np.packbits(rng.random((n, 6, 200, 200)) < 0.05, axis=-1) for p in ("stp3", "uniad")}
    gt = GroundTruth([f"{i:032x}" for i in range(n)], traj, mask, occ, {p: "test" for p in occ})
    if actions:
        gt.meta_actions = np.array([[["STRAIGHT", "MAINTAIN"]] * 3] * n)
    return gt


@pytest.mark.skipif(not FIXTURE.is_file() and not os.environ.get("CI"),
                    reason="the shared Agent-Driver fixture is not beside this checkout (CI always has it)")
def test_real_agentdriver_pickle_loads_through_the_restricted_loader():
    preds = load_predictions(FIXTURE)
    assert len(preds) == 6019
    with open(FIXTURE, "rb") as f:
        plain = pickle.load(f)  # trusted here: it is the shared fixture, compared against
    assert preds.keys() == plain.keys()
    for token in list(plain)[:200]:
        assert preds[token].dtype == plain[token].dtype and preds[token].shape == (6, 2)
        np.testing.assert_array_equal(preds[token], plain[token])


class Evil:
    def __reduce__(self):
        import os

        return (os.system, ("touch /tmp/llavida-evil-marker",))


@pytest.mark.parametrize("payload, named", [
    ({"tok": Evil()}, "posix.system"),
    ({"tok": np.array([1, "a"], dtype=object)}, "dtype('O')"),
    ({"tok": {1, 2}}, None),
])
def test_restricted_loader_refuses_anything_but_arrays_dicts_lists_scalars(tmp_path, payload, named):
    path = tmp_path / "p.pkl"
    path.write_bytes(pickle.dumps(payload))
    if isinstance(payload["tok"], set):  # sets are opcodes, not globals: harmless data, admitted
        assert safe_load(path) == {"tok": {1, 2}}
        return
    marker = Path("/tmp/llavida-evil-marker")
    marker.unlink(missing_ok=True)
    with pytest.raises(UserError) as err:
        load_predictions(path)
    assert named in str(err.value) and str(path) in str(err.value)
    assert not marker.exists()


def test_restricted_loader_admits_numpy_scalars_and_nested_lists(tmp_path):
    path = tmp_path / "s.pkl"
    path.write_bytes(pickle.dumps({"a": [np.float32(1.5), np.int64(3)], "b": (np.zeros(2, bool),)}))
    obj = safe_load(path)
    assert obj["a"] == [1.5, 3] and isinstance(obj["a"][0], np.float32)
    assert obj["b"][0].dtype == bool


def test_prediction_formats_give_the_same_scores(tmp_path):
    gt = make_gt()
    trajs = {t: (gt.traj[i] + 0.25).astype(np.float64) for i, t in enumerate(gt.tokens)}
    as_lists = {t: v.tolist() for t, v in trajs.items()}
    (tmp_path / "p.json").write_text(json.dumps(as_lists))
    (tmp_path / "p.jsonl").write_text("".join(json.dumps({"token": t, "trajectory": v}) + "\n"
                                              for t, v in as_lists.items()))
    (tmp_path / "p.pkl").write_bytes(pickle.dumps({t: v.reshape(1, 6, 2) for t, v in trajs.items()}))
    (tmp_path / "flat.pkl").write_bytes(pickle.dumps({t: v.reshape(12) for t, v in trajs.items()}))
    outs = [evaluate(load_predictions(tmp_path / n), gt) for n in ("p.json", "p.jsonl", "p.pkl", "flat.pkl")]
    assert all(o == outs[0] for o in outs)
    assert "meta_action" not in outs[0]


def test_raw_answers_are_parsed_with_meta_actions_and_unparsed_counted(tmp_path):
    gt = make_gt(actions=True)
    rows = []
    for i, t in enumerate(gt.tokens):
        acts = [("STRAIGHT", "MAINTAIN")] * 3 if i % 2 == 0 else [("TURN_LEFT", "MAINTAIN")] * 3
        text = format_answer(np.round(gt.traj[i], 2), acts, reasoning="fine")
        rows.append({"token": t, "text": text if i != 4 else "### 3-second trajectory: [(1.0, 2.0)]"})
    path = tmp_path / "answers.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    with pytest.raises(UserError, match=gt.tokens[4]):
        evaluate(load_predictions(path), gt)
    out = evaluate(load_predictions(path), gt, allow_missing=True)
    assert out["coverage"] == {"complete": False, "missing": 0, "unparsed": 1, "extra_tokens": 0,
                               "unparsed_tokens": [gt.tokens[4]]}
    assert out["stp3"]["num_samples"] == 4
    meta = out["meta_action"]
    assert meta["num_samples"] == 4
    assert meta["lateral"]["per_interval"] == {"1s": 50.0, "2s": 50.0, "3s": 50.0}
    assert meta["longitudinal"]["cumulative"]["3s"] == 100.0
    assert out["uniad"]["l2"]["avg"] < 0.01  # two-decimal rounding only


def test_missing_prediction_is_an_error_naming_the_token():
    gt = make_gt()
    preds = {t: gt.traj[i] for i, t in enumerate(gt.tokens) if i != 2}
    with pytest.raises(UserError, match=f"no prediction for GT token {gt.tokens[2]}"):
        evaluate(preds, gt)
    out = evaluate(preds, gt, allow_missing=True)
    assert out["coverage"]["complete"] is False and out["coverage"]["missing"] == 1
    assert out["stp3"]["num_samples"] == 4


@pytest.mark.parametrize("bad", [np.zeros((7, 2)), np.zeros((1, 7, 2)), np.zeros(10), [[0, 1]] * 5,
                                 np.full((6, 2), np.nan), "x"])
def test_bad_prediction_shapes_name_the_token(bad):
    gt = make_gt()
    preds = {t: gt.traj[i] for i, t in enumerate(gt.tokens)}
    preds[gt.tokens[1]] = bad
    if isinstance(bad, str):  # a string is a raw answer: unparsed, with a reason
        with pytest.raises(UserError, match=f"{gt.tokens[1]}.*does not parse"):
            from llavida_core.answer import parse_answer

            preds[gt.tokens[1]] = parse_answer(bad)
            evaluate(preds, gt)
        return
    with pytest.raises(UserError, match=gt.tokens[1]):
        evaluate(preds, gt)


def test_duplicate_jsonl_token_and_bad_rows_are_errors(tmp_path):
    path = tmp_path / "d.jsonl"
    path.write_text('{"token": "a", "trajectory": [[0, 0]]}\n{"token": "a", "trajectory": [[0, 0]]}\n')
    with pytest.raises(UserError, match="appears twice"):
        load_predictions(path)
    path.write_text('{"token": "a"}\n')
    with pytest.raises(UserError, match="neither 'trajectory' nor 'text'"):
        load_predictions(path)
    with pytest.raises(UserError, match="not found"):
        load_predictions(tmp_path / "nope.json")


def test_agentdriver_export_import_round_trip(tmp_path):
    gt = make_gt(n=4, seed=2)
    files = export_agentdriver(gt, tmp_path / "ad")
    assert sorted(p.name for p in files) == ["gt_traj.pkl", "gt_traj_mask.pkl", "stp3_gt_seg.pkl",
                                             "uniad_gt_seg.pkl"]
    with open(tmp_path / "ad" / "stp3_gt_seg.pkl", "rb") as f:
        plain = pickle.load(f)  # the community's own code reads it with plain pickle
    assert list(plain) == gt.tokens and plain[gt.tokens[0]].shape == (1, 6, 200, 200)
    np.testing.assert_array_equal(plain[gt.tokens[3]][0] != 0, gt.dense_maps("stp3", 3))
    with open(tmp_path / "ad" / "gt_traj.pkl", "rb") as f:
        assert pickle.load(f)[gt.tokens[1]].shape == (1, 6, 2)
    back = load_gt(tmp_path / "ad", "agentdriver")
    assert back.tokens == gt.tokens
    np.testing.assert_array_equal(back.traj, gt.traj)
    np.testing.assert_array_equal(back.traj_mask, gt.traj_mask)
    for p in ("stp3", "uniad"):
        np.testing.assert_array_equal(back.occ[p], gt.occ[p])
        assert back.occ_source[p] == f"agentdriver:{p}_gt_seg.pkl"
    preds = {t: gt.traj[i] * 1.1 for i, t in enumerate(gt.tokens)}
    a, b = evaluate(preds, gt), evaluate(preds, back)
    for p in ("stp3", "uniad"):
        a[p].pop("occupancy"), b[p].pop("occupancy")
    assert a == b


def test_agentdriver_seven_step_and_single_protocol(tmp_path):
    gt = make_gt(n=2)
    folder = tmp_path / "ad"
    folder.mkdir()
    seven = {t: np.concatenate([np.zeros((1, 1, 2)), gt.traj[i][None]], axis=1) for i, t in enumerate(gt.tokens)}
    (folder / "gt_traj.pkl").write_bytes(pickle.dumps(seven))
    (folder / "gt_traj_mask.pkl").write_bytes(pickle.dumps({t: np.ones((1, 7, 2)) for t in gt.tokens}))
    maps = {t: np.concatenate([np.ones((1, 1, 200, 200)), gt.dense_maps("uniad", i)[None]], axis=1)
            for i, t in enumerate(gt.tokens)}
    (folder / "uniad_gt_seg.pkl").write_bytes(pickle.dumps(maps))
    back = load_gt(folder, "agentdriver", protocols=("uniad",))  # no stp3 file needed
    np.testing.assert_array_equal(back.traj, gt.traj)
    np.testing.assert_array_equal(back.occ["uniad"], gt.occ["uniad"])
    with pytest.raises(UserError, match="stp3_gt_seg.pkl"):
        load_gt(folder, "agentdriver")


def test_npz_round_trip_and_errors(tmp_path):
    gt = make_gt(actions=True)
    save_gt_npz(tmp_path / "gt" / "val.npz", gt)
    back = load_gt(tmp_path, "llavida", "val")
    assert back.tokens == gt.tokens and back.occ_source["uniad"] == "llavida:gt/val.npz"
    np.testing.assert_array_equal(back.meta_actions, gt.meta_actions)
    with pytest.raises(UserError, match="GT file not found"):
        load_gt(tmp_path, "llavida", "train")
    with pytest.raises(UserError, match="unknown GT format"):
        load_gt(tmp_path, "nuscenes")
    np.savez(tmp_path / "gt" / "bad.npz", tokens=np.array(["a"]), traj=np.zeros((1, 6, 2)))
    with pytest.raises(UserError, match="missing array"):
        load_gt(tmp_path, "llavida", "bad")


@pytest.mark.skipif(not FIXTURE.is_file() and not os.environ.get("CI"),
                    reason="the shared Agent-Driver fixture is not beside this checkout (CI always has it)")
def test_cli_scores_the_real_pickle_against_agentdriver_gt(tmp_path, capsys):
    from llavida_core.cli import main

    with open(FIXTURE, "rb") as f:
        plain = pickle.load(f)
    tokens = list(plain)[:40]
    gt = make_gt(n=40, seed=5)
    gt.tokens = tokens
    gt.traj = np.stack([plain[t] for t in tokens]).astype(np.float32) + np.float32(0.5)  # 0.5 m off in x and y
    gt.traj_mask = np.ones_like(gt.traj)
    export_agentdriver(gt, tmp_path / "ad")
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--predictions", str(FIXTURE), "--gt-dir", str(tmp_path / "ad"), "--gt-format",
              "agentdriver", "--output", str(tmp_path / "out.json")])
    assert exc.value.code == 0, capsys.readouterr().err
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["coverage"]["extra_tokens"] == 6019 - 40 and out["coverage"]["complete"] is True
    assert out["stp3"]["occupancy"] == "agentdriver:stp3_gt_seg.pkl"
    assert out["uniad"]["per_step"]["l2"] == pytest.approx([np.sqrt(0.5)] * 6, rel=1e-6)
