"""The one options schema (data/options.py): nested, validated with the config, and version-1 files (written
by the code before the nesting, tests/fixtures/v1/) still read: datasets, checkpoints, run configs, markers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from llavida_core.data.options import MATCHED, BuildOptions, flatten_v1, nest_v1
from llavida_core.errors import UserError
from llavida_core.prompts import PromptOptions

V1 = Path(__file__).parent / "fixtures" / "v1"


@pytest.fixture(scope="module")
def rebuilt(tmp_path_factory):
    """The inputs of the fixtures rebuilt by today's code: the test profile's synthetic data and options."""
    from llavida_core.config import resolve
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.synth import synthesize

    cfg = resolve(overrides={"backbone": "qwen25vl", "preset": "test"})
    syn = cfg.data.synthetic
    tmp = tmp_path_factory.mktemp("v1")
    synthesize(tmp / "nus", scenes=syn.scenes, version=cfg.data.version, seed=syn.seed, density=syn.density,
               image_size=tuple(syn.image_size), progress=False)
    build_dataset(tmp / "nus", cfg.data.version, tmp / "DS", options=cfg.data.options, progress=False)
    return tmp


def _v1_dataset(rebuilt: Path, tmp_path: Path) -> Path:
    old = tmp_path / "DS-v1"
    shutil.copytree(rebuilt / "DS", old)
    meta = json.loads((V1 / "metadata.json").read_text())
    meta["dataroot"] = str(rebuilt / "nus")
    (old / "metadata.json").write_text(json.dumps(meta))
    return old


def test_a_version_1_dataset_loads_with_the_options_of_todays_build(rebuilt, tmp_path):
    from llavida_core.data.dataset import load_dataset

    new, old = load_dataset(rebuilt / "DS"), load_dataset(_v1_dataset(rebuilt, tmp_path))
    assert new.metadata["schema_version"] == 2 and json.loads((V1 / "metadata.json").read_text())[
        "schema_version"] == 1
    assert old.options == new.options  # every option, the thresholds and on_rejected included
    assert old.options.prompt == PromptOptions(layout="schema_first", views="front") and old.options.direct_ratio == 1
    assert old.metadata["splits"] == new.metadata["splits"] and old.perception_source == new.perception_source == "gt"
    assert old.metadata["annotator"] == new.metadata["annotator"]
    assert old.records("val") == new.records("val")  # the records themselves never changed format


def test_a_version_1_checkpoint_record_is_checked_against_todays_options(rebuilt, tmp_path):
    from llavida_core.data.dataset import load_dataset
    from llavida_core.modelio.saved import check_options

    shutil.copy(V1 / "llavida_training.json", tmp_path / "llavida_training.json")
    options = load_dataset(rebuilt / "DS").options
    check_options(tmp_path, options)
    for key, value in (("views", "all"), ("layout", "paper"), ("variant", "paper_verbatim")):
        with pytest.raises(UserError, match=rf"llavida_training.json: model trained with prompt\.{key}="):
            check_options(tmp_path, options.model_copy(update={"prompt": options.prompt.model_copy(
                update={key: value})}))


def test_a_version_1_run_config_and_its_stage_markers_stay_valid():
    from llavida_core.config import read_run_config, resolve
    from llavida_core.training.pipeline import config_digest, first_difference, semantic

    old = read_run_config(V1 / "config.yaml")
    now = resolve(overrides={"backbone": "qwen25vl", "preset": "test"})
    assert first_difference(semantic(old.to_dict()), semantic(now.to_dict())) is None  # the rerun is accepted
    for stage in ("build", "sft"):  # the markers version 1 wrote are accepted (Pipeline tries both digests)
        assert config_digest(now, stage, version=1) == json.loads((V1 / f"{stage}.COMPLETE").read_text())["config"]
    assert config_digest(now, "build") != config_digest(now, "build", version=1)


def test_the_matched_set_is_the_prompt_schema():
    assert MATCHED == tuple(PromptOptions.model_fields)
    assert set(BuildOptions.model_fields) & set(MATCHED) == set()  # nothing re-declared beside the prompt


def test_version_1_spelling_round_trips():
    flat = {"layout": "system", "prompt_variant": "paper_verbatim", "ablations": {"ego": False}, "l0": 10.0}
    nested = nest_v1(flat)
    assert nested == {"l0": 10.0, "prompt": {"layout": "system", "variant": "paper_verbatim",
                                             "ablations": {"ego": False}}}
    assert flatten_v1(nested) == flat
    assert BuildOptions.model_validate(flat) == BuildOptions.model_validate(nested)
    with pytest.raises(ValueError, match="views is given flat and under prompt"):
        BuildOptions.model_validate({"views": "front", "prompt": {"views": "all"}})


def test_train_set_overrides_the_profile_before_anything_is_written(tmp_path, capsys):
    from llavida_core.cli import main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(out), "--stages", "build",
              "--set", "data.options.prompt.veiws=front"])
    assert exit_.value.code == 2 and "unknown config key 'data.options.prompt.veiws'" in capsys.readouterr().err
    assert not out.exists()  # refused with the config: no config.yaml to refuse the fix later
    main_ok = ["train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(out), "--stages", "build",
               "--set", "data.options.max_objects=1", "--set", "data.options.prompt.object_history=true"]
    with pytest.raises(SystemExit) as exit_:
        main(main_ok)
    assert exit_.value.code == 0
    from llavida_core.config import read_run_config
    from llavida_core.data.dataset import load_dataset

    saved = read_run_config(out / "config.yaml").data.options
    assert saved.max_objects == 1 and saved.prompt.object_history and saved.prompt.layout == "schema_first"
    assert load_dataset(out / "dataset").options == saved
