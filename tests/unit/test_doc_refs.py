"""Code cites the docs pages (docs/architecture.md): every ``docs/….md`` named in the package, the tests and the
benchmarks exists, each ``#anchor`` is a heading of that page (GitHub's anchors, as docs/conf.py gives them), and
nothing cites the README for what moved into docs/ (it is the front page: commands and links only)."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SOURCES = [p for d in ("nldamp", "tests", "bench") for p in sorted((REPO / d).rglob("*.py"))]
REFERENCE = re.compile(r"docs/([A-Za-z0-9_/.-]+\.md)(#[A-Za-z0-9_-]+)?")
HEADING = re.compile(r"^#{1,6} +(.+?) *$", re.M)


def anchors(page: Path) -> set[str]:
    """The anchors of a Markdown page's headings: lower case, punctuation dropped, spaces as hyphens; a repeated
    heading's with -1, -2, … (GitHub's rule)."""
    seen: dict[str, int] = {}
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.M | re.S)  # a code block's "#" is no heading
    for title in HEADING.findall(text):
        slug = re.sub(r"[^\w\- ]", "", title.strip().lower()).replace(" ", "-")
        seen[slug] = seen.get(slug, -1) + 1
        if seen[slug]:
            seen[f"{slug}-{seen[slug]}"] = 0
    return set(seen)


def test_the_anchor_rule_is_githubs() -> None:
    assert "the-papers-claim-measured" in anchors(REPO / "docs" / "tuning.md")
    assert "the-drives-transport-delay" in anchors(REPO / "docs" / "can.md")


def test_every_docs_page_and_anchor_cited_in_the_code_exists() -> None:
    broken = []
    for source in SOURCES:
        for page, anchor in REFERENCE.findall(source.read_text()):
            path = REPO / "docs" / page
            if not path.is_file() or (anchor and anchor[1:] not in anchors(path)):
                broken.append(f"{source.relative_to(REPO)}: docs/{page}{anchor}")
    assert not broken


def test_nothing_cites_the_readme() -> None:
    assert [str(s.relative_to(REPO)) for s in SOURCES
            if s.name != Path(__file__).name and "README" in s.read_text()] == []
