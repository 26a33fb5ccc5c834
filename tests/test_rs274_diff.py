"""Differential tests: our interpreter against LinuxCNC's rs274 on the shared corpus.

One parametrised test per corpus program (ids are the corpus paths), so a failure names the program
and its first difference (record index, our source line, ours vs rs274). The reference side itself is
checked first against hand-computed G53 positions and against the traces shipped with LinuxCNC's
own interp_tests, so that a difference reported below is the interpreter's, not the harness's.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import replace
from pathlib import Path

import pytest
import rs274ref as R
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

CASES = R.corpus_cases()
PROGRAMS = [c for c in CASES if not c.bad]
BAD = [c for c in CASES if c.bad]


def _params(cases: list[R.Case]) -> list:
    if not cases:  # corpus absent: one placeholder that skips
        return [pytest.param(None, id="corpus-absent")]
    return [pytest.param(c, id=c.id, marks=[pytest.mark.slow] if c.large else []) for c in cases]


def _need(case: R.Case | None) -> R.Case:
    if case is None:
        pytest.skip("shared G-code corpus ../shared/gcode-corpus is absent")
    return case


# --------------------------------------------------------------------------------------------------
# The reference harness
# --------------------------------------------------------------------------------------------------

# Every G53 position below is worked out by hand from the LinuxCNC documentation
# (machine = rotate(program + G92, R) + G5x), not from rs274's output.
HAND_PROGRAM = """\
G21 G90 G17 G94
G10 L2 P1 X10 Y20 Z0 R90
G54 G0 X1 Y0 Z5
G92 X0 Y0
G1 X1 F100
G10 L2 P1 R0
G92.1
G20
G0 X1 Y1 Z0
G1 X2 F10
G18 G2 X3 Z0 I0.5 K0
G19 G3 Y2 Z0 J0.5 K0
G17 G21
G93 G1 X70 F2
G94 G1 A90 F30
T2 M6 G43 H2
G1 Z-1 F100
M3 S1000
M8
G0 Z2
M9
M5
G4 P1.5
M2
"""
HAND_EXPECTED = [
    # kind, end (mm/deg), centre, plane, turns, feed (mm/min or deg/min), tool Z offset (mm)
    ("rapid", (10, 21, 5, 0, 0, 0), None, None, 0, 0, 0),  # (1,0) rotated 90 deg + (10,20)
    ("feed", (10, 22, 5, 0, 0, 0), None, None, 0, 100, 0),  # G92 shifts by (1,0) before rotating
    ("rapid", (35.4, 45.4, 0, 0, 0, 0), None, None, 0, 0, 0),  # 1 in + 10 mm
    ("feed", (60.8, 45.4, 0, 0, 0, 0), None, None, 0, 254, 0),  # F10 in/min
    ("arc", (86.2, 45.4, 0, 0, 0, 0), (73.5, 0), "XZ", -1, 254, 0),  # G2 in G18: clockwise seen from +Y
    ("arc", (86.2, 70.8, 0, 0, 0, 0), (58.1, 0), "YZ", 1, 254, 0),
    ("feed", (80, 70.8, 0, 0, 0, 0), None, None, 0, 12.4, 0),  # G93 F2 over 6.2 mm
    ("feed", (80, 70.8, 0, 90, 0, 0), None, None, 0, 30, 0),  # rotary only: deg/min
    ("tool_change", 2),
    ("feed", (80, 70.8, -1, 90, 0, 0), None, None, 0, 100, 0.2 * 25.4),  # tool 2 of default_tools()
    ("spindle", 1000),
    ("coolant", 8),
    ("rapid", (80, 70.8, 2, 90, 0, 0), None, None, 0, 0, 0.2 * 25.4),
    ("coolant", 9),
    ("spindle", 0),
    ("dwell", 1.5),
    ("end", 0),
]


@pytest.mark.rs274
def test_reference_matches_hand_computed_g53_positions(rs274, tmp_path: Path) -> None:
    program = tmp_path / "hand.ngc"
    program.write_text(HAND_PROGRAM)
    run = R.run_rs274(program)
    assert run.ok, run.error
    recs = R.parse_trace(run.trace)
    assert [r.kind for r in recs] == [e[0] for e in HAND_EXPECTED]
    for rec, exp in zip(recs, HAND_EXPECTED, strict=True):
        if rec.kind not in R.MOTION:
            assert rec.value == pytest.approx(exp[1]), rec
            continue
        _, end, centre, plane, turns, feed, tool_z = exp
        assert rec.end == pytest.approx(end, abs=1e-4), rec
        assert (rec.plane, rec.turns) == (plane, turns) if rec.kind == "arc" else True
        if centre is not None:
            assert rec.center == pytest.approx(centre, abs=1e-4), rec
        if rec.kind != "rapid":
            assert rec.feed == pytest.approx(feed, rel=1e-6), rec
        assert rec.tool_offset == pytest.approx((0, 0, tool_z), abs=1e-9), rec


@pytest.mark.rs274
def test_reference_tolerance_covers_print_resolution(rs274, tmp_path: Path) -> None:
    """A position rs274 rounds to 4 inch decimals must still match its exact value in mm."""
    program = tmp_path / "round.ngc"
    program.write_text("G20 G0 X0.123456 Y-1.000049\nM2\n")
    (rec, _end) = R.parse_trace(R.run_rs274(program).trace)
    exact = R.Rec("rapid", 1, end=(0.123456 * 25.4, -1.000049 * 25.4, 0, 0, 0, 0))
    assert R.compare_rec(exact, rec) is None
    off = R.Rec("rapid", 1, end=(0.123456 * 25.4 + 0.006, -1.000049 * 25.4, 0, 0, 0, 0))
    assert R.compare_rec(off, rec) == "end"


@pytest.mark.rs274
def test_hand_program_matches_and_injected_faults_are_caught(rs274, tmp_path: Path) -> None:
    """Ours equals rs274 on the hand program, and each kind of fault injected into ours is reported."""
    program = tmp_path / "hand.ngc"
    program.write_text(HAND_PROGRAM)
    case = R.Case("hand.ngc", program)
    ref = R.parse_trace(R.run_rs274(program, case.tools()).trace)
    ours = R.from_ours(R.run_ours(case))
    assert R.first_difference(ours, ref) is None, R.first_difference(ours, ref)

    def mutate(k: int, **changes: object) -> list[R.Rec]:
        return ours[:k] + [replace(ours[k], **changes)] + ours[k + 1:]

    feed = next(k for k, r in enumerate(ours) if r.kind == "feed")
    arc = next(k for k, r in enumerate(ours) if r.kind == "arc")
    end = ours[feed].end
    faults = {
        "end": mutate(feed, end=(end[0] + 0.003, *end[1:])),
        "feed": mutate(feed, feed=ours[feed].feed * 1.001),
        "turns": mutate(arc, turns=-ours[arc].turns),
        "center": mutate(arc, center=(ours[arc].center[0], ours[arc].center[1] + 0.01)),
        "tool_offset": mutate(len(ours) - 5, tool_offset=(0.0, 0.0, 5.0)),
        "value": mutate(next(k for k, r in enumerate(ours) if r.kind == "dwell"), value=1.6),
        "count": ours[:-1],
        "kind": ours[:feed] + [ours[feed + 1], ours[feed]] + ours[feed + 2:],
    }
    for what, faulty in faults.items():
        diff = R.first_difference(faulty, ref)
        assert diff is not None and diff.what.split()[0] in (what, "end"), (what, diff)


START_PARAMETERS = {  # mm / deg, as in a metric machine's .var file
    5161: 10.0, 5162: -20.0, 5163: 30.0, 5181: 1.5, 5182: 2.5, 5183: 3.5,  # G28, G30 homes
    5210: 1.0, 5211: 0.5, 5212: 0.25, 5213: 0.0,  # G92 in force
    5221: 100.0, 5222: 200.0, 5223: -50.0, 5241: -12.7, 5242: 25.4, 5243: 5.0, 5244: 90.0,  # G54, G55
}


@pytest.mark.rs274
def test_start_parameters_reach_both_sides_alike(rs274, tmp_path: Path) -> None:
    """Work offsets, G28/G30 homes and a G92 offset given as start parameters (a .var file)."""
    program = tmp_path / "params.ngc"
    program.write_text("G21 G90\nG0 X1 Y2 Z3 A0\nG55 G0 X1 Y2 A3\nG20 G0 X1\nG28\nG21 G30\nG54 G0 X0 Y0\n"
                       "G92.3\nG0 X0\nM2\n")
    outcome = R.evaluate(R.Case("params.ngc", program, parameters=tuple(START_PARAMETERS.items())))
    assert outcome.status == "match" and outcome.ref >= 8, f"{outcome.status}: {outcome.detail}"


@pytest.mark.rs274
def test_program_starts_at_the_machine_origin(rs274, tmp_path: Path) -> None:
    """Axes a first move does not name stay where the machine is: rs274 starts at G53 zero."""
    program = tmp_path / "start.ngc"
    program.write_text("G21 G90\nG0 X1\nM2\n")
    outcome = R.evaluate(R.Case("start.ngc", program, parameters=tuple(START_PARAMETERS.items())))
    assert outcome.status == "match", f"{outcome.status}: {outcome.detail}"


# Small programs, one feature group each, compared with rs274 like the corpus (the corpus is CAM-heavy;
# these reach the corners: rotated work offsets, arc formats in all planes, G52/G92.x, inverse time,
# rotary feeds, dynamic tool offsets, spindle/coolant states, every drilling cycle, polar, units,
# O-word control flow, path modes and homes).
FEATURE_TOURS = {name: "\n".join(lines) + "\n" for name, lines in {
    "rotated-wcs-arcs": (
        "G21 G90 G17 F500", "G10 L2 P2 X10 Y5 Z0 R30", "G55 G0 X0 Y0 Z1", "G2 X10 Y0 R5",
        "G3 X0 Y0 I-5 J0 P2", "G1 X3 Y4", "G92 X0 Y0", "G1 X1 Y1", "G92.1", "G54 G0 X0 Y0", "M2",
    ),
    "arc-distance-modes": (
        "G21 G90 G17 F500", "G0 X0 Y0", "G91.1 G2 X5 Y5 I5 J0", "G90.1 G3 X5 Y-5 I5 J0",
        "G91.1 G2 X15 Y-5 R-6", "M2",
    ),
    "planes-r-format": (
        "G21 G90 F300", "G0 X0 Y0 Z0", "G18 G2 X10 Z5 R8", "G3 X0 Z0 R-8", "G19 G3 Y10 Z0 R6",
        "G2 Y0 Z0 J-5 K0", "G17 G2 X0 Y0 I5 J0 Z-2 P3", "M2",
    ),
    "g52-g92": (
        "G21 G90 F300", "G0 X1 Y1 Z1", "G52 X3 Y4", "G0 X1 Y1", "G52 X0 Y0", "G92 X0 Y0 Z0", "G0 X5",
        "G92.2", "G0 X5", "G92.3", "G0 X6", "G92.1", "G0 X7", "M2",
    ),
    "inverse-time": (
        "G21 G90 F300", "G0 X0 Y0 Z0", "G93 G2 X20 Y0 R10 F3", "G1 X30 A45 F2", "G1 A90 F4",
        "G18 G3 X40 Z0 R5 F1", "G17 G94 G1 X0 F100", "M2",
    ),
    "rotary-feeds": (
        "G21 G90 G94", "G0 X0 A0", "G1 A90 F100", "G1 X40 B10 F200", "G20 G1 A0 F50", "G1 X2 C10", "G21",
        "G91 G1 X-5 A-10 F300", "G90 M2",
    ),
    "tool-offsets": (
        "G21 G90 F100", "T3 M6", "G43 H3", "G0 X1 Z1", "G43.1 Z2.5", "G1 X0", "G43 H7", "G1 Y1", "G49",
        "G1 Y0", "T5 M6 G43", "G1 Z3", "G43.2 H3", "G1 Z2", "M2",
    ),
    "spindle-coolant": (
        "G21 G90 F100", "M3 S1000", "G1 X1", "S3000", "G1 X2", "M4", "G1 X3", "M5", "S100", "M3", "M7",
        "M8", "G1 X4", "M9", "M8", "G4 P0.25", "M1", "M0", "T2 M6", "G1 X5", "M2",
    ),
    "tool-table-writes": (
        "G21 G90 F100", "M3 S1000", "G1 X1", "T2 M6", "G1 X2", "M3", "G1 X3", "G10 L20 P2 X5 Y5",
        "G55 G1 X0 Y0", "G10 L1 P3 Z7", "T3 M6 G43", "G1 Z0", "G10 L10 P3 Z2", "G43 H3", "G1 Z1", "M2",
    ),
    "rotated-wcs-xz-arc": (  # the XY rotation tilts the XZ arc plane: ours must reject it or match
        "G21 G90 F100", "G10 L2 P1 R30", "G0 X0 Y0 Z0", "G18 G2 X10 Z0 R5", "M2",
    ),
    "drill-cycles": (
        "G21 G90 F100 M3 S1000", "G0 Z5", "G98 G81 X5 Y5 Z-3 R2", "G83 X5 Y10 Z-3 R2 Q1",
        "G99 G73 X10 Y5 Z-3 R2 Q1", "G82 X15 Y5 Z-3 R2 P0.5", "G85 X20 Y5 Z-3 R2", "G86 X25 Y5 Z-3 R2 P0.2",
        "G89 X30 Y5 Z-3 R2 P0.2", "G91 G81 X2 Y0 Z-3 R2 L3", "G90 G80", "G18 G98 G81 X0 Y-3 Z0 R2",
        "G17 G80", "M2",
    ),
    "polar": (
        "G21 G90 F100", "G0 X0 Y0", "G0 @10 ^45 Z5", "G1 @12 ^60", "G1 ^90", "G91 G1 @2", "G90 M2",
    ),
    "units": (
        "G20 G90", "G0 X1 Y1", "G1 X2 F20", "G21 G1 X0", "F100 G20", "G1 X1", "G10 L2 P1 X0.5", "G1 X2",
        "G21 G1 Y0", "M2",
    ),
    "subroutines-loops": (
        "G21 G90 F100", "#<r> = 4", "o10 repeat [3]", "  G91 G2 X[2*#<r>] Y0 R#<r>", "o10 endrepeat", "G90",
        "o20 sub", "  G1 X#1 Y#2", "  o20 return [#1 + #2]", "o20 endsub", "o20 call [1] [2]",
        "G1 Z#<_value>", "#1 = 0", "o30 while [#1 LT 5]", "  #1 = [#1 + 1]", "  o31 if [#1 EQ 3]",
        "    o30 continue", "  o31 endif", "  G1 X#1 Y[#1 * #1]", "o30 endwhile", "o40 do", "  G1 Z[#1]",
        "  #1 = [#1 - 2]", "o40 while [#1 GT 0]", "M2",
    ),
    "path-modes-homes": (
        "G21 G90 F100", "G64 P0.01 Q0.005", "G1 X1 Y0", "G61", "G1 X2", "G61.1", "G1 X3", "G64", "G1 X4",
        "G28.1", "G30.1", "G0 X10", "G28 X1", "G30 Z2", "G53 G0 X3", "M2",
    ),
    "modal-motion-repeat": (
        "G21 G90 F100", "G1 X1", "Y2", "Z3", "G0", "X4", "G2 X6 Y2 R1", "X8 Y2 R1", "G91", "G1 X1 Y1",
        "G90 M30",
    ),
}.items()}


@pytest.mark.rs274
@pytest.mark.parametrize("name", FEATURE_TOURS)
def test_feature_tour_matches_rs274(name: str, rs274, tmp_path: Path) -> None:
    program = tmp_path / f"{name}.ngc"
    program.write_text(FEATURE_TOURS[name])
    outcome = R.evaluate(R.Case(name, program))
    if name == "rotated-wcs-xz-arc":  # our Move cannot represent it: we must reject it
        assert outcome.status == "out_of_scope" and "ours: rejects it too" in outcome.detail, outcome.detail
        return
    assert outcome.status == "match" and outcome.ref > 2, f"{outcome.status}: {outcome.detail}"


@pytest.mark.corpus
@pytest.mark.rs274
def test_reference_g53_moves_land_where_the_program_comments_say(rs274, corpus_dir: Path) -> None:
    # interp_tests/rotation/g53: G55 rotated 45 deg, then G92; the G53 moves go to machine (1, 1).
    recs = R.parse_trace((corpus_dir / "interp_tests/rotation/g53/expected").read_text())
    moves = [r.end[:4] for r in recs if r.kind == "rapid"]
    root2 = 2**0.5
    assert moves == [
        pytest.approx((0, root2, 0, 0), abs=2e-4),  # G55 X1 Y1 rotated by 45 deg
        pytest.approx((1, 1, 0, 0), abs=2e-4),  # G53 X1 Y1
        pytest.approx((1, 1 + root2, 0, 0), abs=2e-4),  # G92 shifts X by sqrt(2) before the rotation
        pytest.approx((1, 1, 0, 0), abs=2e-4),  # G53 X1 Y1
        pytest.approx((1, 1, 0, 1), abs=2e-4),  # G56 (no rotation) + G92, A1
        pytest.approx((1, 1, 0, 1), abs=2e-4),  # G53 X1 Y1 again: a null move
    ]


@pytest.mark.corpus
@pytest.mark.rs274
@pytest.mark.parametrize("case", _params([c for c in PROGRAMS if c.expected]))
def test_reference_reproduces_interp_tests_expected(case: R.Case | None, rs274) -> None:
    """Our rs274 runner (temp dir, tool table, parameters) reproduces LinuxCNC's shipped trace."""
    case = _need(case)
    if case.id in R.OUT_OF_SCOPE_BY_NAME:
        pytest.skip(R.OUT_OF_SCOPE_BY_NAME[case.id])
    run = R.run_rs274(case.program, case.tools(), append_end=False)
    expected = R.parse_trace(case.expected.read_text())
    if not run.ok:
        pytest.skip(f"rs274 2.9 rejects it: {run.error}")
    assert R.first_difference(R.parse_trace(run.trace), expected) is None


def test_out_of_scope_rules() -> None:
    assert R.source_out_of_scope("G1 X1\nG41 D1\n") == "cutter radius compensation (G41/G42)"
    assert R.source_out_of_scope("g 4 2 . 1 d1") is not None  # spaces are insignificant
    assert R.source_out_of_scope("G5.2 X1 Y1 P1 L3") == "splines / NURBS (G5.x)"
    assert R.source_out_of_scope("M98 P100 L2") is not None
    for fine in ("G54 G0 X1", "G59.1", "G43 H5", "(G41 in a comment) G1 X1", "; G76\nG1 X1",
                 "#<g41_x> = 1", "G17 G90 G94 G40 G49 G80", "G0 X1 M5", "G10 L2 P5 X0"):
        assert R.source_out_of_scope(fine) is None, fine


def test_normalise_spindle_and_coolant() -> None:
    recs = [
        R.Rec("rapid", 1, end=(1, 0, 0, 0, 0, 0)),
        R.Rec("spindle", 3, value=0.0),  # S while stopped: no change
        R.Rec("spindle", 4, value=1000.0),
        R.Rec("spindle", 5, value=1000.0),  # a run of spindle changes: the last one counts
        R.Rec("coolant_raw", 6, value=8.0),
        R.Rec("coolant_raw", 7, value=-7.0),  # rs274's M9 = MIST_OFF + FLOOD_OFF
        R.Rec("coolant_raw", 8, value=-8.0),
        R.Rec("coolant", 9, value=8.0),  # ours: M8
        R.Rec("spindle", 10, value=0.0),  # folded into the end
        R.Rec("coolant", 11, value=9.0),
        R.Rec("end", 12),
    ]
    out = R.normalise(recs)
    assert [(r.kind, r.where, r.value) for r in out] == [
        ("rapid", 1, 0), ("spindle", 5, 1000), ("coolant", 6, 8), ("coolant", 8, 9), ("coolant", 9, 8),
        ("end", 12, 0)]


def test_inverse_time_length_rule() -> None:
    start = (10.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    half = R.Rec("arc", 1, end=(-10.0, 0.0, 5.0, 0, 0, 0), center=(0.0, 0.0), plane="XY", turns=1)
    assert R.move_length(start, half) == pytest.approx(((10 * 3.141592653589793) ** 2 + 25) ** 0.5)
    full = R.Rec("arc", 1, end=start, center=(0.0, 0.0), plane="XY", turns=-2)
    assert R.move_length(start, full) == pytest.approx(4 * 3.141592653589793 * 10)
    rotary = R.Rec("feed", 1, end=(10.0, 0, 0, 30.0, 40.0, 0))
    assert R.move_length(start, rotary) == pytest.approx(50.0)


def test_first_difference_names_line_and_values() -> None:
    ours = [R.Rec("feed", 7, end=(1, 2, 3, 0, 0, 0), feed=100.0)]
    ref = [R.Rec("feed", 12, end=(1, 2, 3.01, 0, 0, 0), feed=100.0, tol=1e-4)]
    diff = R.first_difference(ours, ref)
    assert diff is not None and (diff.index, diff.ours_line, diff.trace_line, diff.what) == (0, 7, 12, "end")
    assert "3.0000" in str(diff) and "3.0100" in str(diff)
    assert R.first_difference(ours, ours[:0]).what.startswith("count")
    assert R.first_difference(ours, [R.Rec("feed", 12, end=(1, 2, 3, 0, 0, 0), feed=100.5)]).what == "feed"


def test_null_moves_are_passed_over_only_when_they_keep_the_lists_apart() -> None:
    def feed(line: int, x: float) -> R.Rec:
        return R.Rec("feed", line, end=(x, 0, 0, 0, 0, 0), feed=100.0, tol=1e-3)

    ref = [feed(1, 1.0), feed(2, 1.0), feed(3, 2.0)]  # a repeated point, as in rs274's canned cycles
    assert R.first_difference([feed(1, 1.0), feed(3, 2.0)], ref) is None
    assert R.first_difference([feed(1, 1.0), feed(2, 1.0004), feed(3, 2.0)], ref[::2]) is None
    assert R.first_difference([feed(1, 1.0), feed(2, 1.5), feed(3, 2.0)], ref[::2]) is not None
    rapid = R.Rec("rapid", 2, end=(1.0, 0, 0, 0, 0, 0))
    assert R.first_difference([feed(1, 1.0), rapid, feed(3, 2.0)], [feed(1, 1.0), feed(3, 2.0)]) is None
    diff = R.first_difference([feed(1, 1.0), feed(2, 1.0)], [feed(1, 1.0), feed(3, 2.0)])
    assert diff is not None and diff.what.startswith("count") and "2.0000" in diff.theirs


# --------------------------------------------------------------------------------------------------
# The differential tests proper
# --------------------------------------------------------------------------------------------------


@pytest.mark.corpus
@pytest.mark.rs274
@pytest.mark.parametrize("case", _params(PROGRAMS))
def test_matches_rs274(case: R.Case | None, rs274, rs274_outcomes: list) -> None:
    case = _need(case)
    outcome = R.evaluate(case)
    rs274_outcomes.append(outcome)
    if outcome.status == "out_of_scope":
        pytest.skip(f"out of scope: {outcome.detail}")
    assert outcome.status == "match", f"{outcome.status}: {outcome.detail}"


@pytest.mark.corpus
@pytest.mark.parametrize("case", _params(BAD))
def test_rejects_what_rs274_rejects(case: R.Case | None, rs274_outcomes: list) -> None:
    case = _need(case)
    outcome = R.evaluate(case)
    rs274_outcomes.append(outcome)
    assert outcome.status == "rejected", f"{outcome.status}: {outcome.detail}"


# --------------------------------------------------------------------------------------------------
# Differential fuzzing: random valid programs, both interpreters must agree
# --------------------------------------------------------------------------------------------------

_coord = st.integers(-400, 400).map(lambda v: v / 8)  # exact in binary and in 4 decimals
_pos = st.integers(1, 160).map(lambda v: v / 8)


def _value(draw) -> str:
    v = draw(_coord)
    if draw(st.integers(0, 9)) == 0:  # now and then an expression or a parameter
        w = draw(_pos)
        return draw(st.sampled_from([f"[{v + w:g}-{w:g}]", f"[{v * 2:g}/2]", f"[#1+{v:g}]"]))
    return f"{v:g}"


def _axes(draw, letters: str) -> str:
    chosen = draw(st.lists(st.sampled_from(letters), min_size=1, max_size=len(letters), unique=True))
    return " ".join(f"{a}{_value(draw)}" for a in sorted(chosen))


@st.composite
def _arc(draw) -> str:
    """An incremental arc (G91) whose end lies on its circle, in a random plane, IJK or R format."""
    plane, (p, q), (u, v) = draw(st.sampled_from(
        [("G17", "XY", "IJ"), ("G18", "XZ", "IK"), ("G19", "YZ", "JK")]))
    ci, cj = draw(_coord), draw(_coord)
    if math.hypot(ci, cj) < 0.5:
        ci += 1.0
    theta = math.radians(draw(st.integers(5, 355)))
    ex = ci + (-ci) * math.cos(theta) - (-cj) * math.sin(theta)
    ey = cj + (-ci) * math.sin(theta) + (-cj) * math.cos(theta)
    code = draw(st.sampled_from(["G2", "G3"]))
    normal = {"G17": "Z", "G18": "Y", "G19": "X"}[plane]
    helix = f" {normal}{draw(_coord):g}" if draw(st.booleans()) else ""
    if draw(st.booleans()):
        centre = f"{u}{ci:.4f} {v}{cj:.4f}"
    else:
        r = math.hypot(ci, cj)
        centre = f"R{r:.4f}"  # the short way: both pick the same arc for a given sign
    turns = f" P{draw(st.integers(2, 3))}" if draw(st.integers(0, 9)) == 0 and "R" not in centre else ""
    return f"{plane} G91 {code} {p}{ex:.4f} {q}{ey:.4f}{helix} {centre}{turns}\nG90"


BLOCK_KINDS = ("rapid", "feed", "feed", "arc", "arc", "rotary", "offset", "g92", "g52", "tool", "units",
               "inverse", "spindle", "dwell", "incremental", "cycle")


@st.composite
def _block(draw, kinds: tuple[str, ...] = BLOCK_KINDS) -> str:
    kind = draw(st.sampled_from(kinds))
    if kind == "rapid":
        return f"G0 {_axes(draw, 'XYZ')}"
    if kind == "feed":
        return f"G1 {_axes(draw, 'XYZ')} F{draw(_pos) * 10:g}"
    if kind == "arc":
        return draw(_arc())
    if kind == "rotary":
        return f"G1 {_axes(draw, 'XYZABC')} F{draw(_pos) * 10:g}"
    if kind == "offset":
        n = draw(st.integers(1, 3))
        return f"G10 L2 P{n} {_axes(draw, 'XYZA')}\nG{53 + n}"
    if kind == "g92":
        return draw(st.sampled_from([f"G92 {_axes(draw, 'XYZ')}", "G92.1", "G92.2", "G92.3"]))
    if kind == "g52":
        return f"G52 {_axes(draw, 'XYZ')}"
    if kind == "tool":
        n = draw(st.integers(1, 9))
        return draw(st.sampled_from([f"T{n} M6 G43", f"G43 H{n}", "G49", f"G43.1 Z{draw(_coord):g}"]))
    if kind == "units":
        return draw(st.sampled_from(["G20", "G21"]))
    if kind == "inverse":
        return f"G93 G1 {_axes(draw, 'XYZA')} F{draw(_pos):g}\nG94"
    if kind == "spindle":
        return draw(st.sampled_from(["M3 S1000", "M4 S500", "M5", "S2000", "M8", "M9", "M7"]))
    if kind == "dwell":
        return f"G4 P{draw(_pos) / 10:g}"
    if kind == "cycle":  # any R/Z relation: both must accept it alike or reject it alike
        code = draw(st.sampled_from(["G81", "G82", "G83", "G73", "G85", "G89"]))
        extra = {"G82": " P0.5", "G83": " Q1.5", "G73": " Q1.5", "G89": " P0.25"}.get(code, "")
        mode = draw(st.sampled_from(["G90", "G91"]))
        repeat = f" L{draw(st.integers(1, 3))}" if mode == "G91" else ""
        retract = draw(st.sampled_from(["G98", "G99"]))
        z, r = draw(_coord), draw(_coord)
        return f"{mode} {retract} {code} {_axes(draw, 'XY')} Z{z:g} R{r:g}{extra}{repeat}\nG80 G90"
    return f"G91 G1 {_axes(draw, 'XYZ')} F{draw(_pos) * 10:g}\nG90"


# Rotated work offsets are set up front, and never mixed with G92/G52 or tool changes: rs274's own
# current point is inconsistent there (see "rs274 quirks" in docs/rs274-differential.md).
_rotations = st.lists(st.tuples(st.integers(1, 3), st.integers(-90, 90)), min_size=1, max_size=3).map(
    lambda rs: "".join(f"G10 L2 P{n} R{r}\n" for n, r in rs))
_unrotated = st.lists(_block(), min_size=1, max_size=25).map("\n".join)
_ROTATED_KINDS = tuple(k for k in BLOCK_KINDS if k not in ("g92", "g52", "tool"))
_rotated = st.tuples(_rotations, st.lists(_block(_ROTATED_KINDS), min_size=1, max_size=25)).map(
    lambda p: p[0] + "\n".join(p[1]))
random_program = st.one_of(_unrotated, _rotated).map(
    lambda body: f"G21 G90 G17 G94 F100 #1=2.5\n{body}\nM2\n")

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _agree(text: str) -> None:
    with tempfile.TemporaryDirectory(prefix="fuzz-") as tmp:
        program = Path(tmp) / "fuzz.ngc"
        program.write_text(text)
        outcome = R.evaluate(R.Case("fuzz.ngc", program))
    if outcome.status == "out_of_scope" and "rs274 crashed" in outcome.detail:
        return  # rs274's own bug (reported); nothing to compare
    if outcome.status == "out_of_scope" and ("rs274 rejects it" in outcome.detail
                                             or outcome.detail.startswith(R.ROTATED_ARC)):
        assert "ours: rejects it too" in outcome.detail, f"{outcome.detail}\n--- program ---\n{text}"
        return
    if outcome.status == "ours_error" and "only XY arcs can be rotated" in outcome.detail:
        return  # a documented limit of ours (a Move cannot hold a tilted arc plane): rejected, not wrong
    assert outcome.status == "match", f"{outcome.status}: {outcome.detail}\n--- program ---\n{text}"


@pytest.mark.rs274
@FUZZ
@given(random_program)
def test_random_programs_agree_with_rs274(rs274, text: str) -> None:
    _agree(text)


@pytest.mark.rs274
@pytest.mark.slow
@settings(FUZZ, max_examples=1000)  # derandomised like the quick run: CI must be repeatable
@given(random_program)
def test_random_programs_agree_with_rs274_campaign(rs274, text: str) -> None:
    _agree(text)
