"""The conformance suite (llavida_core/testing.py) over every registered backbone, on its ``test`` preset."""

import pytest

from llavida_core import testing as conformance
from llavida_core.plugins import load_registry

BACKBONES = load_registry().names("backbone")


@pytest.fixture(scope="session")
def built():
    """Presets built once per session and backbone (the checks that mutate a model build their own)."""
    cache = {}

    def get(name):
        if name not in cache:
            backbone = load_registry().backbone(name)
            cache[name] = (backbone, backbone.preset("test"))
        return cache[name]

    return get


@pytest.mark.parametrize("name", BACKBONES)
@pytest.mark.parametrize("n_images", [1, 6])
def test_forward_backward(built, name, n_images):
    conformance.check_forward_backward(*built(name), n_images)


@pytest.mark.parametrize("name", BACKBONES)
@pytest.mark.parametrize("check", conformance.SIMPLE_CHECKS[1:], ids=lambda c: c.__name__)
def test_conformance(built, name, check):
    check(*built(name))


@pytest.mark.parametrize("name", BACKBONES)
@pytest.mark.parametrize("check", conformance.DIRECTORY_CHECKS, ids=lambda c: c.__name__)
def test_conformance_roundtrip(built, name, check, tmp_path):
    check(*built(name), tmp_path)


def test_every_paper_backbone_is_covered():
    assert {"qwen25vl", "internvl"} <= set(BACKBONES)
