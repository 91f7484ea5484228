import os

import pytest

# Tests never reach a hub; real loading code must fail fast and clearly instead.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture
def registry_factory():
    """Build registries with extra test plugins, without touching global state."""
    from llavida_core.plugins import load_registry

    return load_registry
