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
