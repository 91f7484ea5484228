"""Every package folder is listed in pyproject.toml (the plugins/ folder installs as llavida_plugins)."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = set()
    for top, name in (("llavida_core", "llavida_core"), ("plugins", "llavida_plugins")):
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / top)
            found.add(".".join((name, *rel.parts)) if rel.parts else name)
    assert found == listed


def test_ci_runs_exactly_the_readme_test_command():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    section = readme.split("## Tests", 1)[1]
    command = re.search(r"```bash\n(.+?)\n```", section, re.DOTALL).group(1).strip()
    assert "pytest" in command and "pip install" in command  # one command, set-up included
    ci = [line.strip() for line in (root / ".ci" / "run").read_text().splitlines()]
    assert command in ci


# Declared but not imported by llavida itself, each for a reason (docs/design.md "Packaging").
NOT_IMPORTED = {
    "torchvision": "transformers builds the Qwen2.5-VL and InternVL processors (video processors) only with it",
    "trl": "pinned with transformers: the TPO / GRPO losses are checked against trl's (tests/test_training_grpo.py)",
    "datasets": "trl's dependency, pinned to the measured set",
    "pyarrow": "a cap only: pyarrow 26 needs numpy 2, which nuscenes-devkit forbids",
}
IMPORT_NAMES = {"nuscenes-devkit": "nuscenes", "pyyaml": "yaml", "pillow": "PIL"}


def test_every_dependency_is_imported_or_its_reason_is_written():
    import re

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = [re.split(r"[<>=!~ ]", d, maxsplit=1)[0].lower() for d in deps]
    source = "\n".join(p.read_text() for top in ("llavida_core", "plugins") for p in (ROOT / top).rglob("*.py"))
    unused = []
    for name in names:
        module = IMPORT_NAMES.get(name, name.replace("-", "_"))
        if not re.search(rf"^\s*(import|from) {re.escape(module)}(\.|\s|$)", source, re.MULTILINE):
            unused.append(name)
    assert sorted(unused) == sorted(NOT_IMPORTED), unused
