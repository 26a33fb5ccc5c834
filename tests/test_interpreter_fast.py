"""The interpreter's fast paths against its full reader: the same moves and errors on any input.

``Interpreter.run(fast=False)`` sends every line through the lexer and executor (the reference);
``fast=True`` takes plain CAM lines through ``_plain`` (a loop over the read buffer), ``_canonical``
and ``_fast``. Random programs of plain lines mixed with the lines that end a plain run (mode and
offset changes, cycles, loops, errors), read through tiny and normal read buffers, and every corpus
program must give identical Move streams (signed zeros included) and identical error texts.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from modpkm_cnc.errors import GCodeError
from modpkm_cnc.interpreter import InterpreterOptions, interpret
from modpkm_cnc.interpreter import interpreter as interp_module
from modpkm_cnc.interpreter.interpreter import Interpreter, _Source

CORPUS = Path(__file__).resolve().parents[1] / ".." / "shared" / "gcode-corpus"
QUICK = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
CAMPAIGN = settings(max_examples=3000, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def outcome(text: str, fast: bool, chunk: int | None = None) -> list[object]:
    """Moves (reprs, so that -0.0 and 0.0 differ; axes sorted) and then the error text, if any."""
    out: list[object] = []
    with pytest.MonkeyPatch.context() as mp:
        if chunk is not None:
            mp.setattr(_Source, "CHUNK", chunk)
        try:
            for m in Interpreter("t.ngc", text, InterpreterOptions(max_loop_iterations=500)).run(fast=fast):
                out.append(repr(m._replace(axes="".join(sorted(m.axes)))))
        except GCodeError as exc:
            out.append(str(exc))
    return out


# -- random programs ---------------------------------------------------------------------------------

def number(lo: float, hi: float) -> st.SearchStrategy[str]:
    return st.one_of(
        st.floats(lo, hi, allow_nan=False).map(lambda v: f"{v:.4f}"),
        st.integers(int(lo), int(hi)).map(str),
        st.sampled_from(["0", "-0", "-0.", "+1.5", ".5", "-.25", "1.", "0.0000", "12345678901234567890123"]),
    )


_SEP = st.sampled_from(["", " ", "  ", "\t"])
_G = st.sampled_from(["", "", "G0", "G1", "G01", "g1", "G00", "G2", "G3", "G02", "G03", "G1.", "G10"])


@st.composite
def plain_line(draw) -> str:
    """A line of plain words in the orders posts write them, sometimes with something odd."""
    letters = draw(st.lists(st.sampled_from("XYZABCZFIJK"), max_size=5))
    if draw(st.booleans()):
        letters = sorted(letters, key="XYZABCIJKF".index)
    words = []
    for letter in letters:
        value = draw(number(0, 400) if letter == "F" else number(-50, 50))
        words.append(draw(st.sampled_from([letter, letter.lower()])) + draw(_SEP) + value)
    head = draw(st.sampled_from(["", "", "N10 ", "n7", " ", "\t"])) + draw(_G)
    sep = draw(_SEP)
    return head + sep + sep.join(words) + draw(st.sampled_from(["", "", " ", "\r"]))


@st.composite
def arc_line(draw) -> str:
    """A centre-format arc with random end and centre words (mostly refused: the radii differ)."""
    g = draw(st.sampled_from(["G2", "G3", "G02", ""]))
    i, j = draw(number(-20, 20)), draw(number(-20, 20))
    ends = " ".join(f"{a}{draw(number(-30, 30))}" for a in draw(st.sets(st.sampled_from("XYZ"), min_size=1)))
    centre = " ".join(f"{a}{v}" for a, v in zip(draw(st.sampled_from(["IJ", "IK", "JK", "I", "K"])), (i, j),
                                                  strict=False))
    return f"{g} {ends} {centre}"


@st.composite
def circle_arc(draw) -> str:
    """G2/G3 round a centre at (I, J) from X0 Y0 to a point of that circle (rounded to 4 places) or
    a little off it (out of tolerance)."""
    i, j = draw(st.floats(-10, 10)), draw(st.floats(-10, 10))
    t = draw(st.floats(0, 2 * math.pi))
    r = math.hypot(i, j) * draw(st.sampled_from([1.0, 1.0, 1.001, 1.05]))
    x, y = i + r * math.cos(t), j + r * math.sin(t)
    return (f"G0 X0 Y0\n{draw(st.sampled_from(['G2', 'G3']))} X{x:.4f} Y{y:.4f} I{i:.4f} J{j:.4f}"
            + draw(st.sampled_from(["", " F200", " F0", " Z-1"])))


_BREAKS = st.sampled_from([
    "G90", "G91", "G20", "G21", "G17", "G18", "G19", "G90.1", "G91.1", "G93", "G94", "G93 G1 X1 F2",
    "G92 X1 Y-2 Z3 A4", "G92.1", "G54", "G55", "G10 L2 P2 X5 Y-3", "G10 L2 P1 R30", "G10 L2 P1 R0",
    "G43 H1", "G43.1 Z2", "G49", "M6 T2", "T3 M6", "G98 G81 X1 Y1 Z-1 R2 F50", "G80", "G82 X2 Y2 Z-2 R1 P1",
    "F0", "F100", "F-1", "G0", "G1", "M3 S1000", "M5", "G64 P0.1", "G61", "(comment)", "; note", "",
    "#1=2", "G0 X[#1*2]", "G1 X1 F0", "G1 X1 X2", "G2 X1 R2", "G3 X0 Y0 R-1 F10", "G0 X1 I1", "G1 Z-1 Q1",
    "S2000", "G4 P0.5", "G28", "G53 G0 X0", "/G0 X9", "%", "N5", "G40", "M8", "M9", "G0 @1 ^30",
])


def block(body: list[str], kind: int, n: int) -> list[str]:
    """``body`` as it is, or as the body of a loop or a subroutine called twice."""
    if kind == 1:
        return [f"o{n} repeat [2]", *body, f"o{n} endrepeat"]
    if kind == 2:
        return [f"o<s{n}> sub", *body, f"o<s{n}> endsub", f"o<s{n}> call", f"o<s{n}> call"]
    if kind == 3:
        return [f"#{100 + n}=0", f"o{n} while [#{100 + n} LT 2]", *body, f"#{100 + n}=[#{100 + n}+1]",
                f"o{n} endwhile"]
    return body


@st.composite
def program(draw) -> str:
    lines = ["G21 G90 G17", "G0 X0 Y0 Z5", "F300"] if draw(st.booleans()) else []
    for n in range(draw(st.integers(1, 6))):
        body = draw(st.lists(st.one_of(plain_line(), plain_line(), plain_line(), arc_line(), circle_arc(),
                                       _BREAKS), min_size=1, max_size=12))
        lines += block(body, draw(st.integers(0, 3)), n + 1)
    lines.append(draw(st.sampled_from(["M2", "M30", "%", ""])))
    return "\n".join(lines) + draw(st.sampled_from(["\n", "", "\r\n"]))


_CHUNKS = st.sampled_from([None, 1, 7, 64])  # read buffer sizes: lines cut anywhere, or not at all
_RUNS = st.lists(st.one_of(plain_line(), arc_line(), circle_arc()), min_size=1, max_size=40)


def check_program(text: str, chunk: int | None) -> None:
    assert outcome(text, True, chunk) == outcome(text, False)


def check_run(lines: list[str]) -> None:
    text = "G21 G90 G17\nG0 X0 Y0 Z5\nF300\n" + "\n".join(lines) + "\nM2\n"
    assert outcome(text, True, 16) == outcome(text, True) == outcome(text, False)


@QUICK
@given(program(), _CHUNKS)
def test_fast_paths_agree_with_the_full_reader(text: str, chunk: int | None) -> None:
    check_program(text, chunk)


@QUICK
@given(_RUNS)
def test_runs_of_plain_lines_agree_with_the_full_reader(lines: list[str]) -> None:
    check_run(lines)


@pytest.mark.slow
@CAMPAIGN
@given(program(), _CHUNKS)
def test_fast_paths_agree_with_the_full_reader_campaign(text: str, chunk: int | None) -> None:
    check_program(text, chunk)


@pytest.mark.slow
@CAMPAIGN
@given(_RUNS)
def test_runs_of_plain_lines_agree_with_the_full_reader_campaign(lines: list[str]) -> None:
    check_run(lines)


def test_the_plain_loop_takes_cam_lines(monkeypatch) -> None:
    """Plain lines go through ``_plain`` (not only through the per-line paths): every move of a CAM
    program but for the first line of the file and the line after a mode change."""
    taken: list[int] = []
    plain = Interpreter._plain

    def spy(self, done):
        before = len(done)
        result = plain(self, done)
        taken.extend(m.line for m in done[before:])
        return result

    monkeypatch.setattr(Interpreter, "_plain", spy)
    text = ("G21 G90 G17\nG0 X0 Y0 Z5\nG1 Z-1 F300\nX10\nY10 Z-2\nG3 X0 Y0 I-5 J-5\nG2 X10 Y10 I5 J5 F200\n"
            "G0 Z5\nG18\nG2 X5 Z0 I-5 K0\nG1 X20 Z-1\nM2\n")
    moves = list(interpret("t.ngc", text=text))
    assert taken == [2, 3, 4, 5, 6, 7, 8, 10, 11]
    assert [m.line for m in moves] == [2, 3, 4, 5, 6, 7, 8, 10, 11, 12]


# -- the regular expressions ----------------------------------------------------------------------

# The plain patterns of the fast lines (a line comes without its newline): greedy "?" and "*",
# backtracking everywhere.
_NUM = r"[ \t]*([-+]?(?:\d{1,20}\.?\d{0,20}|\.\d{1,20}))[ \t]*"
_PLAIN_CANON = re.compile(r"[ \t]*(?:[Nn]\d+[ \t]*)?(?:[Gg]0*([01])(?![\d.])[ \t]*)?"
                          + "".join(f"(?:[{c}{c.lower()}]{_NUM})?" for c in "XYZABCZF") + r"\r?")
_PLAIN_ARC = re.compile(r"[ \t]*(?:[Nn]\d+[ \t]*)?(?:[Gg]0*([23])(?![\d.])[ \t]*)?"
                        + "".join(f"(?:[{c}{c.lower()}]{_NUM})?" for c in "XYZIJKF") + r"\r?")

_TEXT = st.one_of(
    plain_line(), arc_line(),
    st.text(alphabet="GgNnXxYyZzAaBbCcFfIiJjKkRr0123.-+ \t\r", max_size=30),
    st.text(alphabet=st.characters(max_codepoint=255), max_size=20),  # lines are Latin-1: "²", "½"
    st.lists(st.sampled_from(["G", "0", "00", "1", "2", "3", "X", "Z", "K", "F", "-", ".", " ", "\t", "N",
                              "²", "1" * 21, "9" * 20, "."]), max_size=14).map("".join),
)


@settings(max_examples=600, deadline=None, derandomize=True, database=None)
@given(_TEXT)
def test_the_possessive_patterns_match_as_the_plain_ones(text: str) -> None:
    check_patterns(text)


@pytest.mark.slow
@settings(max_examples=20_000, deadline=None)
@given(_TEXT)
def test_the_possessive_patterns_match_as_the_plain_ones_campaign(text: str) -> None:
    check_patterns(text)


def check_patterns(text: str) -> None:
    for fast, plain in ((interp_module._CANON_LINE, _PLAIN_CANON), (interp_module._ARC_LINE, _PLAIN_ARC)):
        a, b = fast.fullmatch(text), plain.fullmatch(text)
        assert (a and a.groups()) == (b and b.groups())


# -- the corpus -----------------------------------------------------------------------------------

@pytest.mark.corpus
@pytest.mark.slow
def test_fast_paths_agree_with_the_full_reader_on_the_corpus() -> None:
    if not CORPUS.is_dir():
        pytest.skip("shared G-code corpus ../shared/gcode-corpus is absent")
    paths = sorted(p for p in CORPUS.rglob("*") if p.suffix.lower() in (".ngc", ".nc", ".gcode"))
    assert len(paths) > 100
    for path in paths:
        out = []
        for fast in (True, False):
            moves: list[object] = []
            try:
                options = InterpreterOptions(require_program_end=False, max_loop_iterations=100_000)
                for m in Interpreter(str(path), None, options).run(fast=fast):
                    moves.append(repr(m._replace(axes="".join(sorted(m.axes)))))
            except GCodeError as exc:
                moves.append(str(exc))
            out.append(moves)
        assert out[0] == out[1], path.name


def test_moves_come_out_before_the_full_reader_takes_the_next_line() -> None:
    text = "G0 X1\nG0 X2\no1 while [1]\no1 endwhile\nM2\n"
    it = Interpreter("t.ngc", text, InterpreterOptions(max_loop_iterations=10))
    moves = it.run()
    assert [next(moves).end[0], next(moves).end[0]] == [1, 2]
    assert it.iterations == 0  # the loop has not begun
    with pytest.raises(GCodeError, match="max_loop_iterations"):
        next(moves)
