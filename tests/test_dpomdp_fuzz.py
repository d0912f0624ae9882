"""Mutation fuzz test of the ``.dpomdp`` reader.

Random edits of the shared MADP / SDM'Studio problem files (lines deleted, duplicated or swapped,
tokens replaced by other tokens of the file or by junk, random or non-UTF-8 bytes inserted, the
file truncated) must each either load or raise :class:`DpomdpError` with a one-line
``FILE:LINE: message``; any other exception, or a parse that takes too long, is a bug. The
mutants are seeded, so a failure names a mutant that can be rebuilt.
"""

from __future__ import annotations

import itertools
import random
import re
import signal
import time
import traceback
import warnings
from collections import Counter
from pathlib import Path

import pytest

from sb3_sigma.core.dpomdp import DpomdpError, parse_dpomdp, read_dpomdp

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "problems"
SEED = 20240611
N_MUTANTS = 640
LARGE_FILE_BYTES = 20_000  # files above this get one mutant in LARGE_SHARE (they parse slower)
LARGE_SHARE = 19  # coprime with the 10 kinds, so that large files get every kind
PARSE_SECONDS = 5  # per parse, where SIGALRM exists
TOTAL_SECONDS = 60

_TOKEN_RE = re.compile(rb"[^\s:]+")
_LINE_BREAK_RE = re.compile(rb"\r\n|\r|\n")
_BAD_UTF8 = (
    b"\xff",  # never valid
    b"\xfe\xff",
    b"\x80",  # a continuation byte with no lead byte
    b"\xc3",  # a lead byte with no continuation
    b"\xe2\x82",  # a truncated three-byte sequence
    b"\xc0\xaf",  # an overlong encoding of '/'
    b"\xed\xa0\x80",  # a UTF-16 surrogate
    b"\xf8\x88\x80\x80\x80",  # a five-byte form
)
_JUNK = (
    "*",
    ":",
    "",
    "-1",
    "-0",
    "-0.5",
    "-99999999999",
    "99999999999",
    "1e308",
    "1e400",
    "-1e400",
    "1e-400",
    "9" * 5000,  # beyond Python's limit on int() of a digit string
    "0" * 40 + "1",
    "0.5",
    "1.5",
    "+3",
    "1.",
    ".5",
    "1e",
    "nan",
    "inf",
    "uniform",
    "identity",
    "start",
    "T:",
    "O:",
    "R:",
    "reward",
    "cost",
    '"',
    '""',
    '"x y"',
    "#",
    "\t",
    "\x0c",
    "\u2028",
    "é",
)
_KINDS = (
    "delete line",
    "duplicate line",
    "swap lines",
    "token from file",
    "junk token",
    "count",
    "random bytes",
    "truncate",
    "non-UTF-8 bytes",
    "several",
)


class _Timeout(BaseException):
    """A parse ran past PARSE_SECONDS (a BaseException so that no handler in the reader eats
    it)."""


def _content_lines(lines: list[bytes]) -> list[int]:
    """Indices of lines that hold more than a comment (edits of comments rarely matter)."""
    kept = [
        i for i, line in enumerate(lines) if line.strip() and not line.lstrip().startswith(b"#")
    ]
    return kept or list(range(len(lines)))


def _junk(rng: random.Random) -> bytes:
    roll = rng.random()
    if roll < 0.45:
        return rng.choice(_JUNK).encode()
    if roll < 0.6:
        return str(rng.randint(0, 12)).encode()  # small counts and indices
    if roll < 0.7:
        return str(10 ** rng.randint(9, 40) - rng.randint(0, 9)).encode()  # huge counts
    if roll < 0.8:
        return f"{-rng.random() * 10 ** rng.randint(0, 12):.6g}".encode()
    if roll < 0.9:
        return f"{rng.random():.6g}".encode()
    letters = "abcxyz-_.*:+0123456789"
    return "".join(rng.choice(letters) for _ in range(rng.randint(1, 8))).encode()


def _mutate(rng: random.Random, data: bytes, kind: str) -> tuple[bytes, str]:
    """One edit of ``data``: (the mutant, a description of the edit)."""
    lines = data.split(b"\n")
    content = _content_lines(lines)
    if kind == "delete line":
        i = rng.choice(content)
        return b"\n".join(lines[:i] + lines[i + 1 :]), f"line {i + 1} deleted"
    if kind == "duplicate line":
        i = rng.choice(content)
        j = rng.choice((i, rng.randrange(len(lines) + 1)))
        return b"\n".join(lines[:j] + [lines[i]] + lines[j:]), f"line {i + 1} copied to {j + 1}"
    if kind == "swap lines":
        i = rng.choice(content)
        j = rng.choice((min(i + 1, len(lines) - 1), rng.choice(content)))
        lines[i], lines[j] = lines[j], lines[i]
        return b"\n".join(lines), f"lines {i + 1} and {j + 1} swapped"
    if kind in ("token from file", "junk token"):
        offsets = [0, *itertools.accumulate(len(line) + 1 for line in lines)]
        starts = [offsets[i] for i in content]
        tokens = [
            (start + m.start(), start + m.end())
            for i, start in zip(content, starts, strict=True)
            for m in _TOKEN_RE.finditer(lines[i])
        ]
        if not tokens:
            return data, "no token to replace"
        # a third of the edits hit the preamble (counts and names), where the sizes are set
        header = [t for t in tokens if t[0] < starts[min(len(starts) - 1, 12)]] or tokens
        begin, end = rng.choice(header if rng.random() < 0.3 else tokens)
        if kind == "token from file":
            other = rng.choice(tokens)
            new = data[other[0] : other[1]]
        else:
            new = _junk(rng)
        old = data[begin:end]
        description = f"token {old[:30]!r} at byte {begin} replaced by {new[:30]!r}"
        return data[:begin] + new + data[end:], description
    if kind == "count":  # a preamble line (names or a count) becomes one number, often huge
        i = rng.choice(content[:12])
        head, colon, _ = lines[i].partition(b":")
        number = rng.choice((b"0", b"1", b"3", b"99999999999", b"4294967296", _junk(rng)))
        lines[i] = head + b": " + number if colon else number
        return b"\n".join(lines), f"line {i + 1} replaced by {lines[i][:40]!r}"
    if kind == "random bytes":
        at = rng.randrange(len(data) + 1)
        new = bytes(rng.randrange(256) for _ in range(rng.randint(1, 4)))
        return data[:at] + new + data[at:], f"bytes {new!r} inserted at byte {at}"
    if kind == "truncate":
        at = rng.randrange(len(data) + 1)
        return data[:at], f"truncated to {at} bytes"
    if kind == "non-UTF-8 bytes":
        at = rng.randrange(len(data) + 1)
        new = rng.choice(_BAD_UTF8)
        cut = rng.choice((0, 0, len(new)))  # insert, or overwrite as many bytes
        return data[:at] + new + data[at + cut :], f"bytes {new!r} put at byte {at}"
    assert kind == "several", kind
    steps = []
    for _ in range(rng.randint(2, 4)):
        data, step = _mutate(rng, data, rng.choice(_KINDS[:-1]))
        steps.append(step)
    return data, "; ".join(steps)


def mutants(rng: random.Random, files: list[Path], count: int):
    """Yield ``count`` (file, kind, description, mutant bytes); large files are picked less."""
    small = [f for f in files if f.stat().st_size <= LARGE_FILE_BYTES]
    large = [f for f in files if f.stat().st_size > LARGE_FILE_BYTES]
    contents = {f: f.read_bytes() for f in files}
    for number in range(count):
        pool = large if large and (not small or number % LARGE_SHARE == 0) else small
        source = rng.choice(pool)
        kind = _KINDS[number % len(_KINDS)]
        data, description = _mutate(rng, contents[source], kind)
        yield source, kind, description, data


def _parse(path: Path, strict: bool):
    """Read ``path`` with UserWarnings (lenient repairs) suppressed, under a time guard."""
    alarm = hasattr(signal, "SIGALRM")
    if alarm:
        signal.setitimer(signal.ITIMER_REAL, PARSE_SECONDS)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return read_dpomdp(path, strict=strict)
    finally:
        if alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)


def _n_lines(data: bytes) -> int:
    return len(_LINE_BREAK_RE.split(data))


def check_mutant(path: Path, data: bytes) -> tuple[str, str | None]:
    """Write and read one mutant, strictly then (if that fails) leniently.

    :return: (outcome: 'loaded', 'loaded leniently' or 'DpomdpError', a failure or None).
    """
    path.write_bytes(data)
    outcome = "DpomdpError"
    for strict in (True, False):
        try:
            _parse(path, strict)
        except DpomdpError as error:
            message = str(error)
            if "\n" in message or not message.startswith(f"{path}:"):
                return (
                    outcome,
                    f"strict={strict}: message is not one 'FILE:LINE: ...' line: {message!r}",
                )
            if error.line is not None and not 1 <= error.line <= _n_lines(data):
                return outcome, f"strict={strict}: line {error.line} is outside the file: {message}"
            continue
        except _Timeout:
            return outcome, f"strict={strict}: the parse took more than {PARSE_SECONDS} s"
        except Exception as error:  # noqa: BLE001 - any other exception is the bug reported
            frame = traceback.extract_tb(error.__traceback__)[-1]
            where = f"{Path(frame.filename).name}:{frame.lineno} in {frame.name}"
            return outcome, f"strict={strict}: {type(error).__name__} at {where}: {error!s:.200}"
        return ("loaded" if strict else "loaded leniently"), None
    return outcome, None


def _raise_timeout(signum, frame):
    raise _Timeout


@pytest.mark.slow
def test_mutated_problem_files_load_or_raise_dpomdp_error(tmp_path):
    if not SHARED.is_dir():
        pytest.skip(f"the shared problems folder is absent ({SHARED}); nothing to mutate")
    files = sorted(SHARED.rglob("*.dpomdp"))
    if not files:
        pytest.skip(f"the shared problems folder {SHARED} holds no .dpomdp file")
    alarm = hasattr(signal, "SIGALRM")
    previous = signal.signal(signal.SIGALRM, _raise_timeout) if alarm else None
    rng = random.Random(SEED)
    counts: Counter[tuple[str, str]] = Counter()
    failures = []
    started = time.perf_counter()
    try:
        for number, (source, kind, description, data) in enumerate(mutants(rng, files, N_MUTANTS)):
            path = tmp_path / f"mutant{number}_{source.name}"
            outcome, failure = check_mutant(path, data)
            counts[kind, outcome] += 1
            if failure is not None:
                name = source.relative_to(SHARED)
                failures.append(f"mutant {number} of {name} ({kind}: {description}): {failure}")
            path.unlink()
    finally:
        if alarm:
            signal.signal(signal.SIGALRM, previous)
    elapsed = time.perf_counter() - started

    outcomes = ("loaded", "loaded leniently", "DpomdpError")
    print(f"\n{N_MUTANTS} mutants of {len(files)} files in {elapsed:.2f} s (seed {SEED}):")
    for kind in _KINDS:
        print(f"  {kind:16s}" + "".join(f"  {o} {counts[kind, o]:4d}" for o in outcomes))
    totals = Counter()
    for (_, outcome), n in counts.items():
        totals[outcome] += n
    print("  total           " + "".join(f"  {o} {totals[o]:4d}" for o in outcomes))

    assert not failures, f"{len(failures)} mutants failed:\n" + "\n".join(failures[:30])
    assert totals["loaded"] + totals["loaded leniently"] > 0, "no mutant loaded: not testing"
    assert totals["DpomdpError"] > 0, "no mutant raised DpomdpError: not testing"
    assert elapsed < TOTAL_SECONDS, f"{N_MUTANTS} mutants took {elapsed:.1f} s"


def test_a_byte_that_is_not_utf8_names_its_line(tmp_path):
    path = tmp_path / "bad_byte.dpomdp"
    path.write_bytes(b"agents: 2\ndiscount: 1\nvalues: re\xffward\nstates: 2\n")
    with pytest.raises(DpomdpError) as caught:
        read_dpomdp(path)
    message = str(caught.value)
    assert message.startswith(f"{path}:3:"), message
    assert "0xff" in message and "UTF-8" in message and "\n" not in message
    assert caught.value.line == 3


_SMALL = (
    "agents: 2\ndiscount: 1\nvalues: reward\nstates: 2\nstart:\nuniform\n"
    "actions:\n2\n2\nobservations:\n2\n2\nT: * :\nidentity\nO: * :\nuniform\n"
)


@pytest.mark.parametrize(
    ("old", "new", "line", "count"),
    [
        ("states: 2", "states: 99999999999", 4, "99999999999 states"),
        ("actions:\n2\n2", "actions:\n4294967296\n4294967296", 8, "4294967296 actions of agent 0"),
        ("observations:\n2\n2", "observations:\n2\n" + "9" * 5000, 12, "observations of agent 1"),
    ],
)
def test_a_huge_count_is_refused_at_its_line_before_allocating(old, new, line, count):
    text = _SMALL.replace(old, new)
    started = time.perf_counter()
    with pytest.raises(DpomdpError) as caught:
        parse_dpomdp(text, "huge.dpomdp")
    assert time.perf_counter() - started < 1
    message = str(caught.value)
    assert message.startswith(f"huge.dpomdp:{line}: "), message
    assert count in message and "too large" in message


def test_a_long_row_of_integers_ending_in_junk_fails_fast():
    """A row of n integers followed by junk once took 2**n regex steps."""
    text = _SMALL + "R: * : * : * :\n" + "10 " * 60 + "x\n"
    started = time.perf_counter()
    with pytest.raises(DpomdpError, match=r"^junk\.dpomdp:18: expected a number, found 'x'$"):
        parse_dpomdp(text, "junk.dpomdp")
    assert time.perf_counter() - started < 1


def test_numbers_beyond_float_range_are_errors():
    with pytest.raises(DpomdpError, match=r"^inf\.dpomdp:17: expected a reward .*'1e400'$"):
        parse_dpomdp(_SMALL + "R: * : * : * : * : 1e400\n", "inf.dpomdp")
    assert parse_dpomdp(_SMALL + "R: * : * : * : * : -1e300\n").R.min() == -1e300
