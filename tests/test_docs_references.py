"""The project explains the paper in its own files (issue 14, item 4).

* No tracked file names a document outside the repository: the working notes or the design
  document the project was built from, or a ``shared`` folder next to the checkout.
* Every ``docs/paper.md §x`` / ``docs/paper.md Ix`` reference resolves to a section heading /
  a row of the inconsistency table of ``docs/paper.md``.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "docs" / "paper.md"
# spelled in pieces so that this file does not match itself
OUTSIDE = re.compile("PAPER" + "_NOTES" + "|" + "DESIGN" + r"\.md" + "|" + r"(?<![\w.-])(?:\.\./)*shared" + "/")
REF = re.compile(r"docs/paper\.md\s+(§\d+(?:\.\d+[a-z]?)?|I\d+b?)")


def _tracked() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git checkout")
    files = [ROOT / p for p in out.decode().split("\0") if p]
    return [f for f in files if f.is_file()]


def _text(f: Path) -> str | None:
    try:
        return f.read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError):
        return None  # binary files


def test_no_file_points_outside_the_project():
    files = _tracked()
    assert PAPER in files, "docs/paper.md must be tracked"
    bad = []
    for f in files:
        text = _text(f)
        if text is None:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if OUTSIDE.search(line):
                bad.append(f"{f.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert not bad, "references outside the project:\n" + "\n".join(bad)


def _anchors() -> set[str]:
    text = PAPER.read_text(encoding="utf-8")
    out = {"§" + m.group(1) for m in re.finditer(r"^#{2,3} (\d+(?:\.\d+[a-z]?)?)[. ]", text, re.M)}
    out |= {m.group(1) for m in re.finditer(r"^\| (I\d+b?) \|", text, re.M)}
    return out


def test_paper_has_the_numbering_the_code_cites():
    anchors = _anchors()
    # the numbering of the notes it replaces: sections 0-7 with their subsections, I1-I17
    for a in ["§0", "§1.1", "§1.8", "§2", "§3.3", "§4.4", "§5", "§6.8", "§7.1", "§7.2b", "§7.3"]:
        assert a in anchors, a
    for i in list(range(1, 18)) + ["1b"]:
        assert f"I{i}" in anchors, i


def test_every_reference_resolves():
    anchors = _anchors()
    missing = []
    for f in _tracked():
        text = _text(f)
        if text is None:
            continue
        for m in REF.finditer(text):
            ref = m.group(1)
            if ref not in anchors:
                line = text[: m.start()].count("\n") + 1
                missing.append(f"{f.relative_to(ROOT)}:{line}: docs/paper.md {ref}")
    assert not missing, "references to sections docs/paper.md does not have:\n" + "\n".join(missing)
