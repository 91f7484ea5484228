"""registry.yaml (the manifest) agrees with the entry points and with what plugins register."""

import tomllib
from importlib import metadata
from pathlib import Path

import yaml

from llavida_core.plugins import ENTRY_POINT_GROUP, load_registry

ROOT = Path(__file__).resolve().parents[1]


def _manifest():
    return yaml.safe_load((ROOT / "registry.yaml").read_text())["plugins"]


def test_manifest_matches_pyproject_entry_points():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    declared = pyproject["project"]["entry-points"][ENTRY_POINT_GROUP]
    assert {name: spec["module"] for name, spec in _manifest().items()} == declared


def test_manifest_matches_discovered_entry_points():
    discovered = {ep.name: ep.value for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    assert {name: spec["module"] for name, spec in _manifest().items()} == discovered


def test_manifest_lists_exactly_what_plugins_register():
    reg = load_registry()
    registered = {(r.plugin, r.kind, r.name) for r in reg.all()}
    listed = {(plugin, item["kind"], item["name"]) for plugin, spec in _manifest().items()
              for item in spec["provides"]}
    assert registered == listed


def test_backbone_defaults_match_the_plugins():
    """Every listed default is the one the code uses: the manifest describes, it does not configure."""
    from llavida_core.config import SFTConfig

    reg = load_registry()
    sft = SFTConfig()
    for spec in _manifest().values():
        for item in spec["provides"]:
            if item["kind"] != "backbone":
                continue
            backbone = reg.backbone(item["name"])
            options = backbone.parse_options({})
            d = item["defaults"]
            assert backbone.checkpoint == d["checkpoint"]
            assert (options.dtype, options.tiler) == (d["dtype"], d["tiler"]) and d["tiler"] in reg.names("tiler")
            assert (sft.lr_llm, sft.lr_vision, sft.lr_llm if sft.lr_projector is None else sft.lr_projector) == \
                (d["lr_llm"], d["lr_vision"], d["lr_projector"])


def test_the_three_paper_backbones_are_registered():
    assert {"llava_next", "qwen25vl", "internvl"} <= set(load_registry().names("backbone"))
