"""The written docs: README.md and docs/**/*.md. Every relative link and image resolves, anchors name headings that
exist (GitHub's slugs), no heading is over 100 characters, and the README is a front page (at most 250 lines, its
first code block the two commands)."""

import glob
import os
import re
import urllib.parse

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")
DOC_FILES = [README] + sorted(glob.glob(os.path.join(ROOT, "docs", "**", "*.md"), recursive=True))
TWO_COMMANDS = ["pip install -r requirements.txt && python rankirl_rank.py --env hopper",
                "pytest -n auto --dist loadfile"]

FENCE = re.compile(r"^\s*(```|~~~)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
# [text](target) and ![alt](target), an optional "title" after the target; the text may hold `code` and brackets
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^()\s<>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_DEFINITION = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")


def prose_lines(text: str, blank_code: bool = True):
    """(line number, line) outside fenced code blocks, with inline code spans blanked out unless blank_code is False."""
    in_fence = False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            in_fence = not in_fence
        elif not in_fence:
            yield number, re.sub(r"`[^`]*`", lambda m: " " * len(m.group()), line) if blank_code else line


def headings(text: str) -> list:
    """The headings' texts (ATX style, outside fenced code blocks), in order, inline code kept."""
    return [m.group(2) for _, line in prose_lines(text, blank_code=False) if (m := HEADING.match(line))]


def github_slug(heading: str) -> str:
    """GitHub's anchor for a heading: its rendered text lower-cased, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link renders as its text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "").replace("*", "")
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def anchors(path: str) -> set:
    """Every heading's slug in a markdown file, repeats numbered -1, -2, ... as GitHub does."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    seen, slugs = {}, set()
    for heading in headings(text):
        slug = github_slug(heading)
        slugs.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
        seen[slug] = seen.get(slug, 0) + 1
    return slugs


def links(text: str):
    """(line number, target) of every inline link, image and reference definition outside code."""
    for number, line in prose_lines(text):
        for m in INLINE_LINK.finditer(line):
            yield number, m.group(1)
        if m := REFERENCE_DEFINITION.match(line):
            yield number, m.group(1)


def broken_links(path: str, root: str = ROOT) -> list:
    """'file:line: target (why)' for each relative link of a markdown file that does not resolve."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    broken = []
    for number, target in links(text):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("//"):
            continue  # http(s):, mailto: and the like: not this test's business
        file_part, _, anchor = target.partition("#")
        where = f"{os.path.relpath(path, root)}:{number}: {target}"
        resolved = os.path.normpath(os.path.join(os.path.dirname(path), urllib.parse.unquote(file_part))) \
            if file_part else path
        if os.path.commonpath([root, resolved]) != root:
            broken.append(f"{where} (outside the repository)")
        elif not os.path.exists(resolved):
            broken.append(f"{where} (no such file)")
        elif anchor and resolved.endswith(".md") and urllib.parse.unquote(anchor).lower() not in anchors(resolved):
            broken.append(f"{where} (no heading with that anchor in {os.path.relpath(resolved, root)})")
    return broken


def test_the_docs_exist():
    for page in ("rankirl.md", "results.md", "speed.md"):
        assert os.path.exists(os.path.join(ROOT, "docs", page)), f"docs/{page} is missing"


@pytest.mark.parametrize("path", DOC_FILES, ids=lambda p: os.path.relpath(p, ROOT))
def test_every_link_resolves(path):
    assert broken_links(path) == []


@pytest.mark.parametrize("path", DOC_FILES, ids=lambda p: os.path.relpath(p, ROOT))
def test_no_heading_over_100_characters(path):
    with open(path, encoding="utf-8") as f:
        long = [h for h in headings(f.read()) if len(h) > 100]
    assert long == [], f"{os.path.relpath(path, ROOT)}: headings over 100 characters: {long}"


def test_readme_is_a_front_page():
    with open(README, encoding="utf-8") as f:
        text = f.read()
    assert len(text.splitlines()) <= 250, f"README.md has {len(text.splitlines())} lines (at most 250)"
    first_block = re.search(r"^```[^\n]*\n(.*?)^```", text, re.S | re.M)
    assert first_block, "README.md has no fenced code block"
    commands = [line.strip() for line in first_block.group(1).splitlines() if line.strip()]
    assert commands == TWO_COMMANDS, f"README.md's first code block: {commands}, not the two commands"


def test_a_broken_link_is_caught(tmp_path):
    """The checker itself: a missing file, a missing anchor and a missing image are found; good links are not."""
    os.makedirs(tmp_path / "docs")
    (tmp_path / "docs" / "a.png").write_bytes(b"")
    (tmp_path / "docs" / "page.md").write_text("# A `code` heading: one, two\n## Twice\n## Twice\n")
    text = ("# Top\n[ok](docs/page.md) [ok](docs/page.md#a-code-heading-one-two) [ok](docs/page.md#twice-1)\n"
            "![ok](docs/a.png) [ok](#top) [web](https://example.org/x) `[code](not/checked.md)`\n"
            "[bad](docs/missing.md) [bad](docs/page.md#nowhere) ![bad](docs/b.png) [bad](#bottom)\n"
            "```\n[in a code block](not/checked.md)\n```\n")
    (tmp_path / "README.md").write_text(text)
    found = broken_links(str(tmp_path / "README.md"), root=str(tmp_path))
    assert [entry.split(": ", 1)[1].split(" (")[0] for entry in found] == [
        "docs/missing.md", "docs/page.md#nowhere", "docs/b.png", "#bottom"]


GRID_BLOCK = re.compile(r"^<!-- grid\.py results: (\S+) -->\n(.*?)^<!-- end of grid\.py results -->", re.S | re.M)


def stale_result_blocks(path: str) -> list:
    """'file: results path (why)' for each grid.py results block whose table is not its results.md's first table."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    stale = []
    for m in GRID_BLOCK.finditer(text):
        source = os.path.join(os.path.dirname(path), m.group(1))
        if not os.path.isfile(source):
            stale.append(f"{os.path.basename(path)}: {m.group(1)} (no such file)")
            continue
        with open(source, encoding="utf-8") as f:
            lines = f.read().splitlines()
        start = next((i for i, line in enumerate(lines) if line.startswith("|")), len(lines))
        table = lines[start:next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))]
        if not table or m.group(2).splitlines() != table:
            stale.append(f"{os.path.basename(path)}: {m.group(1)} (not its first table; rerun its grid.py command "
                         "with --results-only --readme)")
    return stale


@pytest.mark.parametrize("path", DOC_FILES, ids=lambda p: os.path.relpath(p, ROOT))
def test_results_tables_are_the_grids_own(path):
    assert stale_result_blocks(path) == []


def test_readme_shows_a_grids_results():
    with open(README, encoding="utf-8") as f:
        assert GRID_BLOCK.search(f.read()), "README.md has no grid.py results block"


def test_a_stale_results_table_is_caught(tmp_path):
    (tmp_path / "results.md").write_text("# Results\n\nintro\n\n| a | b |\n|---|---|\n| x | 1.0 |\n\n| other |\n")
    block = "<!-- grid.py results: results.md -->\n{}<!-- end of grid.py results -->\n"
    (tmp_path / "README.md").write_text(block.format("| a | b |\n|---|---|\n| x | 1.0 |\n"))
    assert stale_result_blocks(str(tmp_path / "README.md")) == []
    (tmp_path / "README.md").write_text(block.format("| a | b |\n|---|---|\n| x | 2.0 |\n"))
    assert stale_result_blocks(str(tmp_path / "README.md")) == [
        "README.md: results.md (not its first table; rerun its grid.py command with --results-only --readme)"]
    (tmp_path / "README.md").write_text(block.format("").replace("results.md", "gone.md", 1))
    assert stale_result_blocks(str(tmp_path / "README.md")) == ["README.md: gone.md (no such file)"]
