"""Reader for the MADP ``.dpomdp`` Dec-POMDP file format.

The grammar is the one MADP documents in its ``example.dpomdp``. A file starts with seven
sections, each exactly once and in this order::

    agents: 2                      (or a list of agent names)
    discount: 1.0
    values: reward                 (or cost: every reward is negated)
    states: 3                      (or a list of state names)
    start:                         (the start distribution, one of:)
    0.5 0.5 0.0                    a vector on the next line, or 'uniform' on the next line;
                                   'start: s1' or 'start: 2' (one state, by name or index);
                                   'start include: s1 2' / 'start exclude: s0' (uniform over
                                   the listed states / over all but the listed states)
    actions:                       one line per agent: a count or a list of names
    listen open-left open-right
    2
    observations:                  one line per agent: a count or a list of names
    hear-left hear-right
    2

followed by any number of ``T:``, ``O:`` and ``R:`` entries, in any order; a later entry
overrides what earlier ones set, and anything never set is 0::

    T: <ja> : <s> : <s'> : p       T: <ja> : <s> :  + a row over s'   T: <ja> :  + an S x S matrix,
                                                    or 'uniform'          'uniform' or 'identity'
    O: <ja> : <s'> : <jo> : p      O: <ja> : <s'> : + a row over jo   O: <ja> :  + an S x JO matrix
                                                    or 'uniform'          or 'uniform'
    R: <ja> : <s> : <s'> : <jo> : r     R: <ja> : <s> : <s'> : + a row over jo
    R: <ja> : <s> :  + an S x JO matrix (rows s', columns jo)

A state is a name, an index or ``*``. A joint action ``<ja>`` (likewise a joint observation
``<jo>``) is a joint index, ``*``, or one component per agent, each a name, an index or ``*``
(``listen *``). Joint indices follow MADP: agent 0 is the most significant digit. Indices start
at 0; agents are numbered from 0 in messages, as everywhere in this package. Where a count is
given instead of names, the names are generated (``s0, s1, ...`` for states, ``a0, ...`` and
``o0, ...`` per agent) and may be used like given ones. Agent names are accepted and dropped.
The expected reward kept in :class:`~sb3_sigma.core.problem.DecPOMDP` is
``R[s, ja] = sum_{s', jo} T[s, ja, s'] O[ja, s', jo] R(s, ja, s', jo)``, computed after the whole
file is read, so it uses the final T and O.

Tolerated beyond MADP's own parser: blank lines; ``#`` comments at the end of a line as well as
on their own (``#`` cannot occur in a name or a number); any whitespace between tokens; a row or
matrix wrapped over several lines (only the total count of numbers is checked); ``uniform`` /
``identity`` on the header line itself (``T: * : uniform``); a missing colon at the end of a
header that is followed by a row or matrix; a start vector on the ``start:`` line. Numbers may
carry a sign and an exponent (``+20``, ``1e-3``). The SDM'Studio dialect is read too: double
quotes around names and keywords are dropped (``"tiger-left"``, ``values: "reward"``,
``T: "*" :``; a quoted name may not contain spaces or colons), and the short reward form
``R: <ja> : <s> : r`` means ``R: <ja> : <s> : * : * : r``.

Errors are one exception type, :class:`DpomdpError`, whose one-line message names the file and
line (``dectiger.dpomdp:42: expected a state name or index, found 'tigr-left'``). Probabilities
must lie in [0, 1]; at the end every ``T[s, ja, :]``, ``O[ja, s', :]`` and the start
distribution must sum to 1 within :data:`~sb3_sigma.core.problem.PROBABILITY_TOLERANCE`; the message
names the joint action by its individual action names, the state, and the last line that set
that row.

Strict and lenient reading. ``strict=True`` (the default) makes every problem an error. MADP's
own ``example.dpomdp`` is a syntax demonstration rather than a valid model (it uses action
index 2 for an agent with two actions, and has rows that do not sum to 1), so with
``strict=False`` two kinds of problem are repaired instead, each reported by one
:class:`UserWarning` naming file and line: (a) an entry with an index out of range is skipped
(an out-of-range state in a start list is dropped; if no start state remains the start is
uniform), and (b) a distribution that does not sum to 1 is renormalised (an all-zero one becomes
uniform). Everything else (unknown names, bad numbers, wrong row lengths, missing or misordered
sections) is an error in both modes.

A file must be UTF-8 text (a byte order mark is allowed); lines end with LF, CR LF or CR,
and those alone are counted in line numbers. A byte that is not UTF-8 is an error naming
its line and column. Numbers must be finite (``1e400`` is an error). Before any array is
allocated, the declared counts are checked: a file whose T and O (and names) together would
hold more than :data:`MAX_ENTRIES` numbers, or would not fit in the memory available, is refused
with an error naming the line of the count that made it too large; so is an ``R:`` entry whose
detailed rewards (depending on s' or jo) would outgrow those limits.
"""

from __future__ import annotations

import codecs
import contextlib
import math
import re
import warnings
from pathlib import Path

import numpy as np

from ..errors import ProblemError, UserError
from .machine import available_memory
from .problem import PROBABILITY_TOLERANCE, DecPOMDP

__all__ = ["MAX_ENTRIES", "DpomdpError", "parse_dpomdp", "read_dpomdp"]

MAX_ENTRIES = 2**31
"""The most numbers the arrays T ``[S, JA, S]`` and O ``[JA, S, JO]`` of one file may hold
together (16 GiB of float64), each name of a state, action or observation counting as
``_NAME_ENTRIES`` numbers; also the most the detailed reward tables may hold. A file that
declares more is refused before anything is allocated."""

# Unambiguous (each number matches one way only), so that a failing match of a long row is
# linear: with '\d+\.?\d*' a row of n integers followed by junk took 2**n steps.
_NUMBER = r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
_NUMBER_RE = re.compile(_NUMBER)
_NUMBER_LINE_RE = re.compile(rf"{_NUMBER}(?:\s+{_NUMBER})*")
_INDEX_RE = re.compile(r"[0-9]+")
_MAX_DIGITS = 30  # an index or count with more significant digits reads as 10**_MAX_DIGITS
_LINE_BREAK_RE = re.compile(r"\r\n|\r|\n")
_LINE_BREAK_BYTES_RE = re.compile(rb"\r\n|\r|\n")
_CHECK_MEMORY_ABOVE = 2**24  # numbers; smaller models are not checked against free memory
_NAME_ENTRIES = 16  # the memory of a name (string, list slot, index entry) in 8-byte numbers
_BYTES_PER_ENTRY = 9  # a float64, and a boolean temporary when the model is validated
_QUOTED_RE = re.compile(r'"([^"]*)"')
_DATA_START = frozenset("0123456789+-.")
_KEYWORDS = ("uniform", "identity")
_START_KEYS = ("start", "start include", "start exclude")
_DATA_FORMS = {"T": (2, 3), "O": (2, 3), "R": (3, 4)}  # field counts of headers before data
_MAX_SUM_WARNINGS = 10  # per distribution kind; the rest are summarised in one more warning
_REWARD_CHUNK = 4_000_000  # floats per chunk when taking the expectation of detailed rewards


class DpomdpError(UserError, ValueError):
    """A ``.dpomdp`` file could not be read.

    ``str(error)`` is one line, ``FILE:LINE: expected X, found 'Y'`` (``FILE: ...`` when no
    line applies, e.g. a row that no entry ever set).

    :param filename: the file name as given to the reader.
    :param line: the 1-based line number, or ``None``.
    :param expected: what the reader expected there.
    :param found: the offending text (``None`` for the end of the file).
    :param message: a complete message replacing ``expected X, found Y``.
    """

    def __init__(
        self,
        filename: str,
        line: int | None,
        expected: str,
        found: str | None,
        message: str | None = None,
    ) -> None:
        self.filename = filename
        self.line = line
        self.expected = expected
        self.found = found
        self._message = message
        where = filename if line is None else f"{filename}:{line}"
        body = message if message is not None else f"expected {expected}, found {_quote(found)}"
        super().__init__(f"{where}: {body}")

    def __reduce__(self):
        args = (self.filename, self.line, self.expected, self.found, self._message)
        return type(self), args


class _SkipEntry(Exception):
    """An entry with an out-of-range index, skipped when reading leniently."""


class _RewardsTooLarge(Exception):
    """The detailed reward tables would outgrow :data:`MAX_ENTRIES` or the memory."""

    def __init__(self, pairs: int, entries: int, reason: str) -> None:
        super().__init__(reason)
        self.pairs, self.entries, self.reason = pairs, entries, reason


def _quote(found: str | None) -> str:
    if found is None:
        return "end of file"
    if len(found) > 60:
        found = found[:57] + "..."
    return f"'{found}'"


def read_dpomdp(path: str | Path, strict: bool = True) -> DecPOMDP:
    """Read a MADP ``.dpomdp`` file into a validated :class:`~sb3_sigma.core.problem.DecPOMDP`.

    :param path: the file.
    :param strict: ``False`` skips out-of-range entries and renormalises distributions that
        do not sum to 1, with a :class:`UserWarning` each, instead of raising (module docstring).
    :raises DpomdpError: the file is malformed (also: not UTF-8, or too large to hold in
        memory); the message names file and line.
    :return: the problem, named after the file stem, with ``source`` the path.
    """
    path = Path(path)
    text = _decode(path.read_bytes(), str(path))
    problem, messages = _Reader(text, str(path), strict).read()
    _emit(messages)
    return problem


def parse_dpomdp(text: str, filename: str = "<string>", strict: bool = True) -> DecPOMDP:
    """Parse the text of a ``.dpomdp`` file (see :func:`read_dpomdp`).

    :param text: the file contents.
    :param filename: the name used in messages, the problem name (its stem) and ``source``.
    :param strict: see :func:`read_dpomdp`.
    :raises DpomdpError: the text is malformed.
    """
    problem, messages = _Reader(text, filename, strict).read()
    _emit(messages)
    return problem


def _emit(messages: list[str]) -> None:
    for message in messages:
        warnings.warn(message, UserWarning, stacklevel=3)


def _decode(data: bytes, filename: str) -> str:
    """The text of a file: UTF-8, after an optional byte order mark.

    :raises DpomdpError: at the line and column of the first byte that is not UTF-8.
    """
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8) :]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        bad = error.start
        breaks = list(_LINE_BREAK_BYTES_RE.finditer(data, 0, bad))
        line_start = breaks[-1].end() if breaks else 0
        column = len(data[line_start:bad].decode("utf-8", errors="replace")) + 1
        message = (
            f"the file is not UTF-8 text (byte 0x{data[bad]:02x} at column {column}); "
            "save the file as UTF-8"
        )
        raise DpomdpError(
            filename, len(breaks) + 1, "UTF-8 text", f"0x{data[bad]:02x}", message=message
        ) from None


def _to_int(token: str) -> int:
    """The value of an index or count (ASCII digits); one with more than ``_MAX_DIGITS``
    significant digits, larger than any valid index or count, reads as ``10**_MAX_DIGITS``
    (``int()`` of a very long digit string is slow, and refused beyond 4300 digits)."""
    digits = token.lstrip("0")
    return int(digits or "0") if len(digits) <= _MAX_DIGITS else 10**_MAX_DIGITS


def _too_large(entries: int) -> str | None:
    """Why ``entries`` 8-byte numbers in all cannot be allocated, or ``None``."""
    if entries > MAX_ENTRIES:
        return f"more than the reader's limit of {MAX_ENTRIES:,} numbers ({_gib(MAX_ENTRIES)})"
    if entries > _CHECK_MEMORY_ABOVE:
        available = available_memory()
        if _BYTES_PER_ENTRY * entries > available:
            return f"more than fit in the {available / 2**30:.3g} GiB of memory available"
    return None


def _gib(entries: int) -> str:
    """The memory of ``entries`` 8-byte numbers, for a message: '2.4e+04 GiB'."""
    return f"{8 * float(min(entries, 10**300)) / 2**30:.3g} GiB"  # min(): float() stays finite


def _size_text(tokens: list[str], found: int | list[str], what: str) -> str:
    """A count as written ('99999999999 states', long ones shortened) or a list's length."""
    if isinstance(found, list):
        return f"{len(found)} {what}"
    count = tokens[0]
    if len(count) > 20:
        count = f"{count[:12]}... ({len(count)} digits)"
    return f"{count} {what}"


def _names(found: int | list[str], prefix: str) -> list[str]:
    """The names of a list, or ``prefix0, prefix1, ...`` for a count."""
    return found if isinstance(found, list) else [f"{prefix}{i}" for i in range(found)]


def _split_lines(text: str) -> list[str]:
    """The lines of ``text``, ending at LF, CR LF or CR only (``str.splitlines`` also breaks
    at form feeds and other separators, which editors do not count as lines)."""
    lines = _LINE_BREAK_RE.split(text)
    if len(lines) > 1 and not lines[-1]:
        lines.pop()  # the text ends with a line break
    return lines


def _clean_lines(lines: list[str], filename: str) -> list[tuple[int, str]]:
    """Non-blank lines as (1-based number, text) with comments and double quotes removed."""
    cleaned = []
    for number, raw in enumerate(lines, start=1):
        hash_at = raw.find("#")
        if hash_at >= 0:
            raw = raw[:hash_at]
        if '"' in raw:
            raw = _unquote(raw, number, filename)
        raw = raw.strip()
        if raw:
            cleaned.append((number, raw))
    return cleaned


def _unquote(raw: str, number: int, filename: str) -> str:
    for match in _QUOTED_RE.finditer(raw):
        if not match.group(1).strip() or re.search(r"[\s:]", match.group(1)):
            raise DpomdpError(
                filename, number, "a quoted name without spaces or colons", match.group(0)
            )
    unquoted = _QUOTED_RE.sub(r" \1 ", raw)
    if '"' in unquoted:
        raise DpomdpError(filename, number, "a closing '\"'", raw.strip())
    return unquoted


def _is_data(text: str) -> bool:
    """Whether a line holds numbers or a keyword (a row, matrix, 'uniform' or 'identity')."""
    return text[0] in _DATA_START or text.split(None, 1)[0] in _KEYWORDS


def _is_index(token: str) -> bool:
    return _INDEX_RE.fullmatch(token) is not None


def _joint_index(components: list[np.ndarray], sizes: tuple[int, ...]) -> np.ndarray:
    """Joint indices of the Cartesian product of per-agent index arrays, agent 0 most
    significant (the MADP convention, as ``np.ravel_multi_index``)."""
    joint = components[0]
    for component, size in zip(components[1:], sizes[1:], strict=True):
        joint = (joint[:, None] * size + component[None, :]).ravel()
    return joint


class _RewardTable:
    """Rewards R(s, ja, s', jo) without a dense [S, JA, S, JO] array.

    Most files set R(s, ja) only (``R: ja : s : * : * : r``); those values live in
    ``base[S, JA]``. A pair (s, ja) that gets an entry depending on s' or jo gets its own
    [S, JO] block, initialised from ``base`` and looked up through ``block_of``.
    """

    def __init__(self, n_states: int, n_joint_actions: int, n_joint_observations: int) -> None:
        self.n_states = n_states
        self.n_joint_observations = n_joint_observations
        self.base = np.zeros((n_states, n_joint_actions))
        self.block_of = np.full((n_states, n_joint_actions), -1, dtype=np.int64)
        self.blocks = np.zeros((0, n_states, n_joint_observations))
        self.n_blocks = 0

    def set(self, s: np.ndarray, ja: np.ndarray, s_next: np.ndarray, jo: np.ndarray, value):
        """Set R(s, ja, s', jo) over the product of the index arrays; ``value`` broadcasts to
        ``[len(s_next), len(jo)]``."""
        value = np.asarray(value, dtype=float)
        pairs = np.ix_(s, ja)
        everywhere = len(s_next) == self.n_states and len(jo) == self.n_joint_observations
        if value.ndim == 0 and everywhere:
            self.base[pairs] = value
            self.block_of[pairs] = -1
            return
        fresh = self.block_of[pairs] < 0
        if fresh.any():
            new_ids = self._allocate(int(fresh.sum()))  # may renumber the blocks in use
            ids = self.block_of[pairs]
            self.blocks[new_ids] = self.base[pairs][fresh][:, None, None]
            ids[fresh] = new_ids
            self.block_of[pairs] = ids
        else:
            ids = self.block_of[pairs]
        self.blocks[np.ix_(ids.ravel(), s_next, jo)] = value

    def _allocate(self, count: int) -> np.ndarray:
        """Ids of ``count`` new blocks, growing the table (by doubling where that fits).

        :raises _RewardsTooLarge: the table would exceed :data:`MAX_ENTRIES` or the memory.
        """
        needed = self.n_blocks + count
        if needed > len(self.blocks) and self.n_blocks > 0:
            # blocks of pairs since set everywhere again ('R: ... : * : * : r') are free:
            # keep the ones in use, renumbered from 0, so that at most S*JA are ever needed
            live = self.block_of >= 0
            kept = self.block_of[live]
            self.blocks[: len(kept)] = self.blocks[kept]
            self.block_of[live] = np.arange(len(kept))
            self.n_blocks = len(kept)
            needed = self.n_blocks + count
        if needed > len(self.blocks):
            per_block = self.n_states * self.n_joint_observations
            reason = _too_large(needed * per_block)
            if reason is not None:
                raise _RewardsTooLarge(needed, needed * per_block, reason)
            size = min(max(needed, 2 * len(self.blocks)), self.block_of.size)
            if _too_large(size * per_block) is not None:
                size = needed
            try:
                grown = np.zeros((size, *self.blocks.shape[1:]))
            except MemoryError:
                raise _RewardsTooLarge(needed, size * per_block, "not enough memory") from None
            grown[: self.n_blocks] = self.blocks[: self.n_blocks]
            self.blocks = grown
        ids = np.arange(self.n_blocks, needed)
        self.n_blocks = needed
        return ids

    def expected(self, T: np.ndarray, O: np.ndarray) -> np.ndarray:
        """R[s, ja] = sum_{s', jo} T[s, ja, s'] O[ja, s', jo] R(s, ja, s', jo)."""
        R = self.base.copy()
        s_idx, ja_idx = np.nonzero(self.block_of >= 0)
        chunk = max(1, _REWARD_CHUNK // (self.n_states * self.n_joint_observations))
        for start in range(0, len(s_idx), chunk):
            s, ja = s_idx[start : start + chunk], ja_idx[start : start + chunk]
            blocks = self.blocks[self.block_of[s, ja]]
            R[s, ja] = np.einsum("kt,kto,kto->k", T[s, ja], O[ja], blocks)
        return R


class _Reader:
    """One pass over the cleaned lines of a file, writing into numpy arrays."""

    def __init__(self, text: str, filename: str, strict: bool) -> None:
        self.filename = filename
        self.strict = strict
        self.messages: list[str] = []
        raw_lines = _split_lines(text)
        self.lines = _clean_lines(raw_lines, filename)
        self.last_line = max(1, len(raw_lines))
        self.pos = 0
        self.cache: dict[tuple[str, str], np.ndarray] = {}
        self.n_names = 0  # states, actions and observations declared so far (check_size)
        self.size_line = 1  # the line of the last count read

    # ----------------------------------------------------------------- errors and warnings

    def error(self, line, expected, found, message=None) -> DpomdpError:
        return DpomdpError(self.filename, line, expected, found, message)

    def out_of_range(self, line: int, expected: str, found: str) -> None:
        """An index beyond its range: an error, or a skipped entry when lenient."""
        error = self.error(line, expected, found)
        if self.strict:
            raise error
        self.messages.append(f"{error}; entry skipped (strict=False)")
        raise _SkipEntry

    # ----------------------------------------------------------------- line access

    def peek(self) -> tuple[int, str] | None:
        return self.lines[self.pos] if self.pos < len(self.lines) else None

    def found_here(self) -> tuple[int, str | None]:
        """Line number and first token of the next line (for 'found ...' in messages)."""
        item = self.peek()
        if item is None:
            return self.last_line, None
        return item[0], item[1].split()[0]

    def take_block(self) -> list[tuple[int, str]]:
        """The data lines (numbers, 'uniform', 'identity') that follow, consumed."""
        start = self.pos
        while self.pos < len(self.lines) and _is_data(self.lines[self.pos][1]):
            self.pos += 1
        return self.lines[start : self.pos]

    def section(self, keys: tuple[str, ...]) -> tuple[int, str, str]:
        """The next line, which must be ``key: rest`` for one of ``keys``."""
        line, found = self.found_here()
        item = self.peek()
        expected = " or ".join(f"'{key}:'" for key in keys)
        if item is None:
            raise self.error(line, expected, None)
        key, colon, rest = item[1].partition(":")
        key = " ".join(key.split())
        if not colon or key not in keys:
            raise self.error(line, expected, f"{key}:" if colon else found)
        self.pos += 1
        return line, key, rest.strip()

    # ----------------------------------------------------------------- the whole file

    def read(self) -> tuple[DecPOMDP, list[str]]:
        self.read_preamble()
        S, JA, JO = self.n_states, self.n_joint_actions, self.n_joint_observations
        try:  # check_size has refused models beyond the memory, where it could tell
            self.T = np.zeros((S, JA, S))
            self.O = np.zeros((JA, S, JO))
            self.T_lines = np.zeros((S, JA), dtype=np.int64)  # last line that set each row
            self.O_lines = np.zeros((JA, S), dtype=np.int64)
            self.rewards = _RewardTable(S, JA, JO)
        except MemoryError:
            message = (
                f"the model's arrays T and O ({_gib(S * JA * S + JA * S * JO)}) could not be "
                "allocated: not enough memory; check the counts of states, actions and "
                "observations"
            )
            raise self.error(self.size_line, "a model that fits in memory", None, message) from None
        handlers = {"T": self.transition_entry, "O": self.observation_entry}
        handlers["R"] = self.reward_entry
        while (item := self.peek()) is not None:
            line, text = item
            self.pos += 1
            key, colon, rest = text.partition(":")
            key = key.strip()
            if not colon or key not in handlers:
                found = f"{key}:" if colon else text.split()[0]
                raise self.error(line, "a 'T:', 'O:' or 'R:' entry", found)
            fields = [" ".join(field.split()) for field in rest.split(":")]
            block = None
            if fields[-1] in _KEYWORDS:  # 'T: * : uniform' on one line
                block, fields[-1] = [(line, fields[-1])], ""
            elif (
                fields[-1]
                and len(fields) + 1 in _DATA_FORMS[key]
                and (following := self.peek()) is not None
                and _is_data(following[1])
            ):
                fields.append("")  # 'T: ja : s' followed by a row: the final colon is missing
            if block is None and not fields[-1]:
                block = self.take_block()
            with contextlib.suppress(_SkipEntry):
                handlers[key](line, fields, block)
        return self.build(), self.messages

    def build(self) -> DecPOMDP:
        self.b0 = self.checked_start()
        self.check_rows("T", self.T, self.T_lines)
        self.check_rows("O", self.O, self.O_lines)
        R = self.rewards.expected(self.T, self.O)
        if self.cost:
            R = -R
        if not np.isfinite(R).all():  # finite rewards near 1e308 can still sum to infinity
            s, ja = np.argwhere(~np.isfinite(R))[0]
            message = (
                f"the expected reward of joint action {self.joint_action_name(ja)} in state "
                f"{self.state_names[s]} is not finite; use rewards well below 1e308"
            )
            raise self.error(None, "finite rewards", None, message=message)
        problem = DecPOMDP(
            name=Path(self.filename).stem,
            state_names=self.state_names,
            action_names=self.action_names,
            observation_names=self.observation_names,
            b0=self.b0,
            T=self.T,
            O=self.O,
            R=R,
            discount=self.discount,
            source=self.filename,
        )
        try:
            return problem.validate()
        except ProblemError as error:  # not expected: every check above comes first
            raise self.error(None, "a valid model", None, message=str(error)) from error

    # ----------------------------------------------------------------- preamble

    def read_preamble(self) -> None:
        line, _, rest = self.section(("agents",))
        tokens = rest.split()
        if len(tokens) == 1 and _is_index(tokens[0]):
            n_agents = _to_int(tokens[0])
        else:
            n_agents = len(self.names(tokens, line, "agent"))
        if n_agents < 2:
            raise self.error(line, "at least 2 agents (a Dec-POMDP)", rest)
        self.n_agents = n_agents

        line, _, rest = self.section(("discount",))
        if not _NUMBER_RE.fullmatch(rest) or not 0.0 <= float(rest) <= 1.0:
            raise self.error(line, "a discount in [0, 1]", rest)
        self.discount = float(rest)

        line, _, rest = self.section(("values",))
        if rest not in ("reward", "cost"):
            raise self.error(line, "'reward' or 'cost'", rest)
        self.cost = rest == "cost"

        line, _, rest = self.section(("states",))
        tokens = rest.split()
        states = self.count_or_names(tokens, line, "state")
        self.n_states = states if isinstance(states, int) else len(states)
        self.check_size(line, _size_text(tokens, states, "states"), self.n_states, 1, 1)
        self.state_names = _names(states, "s")
        self.state_index = {name: i for i, name in enumerate(self.state_names)}

        self.read_start()
        self.action_names = self.per_agent("actions", "action", "a")
        self.n_joint_actions = math.prod(len(names) for names in self.action_names)
        self.observation_names = self.per_agent("observations", "observation", "o")
        self.action_index = [{n: i for i, n in enumerate(names)} for names in self.action_names]
        self.observation_index = [
            {n: i for i, n in enumerate(names)} for names in self.observation_names
        ]
        self.n_actions = tuple(len(names) for names in self.action_names)
        self.n_observations = tuple(len(names) for names in self.observation_names)
        self.n_joint_actions = math.prod(self.n_actions)
        self.n_joint_observations = math.prod(self.n_observations)

    def check_size(self, line: int, what: str, count: int, ja: int, jo: int) -> None:
        """Refuse, before their names or arrays are allocated, ``count`` more states, actions
        or observations that would make the model too large.

        :param what: the count as read, for the message ('99999999999 states').
        :param count: how many states, actions or observations that line declares.
        :param ja: the joint actions known so far (agents not read yet count 1), likewise
            ``jo``; so T and O hold at least the numbers counted here.
        """
        self.n_names += count
        self.size_line = line
        S = self.n_states
        numbers = S * ja * S + ja * S * jo
        entries = numbers + _NAME_ENTRIES * self.n_names
        reason = _too_large(entries)
        if reason is not None:
            message = (
                f"{what} make the model too large: it would take at least {_gib(entries)} "
                f"({float(min(numbers, 10**300)):.3g} numbers in T and O, "
                f"{float(self.n_names):.3g} names), {reason}; check the counts of states, "
                "actions and observations"
            )
            raise self.error(line, "a model that fits in memory", what, message=message)

    def names(self, tokens: list[str], line: int, what: str) -> list[str]:
        """A list of distinct names (not numbers, not '*')."""
        seen: set[str] = set()
        for token in tokens:
            if token == "*" or _NUMBER_RE.fullmatch(token):
                raise self.error(line, f"a {what} name (or a single count)", token)
            if token in seen:
                raise self.error(line, f"distinct {what} names", token)
            seen.add(token)
        if not tokens:
            raise self.error(line, f"a number of {what}s or a list of {what} names", None)
        return list(tokens)

    def count_or_names(self, tokens: list[str], line: int, what: str) -> int | list[str]:
        """A count (names are generated from it by :func:`_names` once the size is checked),
        or a list of names."""
        if len(tokens) == 1 and _is_index(tokens[0]):
            count = _to_int(tokens[0])
            if count < 1:
                raise self.error(line, f"at least one {what}", tokens[0])
            return count
        return self.names(tokens, line, what)

    def per_agent(self, section: str, what: str, prefix: str) -> list[list[str]]:
        """``actions:`` / ``observations:``: one line per agent follows."""
        line, _, rest = self.section((section,))
        if rest:
            expected = f"the end of the line after '{section}:' (one line per agent follows)"
            raise self.error(line, expected, rest)
        result = []
        n_joint = 1  # joint actions (observations) of the agents read so far
        for agent in range(self.n_agents):
            line, found = self.found_here()
            item = self.peek()
            if item is None or ":" in item[1]:
                expected = f"the {what}s of agent {agent} (a count or names, one line per agent)"
                raise self.error(line, expected, found if item is None else item[1])
            self.pos += 1
            tokens = item[1].split()
            names = self.count_or_names(tokens, line, what)
            count = names if isinstance(names, int) else len(names)
            n_joint *= count
            what_count = _size_text(tokens, names, f"{what}s of agent {agent}")
            if section == "actions":
                self.check_size(line, what_count, count, n_joint, 1)
            else:
                self.check_size(line, what_count, count, self.n_joint_actions, n_joint)
            result.append(_names(names, prefix))
        return result

    def read_start(self) -> None:
        line, key, rest = self.section(_START_KEYS)
        S = self.n_states
        tokens = rest.split()
        if key != "start":
            self.start_line = line
            chosen = self.start_states(tokens, line)
            if key == "start exclude":
                chosen = sorted(set(range(S)) - set(chosen))
                if not chosen:
                    raise self.error(line, "at least one state left after 'start exclude:'", rest)
            self.set_start_states(chosen)
        elif not tokens:
            block = self.take_block()
            values, lines = self.numbers(block, line, 1, S, "start distribution", ("uniform",))
            self.start_line = int(lines[0])
            self.b0 = np.full(S, 1.0 / S) if isinstance(values, str) else values[0]
        elif tokens == ["uniform"]:
            self.start_line, self.b0 = line, np.full(S, 1.0 / S)
        elif len(tokens) == 1 and (_is_index(tokens[0]) or not _NUMBER_RE.fullmatch(tokens[0])):
            # one state by name or index ('start: 1.0' with one state is a vector, below)
            self.start_line = line
            self.set_start_states(self.start_states(tokens, line))
        else:  # a vector on the 'start:' line itself
            values, _ = self.numbers([(line, rest)], line, 1, S, "start distribution", ())
            self.start_line, self.b0 = line, values[0]

    def start_states(self, tokens: list[str], line: int) -> list[int]:
        """States listed by name or index; out-of-range ones are dropped when lenient."""
        if not tokens:
            raise self.error(line, "a list of state names or indices", None)
        chosen: list[int] = []
        for token in tokens:
            with contextlib.suppress(_SkipEntry):
                chosen.extend(int(i) for i in self.states(token, line))
        return chosen

    def set_start_states(self, chosen: list[int]) -> None:
        S = self.n_states
        self.b0 = np.zeros(S)
        if chosen:
            self.b0[sorted(set(chosen))] = 1.0 / len(set(chosen))
        else:  # lenient: every listed state was out of range
            self.b0[:] = 1.0 / S
            self.messages.append(
                f"{self.filename}:{self.start_line}: no valid start state; using a uniform start"
            )

    # ----------------------------------------------------------------- indices

    def states(self, field: str, line: int) -> np.ndarray:
        """State indices of a state field: a name, an index or '*'."""
        cached = self.cache.get(("s", field))
        if cached is not None:
            return cached
        S = self.n_states
        if field == "*":
            result = np.arange(S)
        elif _is_index(field):
            if _to_int(field) >= S:
                self.out_of_range(line, f"a state index in 0..{S - 1}", field)
            result = np.array([_to_int(field)])
        elif field in self.state_index:
            result = np.array([self.state_index[field]])
        else:
            raise self.error(line, "a state name or index", field)
        self.cache[("s", field)] = result
        return result

    def joint_actions(self, field: str, line: int) -> np.ndarray:
        return self.joint(field, line, "action", self.n_actions, self.action_index)

    def joint_observations(self, field: str, line: int) -> np.ndarray:
        return self.joint(field, line, "observation", self.n_observations, self.observation_index)

    def joint(self, field, line, what, sizes, name_index) -> np.ndarray:
        """Joint indices of a joint action/observation field: a joint index, '*', or one
        component (name, index or '*') per agent."""
        cached = self.cache.get((what, field))
        if cached is not None:
            return cached
        tokens = field.split()
        n_joint = math.prod(sizes)
        if len(tokens) == 1 and tokens[0] == "*":
            result = np.arange(n_joint)
        elif len(tokens) == 1 and _is_index(tokens[0]):
            if _to_int(tokens[0]) >= n_joint:
                self.out_of_range(line, f"a joint {what} index in 0..{n_joint - 1}", tokens[0])
            result = np.array([_to_int(tokens[0])])
        elif len(tokens) == self.n_agents:
            components = [
                self.component(token, agent, line, what, sizes[agent], name_index[agent])
                for agent, token in enumerate(tokens)
            ]
            result = _joint_index(components, sizes)
        else:
            expected = (
                f"a joint {what}: one {what} per agent ({self.n_agents}), "
                f"a joint {what} index or '*'"
            )
            raise self.error(line, expected, field)
        self.cache[(what, field)] = result
        return result

    def component(self, token, agent, line, what, size, name_index) -> np.ndarray:
        if token == "*":
            return np.arange(size)
        if _is_index(token):
            if _to_int(token) >= size:
                self.out_of_range(line, f"an {what} index of agent {agent} in 0..{size - 1}", token)
            return np.array([_to_int(token)])
        if token in name_index:
            return np.array([name_index[token]])
        raise self.error(line, f"an {what} name or index of agent {agent}", token)

    # ----------------------------------------------------------------- values

    def value(self, field: str, line: int, probability: bool) -> float:
        what = "a probability" if probability else "a reward"
        if not _NUMBER_RE.fullmatch(field):
            raise self.error(line, f"{what} (a number)", field)
        number = float(field)
        if not math.isfinite(number):
            raise self.error(line, f"{what} (a number of at most about 1e308)", field)
        if probability and not 0.0 <= number <= 1.0 + PROBABILITY_TOLERANCE:
            raise self.error(line, "a probability in [0, 1]", field)
        return number

    def numbers(self, block, header_line, rows, cols, what, keywords, probability=True):
        """The numbers of a row (``rows == 1``) or matrix, or one of ``keywords``.

        :return: (keyword or float array [rows, cols], line of each row).
        """
        shape = f"a row of {cols} numbers" if rows == 1 else f"a {rows}x{cols} matrix"
        allowed = "".join(f" or '{k}'" for k in keywords)
        if not block:
            line, found = self.found_here()
            raise self.error(line, f"{shape}{allowed} ({what}) on the next line", found)
        first_line, first_text = block[0]
        if first_text.split()[0] in _KEYWORDS:
            if first_text not in keywords or len(block) > 1:
                raise self.error(first_line, f"{shape}{allowed} ({what})", first_text)
            return first_text, np.full(rows, first_line)
        rows_read, counts = [], []
        for line, text in block:
            if not _NUMBER_LINE_RE.fullmatch(text):
                bad = next((t for t in text.split() if not _NUMBER_RE.fullmatch(t)), text)
                raise self.error(line, "a number", bad)
            values = np.array(text.split(), dtype=float)
            if not np.isfinite(values).all():
                bad = text.split()[int(np.argmin(np.isfinite(values)))]
                raise self.error(line, "a number of at most about 1e308", bad)
            outside = (values < 0) | (values > 1 + PROBABILITY_TOLERANCE)
            if probability and outside.any():
                bad = text.split()[int(np.argmax(outside))]
                raise self.error(line, "a probability in [0, 1]", bad)
            rows_read.append(values)
            counts.append(len(values))
        if sum(counts) != rows * cols:
            self.raise_shape(block, counts, rows, cols, what)
        flat_lines = np.repeat([line for line, _ in block], counts)
        return np.concatenate(rows_read).reshape(rows, cols), flat_lines[::cols]

    def raise_shape(self, block, counts, rows, cols, what) -> None:
        for (line, text), count in zip(block, counts, strict=True):
            if count != cols:
                raise self.error(line, f"a row of {cols} numbers ({what})", text)
        line = block[min(rows, len(block) - 1)][0]  # the first extra row, or the last one
        found = f"{len(block)} row" + ("s" if len(block) > 1 else "")
        raise self.error(line, f"{rows} rows of {cols} numbers ({what})", found)

    # ----------------------------------------------------------------- T, O and R entries

    def form_error(self, line: int, forms: str, fields: list[str], key: str) -> DpomdpError:
        return self.error(line, f"one of {forms}", f"{key}: " + " : ".join(fields))

    def transition_entry(self, line: int, fields: list[str], block) -> None:
        S = self.n_states
        if len(fields) == 4 and fields[3]:
            ja, s = self.joint_actions(fields[0], line), self.states(fields[1], line)
            s_next = self.states(fields[2], line)
            p = self.value(fields[3], line, probability=True)
            if len(s) == len(ja) == len(s_next) == 1:
                self.T[s[0], ja[0], s_next[0]] = p
                self.T_lines[s[0], ja[0]] = line
            else:
                self.T[np.ix_(s, ja, s_next)] = p
                self.T_lines[np.ix_(s, ja)] = line
        elif len(fields) == 3 and not fields[2]:
            ja, s = self.joint_actions(fields[0], line), self.states(fields[1], line)
            row, lines = self.numbers(block, line, 1, S, "one per end state", ("uniform",))
            self.T[np.ix_(s, ja)] = 1.0 / S if isinstance(row, str) else row[0]
            self.T_lines[np.ix_(s, ja)] = lines[0]
        elif len(fields) == 2 and not fields[1]:
            ja = self.joint_actions(fields[0], line)
            matrix, lines = self.numbers(
                block, line, S, S, "rows: states, columns: end states", _KEYWORDS
            )
            if isinstance(matrix, str):
                matrix = np.eye(S) if matrix == "identity" else np.full((S, S), 1.0 / S)
            self.T[:, ja, :] = matrix[:, None, :]
            self.T_lines[:, ja] = lines[:, None]
        else:
            forms = "'T: ja : s : s' : p', 'T: ja : s :' + a row, 'T: ja :' + a matrix"
            raise self.form_error(line, forms, fields, "T")

    def observation_entry(self, line: int, fields: list[str], block) -> None:
        S, JO = self.n_states, self.n_joint_observations
        if len(fields) == 4 and fields[3]:
            ja, s_next = self.joint_actions(fields[0], line), self.states(fields[1], line)
            jo = self.joint_observations(fields[2], line)
            p = self.value(fields[3], line, probability=True)
            if len(ja) == len(s_next) == len(jo) == 1:
                self.O[ja[0], s_next[0], jo[0]] = p
                self.O_lines[ja[0], s_next[0]] = line
            else:
                self.O[np.ix_(ja, s_next, jo)] = p
                self.O_lines[np.ix_(ja, s_next)] = line
        elif len(fields) == 3 and not fields[2]:
            ja, s_next = self.joint_actions(fields[0], line), self.states(fields[1], line)
            row, lines = self.numbers(block, line, 1, JO, "one per joint observation", ("uniform",))
            self.O[np.ix_(ja, s_next)] = 1.0 / JO if isinstance(row, str) else row[0]
            self.O_lines[np.ix_(ja, s_next)] = lines[0]
        elif len(fields) == 2 and not fields[1]:
            ja = self.joint_actions(fields[0], line)
            what = "rows: end states, columns: joint observations"
            matrix, lines = self.numbers(block, line, S, JO, what, ("uniform",))
            self.O[ja] = 1.0 / JO if isinstance(matrix, str) else matrix
            self.O_lines[ja] = lines
        else:
            forms = "'O: ja : s' : jo : p', 'O: ja : s' :' + a row, 'O: ja :' + a matrix"
            raise self.form_error(line, forms, fields, "O")

    def reward_entry(self, line: int, fields: list[str], block) -> None:
        try:
            self.set_rewards(line, fields, block)
        except _RewardsTooLarge as error:
            message = (
                "rewards that depend on the end state or the joint observation, for "
                f"{error.pairs:,} (state, joint action) pairs, would take {_gib(error.entries)}"
                f", {error.reason}; give rewards per state and joint action ('R: ja : s : r')"
            )
            raise self.error(line, "rewards that fit in memory", None, message=message) from None

    def set_rewards(self, line: int, fields: list[str], block) -> None:
        S, JO = self.n_states, self.n_joint_observations
        all_states, all_jo = np.arange(S), np.arange(JO)
        n = len(fields)
        if n == 5 and fields[4]:
            ja, s = self.joint_actions(fields[0], line), self.states(fields[1], line)
            s_next = self.states(fields[2], line)
            jo = self.joint_observations(fields[3], line)
            self.rewards.set(s, ja, s_next, jo, self.value(fields[4], line, probability=False))
        elif n == 4 and not fields[3]:
            ja, s = self.joint_actions(fields[0], line), self.states(fields[1], line)
            s_next = self.states(fields[2], line)
            row, _ = self.numbers(block, line, 1, JO, "one per joint observation", (), False)
            self.rewards.set(s, ja, s_next, all_jo, row)
        elif n == 3 and not fields[2]:
            ja, s = self.joint_actions(fields[0], line), self.states(fields[1], line)
            what = "rows: end states, columns: joint observations"
            matrix, _ = self.numbers(block, line, S, JO, what, (), False)
            self.rewards.set(s, ja, all_states, all_jo, matrix)
        elif n == 3:  # SDM'Studio's short form 'R: ja : s : r'
            ja, s = self.joint_actions(fields[0], line), self.states(fields[1], line)
            self.rewards.set(s, ja, all_states, all_jo, self.value(fields[2], line, False))
        else:
            forms = (
                "'R: ja : s : s' : jo : r', 'R: ja : s : s' :' + a row, "
                "'R: ja : s :' + a matrix, 'R: ja : s : r'"
            )
            raise self.form_error(line, forms, fields, "R")

    # ----------------------------------------------------------------- distributions

    def checked_start(self) -> np.ndarray:
        total = float(self.b0.sum())
        if abs(total - 1.0) <= PROBABILITY_TOLERANCE:
            return self.b0
        message = f"start probabilities sum to {total:.6g}, expected 1"
        if self.strict:
            raise self.error(self.start_line, "1", f"{total:.6g}", message=message)
        self.messages.append(f"{self.filename}:{self.start_line}: {message}; renormalised")
        S = self.n_states
        return self.b0 / total if total > 0 else np.full(S, 1.0 / S)

    def check_rows(self, what: str, array: np.ndarray, lines: np.ndarray) -> None:
        """Every array[i, j, :] sums to 1; T rows are (s, ja), O rows are (ja, s')."""
        sums = array.sum(axis=-1)
        bad = np.argwhere(np.abs(sums - 1.0) > PROBABILITY_TOLERANCE)
        if not len(bad):
            return
        # file order: rows set by some line first (by that line), then rows never set
        row_lines = lines[bad[:, 0], bad[:, 1]]
        bad = bad[np.lexsort((row_lines, row_lines == 0))]
        if self.strict:
            raise self.row_error(what, sums, lines, *bad[0])
        for count, (i, j) in enumerate(bad):
            total = sums[i, j]
            if count < _MAX_SUM_WARNINGS:
                repair = "renormalised" if total > 0 else "made uniform"
                self.messages.append(f"{self.row_error(what, sums, lines, i, j)}; {repair}")
            if total > 0:
                array[i, j] /= total
            else:
                array[i, j] = 1.0 / array.shape[-1]
        if len(bad) > _MAX_SUM_WARNINGS:
            self.messages.append(
                f"{self.filename}: {len(bad) - _MAX_SUM_WARNINGS} more {what} rows did not sum"
                " to 1; renormalised (all-zero rows made uniform)"
            )

    def row_error(self, what, sums, lines, i, j) -> DpomdpError:
        ja, s = (j, i) if what == "T" else (i, j)
        label = "state" if what == "T" else "end state"
        total = f"{sums[i, j]:.6g}"
        line = int(lines[i, j]) or None
        message = (
            f"{what} probabilities for joint action {self.joint_action_name(ja)} and {label} "
            f"{self.state_names[s]} sum to {total}, expected 1"
        )
        if line is None:
            message += f" (no {what} entry sets them)"
        return self.error(line, "1", total, message=message)

    def joint_action_name(self, ja: int) -> str:
        actions = np.unravel_index(int(ja), self.n_actions)
        names = (self.action_names[i][a] for i, a in enumerate(actions))
        return "(" + ", ".join(names) + ")"
