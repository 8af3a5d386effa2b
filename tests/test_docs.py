"""docs/ cannot drift from the code: docs/cli.md's option tables against the parsers themselves,
and every error message the docs quote against the strings the code can print."""
import argparse
import ast
import re
from pathlib import Path

import pytest

from model import cli as model_cli
from pipeline import cli as pipeline_cli

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
CLI_MD = (ROOT / "docs" / "cli.md").read_text()


# ---------------------------------------------------------------- the command reference

def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


PARSERS = {f"{prog} {name}": sub for prog, parser in (("dataprep", pipeline_cli.build_parser()),
                                                      ("model", model_cli.build_parser()))
           for name, sub in subcommands(parser).items()}


def sections(text: str) -> dict[str, str]:
    """'dataprep render' -> its section of docs/cli.md (up to the next ## heading)."""
    parts = re.split(r"^## `((?:dataprep|model) [a-z-]+)`\s*$", text, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2]))


def documented_options(section: str) -> dict[str, str]:
    """option -> the second cell of its table row ('default' in every options table)."""
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else []
        if len(cells) >= 2:
            for option in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", cells[0]):
                rows[option] = cells[1]
    return rows


def test_every_subcommand_has_a_section_and_every_section_a_subcommand():
    assert sorted(sections(CLI_MD)) == sorted(PARSERS)


@pytest.mark.parametrize("command", sorted(PARSERS))
def test_the_options_table_is_the_parser(command):
    parser, section = PARSERS[command], sections(CLI_MD)[command]
    actions = {a.option_strings[-1]: a for a in parser._actions if a.option_strings and a.dest != "help"}
    documented = documented_options(section)
    assert sorted(documented) == sorted(actions), f"docs/cli.md, {command}: options differ from --help"
    for option, action in actions.items():
        cell = documented[option]
        if action.required:
            assert "required" in cell, f"{command} {option}: required, docs say {cell!r}"
        elif isinstance(action, argparse._StoreTrueAction):
            assert cell.startswith("off"), f"{command} {option}: a switch, docs say {cell!r}"
        elif action.default is not None:
            default = str(action.default)
            assert re.search(rf"(?<![\w.]){re.escape(default)}(?![\w])", cell), \
                f"{command} {option}: default {default!r}, docs say {cell!r}"
        for choice in action.choices or ():
            assert str(choice) in section, f"{command} {option}: choice {choice!r} is not in its section"
    for action in parser._actions:
        if not action.option_strings:     # positionals: named in the section's synopsis or table
            assert (action.metavar or action.dest.upper()) in section or action.dest in section, \
                f"{command}: positional {action.dest} is not in its section"


# ---------------------------------------------------------------- quoted messages

PLACEHOLDER = re.compile(r"<[^<>]*>|(?<!\")\.\.\.(?!\")|…")   # what docs write for a varying part
MESSAGE_COLUMNS = ("message", "error", "refusal")


def code_templates() -> list[tuple[re.Pattern, int]]:
    """Every string literal and f-string of the packages as a regex (a formatted value matches
    anything), with its count of literal characters."""
    out = []
    for package in ("dataprep", "model", "pipeline"):
        for path in (ROOT / package).rglob("*.py"):
            tree = ast.parse(path.read_text())
            inside_fstrings = {id(v) for node in ast.walk(tree) if isinstance(node, ast.JoinedStr) for v in node.values}
            for node in ast.walk(tree):
                if isinstance(node, ast.JoinedStr):
                    literal = [v.value if isinstance(v, ast.Constant) else None for v in node.values]
                elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in inside_fstrings:
                    literal = [node.value]
                else:
                    continue
                size = sum(len(part) for part in literal if part)
                if size >= 8:
                    out.append((re.compile("".join(".*?" if p is None else re.escape(p) for p in literal)), size))
    return out


TEMPLATES = code_templates()


def explained(quote: str) -> bool:
    """Whether the code can print ``quote``: templates match half its fixed characters between
    them, or one of 15 or more fixed characters matches inside it (the rest being values: paths,
    numbers, names)."""
    text = PLACEHOLDER.sub("\x00", quote)
    fixed = [i for i, c in enumerate(text) if c != "\x00"]
    covered, longest = set(), 0
    for pattern, size in TEMPLATES:
        for match in pattern.finditer(text):
            if match.end() > match.start():
                covered.update(range(match.start(), match.end()))
                longest = max(longest, size)
    return longest >= 15 or len(covered.intersection(fixed)) >= 0.5 * len(fixed)


def quoted_messages():
    """(file, line, message): code spans in a table column headed message/error/refusal, and
    spans that start with `dataprep: ` or `model: ` anywhere; those of under 12 fixed characters
    (`dataprep: <reason>`) are formats, not messages."""
    for doc in DOCS:
        lines, column = doc.read_text().splitlines(), None
        for number, line in enumerate(lines, 1):
            if line.startswith("|"):
                cells = [c.strip() for c in line.strip().strip("|").split("|")]
                if number == 1 or not lines[number - 2].startswith("|"):        # a header row
                    column = next((i for i, c in enumerate(cells) if c.lower() in MESSAGE_COLUMNS), None)
                elif column is not None and column < len(cells) and not set(cells[column]) <= set("-: "):
                    for span in re.findall(r"`([^`]+)`", cells[column]):
                        yield doc.name, number, span
            else:
                column = None
            for span in re.findall(r"`((?:dataprep|model): [^`]+)`", line):
                yield doc.name, number, span


QUOTES = [q for q in quoted_messages() if len(PLACEHOLDER.sub("", q[2])) >= 12]


def test_the_message_check_tells_a_printed_message_from_a_drifted_one():
    assert len(QUOTES) > 50
    assert explained("dataprep: warning: HDRI <file> left out: <reason>")
    assert explained("side1/scan.toml: key 'up': 'up' is not one of +x, -x, +y, -y, +z, -z")
    assert not explained("HDRI folder is missing; the job was cancelled")
    assert not explained("nomesh: the folder holds no mesh file at all")


def test_every_message_the_docs_quote_is_one_the_code_prints():
    drifted = [f"{doc}:{number}: {quote}" for doc, number, quote in QUOTES if not explained(quote)]
    assert not drifted, "docs quote messages the code does not print:\n" + "\n".join(drifted)
