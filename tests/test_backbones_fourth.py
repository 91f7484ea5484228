"""A fourth backbone from a test package (written by following docs/writing-a-backbone-plugin.md)
registers through the plugin manager and passes the whole conformance suite."""

import json

import fourth_backbone
import pytest
from typer.testing import CliRunner

from llavida_core import testing as conformance
from llavida_core.cli import make_app
from llavida_core.plugins import load_registry


@pytest.fixture(scope="module")
def registry():
    return load_registry(extra_plugins=[(fourth_backbone, "fourth")])


def test_fourth_backbone_registers_beside_the_builtin_ones(registry):
    assert "qwen2vl_fourth" in registry.names("backbone")
    assert "qwen2vl_fourth" in registry.names("template")
    assert {"qwen25vl", "internvl"} <= set(registry.names("backbone"))
    assert registry.items["backbone"]["qwen2vl_fourth"].plugin == "fourth"
    # Not loaded without the extra plugin, nor when it is disabled.
    assert "qwen2vl_fourth" not in load_registry().names("backbone")
    assert "qwen2vl_fourth" not in load_registry(extra_plugins=[(fourth_backbone, "fourth")],
                                                 disabled=["fourth"]).names("backbone")


def test_fourth_backbone_passes_the_conformance_suite(registry, tmp_path):
    conformance.run_all(registry.backbone("qwen2vl_fourth"), tmp_path)


def test_fourth_backbone_in_the_cli(registry):
    runner = CliRunner()
    out = runner.invoke(make_app(registry=registry), ["backbones", "list", "--json"])
    assert out.exit_code == 0, out.output
    row = {r["name"]: r for r in json.loads(out.output)}["qwen2vl_fourth"]
    assert row["plugin"] == "fourth" and row["template"] == "qwen2vl_fourth"
    out = runner.invoke(make_app(registry=registry), ["backbones", "inspect", "qwen2vl_fourth", "--json"])
    assert out.exit_code == 0, out.output
    assert json.loads(out.output)["parameters"] == 2_208_985_600  # Qwen2-VL-2B-Instruct (tied head)
