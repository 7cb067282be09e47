"""Every reference in the code and the docs resolves inside the repository.

A reader of the repository can open what the code cites: paper equations and sections, the
``docs/*.md`` files and the numbered sections of ``docs/reference.md``, and the files of the
repository. Files outside it and issue numbers (neither is in the repository) are never cited.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
#: What the check reads: the packages (code, config, package metadata), the docs, the bench and tools.
SOURCES = sorted(
    p
    for pattern in ("ros_ws/src/**/*.py", "ros_ws/src/**/*.yaml", "ros_ws/src/**/*.xml", "docs/**/*.md",
                    "bench/*.py", "tools/*.py", "README.md", "docker/*")
    for p in REPO.glob(pattern)
    if p.is_file()
)
#: Citations a reader cannot follow: a file outside the repository, an issue number.
UNRESOLVABLE = (
    (re.compile(r"REFERENCE\.md"), "a file outside the repository (cite docs/reference.md)"),
    (re.compile(r"\.\./shared|seeds/cc-isac-paper"), "a file outside the repository"),
    (re.compile(r"\b[Ii]ssues? ?#?\d+\b|\bissue-\d+\b"), "an issue number (not in the repository)"),
)
SECTION_CITE = re.compile(r"(?:docs/)?reference\.md,? (?:sections?|sec\.) ((?:\d+(?:, | and | or |-))*\d+)")
DOC_CITE = re.compile(r"\bdocs/([A-Za-z0-9_/.-]+\.md)\b")


def _text(path: Path) -> str:
    return path.read_text(errors="replace")


def test_the_check_reads_the_code_and_the_docs():
    names = {p.relative_to(REPO).as_posix() for p in SOURCES}
    assert "docs/reference.md" in names and "README.md" in names
    assert any(n.startswith("ros_ws/src/ccisac_bs/ccisac_bs/") for n in names)


@pytest.mark.parametrize("pattern,why", UNRESOLVABLE, ids=["reference-file", "shared", "issue-number"])
def test_nothing_cites_what_the_repository_does_not_hold(pattern, why):
    hits = [
        f"{p.relative_to(REPO)}:{i}: {line.strip()}"
        for p in SOURCES
        if p.name != Path(__file__).name
        for i, line in enumerate(_text(p).splitlines(), 1)
        if pattern.search(line)
    ]
    assert not hits, f"cites {why}:\n" + "\n".join(hits)


def test_every_cited_reference_section_exists():
    sections = set(re.findall(r"^## (\d+)\.", _text(REPO / "docs" / "reference.md"), re.M))
    assert sections, "docs/reference.md has no numbered '## N.' sections"
    missing = []
    for p in SOURCES:
        for i, line in enumerate(_text(p).splitlines(), 1):
            for m in SECTION_CITE.finditer(line):
                for n in re.findall(r"\d+", m.group(1)):
                    if n not in sections:
                        missing.append(f"{p.relative_to(REPO)}:{i}: section {n}")
    assert not missing, f"docs/reference.md has sections {sorted(sections, key=int)}; cited:\n" + "\n".join(missing)


def test_every_cited_doc_exists():
    missing = [
        f"{p.relative_to(REPO)}:{i}: docs/{m.group(1)}"
        for p in SOURCES
        for i, line in enumerate(_text(p).splitlines(), 1)
        for m in DOC_CITE.finditer(line)
        if not (REPO / "docs" / m.group(1)).is_file()
    ]
    assert not missing, "cited docs that do not exist:\n" + "\n".join(missing)
