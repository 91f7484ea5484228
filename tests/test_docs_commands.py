"""Every `llavida ...` command in README.md and docs/*.md is one the CLI has: its subcommands exist and each
--flag is an option of that subcommand (parsed with the real Typer/click app; placeholders such as
/path/to/... count too), and the cheap ones (no trained model needed) run as written. So the docs cannot go
stale again (docs/inference.md named a `build-dataset --answer-format` flag that never existed)."""

from __future__ import annotations

import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import typer
from typer import Exit
from typer._click.exceptions import BadOptionUsage, NoSuchOption, UsageError  # click as typer vendors it
from typer.testing import CliRunner

from llavida_core.cli import make_app

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
ENV = re.compile(r"[A-Z_][A-Z0-9_]*=\S*")
CLI = typer.main.get_command(make_app())  # the click command tree of the real app
ROOT_COMMANDS = tuple(CLI.commands)
# Commands that need no trained model, data or download: run as written.
CHEAP = {("plugins", "list"), ("backbones", "list"), ("backbones", "inspect"), ("config", "show")}


@dataclass
class Doc:
    where: str  # file:line
    text: str
    env: dict
    words: list[str]  # after `llavida`
    fenced: bool = True  # in a code block (copied and run), not a `llavida ...` span of the prose


def _segments(line: str):
    """The shell commands of one line (``a && b; c``), a trailing ``# comment`` dropped."""
    line = re.sub(r"\s+#\s.*$", "", line)
    yield from (s.strip() for s in re.split(r"&&|;", line) if s.strip())


def _parse(segment: str, where: str, fenced: bool = True) -> Doc | None:
    """A ``[ENV=v ...] llavida ARGS`` (or ``... -m llavida_core.cli ARGS``) segment, else None."""
    try:
        tokens = shlex.split(segment.replace("\\|", "|"))
    except ValueError:
        tokens = segment.split()
    env = {}
    while tokens and ENV.fullmatch(tokens[0]):
        key, _, value = tokens.pop(0).partition("=")
        env[key] = value
    if tokens[:1] == ["llavida"]:
        words = tokens[1:]
    elif "llavida_core.cli" in tokens and tokens[tokens.index("llavida_core.cli") - 1] == "-m":
        words = tokens[tokens.index("llavida_core.cli") + 1:]
    else:
        return None
    return Doc(where, segment, env, words, fenced)


def _fenced(path: Path, text: str):
    """Commands of the fenced blocks: ``\\`` continuations joined, an indented synopsis line continues the
    command above it, a ``$ `` prompt dropped."""
    for block in re.finditer(r"^```[^\n]*\n(.*?)^```", text, re.S | re.M):
        first = text.count("\n", 0, block.start(1)) + 1
        joined: list[tuple[int, str]] = []
        for i, raw in enumerate(block.group(1).splitlines()):
            line = raw.removeprefix("$ ")
            if joined and (joined[-1][1].endswith("\\") or (raw[:1].isspace() and raw.strip().startswith("["))):
                joined[-1] = (joined[-1][0], joined[-1][1].rstrip("\\") + " " + line.strip())
            else:
                joined.append((first + i, line))
        for number, line in joined:
            for segment in _segments(line):
                doc = _parse(segment, f"{path.name}:{number}")
                if doc is not None:
                    yield doc


def _inline(path: Path, text: str):
    """`llavida ...` spans of the prose, and spans that start with a subcommand and a flag (`predict --mode`;
    data-format.md named an `evaluate --model` that never existed)."""
    sub = "|".join(map(re.escape, ROOT_COMMANDS))
    for span in re.finditer(rf"`((?:llavida |(?:{sub}) --)[^`]+)`", text):
        command = span.group(1) if span.group(1).startswith("llavida ") else f"llavida {span.group(1)}"
        doc = _parse(" ".join(command.split()), f"{path.name}:{text.count(chr(10), 0, span.start()) + 1}",
                     fenced=False)
        if doc is not None:
            yield doc


def doc_commands(paths=DOCS) -> list[Doc]:
    out = []
    for path in paths:
        text = path.read_text(encoding="utf-8")
        out += [*_fenced(path, text), *_inline(path, text)]
    return out


def _clean(word: str) -> str:
    return word.strip("[]()")


def _options(cmd) -> set[str]:
    return {o for p in cmd.params for o in (*getattr(p, "opts", ()), *getattr(p, "secondary_opts", ()))} | {"--help"}


def check(doc: Doc, root) -> tuple[list[str], object]:
    """``(problems, the subcommand)`` of a documented command, checked against the click command tree."""
    # `--output/--report` in prose: each flag of the pair (`--kv-cache/--no-kv-cache` too)
    words = [f for w in map(_clean, doc.words) if w and w not in ("|", "...", "…")
             for f in (w.split("/") if w.startswith("--") and "/--" in w else [w])]
    cmd, path, problems, flags = root, [], [], []
    while words and words[0].startswith("--") and words[0].split("=")[0] in _options(root):
        flags.append(words.pop(0))
        if flags[-1] == "--disable-plugin" and words:
            words.pop(0)
    if {"--help", "--version"} & set(flags):
        return [], root
    while hasattr(cmd, "commands") and words and not words[0].startswith("-"):
        names = words.pop(0).split("|")  # `bench evaluator|latency`: each alternative must exist
        missing = [n for n in names if n not in cmd.commands]
        if missing:
            return [f"no subcommand {' '.join(path + [missing[0]])!r}"], None
        path.append(names[0])
        cmd = cmd.commands[names[0]]
    if hasattr(cmd, "commands") and not {"--help", "--version"} & set(words):
        return [f"{' '.join(path) or 'llavida'} needs a subcommand"], None
    known = _options(cmd)
    problems += [f"{' '.join(path)}: no option {w.split('=')[0]}" for w in words
                 if w.startswith("--") and w.split("=")[0] not in known]
    if not problems and doc.fenced and not hasattr(cmd, "commands"):  # prose may name a flag alone
        problems += _click_parse(cmd, path, words)
    return problems, cmd


def _click_parse(cmd, path, words) -> list[str]:
    """click's own parse: an unknown option or one missing its value fails; placeholder values do not."""
    args = [w for w in words if w not in ("--help",)]
    try:
        cmd.make_context(" ".join(path), args)
    except (NoSuchOption, BadOptionUsage) as err:
        return [f"{' '.join(path)}: {err.format_message()}"]
    except (UsageError, Exit):  # a placeholder value (`--scenes N`), a missing required option, extra words
        pass
    return []


DOC_COMMANDS = doc_commands()


def test_the_docs_hold_the_commands_a_newcomer_copies():
    texts = [d.text for d in DOC_COMMANDS]
    assert len(DOC_COMMANDS) >= 40
    assert any(t.startswith("llavida predict --model runs/demo/tpo/model") for t in texts)
    assert any("LLAVIDA_PLUGIN_MODULES=fourth_backbone llavida backbones inspect qwen2vl_fourth" in d.text
               and d.env == {"PYTHONPATH": "tests", "LLAVIDA_PLUGIN_MODULES": "fourth_backbone"} for d in DOC_COMMANDS)
    assert any("/path/to/" in t for t in texts)  # placeholders are checked too
    assert any(d.words[:1] == ["train"] and "--stages" in d.words for d in DOC_COMMANDS)  # a multi-line synopsis


@pytest.mark.parametrize("doc", DOC_COMMANDS, ids=lambda d: f"{d.where} {' '.join(d.words[:2])}")
def test_documented_command_exists_with_its_flags(doc):
    problems, _ = check(doc, CLI)
    assert not problems, f"{doc.where}: `{doc.text}`: {'; '.join(problems)}"


def test_the_checker_catches_stale_commands(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("Build with `llavida build-dataset --answer-format compact`.\n`evaluate --model` and "
                    "`predict --kv-cache/--no-kv-cache`.\n```\n"
                    "llavida predict --backbone qwen25vl \\\n    --moed direct\nllavida trian --preset tiny\n"
                    "llavida evaluate --predictions P --gt-dir DS\n"
                    "llavida bench evaluator --samples\n```\n")
    docs = doc_commands([page])
    assert [check(d, CLI)[0] for d in docs if d.where == "page.md:2"] == [
        ["evaluate: no option --model"],  # a subcommand span of the prose
        []]  # `predict --kv-cache/--no-kv-cache`: both flags exist
    found = {d.where: check(d, CLI)[0] for d in docs}
    assert found["page.md:1"] == ["build-dataset: no option --answer-format"]
    assert found["page.md:4"] == ["predict: no option --moed"]  # the continuation line was joined
    assert found["page.md:6"] == ["no subcommand 'trian'"]
    assert found["page.md:7"] == []
    assert found["page.md:8"] and "requires an argument" in found["page.md:8"][0]


def _cheap(doc: Doc) -> bool:
    problems, _ = check(doc, CLI)
    words = [_clean(w) for w in doc.words]
    if doc.fenced and ("--help" in words or words == ["--version"]):
        return True
    path = tuple(w for w in words if not w.startswith("-"))[:2]
    return doc.fenced and not problems and path in CHEAP and "--source" not in words


CHEAP_COMMANDS = [d for d in DOC_COMMANDS if _cheap(d)]


def test_some_documented_commands_are_cheap_enough_to_run():
    kinds = {tuple(w for w in d.words if not w.startswith("-"))[:2] for d in CHEAP_COMMANDS}
    assert {("backbones", "list"), ("backbones", "inspect"), ("config", "show"), ("plugins", "list")} <= kinds


@pytest.mark.parametrize("doc", CHEAP_COMMANDS, ids=lambda d: f"{d.where} {' '.join(d.words[:3])}")
def test_cheap_documented_command_runs_as_written(doc, monkeypatch):
    """In-process, from the repository root, with the command's environment (PYTHONPATH on sys.path)."""
    monkeypatch.chdir(ROOT)
    for entry in reversed(doc.env.get("PYTHONPATH", "").split(":")):
        if entry:
            monkeypatch.syspath_prepend(str(ROOT / entry))
    result = CliRunner().invoke(make_app(), [_clean(w) for w in doc.words], env=doc.env)
    assert result.exit_code == 0, f"{doc.where}: `{doc.text}` exited {result.exit_code}: {result.output[-500:]}"
    assert result.output.strip()
    if "fourth_backbone" in doc.env.get("LLAVIDA_PLUGIN_MODULES", ""):
        assert "qwen2vl_fourth" in result.output  # the plugin the variables register


def test_the_console_script_prints_its_version():
    import subprocess

    script = Path(sys.executable).with_name("llavida")
    out = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and re.fullmatch(r"llavida \S+ \(Python 3\.\d+\.\d+\)\n", out.stdout), out
