"""The user documentation: links resolve, the README stays a front door, the env card is current."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from inspect_env.env.card import NO_DOCSTRING, arguments_table, field_docs, render_page, update_page
from inspect_env.env.config import InspectStationConfig
from inspect_env.env.evidence import EvidenceConfig

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PAGES += sorted((ROOT / "docs" / "dev").glob("*.md"))
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def _links(path: Path) -> list[str]:
    text = FENCE.sub("", path.read_text())
    return [m.group(1) for m in LINK.finditer(text)]


def _anchors(path: Path) -> set[str]:
    """GitHub's heading anchors of a Markdown file."""
    text = FENCE.sub("", path.read_text())
    out = set()
    for heading in re.findall(r"^#+\s+(.*)$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        out.add(slug)
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    broken = []
    for target in _links(page):
        if re.match(r"^[a-z]+:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        resolved = (page.parent / file_part).resolve() if file_part else page
        if not resolved.exists():
            broken.append(target)
        elif ROOT not in resolved.parents and resolved != ROOT:
            broken.append(f"{target} (outside the repository)")
        elif anchor and resolved.suffix == ".md" and anchor not in _anchors(resolved):
            broken.append(f"{target} (no such heading)")
    assert not broken, f"{page.relative_to(ROOT)}: broken links {broken}"


def test_readme_is_a_front_door():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) < 250, f"README.md has {len(lines)} lines; move detail to docs/"


def test_env_card_tables_are_current():
    assert update_page(ROOT / "docs" / "environment.md", check=True), (
        "docs/environment.md is out of date: run python -m inspect_env env-card"
    )


@pytest.mark.parametrize("cls", [InspectStationConfig, EvidenceConfig])
def test_arguments_table_has_every_field(cls):
    table = arguments_table(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        assert f"| `{f.name}` |" in table
        assert f.name in docs
    assert docs["resolution" if cls is EvidenceConfig else "scan_budget"]


def test_field_docs_reads_attribute_docstrings():
    @dataclasses.dataclass
    class Toy:
        a: int = 1
        """First, with ``code`` and a | pipe."""
        b: str = "x"
        c: tuple = dataclasses.field(default_factory=tuple)
        """Third."""

    assert field_docs(Toy) == {"a": "First, with ``code`` and a | pipe.", "b": "", "c": "Third."}
    table = arguments_table(Toy)
    assert "| `a` | `int` | `1` | First, with `code` and a \\| pipe. |" in table
    assert f"| `b` | `str` | `'x'` | {NO_DOCSTRING} |" in table
    assert "| `c` | `tuple` | `tuple()` | Third. |" in table


def test_stale_or_unmarked_page_is_caught(tmp_path):
    page = (ROOT / "docs" / "environment.md").read_text()
    stale = page.replace("| `scan_budget` |", "| `scan_budget_old` |")
    assert render_page(stale) == page
    path = tmp_path / "environment.md"
    path.write_text(stale)
    assert not update_page(path, check=True)
    assert path.read_text() == stale  # check writes nothing
    assert not update_page(path)
    assert path.read_text() == page
    with pytest.raises(ValueError, match="BEGIN GENERATED: arguments"):
        render_page("no markers here")
