"""Every results table in docs/RESULTS.md and the README is generated, none hand-copied: each sits
between a marker naming its source and `<!-- end -->`, and is byte for byte the table that source
gives today.

    <!-- study: studies/traffic.toml, table: av_share, part: 1, where: evaluated on=merge2 -->
    | group | evaluated on | ... |
    ...
    <!-- end -->

- `study: SPEC, table: NAME`: the study folder's committed `tables/NAME.md`, which
  `avfleet study SPEC --figures-only` writes (tests/test_study_runs.py regenerates every committed
  table from the committed logs alone and checks it is byte for byte the same);
- `file: PATH`: a committed output of another command (e.g. docs/figures/targets.md, written
  by the command its page names), compared against that file;
- `part: N` (default 1): the N-th Markdown table of that output;
- `where: COLUMN=V1|V2|...` (optional): only the rows whose cell in COLUMN is one of the values
  (the header and its rule always).

Any other table in these pages fails the test, except the reference tables named in REFERENCE
(versions, the commands, the layout, the spec's keys): they hold no measured figure.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = ["docs/RESULTS.md", "README.md"]
MARK = re.compile(r"^<!-- ((?:study|file): .*?) -->$")
END = "<!-- end -->"
# The header rows of the tables that hold no measured figure.
REFERENCE = {
    "| what | version |",
    "| command | what it does | guide |",
    "| path | layer | what |",
}


def parse_mark(text: str) -> dict[str, str]:
    keys = dict(re.findall(r"(study|file|table|part|where): ([^,]+)", text))
    assert ("study" in keys) != ("file" in keys), f"a marker names a study or a file: {text!r}"
    assert "study" not in keys or "table" in keys, f"a study's marker names its table: {text!r}"
    return {k: v.strip() for k, v in keys.items()}


def blocks(page: str) -> tuple[list[tuple[int, dict[str, str], str]], list[tuple[int, str]]]:
    """The marked tables of a page (line, marker, text between the marker and its end) and every
    table outside a marker (line, header)."""
    lines = (ROOT / page).read_text().split("\n")
    marked, loose = [], []
    i = 0
    while i < len(lines):
        m = MARK.match(lines[i])
        if m:
            j = lines.index(END, i + 1)
            marked.append((i + 1, parse_mark(m.group(1)), "\n".join(lines[i + 1:j]) + "\n"))
            i = j + 1
            continue
        if lines[i].startswith("|") and (i == 0 or not lines[i - 1].startswith("|")):
            loose.append((i + 1, lines[i]))
        i += 1
    return marked, loose


def tables_of(markdown: str) -> list[list[str]]:
    """The Markdown tables of a text, each as its lines."""
    out, cur = [], []
    for line in markdown.split("\n"):
        if line.startswith("|"):
            cur.append(line)
        elif cur:
            out.append(cur)
            cur = []
    if cur:
        out.append(cur)
    return out


def cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def excerpt(markdown: str, mark: dict[str, str]) -> str:
    found = tables_of(markdown)
    part = int(mark.get("part", "1"))
    assert 1 <= part <= len(found), f"{mark}: the source has {len(found)} tables"
    rows = found[part - 1]
    if "where" in mark:
        column, _, values = mark["where"].partition("=")
        header = cells(rows[0])
        assert column.strip() in header, f"{mark}: no column {column!r} in {header}"
        k = header.index(column.strip())
        wanted = {v.strip() for v in values.split("|")}
        rows = rows[:2] + [r for r in rows[2:] if cells(r)[k] in wanted]
    return "\n".join(rows) + "\n"


MARKED = {page: blocks(page) for page in PAGES}


def study_folder(spec: str) -> Path:
    import experiments.spec

    return experiments.spec.load_spec(str(ROOT / spec)).folder


CASES = [(page, line, mark, text) for page in PAGES for line, mark, text in MARKED[page][0]]


@pytest.mark.parametrize("page, line, mark, text", CASES, ids=[f"{p}:{n}" for p, n, _, _ in CASES])
def test_each_table_is_what_its_source_gives(page, line, mark, text):
    if "study" in mark:
        source = study_folder(mark["study"]) / "tables" / f"{mark['table']}.md"
        assert source.exists(), f"{page}:{line}: `avfleet study {mark['study']} --figures-only` writes no {source.name}"
    else:
        source = ROOT / mark["file"]
        assert source.exists(), f"{page}:{line}: no {mark['file']}"
    want = excerpt(source.read_text(), mark)
    assert text == want, f"{page}:{line}: the table differs from its source {mark}:\n{want}"


@pytest.mark.parametrize("page", PAGES)
def test_no_table_without_a_source(page):
    marked, loose = MARKED[page]
    assert marked or page == "README.md", f"{page} has no generated table"
    unsourced = [f"{page}:{n}: {header}" for n, header in loose if header not in REFERENCE]
    assert not unsourced, "tables with no study or command behind them:\n" + "\n".join(unsourced)


def test_the_readme_has_its_headline_table():
    marked, _ = MARKED["README.md"]
    assert any("study" in m for _, m, _ in marked), "the README's headline table comes from a study"


def test_the_marker_parser():
    md = "# t\n\n| a | b |\n|---|---|\n| x | 1 |\n| y | 2 |\n\ntext\n\n| c |\n|---|\n| z |\n"
    assert excerpt(md, {"part": "1", "where": "a=y"}) == "| a | b |\n|---|---|\n| y | 2 |\n"
    assert excerpt(md, {"part": "2"}) == "| c |\n|---|\n| z |\n"
    assert parse_mark("study: studies/x.toml, table: t, part: 2, where: evaluated on=merge2|merge0") == {
        "study": "studies/x.toml", "table": "t", "part": "2", "where": "evaluated on=merge2|merge0"}
