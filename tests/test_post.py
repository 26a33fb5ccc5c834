"""``post`` on small inline programs: options, origin, clock, atomicity, cancel, progress and the CLI."""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest

from modpkm_cnc.cli import main
from modpkm_cnc.errors import Cancelled, GCodeError, ModpkmError, PlanningError
from modpkm_cnc.kinematics import load_machine
from modpkm_cnc.output import read_joint_stream, read_metadata
from modpkm_cnc.planning import PostOptions, PostSummary, post
from modpkm_cnc.planning.post import default_origin

SQUARE = "G21 G90 G94 G64\nG1 X20 F6000\nG1 Y20\nG1 X0\nG1 Y0\nM2\n"


@pytest.fixture(scope="module")
def biglide3():
    return load_machine("biglide3")


def _post(tmp_path, text, machine="biglide3", name="prog.ngc", **options):
    out = tmp_path / "out.mcap"
    summary = post(name, machine, out, text=text, options=PostOptions(**options))
    return summary, read_joint_stream(out), out


def _fk(machine, q):
    return np.asarray(machine.forward(np.atleast_2d(q)))[0]


def test_default_origin_is_the_workspace_centre_on_linear_axes_only():
    m = load_machine("orthoglide")
    np.testing.assert_allclose(default_origin(m), (m.workspace_lo + m.workspace_hi) / 2)
    m5 = load_machine("biglide5")
    origin = default_origin(m5)
    assert list(origin[3:]) == [0.0, 0.0]  # rotary axes keep absolute angles
    np.testing.assert_allclose(origin[:3], ((m5.workspace_lo + m5.workspace_hi) / 2)[:3])


def test_stream_starts_at_the_origin_and_ends_where_the_program_ends(tmp_path, biglide3):
    summary, s, _ = _post(tmp_path, "G21 G90 G94\nG1 X30 Y-10 Z5 F6000\nM2\n", origin=(20.0, 10.0, -30.0))
    np.testing.assert_allclose(_fk(biglide3, s.q[0]), [20, 10, -30], atol=1e-6)
    np.testing.assert_allclose(_fk(biglide3, s.q[-1]), [50, 0, -25], atol=1e-6)
    assert summary.origin == (20.0, 10.0, -30.0)
    np.testing.assert_array_equal(s.qd[[0, -1]], 0.0)


def test_one_clock_without_gaps_or_repeats_at_the_servo_rate(tmp_path):
    text = "G21 G90 G94\nG1 X10 F3000\nG4 P0.25\nG1 X0 F6000\nM2\n"
    summary, s, _ = _post(tmp_path, text, servo_rate=500.0)
    np.testing.assert_array_equal(s.t, np.arange(s.t.size) / 500.0)
    assert summary.samples == s.t.size and summary.servo_rate_hz == 500.0
    assert s.t[-1] - 1 / 500.0 < summary.cycle_time_s <= s.t[-1]
    # The dwell: a quarter second at rest (at least 125 ticks with zero velocity in a row).
    still = np.all(s.qd == 0, axis=1)
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]]))))[::2]
    assert runs.max() >= 125
    assert summary.runs == 2


def test_a_program_that_never_moves_still_has_its_dwell_on_the_clock(tmp_path, biglide3):
    summary, s, _ = _post(tmp_path, "G21\nG4 P0.5\nM2\n")
    assert summary.runs == 0 and summary.cycle_time_s == pytest.approx(0.5)
    assert s.t[-1] == pytest.approx(0.5) and np.all(s.qd == 0)
    np.testing.assert_allclose(_fk(biglide3, s.q[0]), default_origin(biglide3), atol=1e-9)
    assert summary.psi_max.value is None


def test_feed_override_slows_a_feed_limited_program(tmp_path):
    text = "G21 G90 G94\nG1 X100 F600\nM2\n"  # 10 mm/s: the feed, not the actuators, limits
    slow = _post(tmp_path, text, feed_override=0.5)[0].cycle_time_s
    fast = _post(tmp_path, text, feed_override=1.0)[0].cycle_time_s
    assert fast == pytest.approx(10.0, rel=0.02)
    assert slow == pytest.approx(2 * fast, rel=0.02)


def test_summary_is_json_and_consistent(tmp_path, biglide3):
    summary, s, out = _post(tmp_path, SQUARE)
    d = json.loads(json.dumps(summary.to_dict(), allow_nan=False))
    assert d["machine"] == "biglide3" and d["lines"] == 6 and d["program"] == "prog.ngc"
    assert [a["name"] for a in d["actuators"]] == list(biglide3.joint_names)
    for a, v, acc in zip(summary.actuators, np.abs(s.qd).max(axis=0), np.abs(s.qdd).max(axis=0), strict=True):
        assert a.velocity == pytest.approx(v) and a.acceleration == pytest.approx(acc)
        assert 0 <= a.velocity_fraction <= 1 and 0 <= a.acceleration_fraction <= 1
    assert summary.max_jerk == pytest.approx(np.abs(np.diff(s.qdd, axis=0)).max() * 1000.0)
    assert 0.5 <= summary.psi_min.value <= 1 <= summary.psi_max.value <= 2
    # On the square [0, 20]² the largest ψ is at its (+, +) corner (closest to the parallel singularity
    # on X = Y), reached at the end of line 3 / start of line 4; the blend cuts it by 0.01 mm.
    corner = biglide3.conditioning([[20.0, 20.0, 0.0]]).psi.max()
    assert summary.psi_max.value == pytest.approx(corner, rel=1e-3)
    assert summary.psi_max.line in (3, 4) and summary.kappa_max.line in (3, 4)
    meta = read_metadata(out)
    assert meta["modpkm.summary"] == {k: v for k, v in d.items() if k != "output"}  # no path of this host
    assert meta["modpkm.job"]["machine_source"] == "biglide3.toml"  # the attachment's name


def test_text_makes_the_path_only_a_display_name(tmp_path):
    summary, _, out = _post(tmp_path, SQUARE, name="no/such/dir/shown.ngc")
    assert summary.program == "no/such/dir/shown.ngc"
    assert read_metadata(out)["modpkm.job"]["program"] == "no/such/dir/shown.ngc"


def test_program_file_is_read_when_no_text(tmp_path):
    prog = tmp_path / "p.ngc"
    prog.write_text(SQUARE)
    summary = post(prog, "biglide3", tmp_path / "o.mcap")
    assert summary.lines == 6 and (tmp_path / "o.mcap").is_file()
    with pytest.raises(GCodeError, match="cannot read"):
        post(tmp_path / "missing.ngc", "biglide3", tmp_path / "o2.mcap")


@pytest.mark.parametrize("bad", [
    {"servo_rate": 0.0}, {"servo_rate": float("nan")}, {"servo_rate": 0.5}, {"servo_rate": 1e-300},
    {"feed_override": -1.0}, {"feed_override": 1e-300}, {"feed_override": 0.0009}, {"margin": 0.7},
    {"path_tolerance": -0.1}, {"origin": (1.0, 2.0)}, {"origin": ("a", 0, 0)},
])
def test_bad_options_are_planning_errors(bad):
    with pytest.raises(PlanningError, match=next(iter(bad))):
        PostOptions(**bad)


def test_failure_leaves_an_existing_output_untouched(tmp_path):
    out = tmp_path / "out.mcap"
    out.write_bytes(b"previous result")
    with pytest.raises(PlanningError) as err:
        post("far.ngc", "biglide3", out, text="G21 G90 G94\nG1 X10 F3000\nG1 X400\nM2\n")
    assert err.value.line == 3 and "far.ngc:3:" in str(err.value)
    assert out.read_bytes() == b"previous result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap"]


def test_gcode_errors_pass_through_with_their_line(tmp_path):
    with pytest.raises(GCodeError) as err:
        post("bad.ngc", "biglide3", tmp_path / "o.mcap", text="G21\nG1 X10 F100\nG1 Q\nM2\n")
    assert err.value.line == 3
    assert not (tmp_path / "o.mcap").exists()


def test_rotary_words_on_a_three_axis_machine_are_refused(tmp_path):
    with pytest.raises(ModpkmError, match=r"5ax\.ngc:2"):
        post("5ax.ngc", "biglide3", tmp_path / "o.mcap", text="G21 G90 G94\nG1 X10 B10 F1000\nM2\n")
    assert list(tmp_path.iterdir()) == []


def cancel_after(polls: int):
    """A ``cancelled`` callback that says yes from poll ``polls + 1`` on, and the list of its polls."""
    calls: list[int] = []

    def cancelled() -> bool:
        calls.append(1)
        return len(calls) > polls

    return cancelled, calls


def test_cancel_raises_and_writes_nothing(tmp_path):
    cancelled, _ = cancel_after(2)
    out = tmp_path / "out.mcap"
    with pytest.raises(Cancelled):
        post("p.ngc", "biglide3", out, text=SQUARE, cancelled=cancelled)
    assert list(tmp_path.iterdir()) == []


def test_progress_reports_stages_in_order_with_fractions(tmp_path):
    seen: list[tuple[str, float]] = []
    post("p.ngc", "biglide3", tmp_path / "o.mcap", text=SQUARE, progress=lambda s, f: seen.append((s, f)))
    stages = [s for s, _ in seen]
    assert stages[0] == "interpret" and stages[-1] == "write" and "plan" in stages
    plan = [f for s, f in seen if s == "plan"]
    assert plan == sorted(plan) and plan[-1] == 1.0 and all(0 <= f <= 1 for _, f in seen)
    assert seen[-1] == ("write", 1.0)


def test_tool_length_offset_enters_the_kinematics(tmp_path, biglide3):
    # G43.1 Z20: the tool is 20 mm longer, so the pivot P must stay 20 mm higher above the same tip.
    _, s, _ = _post(tmp_path, "G21 G90 G94\nG43.1 Z20\nG1 X10 Z5 F3000\nM2\n")
    longer = biglide3.with_tool_length(biglide3.tool_length + 20.0)
    np.testing.assert_allclose(_fk(longer, s.q[-1]), [10, 0, 5], atol=1e-6)
    np.testing.assert_allclose(_fk(biglide3, s.q[-1]), [10, 0, 25], atol=1e-6)


def test_summary_type_is_frozen(tmp_path):
    summary = _post(tmp_path, SQUARE)[0]
    assert isinstance(summary, PostSummary)
    with pytest.raises(AttributeError):
        summary.samples = 0  # type: ignore[misc]


def test_cli_prints_table_or_json_and_errors_without_traceback(tmp_path, capsys):
    prog = tmp_path / "p.ngc"
    prog.write_text(SQUARE)
    out = tmp_path / "o.mcap"
    assert main(["post", str(prog), "--machine", "biglide3", "-o", str(out)]) == 0
    captured = capsys.readouterr()
    assert "cycle time" in captured.out and "q1" in captured.out
    assert captured.err == ""  # no progress bar when stderr is not a terminal
    assert main(["post", str(prog), "--machine", "biglide3", "-o", str(out), "--json",
                 "--servo-rate", "250", "--origin=-10,0,5", "--feed-override", "0.8"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["servo_rate_hz"] == 250 and d["origin"] == [-10, 0, 5]
    prog.write_text("G21 G90 G94\nG1 X10 F3000\nG1 X400\nM2\n")
    assert main(["post", str(prog), "--machine", "biglide3", "-o", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert f"{prog}:3:" in err and "Traceback" not in err
    assert not (tmp_path / "x.mcap").exists()
    with pytest.raises(SystemExit):
        main(["post", str(prog), "--machine", "biglide3", "-o", str(out), "--origin", "1,2"])


def test_progress_bar_on_a_terminal(tmp_path, capsys, monkeypatch):
    import io

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    term = Terminal()
    monkeypatch.setattr("sys.stderr", term)
    prog = tmp_path / "p.ngc"
    prog.write_text(SQUARE)
    assert main(["post", str(prog), "--machine", "biglide3", "-o", str(tmp_path / "o.mcap")]) == 0
    shown = term.getvalue()
    assert "\rplan" in shown and "100.0 %" in shown
    assert shown.endswith("\r")  # the bar clears its line before the summary is printed
    assert "cycle time" in capsys.readouterr().out


def _messages(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in make_reader(f).iter_messages()]


DWELLS = "G21 G90 G94 G64\nG4 P45.5\nG1 X20 F6000\nG4 P101.2\nG1 Y20\nG4 P0.3\nM2\n"


def test_long_dwells_written_a_few_segments_at_a_time_make_the_same_file(tmp_path, monkeypatch):
    # A dwell before the first motion, a long one between two (6 segments of 20 000 ticks) and a short
    # one at the end: laid out a segment at a time the file is the one a single layout makes.
    post_module = importlib.import_module("modpkm_cnc.planning.post")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _post(tmp_path / "a", DWELLS)
    monkeypatch.setattr(post_module, "HOLD_SEGMENTS", 1)
    summary, stream, out = _post(tmp_path / "b", DWELLS)
    assert _messages(tmp_path / "a" / "out.mcap") == _messages(out)  # the metadata has the compute time
    assert summary.cycle_time_s > 147 and stream.t.size == summary.samples


def test_a_job_too_long_to_write_fails_at_its_line_before_writing(tmp_path):
    out = tmp_path / "out.mcap"
    with pytest.raises(PlanningError) as err:  # 10¹² samples: a typo in a dwell
        post("p.ngc", "biglide3", out, text="G21 G90\nG1 X20 F6000\nG4 P1000000000\nG1 X0\nM2\n")
    assert err.value.line == 3 and "samples" in str(err.value) and "dwell" in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_cancel_stops_a_long_dwell_soon(tmp_path):
    # A dwell of 5.8 days (5·10⁸ samples, under the bound) is written a few segments at a time and
    # polls for a cancel between them.
    cancelled, calls = cancel_after(20)
    with pytest.raises(Cancelled):
        post("p.ngc", "biglide3", tmp_path / "out.mcap", text="G21\nG1 X20 F6000\nG4 P500000\nM2\n",
             cancelled=cancelled)
    assert len(calls) == 21 and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("program", "machine", "unit"), [
    # B turns 60° about a tip that moves 1 µm: q3 = z + 150 (cos B - 1) peaks at B = 0, 10 mm past its
    # stroke; both ends are fine (a bug hunt's case: the checks were 0.5 mm of tip travel apart)
    ("G21 G90\nG0 X0 Y0 Z170 B-30\nG1 X0.001 B30 F100\nM2\n", "biglide4", "mm"),
    ("G21 G90\nG0 X0 Y0 Z170 A-25 B0\nG1 X0.0001 A25 F1000\nM2\n", "biglide5", "mm"),
    ("G21 G90\nG0 X0 Y0 Z170 B-30\nG1 B30 F100\nM2\n", "biglide4", "deg"),  # rotary-only: s in deg
])
def test_a_reorientation_past_a_stroke_is_refused_whatever_the_tip_travel(tmp_path, program, machine, unit):
    with pytest.raises(PlanningError, match=rf"prog.ngc:3: actuator stroke: joint q3 = 16\d\.\d+ mm is "
                       rf"above its stroke max 160 mm .*\(at s = [\d.]+ {unit} of the run\)"):
        _post(tmp_path, program, machine)
    assert not (tmp_path / "out.mcap").exists()


def test_pose_checks_are_dense_in_rotation_too():
    from modpkm_cnc.interpreter import interpret
    from modpkm_cnc.path import PathOptions, build_path
    from modpkm_cnc.planning.checks import dense_parameters

    text = "G21 G90 G64 P0.01\nG0 X0 Y0 Z100 A0 B0\nG1 X0.001 A20 B-40 F500\nG1 X10 A25 B-35\nM2\n"
    run = [r for r in build_path(interpret("p.ngc", text=text), axes=("X", "Y", "Z", "A", "B"),
                                 options=PathOptions()) if hasattr(r, "length")][-1]  # the feeds
    s = dense_parameters(run, 0.5, (3, 4), 0.2)
    angles = run.evaluate(s)[:, 3:]
    assert np.abs(np.diff(angles, axis=0)).max() <= 0.2 + 1e-9
    assert np.diff(s).max() <= 0.5 + 1e-12 and s[0] == 0.0 and s[-1] == run.length


def test_a_latin1_program_reads_alike_from_its_file_and_as_text_and_is_attached_verbatim(tmp_path):
    """Columns are byte offsets whichever way the program comes (a bug hunt saw 2:13 from parse, 2:19
    from post and 2:16 from the service for this line), and the attachment is the file's bytes."""
    from modpkm_cnc.interpreter import interpret
    from modpkm_cnc.output import read_attachments

    bad = tmp_path / "bad.ngc"
    bad.write_bytes(b"G0 X0 Y0\n(\xe9\xe9\xe9) G1 X5 X6 F100\nM2\n")
    messages = []
    for run in (lambda: list(interpret(bad)), lambda: post(bad, "biglide3", tmp_path / "o.mcap"),
                lambda: list(interpret("bad.ngc", text=bad.read_bytes().decode("latin-1")))):
        with pytest.raises(GCodeError) as err:
            run()
        messages.append(str(err.value).split(":", 1)[1])
    assert messages == ["2:13: Multiple X words on one line"] * 3
    good = tmp_path / "good.ngc"
    good.write_bytes(b"(caf\xe9 \xb0C)\nG0 X1 Y2\nM2\n")
    post(good, "biglide3", tmp_path / "g.mcap")
    assert read_attachments(tmp_path / "g.mcap")["good.ngc"] == ("text/x-gcode", good.read_bytes())
