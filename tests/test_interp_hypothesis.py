"""Robustness of the interpreter under random and mutated programs.

Whatever the input (random bytes, random words, mutated lines of real programs, deep nesting, huge
numbers, unbalanced brackets and comments, runaway loops and recursion), the only exception that may
escape is :class:`GCodeError`, nothing hangs (a wall-clock alarm per example), and every move that is
emitted has finite coordinates and a line number inside the program. The quick set is derandomised
with fixed example counts (well under 20 s); ``-m slow`` runs a bigger random campaign.
"""

from __future__ import annotations

import math
import signal
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from itertools import islice
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from modpkm_cnc.errors import GCodeError

interpreter = pytest.importorskip("modpkm_cnc.interpreter")
if not hasattr(interpreter, "interpret"):
    pytest.skip("the interpreter is not there yet", allow_module_level=True)

CORPUS_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "gcode-corpus"
MAX_MOVES = 5_000  # an endless program that keeps moving is fine: the consumer stops reading
LOOP_BOUND = 1_000  # loop iterations the interpreter may run before it must give up
SECONDS = 5.0  # per example: anything slower is a hang

FAST = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SLOW = settings(max_examples=1500, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class Hang(Exception):
    pass


@contextmanager
def alarm(seconds: float) -> Iterator[None]:
    def _raise(signum, frame):  # noqa: ARG001
        raise Hang(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, _raise)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _options() -> object:
    """Small loop and call bounds; no program end required, so that more random programs run through."""
    return interpreter.InterpreterOptions(max_loop_iterations=LOOP_BOUND, max_call_depth=50,
                                          require_program_end=False)


def check(text: str) -> None:
    """Interpret ``text``: only GCodeError may escape, in bounded time, with sane moves."""
    lines = text.count("\n") + 1
    with tempfile.TemporaryDirectory(prefix="hyp-") as tmp:
        path = Path(tmp) / "prog.ngc"
        path.write_text(text, encoding="utf-8", errors="surrogateescape")
        moves = []
        try:
            with alarm(SECONDS):
                moves = list(islice(interpreter.interpret(path, options=_options()), MAX_MOVES))
        except GCodeError as exc:
            assert str(exc), "a GCodeError must say what is wrong"
            assert 0 <= exc.line <= lines + 1, f"error line {exc.line} outside the program ({lines} lines)"
            return
    for move in moves:
        assert 1 <= move.line <= lines + 1, move
        if move.end is not None:
            assert all(math.isfinite(v) for v in move.end), move
        if move.center is not None:
            assert all(math.isfinite(v) for v in move.center), move
        assert math.isfinite(move.feed) and math.isfinite(move.value), move


# --------------------------------------------------------------------------------------------------
# Strategies
# --------------------------------------------------------------------------------------------------

LETTERS = "GMXYZABCIJKRFSTPQLDHNOE@^#$UVW"
_numbers = st.one_of(
    st.integers(-1000, 1000).map(str),
    st.floats(allow_nan=False, allow_infinity=False, width=32).map(lambda v: f"{v:.6f}"),
    st.sampled_from(["1e5", ".", "-", "+.", "1..2", "9" * 400, "0." + "0" * 300 + "1", "-0", "1e-400"]),
    st.integers(1, 40).map(lambda n: "[" * n + "1" + "]" * n),
)
word = st.tuples(st.sampled_from(LETTERS), _numbers).map("".join)
word_line = st.lists(word, max_size=8).map(" ".join)
word_program = st.lists(word_line, max_size=25).map("\n".join)

raw_bytes = st.binary(max_size=400).map(lambda b: b.decode("latin-1"))

SEED_LINES = (
    "G21 G90 G17 G94", "G0 X0 Y0 Z5", "G1 Z-1 F300", "G2 X10 Y0 I5 J0", "G3 X0 Y0 R5", "G18 G2 X5 Z0 K2",
    "G91 G1 X1 Y1", "G90", "G81 X1 Y1 Z-2 R1 F100", "G80", "G4 P0.5", "T1 M6", "G43 H1", "M3 S1000",
    "G54 G0 X1", "G92 X0", "G10 L2 P1 X5 R30", "G93 G1 X5 F2", "G94", "#1 = [2 * 3 + #2]",
    "#<depth> = -1.5", "G1 Z#<depth>", "o100 sub", "G1 X#1 F100", "o100 endsub", "o100 call [1]",
    "o200 repeat [3]", "o200 endrepeat", "o300 if [#1 GT 2]", "o300 else", "o300 endif", "(msg, hi)",
    "G20", "G1 X[sin[30]] Y[atan[1]/[2]]", "M2",
)


def _corpus_lines() -> tuple[str, ...]:
    if not CORPUS_DIR.is_dir():
        return SEED_LINES
    picks = ("linuxcnc/useful-subroutines.ngc", "linuxcnc/skeleton.ngc", "linuxcnc/polar.ngc",
             "linuxcnc/3dtest.ngc", "cam3/scorpion.nc", "linuxcnc/flowsnake.ngc", "linuxcnc/daisy.ngc")
    lines = [ln for p in picks if (CORPUS_DIR / p).exists()
             for ln in (CORPUS_DIR / p).read_text(errors="replace").splitlines() if ln.strip()]
    return tuple(lines) + SEED_LINES


CORPUS_LINES = _corpus_lines()


@st.composite
def mutated_line(draw) -> str:
    line = draw(st.sampled_from(CORPUS_LINES))
    for _ in range(draw(st.integers(0, 3))):
        i = draw(st.integers(0, len(line)))
        op = draw(st.sampled_from(["insert", "delete", "replace", "duplicate"]))
        ch = draw(st.sampled_from(list("[]()#<>=.-+*/;%oO0123456789gGxX eE")))
        if op == "insert":
            line = line[:i] + ch + line[i:]
        elif op == "delete":
            line = line[:i] + line[i + 1:]
        elif op == "replace":
            line = line[:i] + ch + line[i + 1:]
        else:
            line = line[:i] + line[i:] + line[i:]
    return line


mutated_program = st.lists(st.one_of(mutated_line(), st.sampled_from(CORPUS_LINES)),
                           min_size=1, max_size=40).map("\n".join)


def _nest(depth: int, kind: str) -> str:
    if kind == "brackets":
        return f"G1 X{'[' * depth}1{']' * depth} F100"
    if kind == "unary":
        return f"G1 X{'-' * depth}1 F100"
    if kind == "functions":
        return f"G1 X{'abs[' * depth}1{']' * depth} F100"
    if kind == "if":
        opens = "\n".join(f"o{i} if [1]" for i in range(1, depth + 1))
        closes = "\n".join(f"o{i} endif" for i in range(depth, 0, -1))
        return f"{opens}\nG1 X1 F100\n{closes}"
    if kind == "calls":  # a chain of subroutines, each calling the next
        subs = "\n".join(f"o{i} sub\no{i + 1} call\no{i} endsub" for i in range(1, depth + 1))
        return f"{subs}\no{depth + 1} sub\nG1 X1 F100\no{depth + 1} endsub\no1 call\nM2"
    raise ValueError(kind)


NESTINGS = ("brackets", "unary", "functions", "if", "calls")
nested = st.builds(_nest, st.integers(1, 3000), st.sampled_from(NESTINGS))

RUNAWAY = (
    "o1 while [1]\no1 endwhile\nM2",
    "#1=0\no1 while [1]\n#1=[#1+1]\no1 endwhile\nM2",
    "o1 do\no1 while [1]\nM2",
    "o1 sub\no1 call\no1 endsub\no1 call\nM2",  # infinite recursion
    "o1 while [1]\nG1 X1 F100\nG1 X0\no1 endwhile\nM2",  # endless but moving
    "o1 repeat [1e9]\no1 endrepeat\nM2",
    "o1 repeat [1e9]\nG0 X1\nG0 X0\no1 endrepeat\nM2",
    "o<a> sub\no<b> call\no<a> endsub\no<b> sub\no<a> call\no<b> endsub\no<a> call\nM2",
)
runaway = st.sampled_from(RUNAWAY)

UNBALANCED = (
    "G1 X[1+2 F100", "G1 X1+2] F100", "(unclosed comment G1 X1", "G1 X1) F100", "G1 X[[1]", "#<name = 1",
    "#<> = 1", "o100 endsub", "o100 endwhile", "o100 sub\nG1 X1 F1", "G1 X1 (a (b) c) F1", "G1 X#", "G1 X#[",
    "G1 X##1", "G1 X[#<a>]", "o100 if [1]\nG0 X1", "o<> call", "G1 X[1/0] F1", "G1 X[sqrt[-1]] F1",
    "G1 X[ln[0]] F1", "G1 X[10**400] F1", "G1 X[acos[2]] F1", "G1 X1e999 F1",
)
unbalanced = st.lists(st.sampled_from(UNBALANCED + SEED_LINES), min_size=1, max_size=6).map("\n".join)

huge = st.builds(
    lambda axis, num, code: f"G21 G90\n{code} {axis}{num} F{num}\nG2 X1 Y0 R{num}\nG1 X[{num}*{num}] F1\nM2",
    st.sampled_from("XYZABCIJKRFPQ"),
    st.sampled_from(["9" * 400, "1" + "0" * 320, "0." + "0" * 400 + "1", "-" + "9" * 310, "1e308",
                     "123456789.123"]),
    st.sampled_from(["G0", "G1", "G2", "G3", "G4", "G93 G1", "G10 L2 P1", "G92", "G43 H", "T"]),
)

ALL = st.one_of(raw_bytes, word_program, mutated_program, nested, runaway, unbalanced, huge)


# --------------------------------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------------------------------


@FAST
@given(raw_bytes)
def test_random_bytes(text: str) -> None:
    check(text)


@FAST
@given(word_program)
def test_random_words(text: str) -> None:
    check(text)


@FAST
@given(mutated_program)
def test_mutated_real_programs(text: str) -> None:
    check(text)


@settings(FAST, max_examples=60)
@given(nested)
def test_deep_nesting(text: str) -> None:
    check(text)


@pytest.mark.parametrize("text", RUNAWAY, ids=range(len(RUNAWAY)))
def test_runaway_loops_and_recursion_end(text: str) -> None:
    check(text)


@FAST
@given(unbalanced)
def test_unbalanced_and_bad_expressions(text: str) -> None:
    check(text)


@settings(FAST, max_examples=100)
@given(huge)
def test_huge_numbers(text: str) -> None:
    check(text)


def test_errors_point_at_the_offending_line() -> None:
    """Not only no crash: a bad word on line 3 is reported on line 3."""
    with tempfile.TemporaryDirectory(prefix="hyp-") as tmp:
        path = Path(tmp) / "prog.ngc"
        path.write_text("G21 G90\nG0 X0 Y0\nG1 X[1+ F100\nM2\n")
        with pytest.raises(GCodeError) as info:
            list(interpreter.interpret(path, options=_options()))
    assert info.value.line == 3 and info.value.file.endswith("prog.ngc")


@pytest.mark.slow
@SLOW
@given(ALL)
def test_random_campaign(text: str) -> None:
    check(text)
