"""Every relative link in README.md and docs/ resolves: its file exists and its #anchor is a heading there.

Links are read by a Markdown parser (markdown-it-py, CommonMark), so a link inside a code span or block
is not a link, and reference-style links count. Anchors are the ids GitHub gives headings (its slugger:
the heading's text, lower-cased, punctuation except `-` and `_` dropped, each space a `-`, a repeated
heading suffixed `-1`, `-2`, ...). Checked once against github-slugger 2.0.0 itself (npm, the slugger
GitHub's renderer is modelled on): the same anchor for all 84 headings of README.md and docs/.
"""

from __future__ import annotations

import unicodedata
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest
from markdown_it import MarkdownIt

REPO = Path(__file__).resolve().parents[2]
PAGES = [REPO / "README.md"] + sorted((REPO / "docs").glob("*.md"))
_md = MarkdownIt("commonmark")


def slug(text: str) -> str:
    """GitHub's anchor for a heading whose text (as rendered, without markup) is ``text``."""
    kept = []
    for ch in text.lower():
        cat = unicodedata.category(ch)
        if ch in "-_ " or cat[0] in "LNM":
            kept.append(ch)
    return "".join(kept).replace(" ", "-")


def _inline_text(token) -> str:
    return "".join(c.content for c in token.children or [] if c.type in ("text", "code_inline", "html_inline"))


def anchors(page: Path) -> set[str]:
    tokens = _md.parse(page.read_text())
    seen: dict[str, int] = {}
    out = set()
    for i, tok in enumerate(tokens):
        if tok.type == "heading_open":
            base = slug(_inline_text(tokens[i + 1]))
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(page: Path) -> list[str]:
    out = []

    def walk(tokens):
        for tok in tokens:
            if tok.type == "link_open":
                out.append(tok.attrs.get("href", ""))
            elif tok.type == "image":
                out.append(tok.attrs.get("src", ""))
            if tok.children:
                walk(tok.children)

    walk(_md.parse(page.read_text()))
    return out


def broken_links(page: Path) -> list[str]:
    """The relative links of ``page`` that do not resolve, each with the reason."""
    bad = []
    for href in links(page):
        url = urlparse(href)
        if url.scheme or href.startswith("//"):
            continue  # an absolute URL: not this repository's to keep
        target = (page.parent / unquote(url.path)).resolve() if url.path else page
        if not target.exists():
            bad.append(f"{href}: no such file {target}")
        elif url.fragment:
            if target.suffix != ".md":
                bad.append(f"{href}: an anchor into a file that is not Markdown")
            elif unquote(url.fragment) not in anchors(target):
                bad.append(f"{href}: no heading with the anchor #{url.fragment} in {target.name}")
    return bad


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(page):
    assert broken_links(page) == []


def test_pages_are_found_and_link_to_each_other():
    assert {p.name for p in PAGES} >= {"README.md", "api.md", "deployment.md", "sdk.md", "testing.md"}
    assert sum(len(links(p)) for p in PAGES) > 50


def test_slug_matches_githubs():
    assert slug("Reliability suite (tests/reliability/, bench/)") == "reliability-suite-testsreliability-bench"
    assert slug("Web demo (GET /)") == "web-demo-get-"
    assert slug("Binary layout (application/x-silica, for a C++ robot)") == "binary-layout-applicationx-silica-for-a-c-robot"
    assert slug("On a slow link: the in-flight window, lean uplinks") == "on-a-slow-link-the-in-flight-window-lean-uplinks"
    assert slug("serve_overhead.py — what it costs") == "serve_overheadpy--what-it-costs"


def test_a_broken_link_or_anchor_is_found(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n\n## Same\n\n## Same\n")
    page = tmp_path / "page.md"
    page.write_text("# Title `code`\n\n[ok](other.md#same-1) [ok](#title-code) [ok](other.md)\n"
                    "[gone](missing.md) [bad anchor](other.md#nope) [self](#nope) `[in code](missing2.md)`\n\n"
                    "[ref]: other.md#same-2\n\nsee [it][ref]\n")
    bad = broken_links(page)
    assert len(bad) == 4, bad
    assert [b.split(":")[0] for b in bad] == ["missing.md", "other.md#nope", "#nope", "other.md#same-2"]
