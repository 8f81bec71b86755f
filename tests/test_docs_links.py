"""Every relative link and anchor in README.md and docs/**/*.md resolves.

A link is `[text](path)`, `[text](path#anchor)`, `[text](#anchor)` or an image `![alt](path)`,
outside fenced code blocks and inline code; http(s), mailto and other URL schemes are not
checked. A path must name an existing file or folder, relative to the page it is on; an anchor
must be the GitHub slug of a heading on the page it points to (lowercase, punctuation other than
'-' and '_' dropped, spaces to '-', a repeated heading gets -1, -2, ...). A link's text may wrap
over lines. Indented (4-space) code blocks are read as prose: a link-shaped text in one is checked.
A failure names the file and line, the link and what is wrong with it.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

FENCE = re.compile(r"^\s*(```|~~~)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1", re.S)
# [text](target) or ![alt](target): text with brackets nested one level at most and no blank line
# (it may wrap), the target up to the first space (an optional "title" follows) or ")".
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*?\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def markdown_files(root: Path = ROOT) -> list[Path]:
    """README.md and every markdown file under docs/."""
    return [root / "README.md", *sorted((root / "docs").glob("**/*.md"))]


def _prose(text: str) -> list[str]:
    """The file's lines with fenced code blocks blanked (so line numbers stay)."""
    out, fence = [], None
    for line in text.splitlines():
        m = FENCE.match(line)
        if m and (fence is None or m.group(1) == fence):
            fence = m.group(1) if fence is None else None
            out.append("")
        else:
            out.append("" if fence else line)
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading's text."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text stays, its target goes
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """The anchors of a markdown file's headings, duplicates numbered as GitHub numbers them."""
    seen: dict[str, int] = {}
    out = set()
    for line in _prose(path.read_text(encoding="utf-8")):
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path):
    """(line number, target) of every link outside code; a link's text may wrap over lines."""
    text = "\n".join(_prose(path.read_text(encoding="utf-8")))
    for para in re.finditer(r"(?:.+\n?)+", text):  # neither a link nor inline code spans a blank line
        prose = INLINE_CODE.sub(lambda m: "\n" * m.group(0).count("\n"), para.group(0))  # same lines
        first = text.count("\n", 0, para.start()) + 1
        for m in LINK.finditer(prose):
            yield first + prose.count("\n", 0, m.start()), m.group(1)


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """One message per link of ``path`` that does not resolve: file:line, the link, what is wrong."""
    problems = []
    cache: dict[Path, set[str]] = {}
    where = path.relative_to(root) if path.is_relative_to(root) else path
    for line, target in links(path):
        if not target or SCHEME.match(target):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            problems.append(f"{where}:{line}: ({target}): {file_part} does not exist")
            continue
        if not anchor:
            continue
        if dest.is_dir() or dest.suffix.lower() != ".md":
            problems.append(f"{where}:{line}: ({target}): an anchor on {file_part}, which is not a markdown file")
            continue
        if dest not in cache:
            cache[dest] = anchors(dest)
        if anchor not in cache[dest]:
            page = file_part or "this page"
            problems.append(f"{where}:{line}: ({target}): {page} has no heading with anchor #{anchor}")
    return problems


def test_markdown_links_resolve():
    files = markdown_files()
    assert (ROOT / "README.md") in files and len(files) > 1
    problems = [p for f in files for p in broken_links(f)]
    assert not problems, "broken links:\n" + "\n".join(problems)


def test_every_docs_page_is_linked_from_the_readme():
    readme = ROOT / "README.md"
    linked = {(readme.parent / t.partition("#")[0]).resolve() for _, t in links(readme) if not SCHEME.match(t)}
    pages = sorted((ROOT / "docs").glob("*.md"))
    assert pages, "no docs pages"
    missing = [str(p.relative_to(ROOT)) for p in pages if p.resolve() not in linked]
    assert not missing, f"docs pages the README does not link: {missing}"


def test_slug_matches_github():
    assert slug("The closed-loop experiment: `python evaluate.py`") == "the-closed-loop-experiment-python-evaluatepy"
    assert slug("Search settings, tuned: `python benchmarks/bench_tuning.py`") == (
        "search-settings-tuned-python-benchmarksbench_tuningpy")
    assert slug("The object family: beyond the paper's block") == "the-object-family-beyond-the-papers-block"
    assert slug("A planner that looks further (issue 17)") == "a-planner-that-looks-further-issue-17"


def test_checker_finds_a_broken_link_and_a_broken_anchor(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n\n## Part\n\n## Part\n")
    (tmp_path / "fig.png").write_bytes(b"")
    page = tmp_path / "page.md"
    page.write_text(
        "# Top: it's *here*\n\n"
        "[ok](other.md) [ok](other.md#part) [ok](other.md#part-1) [ok](#top-its-here) ![ok](fig.png)\n"
        "[web](https://example.com/none) `[code](missing.md)`\n"
        "```\n[in a fence](missing.md)\n```\n"
        "[gone](missing.md)\n"
        "[bad anchor](other.md#nowhere)\n"
        "![gone](img/none.png)\n"
        "[bad here](#part)\n"
        "[dup too far](other.md#part-2)\n"
        "a link whose text [wraps\nover a line](gone.md) and `code that\nwraps [x](nope.md)`\n")
    problems = broken_links(page, root=tmp_path)
    assert len(problems) == 6, problems
    assert problems[0] == "page.md:8: (missing.md): missing.md does not exist"
    assert problems[1] == "page.md:9: (other.md#nowhere): other.md has no heading with anchor #nowhere"
    assert "img/none.png does not exist" in problems[2]
    assert problems[3] == "page.md:11: (#part): this page has no heading with anchor #part"
    assert "#part-2" in problems[4]
    assert problems[5] == "page.md:13: (gone.md): gone.md does not exist"
