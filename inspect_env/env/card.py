"""The env card's generated tables: the config dataclasses' fields, read from their docstrings.

``docs/environment.md`` holds an *Arguments* table of :class:`InspectStationConfig` and one of
:class:`EvidenceConfig`, each between a pair of markers
(``<!-- BEGIN GENERATED: name -->`` ... ``<!-- END GENERATED: name -->``). The tables are made
here from the fields (name, type, default) and the attribute docstring written under each
field, so the page and the code cannot disagree: ``python -m inspect_env env-card`` rewrites
them, ``--check`` fails when the page is out of date (a test runs it).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import textwrap
from pathlib import Path

from inspect_env.env.config import InspectStationConfig
from inspect_env.env.evidence import EvidenceConfig

CHECKOUT = Path(__file__).resolve().parents[2]
"""The repository root, where this module runs from a source checkout (or an editable install)."""

PAGE: Path | None = (
    CHECKOUT / "docs" / "environment.md" if (CHECKOUT / "pyproject.toml").is_file() else None
)
"""The env card of the source checkout; None where inspect_env is installed from a wheel (the
card, like all of ``docs/``, is only in the repository: only the ``env-card`` command needs it)."""

TABLES = {"arguments": InspectStationConfig, "evidence": EvidenceConfig}
"""Generated tables of the env card: marker name -> config dataclass."""

NO_DOCSTRING = "(no docstring)"


def field_docs(cls: type) -> dict[str, str]:
    """Field name -> the docstring written under the field in the class body ("" if none)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, after in zip(body, [*body[1:], None], strict=True):
        if not isinstance(node, ast.AnnAssign) or not isinstance(node.target, ast.Name):
            continue
        doc = ""
        if (
            isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            doc = inspect.cleandoc(after.value.value)
        docs[node.target.id] = doc
    return docs


def _markdown(text: str) -> str:
    """reST roles and literals of a docstring as Markdown, on one line."""
    text = re.sub(r":(?:class|func|mod|data|attr|meth):`~?([^`]+)`", _role, text)
    text = text.replace("``", "`")
    text = " ".join(text.split())
    return text.replace("|", "\\|")


def _role(match: re.Match[str]) -> str:
    target = match.group(1)
    shown = target.rsplit(".", 1)[-1] if match.group(0).count("~") else target
    return f"`{shown}`"


def _default(field: dataclasses.Field) -> str:
    if field.default is not dataclasses.MISSING:
        return f"`{field.default!r}`"
    if field.default_factory is not dataclasses.MISSING:
        factory = field.default_factory
        return f"`{getattr(factory, '__name__', repr(factory))}()`"
    return "required"


def arguments_table(cls: type = InspectStationConfig) -> str:
    """A Markdown table of ``cls``'s fields: argument, type, default, description."""
    docs = field_docs(cls)
    lines = ["| argument | type | default | description |", "| --- | --- | --- | --- |"]
    for field in dataclasses.fields(cls):
        kind = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", "")
        description = _markdown(docs.get(field.name, "")) or NO_DOCSTRING
        lines.append(
            f"| `{field.name}` | `{_markdown(str(kind))}` | {_default(field)} | {description} |"
        )
    return "\n".join(lines)


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- BEGIN GENERATED: {name} -->", f"<!-- END GENERATED: {name} -->"


def render_page(text: str) -> str:
    """``text`` with every generated table replaced by its current version.

    Raises ``ValueError`` when a table's markers are missing or out of order.
    """
    for name, cls in TABLES.items():
        begin, end = _markers(name)
        start, stop = text.find(begin), text.find(end)
        if start < 0 or stop < start:
            raise ValueError(f"the env card has no {begin} ... {end} pair")
        text = text[: start + len(begin)] + "\n" + arguments_table(cls) + "\n" + text[stop:]
    return text


def update_page(path: str | Path | None = PAGE, check: bool = False) -> bool:
    """Rewrite the generated tables of the page at ``path``; True when it was up to date.

    With ``check=True`` nothing is written. Raises ``ValueError`` when ``path`` is None outside
    a source checkout, when there is no page at ``path`` or when it lacks a table's markers.
    """
    if path is None:
        raise ValueError(
            f"the env card docs/environment.md is part of a source checkout, and inspect_env "
            f"runs from {CHECKOUT / 'inspect_env'}, an install without one: run env-card in a "
            "checkout of the repository, or pass the page's path (--page)"
        )
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no env card at {path} (a source checkout has docs/environment.md)")
    old = path.read_text()
    new = render_page(old)
    if new != old and not check:
        path.write_text(new)
    return new == old
