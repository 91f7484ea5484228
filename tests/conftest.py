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


@pytest.fixture
def modules(tmp_path, monkeypatch):
    """Write importable plugin modules into a folder on sys.path: ``modules(name=source)`` (returns the folder);
    they are dropped from ``sys.modules`` afterwards."""
    import sys
    import textwrap

    monkeypatch.syspath_prepend(str(tmp_path))

    def write(**sources):
        for name, source in sources.items():
            (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))
        return tmp_path

    yield write
    for path in tmp_path.glob("*.py"):
        sys.modules.pop(path.stem, None)
