"""The documentation holds together: every relative link in README.md and docs/ resolves, every
README section, docs page or top-level Markdown file a comment names exists, and every test
that docs/bad-input.md names is a test of the suite; the README's Findings quote the published
report in results/fast."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
import pytest
from conftest import REPO

PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
CODE = re.compile(r"`[^`\n]*`")
SECTION = re.compile(r"README(?:'s)?,? \"([^\"]+)\"")
PAGE_REF = re.compile(r"(?<![\w/.-])(docs/[\w.-]+\.md|[A-Z][A-Z_]*\.md)\b")
COMMENTED = ["pongexp", "studies", "tests", "Makefile", ".ci", "mlproject"]


def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def headings(page: Path) -> list[str]:
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    return [m.group(2).strip() for m in re.finditer(r"^(#+) (.+)$", text, re.M)]


def broken_links(page: Path) -> list[str]:
    """The relative links of a Markdown page (outside code) whose file or anchor is missing."""
    text = CODE.sub("", FENCE.sub("", page.read_text(encoding="utf-8")))
    bad = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue  # http(s), mailto: not checked here
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            bad.append(target)
        elif anchor and (dest.suffix != ".md" or anchor not in map(slug, headings(dest))):
            bad.append(target)
    return bad


def broken_references(text: str, root: Path) -> list[str]:
    """README sections and Markdown files named in ``text`` that ``root`` does not have."""
    sections = set(headings(root / "README.md"))
    bad = [f'README "{s}"' for s in SECTION.findall(text) if s not in sections]
    return bad + [p for p in PAGE_REF.findall(text) if not (root / p).is_file()]


def commented_files() -> list[Path]:
    out = []
    for name in COMMENTED:
        path = REPO / name
        files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        out += [p for p in files if "__pycache__" not in p.parts and p.suffix != ".pyc"]
    return [p for p in out if p != Path(__file__)]  # this file's examples name missing ones


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    assert broken_links(page) == []


def test_every_docs_page_is_linked_from_the_readme():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    linked = {(REPO / t.partition("#")[0]).resolve() for t in LINK.findall(text)}
    assert [p.name for p in PAGES[1:] if p.resolve() not in linked] == []


def test_what_comments_point_at_exists():
    bad = {}
    for path in commented_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        if found := broken_references(text, REPO):
            bad[str(path.relative_to(REPO))] = found
    assert bad == {}


def test_the_checks_find_what_is_missing(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "there.md").write_text("# A page\n\n## Some part\n")
    readme = tmp_path / "README.md"
    readme.write_text(
        "# Top\n\n## Speed\n\n[ok](docs/there.md) [part](docs/there.md#some-part) "
        "[gone](docs/gone.md) [no part](docs/there.md#other) [web](https://example.org)\n"
        "```\n[in code](nowhere.md)\n```\n"
    )
    assert broken_links(readme) == ["docs/gone.md", "docs/there.md#other"]
    quote = '"'
    comment = f"# see README, {quote}Speed{quote} and README {quote}Gone{quote}, docs/there.md"
    comment += ", docs/gone.md, DESIGN.md"
    assert broken_references(comment, tmp_path) == ['README "Gone"', "docs/gone.md", "DESIGN.md"]


def test_every_test_that_bad_input_names_exists():
    page = (REPO / "docs" / "bad-input.md").read_text(encoding="utf-8")
    rows = [line for line in page.splitlines() if line.startswith("| ") and "`test_" in line]
    assert len(rows) >= 20
    defined = set()
    for path in (REPO / "tests").glob("test_*.py"):
        defined |= set(re.findall(r"^def (test_\w+)", path.read_text(encoding="utf-8"), re.M))
    named = set(re.findall(r"`(test_\w+)`", page))
    assert named and named - defined == set()


FINDINGS_ROWS = {
    "DQN": "DQN",
    "DQN+LSTM": "DQN+LSTM",
    "SARSA": "Deep SARSA",
    "SARSA+LSTM": "Deep SARSA+LSTM",
}


def findings() -> str:
    """The README's Findings section."""
    return (REPO / "README.md").read_text().split("\n## Findings\n", 1)[1].split("\n## ", 1)[0]


def findings_table(header: str) -> tuple[list[str], list[list[str]]]:
    """The columns and rows of the Findings table whose header row starts with ``header``."""
    lines = findings().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {header}"))
    table = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        table.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    return table[0], table[2:]


def by_label(text: str) -> str:
    """A report's method names (``SARSA+LSTM < DQN``) as the README writes them."""
    return " < ".join(FINDINGS_ROWS[m] for m in text.split(" < "))


def test_the_readme_findings_table_is_the_published_reports_glance():
    # the table's rows are those of results/fast/glance.csv, cell for cell, methods by label
    glance = pd.read_csv(REPO / "results/fast/glance.csv", dtype=str, keep_default_na=False)
    columns, rows = findings_table("method")
    expected = [[FINDINGS_ROWS[r[0]], *r[1:]] for r in glance.itertuples(index=False)]
    assert len(expected) == 4 and rows == expected and columns == list(glance.columns)


def test_the_readme_claims_table_is_the_published_reports():
    claims = pd.read_csv(REPO / "results/fast/claims.csv", dtype=str, keep_default_na=False)
    columns, rows = findings_table("the paper's claim")
    expected = [[by_label(r[0]), *r[1:]] for r in claims.itertuples(index=False)]
    assert len(expected) == 6 and rows == expected and columns == list(claims.columns)


def test_every_p_value_the_findings_quote_is_one_of_the_report():
    tests = pd.concat(
        [
            pd.read_csv(REPO / f"results/fast/{name}.csv")
            for name in ("table4", "paper_tests", "per_seed_tests")
        ]
    )
    known = [v for c in ("p", "paper_p", "seed_p") if c in tests for v in tests[c].dropna()]
    quoted = re.findall(r"p\s+=\s+([0-9.]+(?:e-\d+)?)", findings())
    assert quoted  # the claims table holds the rest, checked cell by cell above
    for text in quoted:
        digits = len(text.split("e")[0].replace(".", "").lstrip("0"))
        assert any(float(f"{v:.{digits}g}") == float(text) for v in known), text
