"""The README and docs/ name files of this repository; a clean clone must hold every one of them.

Reports kept under docs/runs/ were once silently dropped by a `runs/` ignore rule, so the docs
linked files that never landed. These tests catch both halves: a named file that is missing, and
one that exists here but that git would not commit.
"""

from __future__ import annotations

import itertools
import os
import pathlib
import re
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

# Markdown link targets, and bare paths that start at one of the repository's top-level folders.
_LINK = re.compile(r"\]\(([^)\s]+)\)")
_PATH = re.compile(r"(?<![\w/.])((?:docs|recipes|studies|benchmarks|droid_rl|envs|tests|\.ci)/[\w./-]*[\w/])")


def named_paths(doc: pathlib.Path) -> list[pathlib.Path]:
    """Every repository path that `doc` links or names, resolved against the repository."""
    text = doc.read_text(encoding="utf-8")
    paths = []
    for match in _LINK.finditer(text):
        target = match.group(1).split("#")[0]
        if target and "://" not in target and not target.startswith("mailto:"):
            paths.append((doc.parent / target).resolve())
    paths += [(ROOT / m.group(1)).resolve() for m in _PATH.finditer(text)]
    return paths


def test_the_path_finder_sees_links_and_bare_paths(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("see [the report](runs/a.md#top), `python recipes/b.py --quick` and "
                   "[a site](https://example.org/c.md); not out/d.md", encoding="utf-8")
    assert named_paths(doc) == [(tmp_path / "runs/a.md").resolve(), (ROOT / "recipes/b.py").resolve()]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_path_a_doc_names_exists(doc):
    # relpath, not relative_to: a link out of the repository (../x) is reported, not a crash
    missing = sorted({os.path.relpath(p, ROOT) for p in named_paths(doc) if not p.exists()})
    assert not missing, f"{doc.name} names files that are not in the repository: {missing}"


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_path_a_doc_names_is_ignored_by_git(doc):
    paths = sorted({p.relative_to(ROOT).as_posix() for p in named_paths(doc) if p.exists() and p.is_relative_to(ROOT)})
    if not paths:
        return
    # check-ignore prints the ignored ones and exits 1 when there are none.
    done = subprocess.run(["git", "check-ignore", "--no-index", *paths], cwd=ROOT,
                          capture_output=True, text=True, check=False)
    assert done.returncode in (0, 1), done.stderr
    assert done.stdout.split() == [], f"{doc.name} names files that git ignores: {done.stdout.split()}"


def test_readme_usage_block_runs():
    """The README's library example runs as written (with fewer iterations)."""
    import re

    text = (ROOT / "README.md").read_text()
    (code,) = re.findall(r"```python\n(.*?)```", text, re.DOTALL)
    assert "iterations=1000" in code
    scope: dict = {}
    exec(code.replace("iterations=1000", "iterations=5"), scope)  # noqa: S102 - our own README
    assert scope["mean"].shape == (5, 2) and scope["actions"].shape == (5,)


def _first_table_after(text: str, heading: str) -> list[str]:
    """The rows of the first Markdown table below ``heading``."""
    rest = text.split(f"\n{heading}\n", 1)[1].splitlines()
    table = itertools.dropwhile(lambda line: not line.startswith("|"), rest)
    return [line.strip() for line in itertools.takewhile(lambda line: line.startswith("|"), table)]


def test_readme_results_table_is_the_kept_reports():
    """The README's results table is the confirmatory run's kept report's "Results at a glance", row for row."""
    report = ROOT / "docs" / "runs" / "protocol_rev3_report" / "report.md"
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "docs/runs/protocol_rev3_report/report.md" in readme
    heading = "## Results at a glance"
    assert _first_table_after(readme, heading) == _first_table_after(report.read_text(encoding="utf-8"), heading)


def test_first_table_after_reads_only_that_table():
    text = "# x\n\n| a |\n|---|\n\n## Results at a glance\n\nsome words\n\n| b | c |\n|---|---|\n| 1 | 2 |\n\n| d |\n"
    assert _first_table_after(text, "## Results at a glance") == ["| b | c |", "|---|---|", "| 1 | 2 |"]


# Section links: a moved or renamed heading must not leave a dead `page.md#anchor` behind.
_HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$")
_HTML_ANCHOR = re.compile(r"<a\s+(?:id|name)=\"([^\"]+)\"")
_MD_LINK_TEXT = re.compile(r"\[([^\]]*)\]\([^)]*\)")
# `docs/<page>.md#<anchor>` named in code, docstrings and prose, resolved against the repository.
_CITED_SECTION = re.compile(r"(?<![\w/.])(docs/[\w./-]*\.md)#([\w-]+)")
_CODE_FOLDERS = ("droid_rl", "envs", "recipes", "studies", "benchmarks", "tests")


def heading_anchors(markdown: str) -> set[str]:
    """The anchors GitHub gives a page's headings (lower case, punctuation dropped, spaces to
    hyphens, a repeated heading suffixed -1, -2, ...), plus explicit `<a id="...">` anchors.
    Lines inside fenced code blocks are not headings."""
    anchors, seen, fenced = set(), {}, False
    for line in markdown.splitlines():
        if line.lstrip().startswith(("```", "~~~")):
            fenced = not fenced
            continue
        m = None if fenced else _HEADING.match(line)
        if m:
            text = _MD_LINK_TEXT.sub(r"\1", m.group(1)).strip().lower()
            slug = re.sub(r"[^\w\- ]", "", text).replace(" ", "-")
            anchors.add(f"{slug}-{seen[slug]}" if slug in seen else slug)
            seen[slug] = seen.get(slug, 0) + 1
    return anchors | set(_HTML_ANCHOR.findall(markdown))


def section_links(doc: pathlib.Path) -> list[tuple[pathlib.Path, str]]:
    """Every (page, anchor) that `doc`'s Markdown links point at; a bare `#x` is `doc` itself."""
    out = []
    for match in _LINK.finditer(doc.read_text(encoding="utf-8")):
        target = match.group(1)
        if "#" not in target or "://" in target or target.startswith("mailto:"):
            continue
        page, anchor = target.split("#", 1)
        path = (doc.parent / page).resolve() if page else doc
        if path.suffix == ".md":
            out.append((path, anchor))
    return out


def test_heading_anchors_follow_github():
    text = ("# The full protocol on revision 2's code (3 seeds, paper sizes)\n"
            "## Long runs: `--cache DIR`\n## 4. The cache: [unit files](x.md)\n## Notes\n## Notes\n"
            "```\n# a comment, not a heading\n```\n<a id=\"kept\"></a>\n")
    assert heading_anchors(text) == {
        "the-full-protocol-on-revision-2s-code-3-seeds-paper-sizes", "long-runs---cache-dir",
        "4-the-cache-unit-files", "notes", "notes-1", "kept"}


def test_section_links_see_relative_and_local_anchors(tmp_path):
    (tmp_path / "sub").mkdir()
    doc = tmp_path / "sub" / "a.md"
    doc.write_text("[x](../b.md#top) [y](#here) [z](c.py#L3) [w](https://e.org/d.md#e) [v](b.md)",
                   encoding="utf-8")
    assert section_links(doc) == [((tmp_path / "b.md").resolve(), "top"), (doc, "here")]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_section_a_doc_links_exists(doc):
    dead = sorted(f"{os.path.relpath(page, ROOT)}#{anchor}" for page, anchor in section_links(doc)
                  if page.exists() and anchor not in heading_anchors(page.read_text(encoding="utf-8")))
    assert not dead, f"{doc.name} links sections that no heading has: {dead}"


def test_every_section_code_and_docs_cite_exists():
    sources = [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")]
    for folder in _CODE_FOLDERS:
        sources += (p for p in (ROOT / folder).rglob("*.py") if p.name != "test_docs.py")
    dead = set()
    for source in sources:
        for page, anchor in _CITED_SECTION.findall(source.read_text(encoding="utf-8")):
            path = ROOT / page
            if not path.exists() or anchor not in heading_anchors(path.read_text(encoding="utf-8")):
                dead.add(f"{source.relative_to(ROOT)}: {page}#{anchor}")
    assert not dead, sorted(dead)
