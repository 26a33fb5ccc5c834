"""Unit tests of the RS-274/NGC interpreter: words, expressions, motion, offsets, units, arcs.

Expected values are worked out by hand from the LinuxCNC documentation and closed forms (noted
next to each), not copied from the interpreter's output.
"""

from __future__ import annotations

import math

import pytest

from modpkm_cnc.errors import GCodeError
from modpkm_cnc.interpreter import InterpreterOptions, Move, interpret, read_tool_table

INCH = 25.4


def run(text: str, **options) -> list[Move]:
    options.setdefault("require_program_end", False)
    return list(interpret("t.ngc", text=text, options=InterpreterOptions(**options)))


def motions(text: str, **options) -> list[Move]:
    return [m for m in run(text, **options) if m.kind in ("rapid", "feed", "arc")]


def ends(text: str, **options) -> list[tuple[float, ...]]:
    return [m.end for m in motions(text, **options)]


def error_of(text: str, **options) -> GCodeError:
    with pytest.raises(GCodeError) as info:
        run(text, **options)
    return info.value


def approx(values, abs=1e-9):  # noqa: A002 - mirrors pytest.approx
    return pytest.approx(values, abs=abs)


# --- words, case, comments ------------------------------------------------------------------------


def test_case_spaces_comments_and_line_numbers_are_insignificant() -> None:
    a = ends("G0 X1 Y2 Z3\n")
    b = ends("n10 g 0 x 1 (comment) y2 ; z9\nz3\n")
    assert a[0] == (1, 2, 3, 0, 0, 0)
    assert b[-1] == (1, 2, 3, 0, 0, 0)
    assert b[0] == (1, 2, 0, 0, 0, 0)  # ";" makes the rest of the line a comment


def test_spaces_inside_numbers_and_words_are_removed_like_linuxcnc() -> None:
    assert ends("G0 X 1 0 . 5\n")[0][0] == pytest.approx(10.5)


def test_block_delete_skips_slash_lines_only_when_enabled() -> None:
    text = "G0 X1\n/G0 X2\nG0 X3\n"
    assert [e[0] for e in ends(text)] == [1, 2, 3]  # LinuxCNC's switch is off by default
    assert [e[0] for e in ends(text, block_delete=True)] == [1, 3]


def test_percent_delimited_program_ends_at_second_percent() -> None:
    moves = run("%\nG0 X1\n%\nG0 X2\n", require_program_end=True)
    assert [m.end[0] for m in moves] == [1]


def test_program_without_end_is_rejected_like_linuxcnc_unless_allowed() -> None:
    err = error_of("G0 X1\n", require_program_end=True)
    assert "File ended with no percent sign or program end" in err.message
    assert err.line == 2
    assert ends("G0 X1\n", require_program_end=False) == [(1, 0, 0, 0, 0, 0)]
    # Without a final newline the end is on the last line, just after its text.
    err = error_of("G0 X1\nG0 X2", require_program_end=True)
    assert (err.line, err.col) == (2, 6)


def test_program_stops_at_m2_and_ignores_what_follows() -> None:
    moves = run("G0 X1\nM2\nG0 X2\nthis is not G-code\n")
    assert [m.kind for m in moves] == ["rapid", "end"]
    assert moves[-1].value == 2


# --- expressions and parameters --------------------------------------------------------------------


@pytest.mark.parametrize(("expr", "value"), [
    ("[1+2*3]", 7.0),
    ("[[1+2]*3]", 9.0),
    ("[2**3**2]", 64.0),          # left-associative, as LinuxCNC: (2**3)**2
    ("[2*3**2]", 18.0),           # ** binds tighter than *
    ("[7 MOD 3]", 1.0),
    ("[-7 MOD 3]", 2.0),          # LinuxCNC's MOD is never negative
    ("[10/4]", 2.5),
    ("[1+2 EQ 3]", 1.0),          # comparisons below + -
    ("[2 GT 3 OR 1]", 1.0),       # OR below comparisons
    ("[1 AND 0]", 0.0),
    ("[1 XOR 1]", 0.0),
    ("[3 LE 3]", 1.0),
    ("[3 NE 3.00001]", 0.0),      # EQ/NE compare with LinuxCNC's 0.0001 tolerance
    ("SIN[30]", 0.5),
    ("COS[60]", 0.5),
    ("TAN[45]", 1.0),
    ("ASIN[0.5]", 30.0),
    ("ACOS[0.5]", 60.0),
    ("ATAN[1]/[-1]", 135.0),      # two-argument form, degrees, quadrant-aware
    ("SQRT[16]", 4.0),
    ("ABS[-2.5]", 2.5),
    ("EXP[0]", 1.0),
    ("LN[1]", 0.0),
    ("FIX[-2.5]", -3.0),          # FIX rounds down, FUP up
    ("FUP[-2.5]", -2.0),
    ("ROUND[2.5]", 3.0),          # half away from zero
    ("ROUND[-2.5]", -3.0),
    ("-[2]", -2.0),
    ("-SIN[30]", -0.5),
])
def test_expression_values(expr: str, value: float) -> None:
    assert ends(f"G0 X{expr}\n")[0][0] == pytest.approx(value, abs=1e-12)


@pytest.mark.parametrize(("expr", "message"), [
    ("[1/0]", "Attempt to divide by zero"),
    ("SQRT[-1]", "Negative argument to sqrt"),
    ("LN[0]", "Zero or negative argument to ln"),
    ("ACOS[2]", "Argument to acos out of range"),
    ("[-8**0.5]", "Attempt to raise negative to non-integer power"),
    ("[1+2", "Unclosed expression"),
    ("ATAN[1]", "Slash missing after first ATAN argument"),
    ("SIN 30", "Left bracket missing after unary operation name"),
    ("#<nope>", "Named parameter #<nope> not defined"),
])
def test_expression_errors(expr: str, message: str) -> None:
    err = error_of(f"G0 X{expr}\n")
    assert message in err.message
    assert (err.line, err.col) >= (1, 5)


def test_parameters_set_on_a_line_take_effect_after_the_line() -> None:
    # LinuxCNC reads the whole line, then sets its parameters: X uses the old #1
    xs = [e[0] for e in ends("#1=5\n#1=6 G0 X#1\nG0 X#1\n")]
    assert xs == [5, 6]


def test_numbered_named_indirect_and_global_parameters() -> None:
    text = "#2=3\n#3=7\n#<a>=1.5\n#<_g>=2\nG0 X##2 Y#<a> Z#<_g>\nG0 X#[1+1]\n"
    assert ends(text) == [(7, 1.5, 2, 0, 0, 0), (3, 1.5, 2, 0, 0, 0)]


def test_exists_and_system_parameters() -> None:
    text = ("#<a>=1\nG10 L2 P2 X4\nG55\nG0 X1\nG0 X[EXISTS[#<a>]*10+EXISTS[#<b>]] Y#5220 Z#5241\n"
            "G0 X#<_x>\n")
    e = ends(text)
    # X = 10 in G55 (offset 4); #5220 = 2 (G55 is system 2); #5241 = the G55 X offset
    assert e[1] == (14, 2, 4, 0, 0, 0)
    assert e[2][0] == pytest.approx(14)  # #<_x> is the program X (10)


# --- motion, feed, units ---------------------------------------------------------------------------


def test_g1_needs_a_feed_rate_and_g0_g1_without_axes_are_null_moves() -> None:
    err = error_of("G1 X1\n")
    assert err.message == "Cannot do G1 with zero feed rate"
    moves = motions("G0 X1\nG1 F100\nG0\n")
    assert [m.kind for m in moves] == ["rapid", "feed", "rapid"]
    assert moves[1].end == moves[0].end == moves[2].end


def test_axis_words_without_motion_mode_are_rejected() -> None:
    err = error_of("G21\nX1\n")
    assert (err.line, err.col) == (2, 1)
    assert "Cannot use axis values without a g code that uses them" in err.message


def test_incremental_and_absolute_distance() -> None:
    assert [e[0] for e in ends("G0 X1\nG91 X2\nX2\nG90 X1\n")] == [1, 3, 5, 1]


def test_g20_programs_are_converted_to_mm_including_feed() -> None:
    m = motions("G20\nG1 X1 Y-2 F10\nG2 X2 Y-2 I0.5 J0\n")
    assert m[0].end[:2] == approx((INCH, -2 * INCH))
    assert m[0].feed == pytest.approx(10 * INCH)
    assert m[1].center == approx((1.5 * INCH, -2 * INCH))


def test_feed_is_converted_with_the_units_in_force_when_f_is_read() -> None:
    # LinuxCNC executes F before G20/G21 on a line and never re-converts it afterwards.
    assert motions("G21 F100\nG20\nG1 X1\n")[0].feed == pytest.approx(100.0)
    assert motions("G21\nG20 F10\nG1 X1\n")[0].feed == pytest.approx(10.0)  # F read before G20
    assert motions("G20\nF10\nG1 X1\n")[0].feed == pytest.approx(254.0)


def test_rotary_only_moves_feed_in_degrees_per_minute() -> None:
    m = motions("G20 G1 X1 F10\nA90\n")
    assert m[1].feed == pytest.approx(10.0)  # deg/min, no inch conversion
    assert m[1].end[3] == 90
    assert m[1].axes == frozenset("XA")


def test_inverse_time_needs_f_on_every_feed_block_and_g94_clears_feed() -> None:
    m = motions("G93 G1 X10 F2\nG1 X20 F4\n")
    assert [(x.feed, x.feed_mode) for x in m] == [(2, "inverse_time"), (4, "inverse_time")]
    err = error_of("G93 G1 X10 F2\nG1 X20\n")
    assert "F word missing with inverse time G1 move" in err.message and err.line == 2
    err = error_of("G1 X1 F100\nG93\nG94\nG1 X2\n")  # G93/G94 zero the feed, as LinuxCNC
    assert err.message == "Cannot do G1 with zero feed rate"


def test_g95_and_other_unsupported_codes_name_the_feature_and_column() -> None:
    for text, what, col in (("G1 X1 G95 F1\n", "G95 feed per revolution", 7),
                            ("G0 X0\nG41 D1\n", "G41 cutter radius compensation", 1),
                            ("G33 Z-1 K1\n", "G33 spindle synchronized motion", 1),
                            ("G76 P1\n", "G76 threading cycle", 1),
                            ("G5.2 X1\n", "G5.2 NURBS", 1)):
        err = error_of(text)
        assert err.message == f"unsupported: {what}", text
        assert err.col == col, text


def test_path_control_modes_are_recorded_on_moves() -> None:
    m = motions("G0 X1\nG61\nG0 X2\nG61.1 G0 X3\nG64 P0.02 Q0.01 G0 X4\nG20 G64 P0.001 G0 X5\n")
    assert [x.path_mode for x in m] == ["blend", "exact_stop", "exact_path", "blend", "blend"]
    assert (m[3].p_tol, m[3].q_tol) == (0.02, 0.01)
    assert m[4].p_tol == pytest.approx(0.0254)


# --- arcs ------------------------------------------------------------------------------------------


def test_r_format_centre_is_on_the_right_side_for_each_direction() -> None:
    # From (0,0) to (10,0) with |R| = 10: the centre is at distance sqrt(10^2 - 5^2) from the chord
    # midpoint. G2 (clockwise) with R > 0 takes the short arc: centre to the right of the chord
    # direction (+X), i.e. below it. G3 puts it above; a negative R swaps the sides (long arc).
    h = math.sqrt(75.0)
    for code, r, y in (("G2", 10, -h), ("G3", 10, h), ("G2", -10, h), ("G3", -10, -h)):
        arc = motions(f"G0 X0 Y0\nG1 F100\n{code} X10 Y0 R{r}\n")[-1]
        assert arc.center == approx((5.0, y), abs=1e-9), (code, r)
        assert arc.turns == (-1 if code == "G2" else 1)


def test_ijk_centre_incremental_and_absolute_and_full_circle() -> None:
    inc = motions("G0 X1 Y1\nG1 F100\nG3 X1 Y1 I2 J0\n")[-1]  # full circle back to the start
    assert inc.center == approx((3, 1)) and inc.end[:2] == (1, 1) and inc.turns == 1
    ab = motions("G0 X1 Y1\nG1 F100\nG90.1 G2 X5 Y1 I3 J1\n")[-1]
    assert ab.center == approx((3, 1))


def test_helix_with_extra_turns() -> None:
    arc = motions("G0 X10 Y0 Z0\nG1 F100\nG2 X10 Y0 Z-6 I-10 J0 P3\n")[-1]
    assert arc.turns == -3
    assert arc.end[:3] == (10, 0, -6)


def test_arc_in_xz_and_yz_planes_orders_centre_like_the_plane_name() -> None:
    xz = motions("G0 X0 Z0\nG1 F100\nG18 G2 X10 Z0 I5 K0\n")[-1]
    assert (xz.plane, xz.center, xz.turns) == ("XZ", approx((5, 0)), -1)
    yz = motions("G0 Y0 Z0\nG1 F100\nG19 G3 Y0 Z10 J0 K5\n")[-1]
    assert (yz.plane, yz.center, yz.turns) == ("YZ", approx((0, 5)), 1)


@pytest.mark.parametrize(("r2", "ok"), [
    (10.02, True),     # abs error 0.02 mm < 2*0.01*sqrt(2) = 0.0283 mm
    (10.05, False),    # abs 0.05 > 0.0283 and relative 0.5 % > 0.1 %
])
def test_centre_format_radius_tolerance_small_arcs(r2: float, ok: bool) -> None:
    # start (0,0), centre (10,0): r1 = 10; the end (10 + r2, 0) is r2 from the centre
    text = f"G0 X0 Y0\nG1 F100\nG2 X{10 + r2} Y0 I10 J0\n"
    if ok:
        assert motions(text)[-1].center == approx((10, 0))
    else:
        err = error_of(text)
        assert err.message.startswith("Radius to end of arc differs from radius to start: "
                                      "start=(X0.0000,Y0.0000) center=(X10.0000,Y0.0000)")
        assert "r1=10.0000 r2=10.0500 abs_err=0.05 rel_err=0.4975%" in err.message


def test_centre_format_radius_tolerance_large_arcs_is_relative() -> None:
    # r1 = 1000 mm, error 0.5 mm: above the absolute 0.0283 but only 0.05 % relative -> accepted;
    # an error of 3 mm (> 100 x 0.0283) is rejected whatever the radius.
    assert motions("G0 X0 Y0\nG1 F100\nG2 X2000.5 Y0 I1000 J0\n")
    assert "Radius to end of arc differs" in error_of("G0 X0 Y0\nG1 F100\nG2 X2003 Y0 I1000 J0\n").message


def test_r_format_errors() -> None:
    assert error_of("G1 F100\nG2 X10 R4\n").message == "Arc radius too small to reach end point"
    assert error_of("G1 X1 F100\nG2 X1 R4\n").message == "Current point same as end point of arc"
    assert error_of("G1 F100\nG2 X10 R4 I1\n").message == "Mixed radius-ijk format for arc"
    assert error_of("G1 F100\nG2 X10\n").message == "R i j k words all missing for arc"
    assert error_of("G1 F100\nG2 X10 I5 K1\n").message == "K word given for arc in XY plane"


# --- offsets ---------------------------------------------------------------------------------------


def test_work_offsets_g10_l2_g54_g55_and_g53() -> None:
    text = "G10 L2 P1 X10 Y20\nG10 L2 P2 X-5\nG0 X1 Y1\nG55 G0 X1\nG53 G0 X0\nG54\nG0 Y0\n"
    assert ends(text) == [(11, 21, 0, 0, 0, 0), (-4, 21, 0, 0, 0, 0), (0, 21, 0, 0, 0, 0),
                          (0, 20, 0, 0, 0, 0)]


def test_g10_l20_sets_offset_so_current_point_has_the_given_coordinate() -> None:
    # at machine X=6 (G54 offset 5, program 1): L20 X1 makes the G54 offset 6 - 1 = 5 ... then 4
    e = ends("G10 L2 P1 X5\nG0 X1\nG10 L20 P1 X2\nG0 X2\n")
    assert e[-1][0] == pytest.approx(6 - 2 + 2)


def test_g92_g52_and_their_cancels() -> None:
    text = "G0 X5\nG92 X0\nG0 X1\nG92.1\nG0 X1\nG52 X10\nG0 X1\nG52 X0\nG0 X1\n"
    assert [e[0] for e in ends(text)] == [5, 6, 1, 11, 1]


def test_g92_2_suspends_and_g92_3_restores() -> None:
    assert [e[0] for e in ends("G0 X5\nG92 X0\nG92.2\nG0 X1\nG92.3\nG0 X1\n")] == [5, 1, 6]


def test_coordinate_rotation_g10_l2_r() -> None:
    # machine = rotate(program + G92, R) + G5x: (1, 0) rotated by 90 deg is (0, 1)
    assert ends("G10 L2 P1 X10 Y20 R90\nG0 X1 Y0\n")[0][:2] == approx((10, 21))


def test_g28_goes_through_the_intermediate_point_to_the_stored_home() -> None:
    m = motions("G10 L2 P1 X5\nG0 X1 Y1\nG28 X3\n", parameters={5161: 100, 5162: 50})
    assert [x.end[:2] for x in m] == [(6, 1), (8, 1), (100, 1)]  # only X given: only X goes home


def test_tool_length_offset_is_carried_separately_and_shifts_the_tool_tip() -> None:
    tools = {1: (0.0, 0.0, 10.0), 2: (0.0, 0.0, 30.0)}
    m = run("G0 Z5\nG43 H1\nG0 X1\nG0 Z0\nG43.1 Z2\nG0 X2\nG49\nG0 X3\n", tool_table=tools)
    mo = [x for x in m if x.kind == "rapid"]
    # G43 does not move the spindle: the tool tip is 10 mm lower until Z is programmed again;
    # G43.1 Z2 then puts the tip 2 below the nose (at 10), i.e. at 8; G49 at the nose (10).
    assert [x.end[2] for x in mo] == [5, -5, 0, 8, 10]
    assert [x.tool_offset[2] for x in mo] == [0, 10, 10, 2, 0]
    assert [x.tool_offset for x in m if x.kind == "tool_offset"] == [(0, 0, 10), (0, 0, 2), (0, 0, 0)]
    assert mo[1].tool_offset == (0, 0, 10)


def test_g53_moves_the_spindle_nose_to_the_machine_coordinate() -> None:
    m = motions("G43 H1\nG53 G0 Z0\n", tool_table={1: (0.0, 0.0, 10.0)})
    assert m[0].end[2] == -10  # tool tip 10 below the spindle nose at machine Z0


def test_unknown_tool_in_a_given_table_is_rejected() -> None:
    err = error_of("G43 H7\n", tool_table={1: (0, 0, 1)})
    assert err.message == "Requested tool 7 not found in the tool table"
    assert err.col == 5


def test_read_tool_table(tmp_path) -> None:
    path = tmp_path / "t.tbl"
    path.write_text("; header\nT1 P1 Z12.5 D6 ;first\nT7 P2 X1 Z-3\n")
    assert read_tool_table(path) == {1: (0.0, 0.0, 12.5), 7: (1.0, 0.0, -3.0)}


# --- events ----------------------------------------------------------------------------------------


def test_spindle_coolant_tool_change_dwell_and_stops() -> None:
    m = run("S1000 M3\nS2000\nM4\nM8\nM9\nT3 M6\nG4 P1.5\nM0\nM1\nM60\nM5\nM30\n")
    events = [(x.kind, x.value) for x in m]
    assert events == [
        ("spindle", 1000), ("spindle", 2000), ("spindle", -2000), ("coolant", 8), ("coolant", 9),
        ("spindle", 0), ("tool_change", 3),  # M6 stops the spindle (LinuxCNC's tool change does)
        ("dwell", 1.5), ("pause", 0), ("pause", 1), ("pause", 60), ("spindle", 0), ("end", 30)]


def test_feed_mode_change_event() -> None:
    m = run("G93\nG94\n")
    assert [(x.kind, x.feed_mode) for x in m] == [("feed_mode", "inverse_time"), ("feed_mode", "per_minute")]


# --- errors: line and column -----------------------------------------------------------------------


@pytest.mark.parametrize(("text", "line", "col", "message"), [
    ("G0 X1\nG1 X1 G0 Y2\n", 2, 7, "Two G codes used from same modal group"),
    ("G0 X1 X2\n", 1, 7, "Multiple X words on one line"),
    ("M3 M4\n", 1, 4, "Two M codes used from same modal group"),
    ("G0 X1 E5\n", 1, 7, "Unknown word starting with e"),
    ("G0 X1 (a (b) c)\n", 1, 10, "Nested comment found"),
    ("G0 X1 (open\n", 1, 7, "Unclosed comment found"),
    ("G0 X1 &\n", 1, 7, "Bad character used"),
    ("G0 X1\nG99.5\n", 2, 1, "Unknown G code used: G99.5"),
    ("M123\n", 1, 1, "Unknown M code used: M123"),
    ("G0 X1 Y2 I3\n", 1, 10, "I word with no G2, G3, G5, G5.1, G10, G76, or G87 to use it"),
    ("#1 5\n", 1, 5, "Equal sign missing in parameter setting"),  # "#1 5" is "#15"
    ("G92\n", 1, 1, "All axes missing with G52 or G92"),
    ("G4\n", 1, 1, "Dwell time missing with G4"),
])
def test_error_messages_name_line_and_column(text: str, line: int, col: int, message: str) -> None:
    err = error_of(text)
    assert message in err.message
    assert (err.line, err.col) == (line, col)
    assert str(err).startswith(f"t.ngc:{line}:{col}: ")


def test_moves_before_an_error_are_yielded_lazily(tmp_path) -> None:
    path = tmp_path / "p.ngc"
    path.write_text("G0 X1\nG0 X1 X2\n")
    moves = interpret(path)
    assert next(moves).end[0] == 1  # the bad line 2 is not read yet
    with pytest.raises(GCodeError) as info:
        next(moves)
    assert info.value.line == 2 and info.value.file == str(path)


def test_missing_file_is_a_gcode_error(tmp_path) -> None:
    with pytest.raises(GCodeError):
        list(interpret(tmp_path / "absent.ngc"))


def test_changing_the_active_offset_does_not_move_the_machine() -> None:
    # G10 L2 on the active system: the next move without X keeps the machine X (1), the program
    # X becomes 1 - 5 = -4; "G0 X1" then goes to machine 6.
    assert [e[:2] for e in ends("G0 X1\nG10 L2 P1 X5\nG0 Y1\nG0 X1\n")] == [(1, 0), (1, 1), (6, 1)]
    assert [e[0] for e in ends("G0 X1\n#5221=5\nG0 Y1\nG0 X1\n")] == [1, 1, 6]


def test_g10_l20_in_a_rotated_system() -> None:
    # R30: the machine point of program (2, 1) is (2cos30 - sin30, 2sin30 + cos30); L20 X0 Y0 makes it
    # the origin, so program (1, 0) is that point plus (cos30, sin30).
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    e = ends("G10 L2 P1 R30\nG0 X2 Y1\nG10 L20 P1 X0 Y0\nG0 X1\n")
    assert e[-1][:2] == approx((2 * c - s + c, 2 * s + c + s), abs=1e-9)


@pytest.mark.parametrize(("units", "radius", "ok"), [
    # LinuxCNC 2.9 lets an R arc fall short of half the chord by 0.00005 inch (0.00127 mm) in either
    # unit system (boundaries measured once with its rs274): chord 10 mm / 1 inch
    ("G21", "4.9988", True), ("G21", "4.9986", False), ("G20", "0.49996", True), ("G20", "0.49994", False),
])
def test_r_format_reach_tolerance(units: str, radius: str, ok: bool) -> None:
    end = "10" if units == "G21" else "1"
    text = f"{units} F10\nG2 X{end} Y0 R{radius}\n"
    if ok:
        assert motions(text)[-1].kind == "arc"
    else:
        assert error_of(text).message == "Arc radius too small to reach end point"


def test_zero_radius_arc_threshold() -> None:
    assert motions("G21 F10\nG2 X0.0028 Y0 I0.0014 J0\n")[-1].kind == "arc"
    assert error_of("G21 F10\nG2 X0.0022 I0.0011 J0\n").message.startswith("Zero-radius arc: start=(X0.0000")


def test_position_and_tool_parameters_follow_the_state() -> None:
    # #5420.. = current program position (program units), #5400 = tool in the spindle
    e = ends("G20 G0 X1 Y2\nT4 M6\nG0 X#5421 Y#5420 Z#5400\n")
    assert e[-1][:3] == approx((2 * INCH, 1 * INCH, 4 * INCH))


@pytest.mark.parametrize(("program", "z"), [
    # rs274 (checked once by hand) re-reads its position after M6 from the canonical layer, which has
    # not seen a G43 made since the last move: G43 on the M6 line or before it leaves the tip where it
    # was (Z0); a G43 on a later line shifts the tip by the offset (Z-10) until Z is programmed.
    ("G0 Z0\nT1 M6\nG43 H1\nG0 X1\n", -10.0),
    ("G0 Z0\nT1 M6 G43 H1\nG0 X1\n", 0.0),
    ("G0 Z0\nG43 H1\nT1 M6\nG0 X1\n", 0.0),
])
def test_m6_re_reads_the_position_like_rs274(program: str, z: float) -> None:
    m = motions(program, tool_table={1: (0.0, 0.0, 10.0)})
    assert m[-1].end[2] == z and m[-1].tool_offset == (0, 0, 10)


def test_a_utf8_byte_order_mark_is_skipped_and_lines_stay_right(tmp_path):
    """Windows editors start files with EF BB BF; positions are byte offsets (loops and calls seek back
    to them), so the mark reads as blanks and a loop after it still works."""
    body = ("G21 G90\r\no100 sub\r\nG1 X#1 F100\r\no100 endsub\r\n#2 = 0\r\no101 while [#2 LT 2]\r\n"
            "o100 call [#2 + 1]\r\n#2 = [#2 + 1]\r\no101 endwhile\r\nG1 Q5\r\nM2\r\n")
    path = tmp_path / "bom.ngc"
    path.write_bytes(b"\xef\xbb\xbf" + body.encode())
    with pytest.raises(GCodeError) as err:
        list(interpret(path))
    assert err.value.line == 10
    path.write_bytes(b"\xef\xbb\xbf" + body.replace("G1 Q5\r\n", "").encode())
    assert [m.end[0] for m in interpret(path) if m.kind == "feed"] == [1.0, 2.0]


def test_a_non_ascii_character_is_named_as_such():
    with pytest.raises(GCodeError, match=r"2:6: Bad character used: a non-ASCII byte") as err:
        run("G21 G90\nG0 X1\u00a0Y2\nM2\n")
    assert "non-breaking space" in str(err.value)


@pytest.mark.parametrize(("words", "p", "q"), [
    ("G64 P0.5", 0.5, 0.5), ("G64 P0.5 Q0.1", 0.5, 0.1), ("G64", 0.0, 0.0), ("G64 Q0.2", 0.0, 0.2),
    ("G64 P0.5 Q-1", 0.5, 0.5), ("G64 P-1 Q0.3", 0.0, 0.3), ("G20 G64 P0.01", 0.254, 0.254),
])
def test_g64_tolerances_are_linuxcncs(words, p, q):
    # rs274 traces SET_MOTION_CONTROL_MODE(CANON_CONTINUOUS, P) and SET_NAIVECAM_TOLERANCE(Q): a Q not
    # given (or negative) is the P, so the common "G64 P0.05" CAM header turns the naive CAM detector on.
    (move,) = motions(f"G21\n{words}\nG1 X1 F100\n")
    assert (move.p_tol, move.q_tol) == approx((p, q))


@pytest.mark.parametrize("assign", ["#<_x> = 10", "#<_feed> = 1", "#<_u> = 1", "#<_metric> = 0", "#5400 = 3",
                                    "#5413 = 1", "#5420 = 3", "#5428 = 1", "#<_flood> = 1", "#<_mist> = 1",
                                    "#<_abs_x> = 1", "#<_abs_c> = 1"])
def test_read_only_parameters_refuse_writes_like_linuxcnc(assign):
    # A write would leave a frozen copy that later reads return (G1 Y#<_x> going to the old value).
    err = error_of(f"G21 G90\nG0 X50\n{assign}\nG1 Y#<_x> F100\n")
    assert (err.line, err.col) == (3, 1) and "Cannot assign to read-only parameter" in err.message


def test_parameters_next_to_the_read_only_ones_stay_writable():
    text = "#<_mine> = 3\n#5399 = 4\n#5414 = 5\n#5429 = 6\nG0 X[#<_mine> + #5399 + #5414 + #5429]\n"
    assert ends(text) == [(18.0, 0, 0, 0, 0, 0)]


def test_a_repeated_canned_cycle_reads_its_kept_r_and_depth_in_the_new_units():
    # rs274: after G21 the G81 of line 5 rapids to R = 0.1 mm and drills to -0.2 mm (the numbers given
    # under G20, read as millimetres), from the old retract level 0.1 in = 2.54 mm.
    text = "G20 G90 G17\nG0 X0 Y0 Z1\nG81 X1 Y1 Z-0.2 R0.1 F10\nG21\nX10\nG80\n"
    after = [m.end[:3] for m in motions(text) if m.line == 5]
    assert after == [approx((10, 25.4, 2.54)), approx((10, 25.4, 0.1)), approx((10, 25.4, -0.2)),
                     approx((10, 25.4, 0.1))]


def test_a_repeated_peck_cycle_reads_its_kept_q_in_the_new_units():
    # rs274: after G21 the G83 of line 5 pecks 0.2 mm (Q0.2 given under G20, read as millimetres):
    # feeds to -0.1 then -0.3 from R = 0.1 mm.
    text = "G20 G17 G90 G99\nG0 X0 Y0 Z0.5\nG83 X0 Y0 Z-0.3 R0.1 Q0.2 F10\nG21\nX10\nG80\n"
    feeds = [m.end[2] for m in motions(text) if m.line == 5 and m.kind == "feed"]
    assert feeds == [approx(-0.1), approx(-0.3)]


@pytest.mark.parametrize("blank", ["\xa0", "\x0c", "\x0b", "\x85"])
def test_only_spaces_and_tabs_are_blanks(blank):
    """A Latin-1 no-break space (or a form feed) is a bad character, as in LinuxCNC, not a blank: the
    quick path of a line without comments dropped every Unicode space, the full one only these."""
    for line in (f"G0 X1{blank}Y2", f"G0 X1{blank}Y2 (comment)"):
        with pytest.raises(GCodeError, match=r"2:6: Bad character used"):
            run(f"G21 G90\n{line}\nM2\n")
