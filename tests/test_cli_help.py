"""`navrl --help` reads as a user's page: a one-line description, the commands, every option
explained (the parser walked, not the text grepped)."""

import argparse
import subprocess
import sys
from pathlib import Path

from rl_service.app.cli.parser import DESCRIPTION, build_parser


def _subcommands(parser: argparse.ArgumentParser) -> argparse._SubParsersAction:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def _undocumented(parser: argparse.ArgumentParser) -> list[str]:
    """``navrl CMD --option`` (or ``navrl CMD POSITIONAL``) of every action without help."""
    missing = []
    sub = _subcommands(parser)
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, p in sub.choices.items():
        if not (helps.get(name) or "").strip():
            missing.append(f"navrl {name} (no help line in the command list)")
        for action in p._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if not (action.help or "").strip() or action.help == argparse.SUPPRESS:
                what = "/".join(action.option_strings) or (action.metavar or action.dest)
                missing.append(f"navrl {name} {what}")
    return missing


def test_every_option_of_every_subcommand_has_help():
    missing = _undocumented(build_parser())
    assert not missing, "options without a help string: " + ", ".join(missing)


def test_the_walk_finds_an_option_without_help():
    parser = build_parser()
    quickstart = _subcommands(parser).choices["quickstart"]
    quickstart.add_argument("--undocumented-flag")
    assert "navrl quickstart --undocumented-flag" in _undocumented(parser)


def test_top_level_help_is_a_user_description_and_the_command_list():
    parser = build_parser()
    text = parser.format_help()
    lines = [line for line in text.splitlines() if line.strip()]
    assert lines[0].startswith("usage: navrl")
    assert lines[1] == DESCRIPTION  # one line, right under the usage
    assert len(DESCRIPTION) <= 80 and "\n" not in DESCRIPTION
    # not the module docstring a developer reads
    assert "``" not in text and "argument parsing" not in text and "entry point" not in text
    for name in _subcommands(parser).choices:
        assert f"\n    {name}" in text, f"navrl --help does not list {name}"
    assert "navrl COMMAND --help" in text


def test_navrl_help_runs_as_a_console_command():
    # the installed entry point (pyproject's [project.scripts]), as a user types it
    navrl = Path(sys.executable).with_name("navrl")
    out = subprocess.run(
        [str(navrl), "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    assert DESCRIPTION in out and "quickstart" in out
