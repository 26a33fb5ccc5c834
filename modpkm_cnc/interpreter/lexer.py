"""Turning one physical line of RS-274/NGC text into a :class:`Block`.

Like LinuxCNC's ``close_and_downcase``, blanks and tabs are dropped and letters lower-cased outside
comments; ``( ... )`` and ``;`` comments are removed (a ``\\0`` stands where a parenthesised comment
was, so that it still separates words). Positions in a :class:`Block` are indices into the normalised
text; :func:`column` maps them back to 1-based columns of the original line for error messages.

Plain CAM lines (letters and numbers only) take a fast path: one regular expression checks the line
and ``findall`` splits it. Everything else (parameters, expressions, comments, O-words) goes through
the full reader.
"""

from __future__ import annotations

import math
import re

from modpkm_cnc.interpreter.expressions import (
    ParameterSource,
    ParseError,
    read_expression,
    read_parameter_index,
    read_value,
)

_FAST_LINE = re.compile(r"(?:n\d+)?(?:[abcdfghijklmpqrstxyz][-+]?(?:\d{1,20}\.?\d{0,20}|\.\d{1,20}))*")
_FAST_WORD = re.compile(r"([a-z])([-+]?[\d.]+)")
_LINE_NUMBER = re.compile(r"n[\d.]*")
_O_KEYWORDS = (
    "endrepeat", "endwhile", "continue", "endsub", "elseif", "repeat", "return", "endif", "break",
    "while", "call", "else", "sub", "do", "if",
)
WORD_LETTERS = frozenset("abcdfhijklpqrstxyzuvw@^$")  # letters with a value (besides g, m)


class Block:
    """The words of one line. ``words`` maps a letter to its value (program units as written)."""

    __slots__ = ("words", "pos", "g", "gpos", "m", "mpos", "assigns", "oword", "delete", "comments",
                 "norm")

    def __init__(self) -> None:
        self.words: dict[str, float] = {}
        self.pos: dict[str, int] | None = None   # letter -> index in norm (None: fast path)
        self.g: list[int] = []                    # G codes times ten (G61.1 -> 611)
        self.gpos: list[int] | None = None
        self.m: list[int] = []
        self.mpos: list[int] | None = None
        self.assigns: list[tuple[int | str, float]] = []
        self.oword: OWord | None = None
        self.delete = False
        self.comments: tuple[str, ...] = ()
        self.norm = ""


class OWord:
    """``o<name> keyword [args]``; ``rest`` is the index of the arguments in the normalised line."""

    __slots__ = ("name", "keyword", "rest", "pos", "kpos")

    def __init__(self, name: str, keyword: str, rest: int, pos: int, kpos: int) -> None:
        self.name, self.keyword, self.rest, self.pos, self.kpos = name, keyword, rest, pos, kpos


def blanks_out(raw: str) -> str:
    """``raw`` without spaces, tabs and carriage returns, as LinuxCNC reads a line. Not str.split()'s
    every Unicode space: a Latin-1 no-break space (0xA0) is a bad character there, not a blank."""
    return raw.replace(" ", "").replace("\t", "").replace("\r", "")  # three passes beat one translate


def normalize(raw: str) -> tuple[str, tuple[str, ...]]:
    """Normalised text and the comments of a line (raises ParseError with a *raw* index)."""
    if "(" not in raw and ";" not in raw:
        return blanks_out(raw).lower(), ()
    norm, comments, _ = _normalize_slow(raw)
    return norm, comments


def _normalize_slow(raw: str) -> tuple[str, tuple[str, ...], list[int]]:
    out: list[str] = []
    colmap: list[int] = []
    comments: list[str] = []
    i, n = 0, len(raw)
    while i < n:
        c = raw[i]
        if c == ";":
            comments.append(raw[i + 1:].rstrip("\r\n"))
            break
        if c == "(":
            j = i + 1
            while j < n and raw[j] != ")":
                if raw[j] == "(":
                    raise ParseError(-j - 1, "Nested comment found")
                j += 1
            if j >= n:
                raise ParseError(-i - 1, "Unclosed comment found (expected ')')")
            comments.append(raw[i + 1:j])
            out.append("\0")
            colmap.append(i)
            i = j + 1
            continue
        if c not in " \t\r\n":
            out.append(c.lower())
            colmap.append(i)
        i += 1
    return "".join(out), tuple(comments), colmap


def column(raw: str, pos: int) -> int:
    """1-based column in ``raw`` of index ``pos`` of the normalised line (negative: raw index - 1)."""
    if pos < 0:
        return -pos
    try:
        _, _, colmap = _normalize_slow(raw)
    except ParseError as exc:
        return -exc.pos if exc.pos < 0 else 1
    if pos < len(colmap):
        return colmap[pos] + 1
    return (colmap[-1] + 2) if colmap else 1


def parse(raw: str, params: ParameterSource) -> Block:
    """Read one line into a Block (expressions evaluated with ``params``)."""
    norm, comments = normalize(raw)
    block = Block()
    block.norm = norm
    block.comments = comments
    if _FAST_LINE.fullmatch(norm):
        words = block.words
        for letter, text in _FAST_WORD.findall(norm):
            try:
                value = float(text)
            except ValueError:
                return _parse_slow(norm, comments, params)
            if letter == "g":
                block.g.append(_g_code(value, 0))
            elif letter == "m":
                block.m.append(_m_code(value, 0))
            elif letter == "n":
                continue
            elif letter in words:
                return _parse_slow(norm, comments, params)  # for the error position
            else:
                words[letter] = value
        return block
    return _parse_slow(norm, comments, params)


def _g_code(value: float, pos: int) -> int:
    if value < 0.0:
        raise ParseError(pos, f"Negative G code used: G{value:g}")
    code = math.floor(value * 10.0 + 0.5)
    if abs(code - value * 10.0) > 0.001:
        raise ParseError(pos, f"Unknown G code used: G{value:g}")
    return int(code)


def _m_code(value: float, pos: int) -> int:
    if value < 0.0:
        raise ParseError(pos, f"Negative M code used: M{value:g}")
    code = math.floor(value + 0.5)
    if abs(code - value) > 0.0001:
        raise ParseError(pos, f"Non-integer value for integer: M{value:g}")
    return int(code)


def _parse_slow(norm: str, comments: tuple[str, ...], params: ParameterSource) -> Block:
    block = Block()
    block.norm, block.comments = norm, comments
    block.pos, block.gpos, block.mpos = {}, [], []
    s, n = norm, len(norm)
    i = 0
    if i < n and s[i] == "/":
        block.delete = True
        i += 1
    while i < n and s[i] == "\0":
        i += 1
    m = _LINE_NUMBER.match(s, i)
    if m:
        i = m.end()
    while i < n and s[i] == "\0":
        i += 1
    if i < n and s[i] == "o":
        block.oword = _read_oword(s, i, params)
        return block
    while i < n:
        c = s[i]
        if c == "\0":
            i += 1
            continue
        start = i
        if c == "#":
            key, j = read_parameter_index(s, i, params)
            if j >= n or s[j] != "=":
                raise ParseError(j, "Equal sign missing in parameter setting")
            value, i = read_value(s, j + 1, params)
            if not math.isfinite(value):
                raise ParseError(start, f"Number out of range in parameter setting: {value}")
            block.assigns.append((key, value))
            continue
        if c == "g":
            value, i = read_value(s, i + 1, params)
            if not math.isfinite(value):
                raise ParseError(start, "Unknown G code used (number out of range)")
            block.g.append(_g_code(value, start))
            block.gpos.append(start)
            continue
        if c == "m":
            value, i = read_value(s, i + 1, params)
            if not math.isfinite(value):
                raise ParseError(start, "Unknown M code used (number out of range)")
            block.m.append(_m_code(value, start))
            block.mpos.append(start)
            continue
        if c == "n":
            raise ParseError(i, "Line number (N word) is only allowed at the start of a line")
        if c == "o":
            raise ParseError(i, "O word is only allowed at the start of a line")
        if c not in WORD_LETTERS:
            if not c.isascii():  # lines are Latin-1 decoded, lowercased bytes: their letter means nothing
                raise ParseError(i, "Bad character used: a non-ASCII byte (G-code is ASCII; a UTF-8 "
                                    "character such as a non-breaking space or a typographic quote?)")
            if c.isalpha():
                raise ParseError(i, f"Unknown word starting with {c}")
            raise ParseError(i, f"Bad character used: {c!r}")
        value, i = read_value(s, i + 1, params)
        if not math.isfinite(value):
            raise ParseError(start, f"Number out of range in {c.upper()} word: {value}")
        if c in block.words:
            raise ParseError(start, f"Multiple {c.upper()} words on one line")
        block.words[c] = value
        block.pos[c] = start
    return block


def _read_oword(s: str, i: int, params: ParameterSource) -> OWord:
    j = i + 1
    if j < len(s) and s[j] == "<":
        k = s.find(">", j)
        if k < 0:
            raise ParseError(j, "Named O word not terminated (expected '>')")
        name = s[j + 1:k]
        j = k + 1
    else:
        value, j = read_value(s, j, params)
        name = str(int(math.floor(value + 0.5)))
    kpos = j
    for kw in _O_KEYWORDS:
        if s.startswith(kw, j):
            return OWord(name, kw, j + len(kw), i, kpos)
    if not s[j:].strip("\0") and name.isdigit():
        return OWord(name, "", j, i, kpos)  # a bare program number: Fanuc-style subprogram (M98)
    raise ParseError(j, f"Unknown control word after O{name}: {s[j:j + 8]!r} "
                        "(expected sub, endsub, call, if, while, do, repeat, ...)")


def oword_args(s: str, i: int, params: ParameterSource) -> list[float]:
    """The ``[expr]`` arguments after an O-word keyword (comments allowed between)."""
    args: list[float] = []
    n = len(s)
    while i < n:
        if s[i] == "\0":
            i += 1
            continue
        if s[i] != "[":
            raise ParseError(i, f"Expected '[' expression after O word, found {s[i]!r}")
        v, i = read_expression(s, i, params)
        args.append(v)
    return args
