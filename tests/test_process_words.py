"""Committed text speaks to users: no words about how the project was made.

Every git-tracked text file is searched for references to the project's own bookkeeping (issue
and session numbers, a machine it was made on, documents outside the repository); a hit fails
naming ``file:line``. The thesis is cited by its sections and equation numbers instead.
"""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Spelled in pieces so that this file does not match itself.
PATTERNS = {
    "an issue number": re.compile(r"\b[Ii]ssues? #?\d+"),
    "a session number": re.compile(r"\b[Ss]ession \d+"),
    "the machine it was made on": re.compile(r"\b[Dd]evelopment " + "machines?"),
    "a reference to the spec": re.compile(r"\bSP" + r"EC\b"),
    "a reference to the design notes": re.compile(r"\bDES" + r"IGN\b"),
    "a path outside the repository": re.compile(r"\.\./sh" + r"ared"),
    "a first-person work log": re.compile(r"\bI enq" + r"ueued\b"),
}
#: Tests read the MADP problem files beside the checkout, and say so.
ALLOWED = [(re.compile(r"^tests/"), re.compile(r"\.\./sh" + r"ared/problems"))]


def _tracked_files() -> list[str]:
    try:
        listed = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60
        )
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [name for name in listed.stdout.decode().split("\0") if name]


def _text(path: Path) -> str | None:
    """The file's text, or None for a binary file (or one that is gone)."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    if b"\0" in data[:8192]:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _allowed(name: str, line: str, match: re.Match) -> bool:
    return any(
        where.search(name) and what.match(line, match.start())
        for where, what in ALLOWED
    )  # fmt: skip


def find_process_words(names: list[str]) -> list[str]:
    """``file:line: what (the line)`` for every hit in the named files."""
    hits = []
    for name in names:
        text = _text(ROOT / name)
        if text is None:
            continue
        for number, line in enumerate(text.splitlines(), start=1):
            for what, pattern in PATTERNS.items():
                for match in pattern.finditer(line):
                    if not _allowed(name, line, match):
                        hits.append(f"{name}:{number}: {what}: {line.strip()[:120]}")
    return hits


def test_no_tracked_file_speaks_of_how_the_project_was_made():
    hits = find_process_words(_tracked_files())
    assert not hits, f"{len(hits)} lines:\n" + "\n".join(hits)


def test_the_search_finds_each_pattern_and_allows_the_tests_problem_files(tmp_path):
    samples = [
        "the targets of iss" + "ue 9", "measured in sess" + "ion 24",
        "on the develop" + "ment machine",
        "see SP" + "EC section 3", "as DES" + "IGN says", "read ../sh" + "ared/seeds/x.txt",
        "trial 5 I enq" + "ueued",
    ]  # fmt: skip
    for sample in samples:
        assert any(p.search(sample) for p in PATTERNS.values()), sample
    line = 'PROBLEMS = ROOT.parent / "shared" / "problems"  # ../sh' + "ared/problems"
    match = PATTERNS["a path outside the repository"].search(line)
    assert _allowed("tests/test_dpomdp.py", line, match)
    assert not _allowed("sb3_sigma/cli.py", line, match)
    assert not any(p.search("a tissue 9 and the specification") for p in PATTERNS.values())
