"""The docs stay honest: the expert table matches the cards, the README stays a front door, links resolve."""

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted((ROOT / "docs").rglob("*.md"))
README_MAX_LINES = 250

_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_FENCE = re.compile(r"^(```|~~~).*?^\1", re.M | re.S)
_CODE_SPAN = re.compile(r"(`+).+?\1", re.S)


def _expert_table():
    spec = importlib.util.spec_from_file_location("expert_table", ROOT / "tools" / "expert_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def relative_links(markdown: str) -> list[str]:
    """Link and image targets outside code, without #anchors; web, mail and in-page links left out."""
    prose = _CODE_SPAN.sub("", _FENCE.sub("", markdown))
    targets = (match.group(1) for match in _LINK.finditer(prose))
    return [t.split("#", 1)[0] for t in targets if not re.match(r"[a-z][a-z0-9+.-]*:|#", t)]


def test_expert_table_matches_the_cards():
    expert_table = _expert_table()
    text = (ROOT / "docs" / "experts.md").read_text()
    assert expert_table.between_markers(text) == expert_table.table().strip(), (
        "docs/experts.md's expert table differs from the cards: run python tools/expert_table.py --write "
        "docs/experts.md"
    )


def test_readme_is_a_front_door():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines; move detail to docs/"


@pytest.mark.parametrize("page", [ROOT / "README.md", *DOCS], ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    broken = [t for t in relative_links(page.read_text()) if not (page.parent / t).exists()]
    assert not broken, f"{page.relative_to(ROOT)} links to missing files: {broken}"


def test_link_finder():
    text = "[a](x.md#s) ![b](img/c.png) [w](https://e.org) [in](#top) `[no](code.md)`\n```\n[no](f.md)\n```\n"
    assert relative_links(text) == ["x.md", "img/c.png"]
