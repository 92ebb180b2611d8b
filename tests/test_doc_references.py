"""Every cross-reference between the docs names a section that exists: a page cites another's section
as `docs/training.md, "Design levers"` or `[training.md](training.md), "Design levers"`, and a reader
who follows it must find a heading that begins with the quoted words (so "Figure 1c" finds
"Figure 1c: lossy communication"). A renamed heading breaks its citations silently otherwise.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
# a Markdown path (bare or as a link's target, an anchor allowed), a comma, then the quoted section
CITATION = re.compile(r'(?:\]\()?([\w./-]+\.md)(?:#[^)\s]*)?\)?,\s+"([^"]+)"')


def _plain(text: str) -> str:
    return " ".join(text.replace("`", "").split())


def headings(page: Path) -> list[str]:
    """The page's headings; a `#` line inside a fenced code block is a shell comment, not one."""
    found, fenced = [], False
    for line in page.read_text().split("\n"):
        if line.startswith("```"):
            fenced = not fenced
        elif line.startswith("#") and not fenced:
            found.append(_plain(line.lstrip("#")))
    return found


def citations(page: Path) -> list[tuple[str, str]]:
    return CITATION.findall(" ".join(page.read_text().split()))


def resolve(page: Path, target: str) -> Path | None:
    """The cited page: relative to the citing one (a link), else to the root or docs/ (prose)."""
    return next((p for p in (page.parent / target, ROOT / target, ROOT / "docs" / target) if p.is_file()), None)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_cited_section_exists(page):
    broken = []
    for target, section in citations(page):
        cited = resolve(page, target)
        if cited is None:
            broken.append(f"{target} (no such page)")
        elif not any(h.startswith(_plain(section)) for h in headings(cited)):
            broken.append(f'{target}, "{section}"')
    assert not broken, f"{page.relative_to(ROOT)} cites sections that do not exist: {broken}"


def test_the_citation_pattern(tmp_path):
    (tmp_path / "a.md").write_text("# Title\n\n## Figure 1c: lossy communication\n\n```bash\n# Results so far\n```\n")
    page = tmp_path / "b.md"
    page.write_text('See [a.md](a.md), "Figure 1c" and a.md, "Figure\n1c: lossy", but a.md, "Results so far".\n')
    found = citations(page)
    assert found == [("a.md", "Figure 1c"), ("a.md", "Figure 1c: lossy"), ("a.md", "Results so far")]
    assert [any(h.startswith(_plain(s)) for h in headings(resolve(page, t))) for t, s in found] == [True, True, False]
