"""The README's "## Command reference" matches `--help`, both ways: every command and option
it lists exists in that command's --help, every (sub)command in --help is listed, and every
option a command's --help shows is listed on that command's lines."""
import argparse
import re
import subprocess
import sys
from pathlib import Path

import pytest

from rigd.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
COMMON = {"-h", "--help", "-v", "--verbose", "-q", "--quiet", "--version"}
OPTION = re.compile(r"(?<![\w-])(--?[a-zA-Z][\w-]*)")


def reference_lines() -> list[str]:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^## Command reference\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, "README.md has no '## Command reference' section"
    lines, fenced = [], False
    for line in m.group(1).splitlines():
        if line.startswith("```"):
            fenced = not fenced
            continue
        if fenced and line.startswith("rigd "):
            lines.append(line.split("  #")[0].strip())      # a trailing comment is prose
    assert lines, "the command reference lists no commands"
    return lines


def _subparsers(parser):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a
    return None


def resolve(line: str):
    """(command path, parser, the line's option tokens) for one reference line."""
    parser, path = build_parser(), []
    words = line.split()[1:]
    for w in words:
        if w.startswith("-") or w.startswith("[") or w.startswith("("):
            break
        sub = _subparsers(parser)
        if sub is not None and w in sub.choices:
            parser, path = sub.choices[w], path + [w]
    return tuple(path), parser, set(OPTION.findall(line))


def leaves(parser, path=()):
    sub = _subparsers(parser)
    if sub is None:
        yield path, parser
        return
    for name, child in sub.choices.items():
        yield from leaves(child, path + (name,))


def test_every_command_and_option_in_the_reference_is_in_its_help():
    problems = []
    for line in reference_lines():
        path, parser, options = resolve(line)
        if not path:
            problems.append(f"{line!r}: not a rigd command")
            continue
        if _subparsers(parser) is not None:
            problems.append(f"{line!r}: `rigd {' '.join(path)}` needs a subcommand")
            continue
        help_text = parser.format_help()
        for opt in sorted(options - COMMON):
            if not re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", help_text):
                problems.append(f"rigd {' '.join(path)}: {opt} is in the README but not in --help")
    assert not problems, "\n".join(problems)


def test_every_command_and_option_in_help_is_in_the_reference():
    listed: dict[tuple, set] = {}
    for line in reference_lines():
        path, _, options = resolve(line)
        listed.setdefault(path, set()).update(options)
    problems = []
    for path, parser in leaves(build_parser()):
        if path not in listed:
            problems.append(f"rigd {' '.join(path)}: in --help but not in the README's command reference")
            continue
        for action in parser._actions:
            strings = set(action.option_strings)
            if not strings or strings & COMMON:
                continue
            if not strings & listed[path]:
                problems.append(f"rigd {' '.join(path)}: {'/'.join(sorted(strings))} is in --help but not "
                                "in the README's command reference")
    assert not problems, "\n".join(problems)


def test_top_level_help_lists_what_the_reference_lists():
    """From the outside: `rigd --help` names every top-level command of the reference."""
    out = subprocess.run([sys.executable, "-m", "rigd.cli", "--help"], capture_output=True, text=True,
                         timeout=60).stdout
    shown = set(re.search(r"\{([^}]*)\}", out).group(1).split(","))
    listed = {line.split()[1] for line in reference_lines()}
    assert shown == listed, f"only in --help: {shown - listed}; only in the README: {listed - shown}"


@pytest.mark.parametrize("path", [p for p, _ in leaves(build_parser()) if p[0] != "twin"],
                         ids=lambda p: " ".join(p))
def test_every_option_has_help_and_shows_its_default(path):
    """Every option says what it is; a real default shows in --help (rigd/twin/cli.py formats
    its own help and is left out here)."""
    parser = dict(leaves(build_parser()))[path]
    help_text = " ".join(parser.format_help().split())
    for action in parser._actions:
        if action.dest in ("help", "version") or isinstance(action, argparse._SubParsersAction):
            continue
        assert action.help, f"rigd {' '.join(path)}: {action.option_strings or action.dest} has no help text"
        d = action.default
        if action.option_strings and d not in (None, False, [], argparse.SUPPRESS) \
                and not isinstance(action, argparse._CountAction):
            assert "default" in help_text, f"rigd {' '.join(path)}: no default shown"
            assert str(d) in help_text, f"rigd {' '.join(path)}: {action.option_strings[0]}'s default {d!r} not shown"
