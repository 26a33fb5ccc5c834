"""Interpreter tests: O-word control flow, subroutines and their files, bounds, canned cycles, CLI."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest

from modpkm_cnc import cli
from modpkm_cnc.errors import GCodeError
from modpkm_cnc.interpreter import InterpreterOptions, Move, interpret
from modpkm_cnc.interpreter.interpreter import Interpreter

CORPUS = Path(__file__).resolve().parents[1] / ".." / "shared" / "gcode-corpus"


def run(text: str, name: str = "t.ngc", **options) -> list[Move]:
    options.setdefault("require_program_end", False)
    return list(interpret(name, text=text, options=InterpreterOptions(**options)))


def xs(text: str, **options) -> list[float]:
    return [m.end[0] for m in run(text, **options) if m.kind in ("rapid", "feed")]


def error_of(text: str, **options) -> GCodeError:
    with pytest.raises(GCodeError) as info:
        run(text, **options)
    return info.value


# --- O words ---------------------------------------------------------------------------------------


def test_if_elseif_else() -> None:
    prog = ("#1={v}\no1 if [#1 LT 0]\nG0 X-1\no1 elseif [#1 EQ 0]\nG0 X0.5\no1 else\nG0 X1\n"
            "o1 endif\nG0 X9\n")
    assert xs(prog.format(v=-3)) == [-1, 9]
    assert xs(prog.format(v=0)) == [0.5, 9]
    assert xs(prog.format(v=4)) == [1, 9]


def test_while_do_while_repeat_break_continue() -> None:
    assert xs("#1=0\no1 while [#1 LT 3]\nG0 X#1\n#1=[#1+1]\no1 endwhile\n") == [0, 1, 2]
    assert xs("#1=5\no2 do\nG0 X#1\n#1=[#1+1]\no2 while [#1 LT 3]\n") == [5]  # body runs once
    assert xs("o3 repeat [3]\nG0 X7\no3 endrepeat\n") == [7, 7, 7]
    brk = "#1=0\no4 while [1]\n#1=[#1+1]\no7 if [#1 GT 2]\no4 break\no7 endif\nG0 X#1\no4 endwhile\nG0 X9\n"
    assert xs(brk) == [1, 2, 9]
    cont = ("#1=0\no5 while [#1 LT 4]\n#1=[#1+1]\no6 if [#1 EQ 2]\no5 continue\no6 endif\nG0 X#1\n"
            "o5 endwhile\n")
    assert xs(cont) == [1, 3, 4]


def test_subroutine_arguments_locals_and_return_value() -> None:
    prog = ("o<sq> sub\n#<t>=[#1*#1]\nG0 X#<t>\no<sq> endsub [#<t>+#2]\n"
            "#<t>=100\no<sq> call [3] [1]\nG0 X#<_value> Y#<t> Z#1\n")
    moves = [m for m in run(prog) if m.kind == "rapid"]
    # #1/#2 and #<t> inside the call are local: outside, #<t> is still 100 and #1 is 0
    assert [m.end[:3] for m in moves] == [(9, 0, 0), (10, 100, 0)]


def test_return_and_subroutine_defined_after_the_main_program() -> None:
    prog = ("o1 call [2]\nG0 X#<_value>\nM2\n"
            "o1 sub\no2 if [#1 GT 1]\no1 return [42]\no2 endif\no1 endsub [0]\n")
    assert xs(prog) == [42]


def test_recursion_works_within_the_depth_bound() -> None:
    prog = ("o<f> sub\no1 if [#1 LE 1]\no<f> return [1]\no1 endif\no<f> call [#1-1]\n"
            "o<f> return [#1*#<_value>]\no<f> endsub\no<f> call [5]\nG0 X#<_value>\n")
    assert xs(prog) == [120]  # 5!


def test_runaway_loop_and_recursion_stop_at_their_bounds() -> None:
    err = error_of("o1 while [1]\nG0 X1\no1 endwhile\n", max_loop_iterations=1000)
    assert "max_loop_iterations=1000" in err.message and err.line == 3
    err = error_of("o<r> sub\no<r> call\no<r> endsub\no<r> call\n", max_call_depth=20)
    assert "max_call_depth=20" in err.message and err.line == 2


def test_nested_sub_definition_and_unmatched_words_are_rejected() -> None:
    assert error_of("o1 sub\no2 sub\no2 endsub\no1 endsub\n").message == "Nested subroutine definition"
    assert "without matching" in error_of("o1 endif\n").message
    assert "has no matching endwhile" in error_of("o1 while [0]\nG0 X1\n").message


def test_subroutine_files_come_from_the_program_folder_or_the_path_only(tmp_path: Path) -> None:
    prog_dir, lib, elsewhere = tmp_path / "prog", tmp_path / "lib", tmp_path / "elsewhere"
    for d in (prog_dir, lib, elsewhere):
        d.mkdir()
    (prog_dir / "here.ngc").write_text("o<here> sub\nG0 X#1\no<here> endsub\nM2\n")
    (lib / "there.ngc").write_text("o<there> sub\nG0 Y#1\no<there> endsub\n")
    (elsewhere / "secret.ngc").write_text("o<secret> sub\nG0 Z1\no<secret> endsub\n")
    main = prog_dir / "main.ngc"
    main.write_text("o<here> call [3]\no<there> call [4]\nM2\n")
    opts = InterpreterOptions(subroutine_path=(lib,))
    moves = [m for m in interpret(main, options=opts) if m.kind == "rapid"]
    assert [m.end[:2] for m in moves] == [(3, 0), (3, 4)]
    with pytest.raises(GCodeError, match="Unable to find subroutine"):
        list(interpret(main, options=InterpreterOptions()))  # lib not on the path
    for name in ("secret", "../elsewhere/secret", "..", "/etc/passwd"):
        main.write_text(f"o<{name}> call\nM2\n")
        with pytest.raises(GCodeError, match="Unable to find subroutine"):
            list(interpret(main, options=opts))


def test_loops_seek_back_in_the_file_instead_of_holding_it(tmp_path: Path) -> None:
    path = tmp_path / "loop.ngc"
    path.write_text("#1=0\no1 while [#1 LT 1000]\n#1=[#1+1]\nG1 X#1 F100\no1 endwhile\nM2\n")
    moves = list(interpret(path))
    assert len(moves) == 1001 and moves[-2].end[0] == 1000 and moves[-2].line == 4


# --- canned cycles ---------------------------------------------------------------------------------
# Expected moves: LinuxCNC's convert_cycle_xy / CYCLE_MACRO logic worked through by hand (and
# checked once against `rs274 -g` output of the same program).


def cycle_moves(text: str) -> list[tuple[str, tuple[float, float, float]]]:
    return [(m.kind[0], m.end[:3]) for m in run(text) if m.kind in ("rapid", "feed")]


def test_g81_g99_repeats_and_modal_reuse() -> None:
    got = cycle_moves("G0 X0 Y0 Z10\nG99 G81 X1 Y1 Z-2 R2 L2 F100\nX5\n")
    # start above R: traverse at Z10 to (1,1), down to R; feed to Z-2; G99 retracts to R; the
    # second repeat starts at R (same place, absolute). "X5" repeats the cycle at X5 from R.
    assert got == [("r", (0, 0, 10)),
                   ("r", (1, 1, 10)), ("r", (1, 1, 2)), ("f", (1, 1, -2)), ("r", (1, 1, 2)),
                   ("r", (1, 1, 2)), ("f", (1, 1, -2)), ("r", (1, 1, 2)),
                   ("r", (5, 1, 2)), ("f", (5, 1, -2)), ("r", (5, 1, 2))]


def test_g81_incremental_g98_uses_the_initial_level() -> None:
    got = cycle_moves("G0 X7 Y1 Z10\nG91 G98 G81 X2 Z-3 R-1 L2 F100\n")
    # G91: R = 10 - 1 = 9 (from the initial level), bottom = R - 3 = 6; G98 retracts to Z10;
    # X advances by 2 each repeat.
    assert got == [("r", (7, 1, 10)),
                   ("r", (9, 1, 10)), ("r", (9, 1, 9)), ("f", (9, 1, 6)), ("r", (9, 1, 10)),
                   ("r", (11, 1, 10)), ("r", (11, 1, 9)), ("f", (11, 1, 6)), ("r", (11, 1, 10))]


def test_g83_peck_drilling_backs_off_by_0_010_inch() -> None:
    got = cycle_moves("G0 X5 Y10 Z5\nG98 G83 Z-3 R2 Q1 F100\n")
    # above R: traverse at Z5, down to R (2); pecks of Q=1 to 1, 0, -1, -2, then -3; between pecks
    # a rapid out to R and back down to 0.254 mm (0.010 in) above the last depth; G98: the last
    # retract goes to the initial level Z5 (LinuxCNC 2.9 as its rs274 shows).
    d = 0.254
    want = [("r", (5, 10, 5)), ("r", (5, 10, 5)), ("r", (5, 10, 2))]
    for depth in (1, 0, -1, -2):
        want += [("f", (5, 10, depth)), ("r", (5, 10, 2)), ("r", (5, 10, depth + d))]
    want += [("f", (5, 10, -3)), ("r", (5, 10, 5))]
    assert [(k, pytest.approx(p)) for k, p in got] == [(k, p) for k, p in want]


def test_g73_g82_g85_g89_bodies() -> None:
    # G99 (retract to R) is LinuxCNC's default; G73 backs off 0.254 mm between pecks
    g73 = cycle_moves("G0 Z5\nG73 Z-3 R1 Q2 F100\n")
    assert [z for _, (_, _, z) in g73] == pytest.approx([5, 5, 1, -1, -1 + 0.254, -3, 1])
    m = run("G0 Z5\nG98 G82 Z-3 R1 P0.5 F100\n")
    assert [(x.kind, x.end[2]) for x in m] == [("rapid", 5), ("rapid", 5), ("rapid", 1), ("feed", -3),
                                               ("dwell", -3), ("rapid", 5)]
    assert m[4].value == 0.5
    g85 = run("G0 Z5\nG98 G85 Z-3 R1 F100\n")  # feeds out to R, then rapid to the initial level
    assert [(x.kind, x.end[2]) for x in g85][-3:] == [("feed", -3), ("feed", 1), ("rapid", 5)]
    g89 = run("G0 Z5\nG89 Z-3 R1 P2 F100\n")
    assert [x.kind for x in g89][-3:] == ["feed", "dwell", "feed"]


def test_cycle_moves_are_exact_path_and_the_mode_is_restored() -> None:
    m = run("G64 P0.1\nG0 Z5\nG81 Z-1 R1 F100\nG80\nG0 X1\n")
    assert {x.path_mode for x in m[1:-1]} == {"exact_path"}
    assert m[0].path_mode == m[-1].path_mode == "blend" and m[-1].p_tol == 0.1


def test_cycle_in_xz_plane_drills_along_y() -> None:
    # XZ plane: the cycle axis is Y; G98 returns to the initial Y (5), G99 (default) to R (1)
    got = cycle_moves("G0 X0 Y5 Z0\nG18 G98 G81 X1 Z2 Y-1 R1 F100\n")
    assert got[-3:] == [("r", (1, 1, 2)), ("f", (1, -1, 2)), ("r", (1, 5, 2))]
    got = cycle_moves("G0 X0 Y5 Z0\nG18 G81 X1 Z2 Y-1 R1 F100\n")
    assert got[-3:] == [("r", (1, 1, 2)), ("f", (1, -1, 2)), ("r", (1, 1, 2))]


@pytest.mark.parametrize(("text", "message"), [
    ("G81 X1 Z-1 F100\n", "R clearance plane unspecified in canned cycle"),
    ("G81 X1 R1 F100\n", "Z value unspecified in XY plane canned cycle"),
    ("G81 X1 Z2 R1 F100\n", "R less than Z in cycle in XY plane"),
    ("G83 X1 Z-2 R1 F100\n", "Q word missing with G83"),
    ("G82 X1 Z-2 R1 F100\n", "Dwell time P word missing with G82"),
    ("G81 X1 Z-2 R1\n", "Cannot feed with zero feed rate"),
    ("G81 X1 Z-2 R1 A3 F100\n", "Cannot put an a in canned cycle"),
    ("G81 X1 Z-2 R1 L0 F100\n", "Cannot do zero repeats of canned cycle"),
    ("G86 X1 Z-2 R1 P1 F100\n", "Spindle not turning in G86"),
])
def test_cycle_errors(text: str, message: str) -> None:
    assert message in error_of(text).message


# --- robustness ------------------------------------------------------------------------------------


def test_only_gcode_errors_escape_for_random_input() -> None:
    rng = random.Random(1234)
    alphabet = "GXYZABCIJKFRPQLMNOST#[]<>()=+-*/.;% 0123456789\n" + "ifwhilesubcallendrepeat"
    for _ in range(400):
        text = "".join(rng.choice(alphabet) for _ in range(rng.randint(1, 60)))
        try:
            list(interpret("fuzz.ngc", text=text,
                           options=InterpreterOptions(max_loop_iterations=200, max_call_depth=10)))
        except GCodeError:
            pass


def test_fast_path_and_full_reader_agree() -> None:
    text = ("G21 G90 G17\nN5 G0 X1 Y2 Z3\nG1 X2 F300\nX3 Y4\nZ-1\ng1x4y5z6\nG91 X1 A10\nG90\n"
            "G0 X1 A20 Z5\nG2 X3 Y5 I1 J0\nG20\nG1 X1 F10\nX2 Y1\nM2\n")
    a = list(Interpreter("t.ngc", text, InterpreterOptions()).run(fast=True))
    b = list(Interpreter("t.ngc", text, InterpreterOptions()).run(fast=False))
    assert a == b and len(a) == 11


# --- CLI -------------------------------------------------------------------------------------------


def test_cli_parse_json_lines(tmp_path: Path, capsys) -> None:
    prog = tmp_path / "p.ngc"
    prog.write_text("G21 G0 X1 Y2 Z3\nG1 X5 F100\nG2 X10 Y2 R2.5\nG4 P1\nM2\n")
    assert cli.main(["parse", str(prog), "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["kind"] for r in rows] == ["rapid", "feed", "arc", "dwell", "end"]
    assert rows[0]["end"] == {"X": 1, "Y": 2, "Z": 3}
    assert rows[1]["feed"] == 100 and rows[1]["feed_mode"] == "per_minute"
    assert rows[2]["center"] == pytest.approx({"X": 7.5, "Y": 2})
    assert (rows[2]["plane"], rows[2]["turns"]) == ("XY", -1)
    assert rows[3]["value"] == 1 and rows[2]["line"] == 3


def test_cli_listing_and_error_exit_status(tmp_path: Path, capsys) -> None:
    prog = tmp_path / "p.ngc"
    prog.write_text("G0 X1\nG1 X2 X3 F1\n")
    assert cli.main(["parse", str(prog)]) == 2
    captured = capsys.readouterr()
    assert "rapid" in captured.out and "X1.0000" in captured.out
    assert f"{prog}:2:7: Multiple X words on one line" in captured.err
    assert "Traceback" not in captured.err


def test_cli_tool_table(tmp_path: Path, capsys) -> None:
    prog, tbl = tmp_path / "p.ngc", tmp_path / "t.tbl"
    tbl.write_text("T1 P1 Z25\n")
    prog.write_text("G43 H1\nG0 Z0\nM2\n")
    assert cli.main(["parse", str(prog), "--json", "--tool-table", str(tbl)]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert rows[1]["tool_offset"] == [0, 0, 25]


def test_a_label_opens_one_block_only_per_scope() -> None:
    # LinuxCNC: "o10 while" on line 1 and again on line 4 of the main program is an error ...
    err = error_of("#1=0\no10 while [#1 LT 1]\n#1=1\no10 endwhile\no10 while [0]\no10 endwhile\n")
    assert err.message == "5: duplicate O-word label: 'o10 while [0]' - defined in line 2"
    err = error_of("o2 if [1]\no2 endif\no2 if [1]\no2 endif\n")
    assert err.message == "3: duplicate O-word label - already defined in line 1: 'o2 if [1]'"
    # ... but loops re-run their own line, and each subroutine has its own labels
    ok = "o<a> sub\no1 if [1]\no1 endif\no<a> endsub\no<a> call\no<a> call\no1 if [1]\nG0 X1\no1 endif\n"
    assert xs(ok) == [1]


def test_fanuc_style_m98_m99_subprograms() -> None:
    # O2 runs 5 times; each run calls O1 5 times (+0.1 each) then truncates and adds 1:
    # 0 -> 0.5 -> 1 -> 1.5 -> 2 ... -> 5. Parameters are global in Fanuc-style calls.
    prog = ("#1=0\nM98 P2 L5\nG0 X#1\nM30\nO2\nM98 P1 L5\n#1=[FIX[#1]+1]\nM99\n"
            "O1\n#1=[#1+0.1]\nM99\n")
    assert xs(prog) == [pytest.approx(5.0)]
    assert xs("M98 P7 L0\nG0 X1\nM2\nO7\nG0 X9\nM99\n") == [1]  # L0: not called
    moves = run("G0 X1\nM99\nG0 X2\n")
    assert [(m.kind, m.value) for m in moves][-1] == ("end", 99)  # M99 in the main program ends it
    assert "Unable to find subprogram O3" in error_of("M98 P3\n").message


@pytest.mark.corpus
@pytest.mark.parametrize("case", ["01-basics", "02-variables", "05-M98-loops", "07-nested-subs"])
def test_m98_m99_match_linuxcnc_expected_traces(case: str) -> None:
    import rs274ref as R

    folder = CORPUS / "interp_tests" / "m98m99" / case
    if not folder.is_dir():
        pytest.skip("shared G-code corpus ../shared/gcode-corpus is absent")
    ours = R.from_ours(R.run_ours(R.Case(case, folder / "test.ngc")))
    ref = R.parse_trace((folder / "expected").read_text())
    assert R.first_difference(ours, ref) is None


def test_a_program_given_as_text_opens_no_file_beside_its_display_name(tmp_path: Path, monkeypatch) -> None:
    # The service interprets texts under a display name ("program.ngc"): a subroutine file in its working
    # folder must not be called; with the folder on subroutine_path it is.
    (tmp_path / "near.ngc").write_text("o<near> sub\nG0 X7\no<near> endsub\nM2\n")
    monkeypatch.chdir(tmp_path)
    text = "o<near> call\nM2\n"
    with pytest.raises(GCodeError, match="Unable to find subroutine"):
        list(interpret("program.ngc", text=text))
    moves = interpret("program.ngc", text=text, options=InterpreterOptions(subroutine_path=(tmp_path,)))
    assert [m.end[0] for m in moves if m.kind == "rapid"] == [7]


def test_moves_of_a_subroutine_file_carry_the_line_of_the_call(tmp_path: Path) -> None:
    # A move's line is one of the program's (messages and the stream's line texts name the program):
    # the outermost call into the subroutine files; a subroutine of the program itself keeps its lines.
    (tmp_path / "outer.ngc").write_text("o<outer> sub\nG0 X#1\no<inner> call [#1 + 1]\no<outer> endsub\nM2\n")
    (tmp_path / "inner.ngc").write_text("o<inner> sub\nG0 Y#1\no<inner> endsub\nM2\n")
    main = tmp_path / "main.ngc"
    main.write_text("o<own> sub\nG0 Z#1\no<own> endsub\nG0 X0\no<outer> call [3]\no<own> call [5]\nM2\n")
    moves = [(m.line, m.end[:3]) for m in interpret(main) if m.kind == "rapid"]
    assert moves == [(4, (0, 0, 0)), (5, (3, 0, 0)), (5, (3, 4, 0)), (2, (3, 4, 5))]


def test_a_program_end_inside_a_subroutine_file_carries_the_line_of_the_call(tmp_path: Path) -> None:
    (tmp_path / "stop.ngc").write_text("o<stop> sub\nG0 X1\nG1 X7 F100 M2\no<stop> endsub\n")
    main = tmp_path / "main.ngc"
    main.write_text("G21\nG0 X0\n\n\no<stop> call\nG0 X9\nM2\n")
    assert [(m.line, m.kind) for m in interpret(main) if m.kind in ("rapid", "feed", "end")] == [
        (2, "rapid"), (5, "rapid"), (5, "feed"), (5, "end")]


def test_a_missing_end_after_a_last_call_without_newline_is_reported_after_its_text(tmp_path: Path) -> None:
    # The end of the file is just after the last line's text, also when that line is a call that
    # returned (to a subroutine file, or to one of the program's own).
    (tmp_path / "side.ngc").write_text("o<side> sub\nG0 X2\no<side> endsub\nM2\n")
    cases = (("G0 X1\no<side> call", (2, 13)), ("o<s> sub\nG0 X3\no<s> endsub\nG0 X1\no<s> call", (5, 10)),
             ("G0 X1\nG0 X2\n", (3, 1)))
    for text, where in cases:
        main = tmp_path / "main.ngc"
        main.write_text(text)
        with pytest.raises(GCodeError, match="File ended with no percent sign") as err:
            list(interpret(main, options=InterpreterOptions(require_program_end=True)))
        assert (err.value.line, err.value.col) == where, text
