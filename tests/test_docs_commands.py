"""Every ``raydata ...`` command in README.md and docs/*.md names a real subcommand with real flags.

Commands are taken from the fenced shell blocks (``bash``, ``console``, ``sh`` and untyped ones) and
parsed by the click command tree itself, without running them: an unknown subcommand or option, an
option missing its value, too many arguments or a value outside a choice fails here, naming the
file and line.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import click
import pytest

from raydata.cli import main

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL = {"", "bash", "sh", "console", "shell"}


def shell_lines(path: Path) -> list[tuple[int, str]]:
    """``(line number, command)`` of each shell line in the fenced shell blocks of ``path``
    (continuation lines joined, comments and ``$`` prompts removed)."""
    out: list[tuple[int, str]] = []
    lang: str | None = None
    pending, start = "", 0
    for number, line in enumerate(path.read_text().splitlines(), 1):
        fence = re.match(r"\s*```\s*(\w*)", line)
        if fence:
            lang = fence.group(1) if lang is None else None
            continue
        if lang is None or lang not in SHELL:
            continue
        text = line.strip().removeprefix("$ ")
        if not pending:
            start = number
        if text.endswith("\\"):
            pending += text[:-1] + " "
            continue
        out.append((start, pending + text))
        pending = ""
    return out


def raydata_commands(line: str) -> list[list[str]]:
    """The argument lists after each ``raydata`` in a shell line (``a && raydata b ; raydata c | jq``)."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|<>")
    lexer.whitespace_split = True
    lexer.commenters = "#"
    words = list(lexer)
    commands, current = [], None
    for word in words:
        if word and set(word) <= set(";&|<>"):
            current = None
        elif current is None and word == "raydata":
            current = []
            commands.append(current)
        elif current is not None:
            current.append(word)
    return commands


def check(args: list[str]) -> str | None:
    """Why click refuses ``raydata ARGS`` (its subcommands, options, arity, choices), or ``None``."""
    command: click.Command = main
    ctx = click.Context(main, info_name="raydata")
    args = list(args)
    while isinstance(command, click.Group):
        options: list[str] = []
        while args and args[0].startswith("-"):
            options.append(args.pop(0))
        try:
            command.make_parser(ctx).parse_args(options)
        except click.UsageError as exc:
            return exc.format_message()
        if not args:
            return None if options else f"{ctx.command_path}: no subcommand"
        name = args.pop(0)
        sub = command.get_command(ctx, name)
        if sub is None:
            return f"{ctx.command_path}: no command {name!r}"
        command, ctx = sub, click.Context(sub, info_name=name, parent=ctx)
    if "--help" in args or "-h" in args:
        return None
    try:
        values, positional, _order = command.make_parser(ctx).parse_args(args)
    except click.UsageError as exc:
        return exc.format_message()
    arguments = [p for p in command.params if isinstance(p, click.Argument)]
    if not any(p.nargs == -1 for p in arguments) and len(positional) > sum(p.nargs for p in arguments):
        return f"{ctx.command_path}: unexpected arguments {positional[sum(p.nargs for p in arguments):]}"
    for param in command.params:
        value = values.get(param.name) if param.name else None
        if value is None or not isinstance(param.type, click.Choice):
            continue
        for v in value if isinstance(value, (list, tuple)) else [value]:
            if v not in param.type.choices:
                return f"{ctx.command_path} {param.opts[0]}: {v!r} is not one of {list(param.type.choices)}"
    return None


def documented() -> list[tuple[str, list[str]]]:
    found = []
    for path in DOCS:
        for number, line in shell_lines(path):
            for args in raydata_commands(line):
                found.append((f"{path.relative_to(ROOT)}:{number}", args))
    return found


def test_the_docs_have_commands_to_check() -> None:
    where = {w.split(":")[0] for w, _ in documented()}
    assert {"README.md", "docs/convert.md", "docs/calibrate.md", "docs/train.md", "docs/eval.md"} <= where


@pytest.mark.parametrize(("where", "args"), documented(), ids=lambda v: v if isinstance(v, str) else None)
def test_documented_command_parses(where: str, args: list[str]) -> None:
    problem = check(args)
    assert problem is None, f"{where}: raydata {shlex.join(args)}: {problem}"


def test_the_checker_catches_what_docs_got_wrong() -> None:
    """The mistakes this test exists for: a subcommand left out, a made-up flag, a wrong choice."""
    assert "keep-epochs" in (check(["train", "--keep-epochs", "30,40,50"]) or "")
    assert check(["train", "rayvit", "--keep-epochs", "30,40,50"]) is None
    assert "no command" in (check(["nope"]) or "")
    assert "--no-such-flag" in (check(["info", "ds.zarr", "--no-such-flag"]) or "")
    assert "lerobot-v9" in (check(["export", "ds.zarr", "--format", "lerobot-v9", "-o", "x"]) or "")
    assert raydata_commands('pip install -e ".[all]" && raydata demo') == [["demo"]]
