"""The licence, the citation file and the method page's anchors that code and docs cite."""

from __future__ import annotations

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _pyproject(key: str) -> str:
    """A ``key = "value"`` or ``key = { text = "value" }`` of pyproject.toml's [project] table
    (tomllib is Python 3.11+; the project supports 3.10)."""
    text = (ROOT / "pyproject.toml").read_text()
    m = re.search(rf'^{key} = (?:\{{ text = )?"([^"]+)"', text, re.MULTILINE)
    assert m, key
    return m.group(1)


def test_the_licence_is_the_one_pyproject_declares():
    declared = _pyproject("license")
    text = (ROOT / "LICENSE").read_text()
    assert declared == "MIT" and text.startswith("MIT License")
    assert "Copyright (c) 2026 droid-rl contributors" in text


def test_the_citation_file_names_the_paper_and_this_software():
    yaml = pytest.importorskip("yaml")
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software"
    version = _pyproject("version")
    assert cff["version"] == version and cff["license"] == "MIT"
    paper = cff["preferred-citation"]
    assert paper["title"].startswith("DROID: Learning from Offline Heterogeneous Demonstrations")
    assert paper["year"] == 2023 and "CoRL" in paper["conference"]["name"]
    assert paper["authors"][0]["family-names"] == "Jayanthi"


def _anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for line in markdown.splitlines():
        m = re.match(r"#+ (.*)", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            out.add(slug)
    return out


def test_every_cited_section_of_the_method_page_exists():
    anchors = _anchors((ROOT / "docs" / "method.md").read_text())
    cited = set()
    for folder in ("droid_rl", "envs", "recipes", "docs", "tests", "benchmarks"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".md") and path.is_file():
                cited |= set(re.findall(r"docs/method\.md#([\w-]+)", path.read_text()))
    cited |= set(re.findall(r"method\.md#([\w-]+)", (ROOT / "README.md").read_text()))
    assert {"avril", "droid", "presets", "networks", "cql"} <= anchors
    assert cited and cited <= anchors, sorted(cited - anchors)
