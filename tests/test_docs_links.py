"""Every relative link of the documentation resolves, and docs/README.md indexes every docs page.

Pages checked: README.md, every ``docs/**/*.md`` and ``experiments/README.md``. For each markdown link
``[text](target)`` and image ``![alt](target)`` outside code (fenced blocks and inline code spans;
``http:``, ``https:`` and ``mailto:`` targets skipped): the target file or folder exists relative to the
page (inside the repository), and a ``#anchor`` (on the same page or on another ``.md`` page) is one of
that page's heading anchors, computed as GitHub computes them: the heading's text (links and code
reduced to their text) in lower case, every character that is not a letter, digit, space, hyphen or
underscore dropped, spaces turned into hyphens; a repeated anchor gets ``-1``, ``-2``, ... Headings
inside fenced code blocks are not headings. No network, no imports of the toolkit: a fraction of a second.
"""
from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DOCS = REPO_ROOT / "docs"
DOCS_INDEX = DOCS / "README.md"

FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
ATX_HEADING = re.compile(r"^ {0,3}(#{1,6})(?:[ \t]+(.*?))?[ \t]*$")
SETEXT_UNDERLINE = re.compile(r"^ {0,3}(=+|-+)[ \t]*$")
CODE_SPAN = re.compile(r"(?<!`)(`+)(?!`)(.+?)(?<!`)\1(?!`)", re.S)
# [text](target) or ![alt](target), optionally with a title: [text](target "title")
LINK = re.compile(r"!?\[((?:[^\[\]]|\[[^\[\]]*\])*)\]\(\s*(<[^>]*>|[^\s()]*)(?:\s+(?:\"[^\"]*\"|'[^']*'))?\s*\)")
HTML_ANCHOR = re.compile(r"<a\s[^>]*\b(?:name|id)=\"([^\"]+)\"", re.I)
EXTERNAL = re.compile(r"^(?:https?|mailto):", re.I)


def pages() -> list[Path]:
    """The pages whose links are checked: README.md, docs/**/*.md, experiments/README.md (those that exist)."""
    found = [REPO_ROOT / "README.md", *sorted(DOCS.rglob("*.md")), REPO_ROOT / "experiments" / "README.md"]
    return [page for page in found if page.is_file()]


def blank_code(text: str) -> str:
    """``text`` with fenced code blocks and inline code spans replaced by spaces (newlines kept, so that
    offsets and line numbers stay those of the page)."""
    out, fence = [], None
    for line in text.split("\n"):
        match = FENCE.match(line)
        if fence is None and match:
            fence = match.group(1)
            out.append(" " * len(line))
        elif fence is not None:
            if match and match.group(1)[0] == fence[0] and len(match.group(1)) >= len(fence) \
                    and not line.strip().lstrip(fence[0]):
                fence = None
            out.append(" " * len(line))
        else:
            out.append(line)
    return CODE_SPAN.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), "\n".join(out))


def heading_text(markdown: str) -> str:
    """The rendered text of a heading's markdown: links and images reduced to their text, code spans to
    their content."""
    text = LINK.sub(lambda m: m.group(1), markdown)
    return CODE_SPAN.sub(lambda m: m.group(2), text)


def slug(text: str) -> str:
    """GitHub's anchor of a heading with this rendered text (before the -1, -2 suffixes of repeats)."""
    kept = "".join(c for c in text.strip().lower() if c.isalnum() or c in " -_")
    return kept.replace(" ", "-")


def headings(text: str) -> list[str]:
    """The headings of a markdown page in order (ATX and setext), not those inside fenced code blocks."""
    found, fence, previous = [], None, ""
    for line in text.split("\n"):
        match = FENCE.match(line)
        if fence is not None:
            if match and match.group(1)[0] == fence[0] and len(match.group(1)) >= len(fence) \
                    and not line.strip().lstrip(fence[0]):
                fence = None
            previous = ""
            continue
        if match:
            fence, previous = match.group(1), ""
            continue
        atx = ATX_HEADING.match(line)
        if atx:
            content = re.sub(r"(?:^|[ \t]+)#+$", "", atx.group(2) or "")  # an optional closing sequence
            found.append(content.strip())
            previous = ""
            continue
        if SETEXT_UNDERLINE.match(line) and previous.strip() and not re.match(r"^ {0,3}([-*+>|]|\d+[.)])", previous):
            found.append(previous.strip())
            previous = ""
            continue
        previous = line
    return found


def anchors(text: str) -> set[str]:
    """Every anchor of a page: one per heading the GitHub way (repeats suffixed -1, -2, ...), plus the
    explicit ``<a name=...>`` / ``id=...`` anchors."""
    seen: dict[str, int] = {}
    result = set()
    for heading in headings(text):
        base = slug(heading_text(heading))
        if base in seen:
            seen[base] += 1
            result.add(f"{base}-{seen[base]}")
        else:
            seen[base] = 0
            result.add(base)
    result.update(HTML_ANCHOR.findall(blank_code(text)))
    return result


def links(text: str) -> list[tuple[int, str]]:
    """(line number, target) of every link and image of a page outside code."""
    found = []
    for match in LINK.finditer(blank_code(text)):
        target = match.group(2)
        if target.startswith("<") and target.endswith(">"):
            target = target[1:-1]
        found.append((text.count("\n", 0, match.start()) + 1, target))
    return found


_ANCHORS: dict[Path, set[str]] = {}


def page_anchors(path: Path) -> set[str]:
    if path not in _ANCHORS:
        _ANCHORS[path] = anchors(path.read_text(encoding="utf-8"))
    return _ANCHORS[path]


def broken_links(page: Path) -> list[str]:
    """One line per link of ``page`` that does not resolve: 'page:line: target: why'."""
    problems = []
    name = page.relative_to(REPO_ROOT).as_posix()
    for line, target in links(page.read_text(encoding="utf-8")):
        if EXTERNAL.match(target):
            continue
        where = f"{name}:{line}: ({target})"
        if not target:
            problems.append(f"{where}: empty link target")
            continue
        path_part, _, anchor = target.partition("#")
        path_part, anchor = unquote(path_part), unquote(anchor)
        if not path_part:
            resolved = page
        elif path_part.startswith("/"):
            resolved = (REPO_ROOT / path_part.lstrip("/")).resolve()
        else:
            resolved = (page.parent / path_part).resolve()
        if resolved != REPO_ROOT and REPO_ROOT not in resolved.parents:
            problems.append(f"{where}: points outside the repository")
            continue
        if not resolved.exists():
            problems.append(f"{where}: no such file or folder {resolved.relative_to(REPO_ROOT).as_posix()}")
            continue
        if anchor and resolved.is_file() and resolved.suffix == ".md" and anchor not in page_anchors(resolved):
            problems.append(f"{where}: no heading with anchor #{anchor} in {resolved.relative_to(REPO_ROOT).as_posix()}")
    return problems


# ---- the rules themselves ----------------------------------------------------------------------------

def test_slug_is_githubs():
    assert slug("Quick start") == "quick-start"
    assert slug(heading_text("A stronger self-supervised loss (`--loss-preset`)")) == \
        "a-stronger-self-supervised-loss---loss-preset"
    assert slug(heading_text("Does the photometric term earn its place? (`experiments/photometric_signal.py`)")) == \
        "does-the-photometric-term-earn-its-place-experimentsphotometric_signalpy"
    assert slug(heading_text("Table 3 ([results/table3.md](results/table3.md))")) == "table-3-resultstable3md"
    assert slug("The network at KITTI's 352 x 1216 (idle machine, load average 1.4-2.1)") == \
        "the-network-at-kittis-352-x-1216-idle-machine-load-average-14-21"
    assert slug("Sparse — dense") == "sparse--dense"


def test_anchors_count_repeats_and_skip_code():
    text = ("# Results\n\n## static\n\n```bash\n# static\n## Results\n```\n\n### static\n\n"
            "## Results ##\n\nSetext\n------\n\n| a |\n| --- |\n")
    assert headings(text) == ["Results", "static", "static", "Results", "Setext"]
    assert anchors(text) == {"results", "static", "static-1", "results-1", "setext"}


def test_links_skip_code_and_read_titles():
    text = ("[a](a.md) `[b](b.md)` ![c](img/c.png \"title\")\n```\n[d](d.md)\n```\n"
            "[`e.py`](../e.py#L1) [f](<g h.md>) [x [y] z](#k)\n")
    assert links(text) == [(1, "a.md"), (1, "img/c.png"), (5, "../e.py#L1"), (5, "g h.md"), (5, "#k")]


# ---- the documentation ------------------------------------------------------------------------------

@pytest.mark.parametrize("page", pages(), ids=lambda p: p.relative_to(REPO_ROOT).as_posix())
def test_relative_links_resolve(page: Path):
    problems = broken_links(page)
    assert not problems, "broken links:\n" + "\n".join(problems)


def test_docs_index_lists_every_docs_page():
    assert DOCS_INDEX.is_file(), "docs/README.md (the index of the docs pages) is missing"
    linked = set()
    for _, target in links(DOCS_INDEX.read_text(encoding="utf-8")):
        path_part = unquote(target.partition("#")[0])
        if path_part and not EXTERNAL.match(target):
            linked.add((DOCS_INDEX.parent / path_part).resolve())
    missing = [p.relative_to(REPO_ROOT).as_posix() for p in sorted(DOCS.rglob("*.md"))
               if p != DOCS_INDEX and p.resolve() not in linked]
    assert not missing, "docs/README.md does not link: " + ", ".join(missing)
