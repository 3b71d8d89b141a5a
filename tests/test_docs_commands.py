"""Every ``meshguard …`` command line in README.md and docs/ parses: the docs cannot name a
command or an option that does not exist, or give an option a value it refuses.

Whole command lines come from code blocks (a line starting with ``meshguard`` or
``.venv/bin/meshguard``, ``\\`` continuations joined, ``#`` comments and a trailing ``&``
dropped) and must parse as they stand. Inline code in the text (```meshguard run monitor
--fresh-baseline```) names a command and options: the command must exist and have them.
Notation, not command: ``[--flag]`` (optional) is read as ``--flag``, ``…`` ends a line, an
upper-case word (``COMMAND``) is a placeholder, and ``meshguard run: error: …`` is output.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

from meshguard.services.cli import build_parser
from tests.conftest import ROOT

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROMPT = re.compile(r"^\s*(?:\$ )?(?:\S*/)?meshguard(?= )")
INLINE = re.compile(r"`((?:\S*/)?meshguard [^`]+)`")


def command_lines(text: str) -> list[tuple[str, str]]:
    """The ``meshguard`` command lines of a Markdown text, each as one line: ``("block",
    line)`` from a code block, ``("inline", text)`` from inline code."""
    found: list[tuple[str, str]] = []
    in_code = False
    pending = ""
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            in_code = not in_code
            continue
        if in_code:
            if pending:
                pending += " " + line.strip()
            elif PROMPT.match(line):
                pending = line.strip()
            if pending.endswith("\\"):
                pending = pending[:-1]
                continue
            if pending:
                found.append(("block", pending))
                pending = ""
        else:
            found += [("inline", code) for code in INLINE.findall(line)]
    return [(kind, line) for kind, line in found if not is_notation(line)]


def is_notation(line: str) -> bool:
    """A placeholder command (``meshguard COMMAND --help``) or a line of output."""
    words = line.split()
    return len(words) > 1 and (words[1].endswith(":") or words[1].isupper())


def argv_of(line: str) -> list[str]:
    line = line.split("…")[0].split("...")[0]
    line = re.sub(r"\[(--[^\]]+)\]", r"\1", line)
    words = shlex.split(line, comments=True)
    while words and words[-1] in ("&", "|", "&&"):
        words.pop()
    return words[1:]  # after `meshguard`


def parser_of(words: list[str]) -> tuple[argparse.ArgumentParser, list[str]]:
    """The (sub)parser the command words lead to, and the words after them."""
    parser = build_parser()
    while words and not words[0].startswith("-"):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or words[0] not in subs[0].choices:
            break
        parser, words = subs[0].choices[words[0]], words[1:]
    return parser, words


CASES = [(doc.relative_to(ROOT).as_posix(), kind, line)
         for doc in DOCS for kind, line in command_lines(doc.read_text())]


def every_option(parser: argparse.ArgumentParser) -> set[str]:
    """The option strings of ``parser`` and of all its subcommands."""
    found = set(parser._option_string_actions)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                found |= every_option(sub)
    return found


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: d.name)
def test_every_option_the_docs_name_exists(doc: Path) -> None:
    """An option in inline code anywhere (a table of options, say) is one of meshguard's."""
    named = set(re.findall(r"`(--[a-z0-9-]+)", doc.read_text()))
    assert not named - every_option(build_parser()), f"{doc.name}: no such options"


def test_the_docs_have_command_lines() -> None:
    assert len(CASES) > 40, CASES  # the extraction works (README alone has ~30)


@pytest.mark.parametrize(("doc", "kind", "line"), CASES)
def test_documented_command_line_parses(doc: str, kind: str, line: str) -> None:
    if kind == "inline":
        parser, rest = parser_of(argv_of(line))
        assert not any(isinstance(a, argparse._SubParsersAction) and a.required
                       for a in parser._actions) or rest, f"{doc}: `{line}`: an incomplete command"
        unknown = [w.split("=")[0] for w in rest
                   if w.startswith("--") and w.split("=")[0] not in parser._option_string_actions]
        assert not unknown, f"{doc}: `{line}` names options {parser.prog} lacks: {unknown}"
        return
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            build_parser().parse_args(argv_of(line))
    except SystemExit as exc:
        if exc.code not in (0, None):  # 0: a documented `--help`
            pytest.fail(f"{doc}: `{line}` does not parse: {err.getvalue().strip()}")
