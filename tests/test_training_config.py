"""Run configs: defaults are the paper's, profiles, YAML round trip, strict keys."""

import json
from pathlib import Path

import pytest
import yaml

from llavida_core.config import PROFILES, RunConfig, dump_yaml, parse_sets, read_run_config, resolve
from llavida_core.errors import UserError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_defaults_are_the_papers_values():
    c = RunConfig()
    assert (c.sft.lr_llm, c.sft.lr_vision, c.sft.epochs, c.sft.per_device_batch, c.sft.global_batch) == \
        (5e-7, 5e-8, 3, 1, 4)
    assert c.sft.lambda_weight == 1.2 and c.sft.select == "val_l2"
    assert (c.tpo.k, c.tpo.temperature, c.tpo.beta, c.tpo.lr_llm, c.tpo.epochs, c.tpo.freeze_vision) == \
        (16, 1.5, 0.1, 5e-7, 1, True)
    assert c.tpo.reward == "l2" and c.tpo.unparsed == "worst" and c.tpo.max_answer_words is None


def test_yaml_round_trip(tmp_path):
    c = resolve(overrides={"backbone": "qwen25vl", "preset": "tiny", "seed": 3})
    assert c.profile == "demo" and c.seed == 3 and c.sft.max_steps == PROFILES["demo"]["sft"]["max_steps"]
    path = tmp_path / "config.yaml"
    path.write_text(dump_yaml(c))
    assert read_run_config(path) == c
    assert dump_yaml(read_run_config(path)) == dump_yaml(c)


def test_layers_merge_in_order(tmp_path):
    f = tmp_path / "run.yaml"
    f.write_text(yaml.safe_dump({"sft": {"lr_llm": 1e-4}, "data": {"options": {"max_objects": 5}}, "seed": 7}))
    c = resolve(file=f, overrides={"backbone": "qwen25vl", "preset": "tiny", "seed": 9})
    assert c.sft.lr_llm == 1e-4  # file over profile
    assert c.sft.max_steps == PROFILES["demo"]["sft"]["max_steps"]  # profile kept where the file is silent
    assert c.data.options.max_objects == 5 and c.data.options.prompt.layout == "schema_first"
    assert c.seed == 9  # flags over the file


def test_flat_version_1_options_in_a_file_override_the_profiles_nested_ones(tmp_path):
    f = tmp_path / "run.yaml"
    f.write_text(yaml.safe_dump({"data": {"options": {"views": "all", "prompt_variant": "paper_verbatim"},
                                          "synthetic": {"render": "all"}}}))
    c = resolve(file=f, overrides={"backbone": "qwen25vl", "preset": "tiny"})
    assert c.data.options.prompt.views == "all" and c.data.options.prompt.variant == "paper_verbatim"
    assert c.data.options.prompt.layout == "schema_first"  # the profile's, where the file is silent
    f.write_text(yaml.safe_dump({"data": {"options": {"views": "all", "prompt": {"views": "front"}}}}))
    with pytest.raises(UserError, match="views is given flat and under prompt"):
        resolve(file=f, overrides={"preset": "tiny"})


def test_a_typo_in_the_data_options_is_refused_with_the_config(tmp_path):
    # before: data.options was an untyped dict checked when the build stage started, after config.yaml
    with pytest.raises(UserError, match=r"data\.options\.prompt\.veiws"):
        resolve(overrides={"preset": "test", "data": {"options": {"prompt": {"veiws": "front"}}}})
    with pytest.raises(UserError, match=r"data\.options\.l0"):
        resolve(overrides={"preset": "test", "data": {"options": {"l0": float("inf")}}})


def test_set_parses_dotted_keys_and_yaml_values():
    assert parse_sets(["data.options.prompt.views=front", "data.options.max_objects=null", "sft.lr_llm=1e-4",
                       "eval.baselines=[constant-velocity]", "data.version=v1.0-mini"]) == {
        "data": {"options": {"prompt": {"views": "front"}, "max_objects": None}, "version": "v1.0-mini"},
        "sft": {"lr_llm": 1e-4}, "eval": {"baselines": ["constant-velocity"]}}
    for bad in ("views", "=front", "a..b=1"):
        with pytest.raises(UserError, match="KEY=VALUE"):
            parse_sets([bad])
    with pytest.raises(UserError, match="already given"):
        parse_sets(["a=1", "a.b=2"])


def test_model_path_uses_the_paper_profile():
    c = resolve(overrides={"backbone": "qwen25vl", "model": "/some/where"})
    assert c.profile == "paper" and c.sft.lr_llm == 5e-7 and c.preset is None


@pytest.mark.parametrize("content, needle", [
    ({"sft": {"learning_rate": 1}}, "sft.learning_rate"),
    ({"bogus": 1}, "bogus"),
    ({"tpo": {"k": 1}}, "tpo.k"),
    ({"tpo": {"freeze_vision": False}}, "lr_vision"),
])
def test_bad_keys_are_one_line_user_errors(tmp_path, content, needle):
    f = tmp_path / "run.yaml"
    f.write_text(yaml.safe_dump(content))
    with pytest.raises(UserError) as err:
        resolve(file=f)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(UserError, match="not found"):
        resolve(file=tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1,\n")
    with pytest.raises(UserError, match="YAML"):
        resolve(file=tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(UserError, match="mapping"):
        resolve(file=tmp_path / "list.yaml")


def test_a_profile_entry_for_one_backbone_applies_to_that_backbone_only(tmp_path):
    llava = resolve(overrides={"backbone": "llava_next", "preset": "tiny"})
    qwen = resolve(overrides={"backbone": "qwen25vl", "preset": "tiny"})
    assert (llava.sft.lr_llm, llava.sft.lr_vision, llava.sft.lr_projector) == (4e-3, 4e-3, 4e-3)
    assert qwen.sft.lr_llm == 2e-3 and llava.sft.max_steps == qwen.sft.max_steps  # the rest is shared
    assert "backbones" not in llava.to_dict()  # a run's config holds the values, not the table
    # a user's file and --set still win over it, and a file may have its own entries
    f = tmp_path / "mine.yaml"
    f.write_text("sft: {lr_llm: 0.001}\nbackbones: {qwen25vl: {sft: {max_steps: 7}}}\n")
    assert resolve(file=f, overrides={"backbone": "llava_next", "preset": "tiny"}).sft.lr_llm == 1e-3
    assert resolve(file=f, overrides={"backbone": "qwen25vl", "preset": "tiny"}).sft.max_steps == 7
    assert resolve(overrides={"backbone": "llava_next", "preset": "tiny", "sft": {"lr_llm": 1e-4}}).sft.lr_llm == 1e-4
    f.write_text("backbones: [llava_next]\n")
    with pytest.raises(UserError, match="mine.yaml: backbones: expected a mapping"):
        resolve(file=f, overrides={"backbone": "llava_next", "preset": "tiny"})


def test_shipped_demo_profile_file_matches_the_built_in_profile():
    from llavida_core.config import export_profile

    assert (CONFIGS / "demo.yaml").read_text() == export_profile("demo")
    shipped = yaml.safe_load((CONFIGS / "demo.yaml").read_text())
    for backbone in ("qwen25vl", "llava_next"):
        assert resolve(overrides={"backbone": backbone, "preset": "tiny"}) == \
            resolve(file=CONFIGS / "demo.yaml", overrides={"backbone": backbone, "preset": "tiny"})
    assert shipped["profile"] == "demo"


@pytest.mark.parametrize("name, kind", [("ddp.yaml", "MULTI_GPU"), ("fsdp.yaml", "FSDP"),
                                        ("deepspeed_zero3.yaml", "DEEPSPEED")])
def test_accelerate_example_configs_parse(name, kind):
    """accelerate's own loader rejects unknown keys, so this checks the files against accelerate 1.16."""
    from accelerate.commands.config.config_args import ClusterConfig

    path = CONFIGS / "accelerate" / name
    assert "NOT exercised on GPUs" in path.read_text()
    cfg = ClusterConfig.from_yaml_file(str(path))
    assert str(cfg.distributed_type).endswith(kind) and cfg.num_processes == 4
    if kind == "FSDP":
        assert cfg.fsdp_config["fsdp_state_dict_type"] == "FULL_STATE_DICT"
    if kind == "DEEPSPEED":
        assert cfg.deepspeed_config["zero_stage"] == 3


def test_deepspeed_check_builds_the_json_deepspeed_validates(tmp_path, monkeypatch, capsys):
    """bench/deepspeed_config_check.py: the JSON accelerate builds from the shipped ZeRO-3 file, every `auto`
    filled as the Trainer would (DeepSpeed's own loader then validates it where the extra is installed,
    docs/recipe.md); a typo in deepspeed_config (which accelerate passes through unchecked) is one line, exit 2."""
    import importlib.util
    import sys

    sys.path.insert(0, str(CONFIGS.parent / "bench"))
    try:
        import deepspeed_config_check as check
    finally:
        sys.path.pop(0)
    ds = check.deepspeed_dict(CONFIGS / "accelerate" / "deepspeed_zero3.yaml", per_device_batch=1, global_batch=8,
                              max_grad_norm=0.5)
    assert ds["zero_optimization"]["stage"] == 3 and ds["bf16"] == {"enabled": True}
    assert ds["gradient_accumulation_steps"] == 2 and ds["gradient_clipping"] == 0.5  # 8 = 1 x 4 GPUs x 2
    assert "auto" not in json.dumps(ds) and "train_batch_size" not in ds
    bad = tmp_path / "ds.yaml"
    bad.write_text((CONFIGS / "accelerate" / "deepspeed_zero3.yaml").read_text().replace("zero_stage:", "zero_stagee:"))
    with pytest.raises(SystemExit) as exc:
        check.deepspeed_dict(bad, per_device_batch=1, global_batch=4, max_grad_norm=1.0)
    assert exc.value.code == 2 and "'zero_stagee'" in capsys.readouterr().err
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "deepspeed" else real_find_spec(n, *a))
    with pytest.raises(SystemExit) as exc:
        check.main([])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "deepspeed is not installed" in err and err.count("\n") == 1
