"""What the project's command lines share: ``--help`` that shows every option's default."""

from __future__ import annotations

import argparse
import textwrap
from typing import Any


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to an option's help, unless the help already speaks of its
    default or there is none to show (``None``, ``False``, empty, a required option)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        shown = not (
            default is None
            or default is False
            or (isinstance(default, str | tuple | list | dict) and not default)
            or default is argparse.SUPPRESS
            or action.required
            or not action.option_strings
            or "default" in text
        )
        if not shown:
            return text
        return f"{text} (default: {str(default).replace('%', '%%')})"

    def _split_lines(self, text: str, width: int) -> list[str]:
        """Wrapped at spaces only: ``gateway-mock`` and ``infogain-standoff`` stay whole."""
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


class CommandParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with :class:`DefaultsHelpFormatter`, its description (a
    module docstring) shown without reStructuredText's double backquotes; the parsers of its
    subcommands are of the same kind."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        if kwargs.get("description"):
            kwargs["description"] = kwargs["description"].replace("``", "'")
        super().__init__(*args, **kwargs)
