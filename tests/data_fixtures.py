"""Shared fixtures of the dataset tests: one synthetic nuScenes root and one default build per session.

Imported by the ``test_data_*`` modules; the results are memoised here so each is made once per session even
though every importing module registers its own copy of the fixture.
"""

from __future__ import annotations

import pytest

_MEMO: dict = {}


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    if "root" not in _MEMO:
        from llavida_core.data.synth import synthesize

        root = tmp_path_factory.mktemp("synth") / "nuscenes"
        synthesize(root, scenes=3, version="v1.0-mini", seed=0)
        _MEMO["root"] = root
    return _MEMO["root"]


@pytest.fixture(scope="session")
def built_ds(synth_root, tmp_path_factory):
    if "ds" not in _MEMO:
        from llavida_core.data.builder import build_dataset

        ds = tmp_path_factory.mktemp("ds") / "DS"
        _MEMO["summary"] = build_dataset(synth_root, "v1.0-mini", ds, progress=False)
        _MEMO["ds"] = ds
    return _MEMO["ds"]


def run_cli(argv: list[str]) -> int:
    """Run ``llavida ARGV`` in-process; the exit code (0 when the command returns normally)."""
    from llavida_core.cli import main

    try:
        main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0
