# SPDX-License-Identifier: Apache-2.0
"""References in the repository's own files stay inside the repository.

Reference: the project's rule that code and documents cite papers (by author and year, collected in
``docs/references.md``) or documents of this repository, never documents or paths outside it: a reader of a
clone has only the clone. Checked exactly, as text, on every tracked source and document file (``*.py``,
``*.md``, ``*.toml``, ``*.sh``, ``*.ipynb``): no mention of the planning documents that lived outside the
repository (unless a file of that name is in the repository), no ``shared/spec`` or ``shared/reference`` path,
and no relative ``../`` path that leaves the repository from the file's directory. Every relative markdown link of
``README.md`` and ``docs/*.md`` resolves to an existing file inside the repository, and a ``#anchor`` on a
markdown target names one of its headings.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SUFFIXES = (".py", ".md", ".toml", ".sh", ".ipynb")
#: Directories never scanned when the file list cannot come from git (build outputs, environments, runs).
UNTRACKED_DIRS = {".git", ".venv", ".ci-venv", "runs", "build", "__pycache__", ".pytest_cache", ".ruff_cache", ".gpu"}

#: Documents that lived outside the repository, as regular expressions. Hyphenated names are matched with or
#: without ``.md`` (they were cited as "name section 1.2"); common words only with it.
OUTSIDE_DOCS = {
    "verification-data.md": r"verification-data",
    "paper-case.md": r"paper-case",
    "prior-art.md": r"prior-art",
    "warp-notes.md": r"warp-notes",
    "interfaces.md": r"\binterfaces\.md",
    "architecture.md": r"\barchitecture\.md",
}
#: Paths outside the repository (the shared planning area).
OUTSIDE_PATHS = r"shared/spec|shared/reference"
RELATIVE_UP = re.compile(r"(?:\.\./)+[A-Za-z0-9_.-]*")
LINK = re.compile(r"!?\[[^\]]*\]\(\s*([^)\s]+)(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def _untracked_dir(p: Path) -> bool:
    parts = p.relative_to(ROOT).parts[:-1]
    return bool(set(parts) & UNTRACKED_DIRS) or any(part.endswith(".egg-info") for part in parts)


def tracked_files() -> list[Path]:
    """The repository's tracked files with the checked suffixes (``git ls-files``; without git, a walk of the tree
    that leaves out the ignored build and run directories)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, text=True, timeout=60
        ).stdout
        files = [ROOT / p for p in out.split("\0") if p]
    except (OSError, subprocess.SubprocessError):
        files = [p for p in ROOT.rglob("*") if p.is_file() and not _untracked_dir(p)]
    return sorted(p for p in files if p.suffix in SUFFIXES and p.is_file())


FILES = tracked_files()
# This file names the outside documents in order to find them.
SCANNED = [p for p in FILES if p != Path(__file__).resolve()]
TRACKED_NAMES = {p.name for p in FILES}


def test_file_list_is_the_repository():
    """The scan sees the repository (README, docs, package, tests), so an empty list cannot pass silently."""
    rel = {p.relative_to(ROOT).as_posix() for p in FILES}
    assert {"README.md", "docs/references.md", "sqwarp/__init__.py", "pyproject.toml"} <= rel


@pytest.mark.parametrize("name", sorted(OUTSIDE_DOCS))
def test_no_outside_documents_cited(name: str):
    """No tracked file mentions a document kept outside the repository (papers are cited instead, see
    docs/references.md); a name is allowed once the repository has a file of that name."""
    if name in TRACKED_NAMES:
        pytest.skip(f"{name} is in the repository")
    pattern = re.compile(OUTSIDE_DOCS[name])
    hits = [
        f"{p.relative_to(ROOT)}:{i}: {line.strip()[:100]}"
        for p in SCANNED
        for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
        if pattern.search(line)
    ]
    assert not hits, f"mentions of {name}, which is not in the repository:\n" + "\n".join(hits)


def test_no_paths_outside_the_repository():
    """No tracked file names the shared planning area or a ``../`` path that leaves the repository when resolved
    from the file's own directory."""
    outside = re.compile(OUTSIDE_PATHS)
    hits = []
    for p in SCANNED:
        for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            if outside.search(line):
                hits.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
            for m in RELATIVE_UP.finditer(line):
                target = (p.parent / m.group(0)).resolve()
                if not target.is_relative_to(ROOT):
                    hits.append(f"{p.relative_to(ROOT)}:{i}: {m.group(0)} leaves the repository")
    assert not hits, "paths outside the repository:\n" + "\n".join(hits)


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    text = FENCE.sub("", md.read_text())
    return {_slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, re.M)}


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


@pytest.mark.parametrize("md", DOCS, ids=[p.relative_to(ROOT).as_posix() for p in DOCS])
def test_markdown_links_resolve(md: Path):
    """Every relative link (and image) of the page points to an existing file inside the repository; an anchor on
    a markdown target is one of that page's headings. Links with a scheme (https:, mailto:) are not checked."""
    text = FENCE.sub("", md.read_text())
    bad = []
    for m in LINK.finditer(text):
        target = m.group(1)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (md.parent / path).resolve() if path else md
        if not dest.is_relative_to(ROOT) or not dest.exists():
            bad.append(f"{target}: no such file in the repository")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading '{anchor}' in {dest.relative_to(ROOT)}")
    assert not bad, f"broken links in {md.relative_to(ROOT)}:\n" + "\n".join(bad)
