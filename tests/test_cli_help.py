"""``--help`` of the command lines: every option explained, with its default."""

import argparse

import pytest

import agents.__main__ as agents_cli
import agents.captures
import agents.fused_captures
import detector.__main__ as detector_cli
import detector.mixing
import inspect_env.__main__ as env_cli
from detector.cli import CommandParser


class _Built(Exception):
    """Raised in place of parsing: the parser ``main`` built."""


def _parser(main, monkeypatch) -> argparse.ArgumentParser:
    def capture(self, *args, **kwargs):
        raise _Built(self)

    monkeypatch.setattr(CommandParser, "parse_args", capture)
    with pytest.raises(_Built) as built:
        main([])
    return built.value.args[0]


CLIS = [env_cli, detector_cli, agents_cli, agents.captures, agents.fused_captures, detector.mixing]


@pytest.mark.parametrize("cli", CLIS, ids=lambda m: m.__name__)
def test_every_option_of_every_command_has_help(cli, monkeypatch):
    parser = _parser(cli.main, monkeypatch)
    subcommands = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    commands = subcommands[0].choices if subcommands else {"": parser}
    assert commands
    for name, command in commands.items():
        assert isinstance(command, CommandParser)
        for action in command._actions:
            if not isinstance(action, argparse._SubParsersAction):
                assert action.help, f"{cli.__name__} {name}: {action.dest} has no help"
        command.format_help()  # every help string formats (a stray % would raise here)


def test_help_shows_defaults_except_where_there_is_none():
    parser = CommandParser(prog="tool", description="Run ``tool``.")
    parser.add_argument("--station", default="gateway-mock", help="where")
    parser.add_argument("--share", default="5 %", help="of 100 %%")
    parser.add_argument("--model", default=None, help="checkpoint")
    parser.add_argument("--init", default="", help="start from")
    parser.add_argument("--fast", action="store_true", help="go")
    parser.add_argument("--out", required=True, default="x", help="folder")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    text = parser.format_help()
    assert "Run 'tool'." in text
    assert "where (default: gateway-mock)" in text  # not wrapped at the hyphen
    assert "of 100 % (default: 5 %)" in text
    for bare in ("checkpoint\n", "start from\n", "go\n", "folder\n"):
        assert bare in text
    assert text.count("default") == 3
