"""The rooms of ``llavida_core`` import one way (docs/design.md "Map of rooms"), read from the source with ``ast``.

- ``training/`` and ``inference/`` never import each other (imports inside functions count);
- the model-I/O floor (``modelio/``) imports neither of them;
- no import circle among the module-level imports of ``llavida_core`` (those under ``if TYPE_CHECKING:`` are
  left out: they never run).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def module_names(root: Path, package: str) -> dict[str, Path]:
    """``{dotted module name: file}`` of every module under ``root`` (the folder of ``package``)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join((package, *parts))] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _top_level(tree: ast.Module):
    """The statements that run when the module is imported (module body, ``if`` / ``try`` blocks), without
    function and class bodies' functions and without ``if TYPE_CHECKING:`` blocks."""
    todo = list(tree.body)
    while todo:
        node = todo.pop(0)
        yield node
        if isinstance(node, ast.If) and _is_type_checking(node):
            todo.extend(node.orelse)
        elif isinstance(node, (ast.If, ast.Try, ast.With, ast.ClassDef)):
            for field in ("body", "orelse", "finalbody", "handlers"):
                todo.extend(getattr(node, field, []))
        elif isinstance(node, ast.ExceptHandler):
            todo.extend(node.body)


def _targets(node, known: set[str], here: str) -> list[str]:
    """The ``known`` modules an ``import`` / ``from ... import`` statement names (``here``: the package a
    relative import starts from)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in known]
    if not isinstance(node, ast.ImportFrom):
        return []
    base = node.module or ""
    if node.level:  # relative: resolved against this module's package
        pkg = here.split(".")[:len(here.split(".")) - node.level + 1]
        base = ".".join([*pkg, *([node.module] if node.module else [])])
    out = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in known]
    if base in known and len(out) < len(node.names):
        out.append(base)
    return out


def imports(root: Path, package: str) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """``(all imports, module-level imports)``: for each module the modules of ``package`` it imports."""
    names = module_names(root, package)
    known = set(names)
    every: dict[str, set[str]] = {}
    top: dict[str, set[str]] = {}
    for name, path in names.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        here = name if path.name == "__init__.py" else name.rpartition(".")[0]
        every[name] = {t for node in ast.walk(tree) for t in _targets(node, known, here)} - {name}
        top[name] = {t for node in _top_level(tree) for t in _targets(node, known, here)} - {name}
    return every, top


def crossings(every: dict[str, set[str]], package: str) -> list[str]:
    """The imports that break the one-way rule between the rooms (as ``a -> b`` lines)."""
    def room(name: str) -> str | None:
        parts = name.split(".")
        return parts[1] if len(parts) > 1 and parts[0] == package else None

    banned = {"training": {"inference"}, "inference": {"training"}, "modelio": {"training", "inference"}}
    return sorted(f"{a} -> {b}" for a, targets in every.items() for b in targets
                  if room(b) in banned.get(room(a), ()))


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (its modules in order, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_training_and_inference_never_import_each_other_and_the_floor_neither():
    every, _ = imports(ROOT / "llavida_core", "llavida_core")
    assert "llavida_core.modelio.samples" in every  # the scan sees the floor
    assert crossings(every, "llavida_core") == []


def test_no_import_circle_among_module_level_imports():
    _, top = imports(ROOT / "llavida_core", "llavida_core")
    assert "llavida_core.backbones.encoding" in top["llavida_core.modelio.engine"]  # the scan sees the arrows
    assert cycle(top) is None


def test_the_checks_catch_a_crossing_and_a_circle(tmp_path):
    pkg = tmp_path / "pkg"
    for folder in ("training", "inference", "modelio"):
        (pkg / folder).mkdir(parents=True)
        (pkg / folder / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "training" / "stage.py").write_text("def f():\n    from pkg.inference import predict\n")
    (pkg / "inference" / "predict.py").write_text("from pkg.modelio.engine import generate\n")
    (pkg / "modelio" / "engine.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.training import stage\n"
        "from . import positions\n")
    (pkg / "modelio" / "positions.py").write_text("import pkg.inference.predict\n")
    every, top = imports(pkg, "pkg")
    assert crossings(every, "pkg") == ["pkg.modelio.engine -> pkg.training.stage",
                                       "pkg.modelio.positions -> pkg.inference.predict",
                                       "pkg.training.stage -> pkg.inference.predict"]
    assert "pkg.inference.predict" not in top["pkg.training.stage"]  # inside a function: not module level
    assert "pkg.training.stage" not in top["pkg.modelio.engine"]  # under TYPE_CHECKING: never runs
    assert cycle(top) == ["pkg.inference.predict", "pkg.modelio.engine", "pkg.modelio.positions",
                          "pkg.inference.predict"]


def test_the_positions_name_plugins_were_given_still_works():
    from llavida_core.backbone import LoadedBackbone, Positions
    from llavida_core.backbones.positions import RopeIndexPositions
    from llavida_core.inference.engine import Positions as old_name

    assert old_name is Positions and issubclass(RopeIndexPositions, old_name)
    assert type(LoadedBackbone.positions(None)) is Positions  # the default scheme needs no loaded model
