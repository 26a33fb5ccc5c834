"""Exports: CSV round trip; joint-space G-code replayed through our own interpreter and forward
kinematics stays within the tolerance of the commanded path and keeps the timing; atomic writes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from test_verify_support import THREE_AXIS, posted

from modpkm_cnc.cli import main
from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.interpreter import interpret
from modpkm_cnc.output.export import joint_gcode, replay_gcode, write_csv, write_gcode
from modpkm_cnc.output.verify import load


@pytest.fixture(scope="module")
def rec():
    return load(posted())


def test_csv_round_trip(rec, tmp_path):
    out = write_csv(rec, tmp_path / "s.csv")
    header = out.read_text().splitlines()[0].split(",")
    assert header[0] == "t_s" and header[1] == "q1_mm" and header[-1] == "q5_mm_s2"
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    nj = len(rec.joint_names)
    np.testing.assert_allclose(table[:, 0], rec.t, rtol=1e-14, atol=1e-15)
    for k, arr in enumerate((rec.q, rec.qd, rec.qdd)):
        np.testing.assert_allclose(table[:, 1 + k * nj: 1 + (k + 1) * nj], arr, rtol=1e-14, atol=1e-9)


@pytest.mark.parametrize("tolerance", [0.01, 0.002])
def test_joint_gcode_replays_within_tolerance(rec, tolerance):
    prog = joint_gcode(rec, tolerance)
    assert prog.deviation <= tolerance
    back = replay_gcode(rec, prog.text)
    # the points (rounded to 1e-5 mm) and the straight joint-space segments between them, by FK
    assert back.deviation <= tolerance + 1e-4
    lines = prog.text.splitlines()
    assert back.points == sum(line.startswith(("G0 ", "G1 ")) for line in lines)
    assert back.points + sum(line.startswith("G4 ") for line in lines) == prog.keep.size
    assert back.duration_s == pytest.approx(rec.t[-1] - rec.t[0], abs=1e-4)
    assert prog.keep.size < rec.t.size / 3  # it does compress


def test_tighter_tolerance_needs_more_points(rec):
    coarse, fine = joint_gcode(rec, 0.05), joint_gcode(rec, 0.002)
    assert fine.keep.size > coarse.keep.size
    assert set(coarse.keep[[0, -1]]) == {0, rec.t.size - 1}


def test_joint_gcode_uses_joint_letters_and_inverse_time(rec):
    text = joint_gcode(rec).text
    assert "G93" in text and text.rstrip().endswith("M2")
    moves = [m for m in interpret("j.ngc", text=text) if m.kind == "feed"]
    assert moves and all(m.feed_mode == "inverse_time" and m.feed > 0 for m in moves)
    g1 = next(line for line in text.splitlines() if line.startswith("G1 "))
    assert [w[0] for w in g1.split()[1:]] == ["X", "Y", "Z", "A", "B", "F"]


def test_a_bad_tolerance_is_an_error_and_writes_nothing(rec, tmp_path):
    out = tmp_path / "j.ngc"
    out.write_text("keep me")
    with pytest.raises(ModpkmError, match="tolerance"):
        write_gcode(rec, out, tolerance=-1)
    assert out.read_text() == "keep me"
    with pytest.raises(ModpkmError, match="cannot write"):
        write_csv(rec, tmp_path / "missing-folder" / "s.csv")
    assert not list(tmp_path.glob(".*.part"))


def test_cli_export(tmp_path, capsys):
    csv, ngc = tmp_path / "s.csv", tmp_path / "s.ngc"
    assert main(["export", str(posted()), "--csv", str(csv), "--gcode", str(ngc), "--tolerance", "0.01"]) == 0
    assert csv.stat().st_size > 0 and ngc.read_text().startswith("( joint-space program")
    assert "tip deviation at most" in capsys.readouterr().out
    assert main(["export", str(posted())]) == 2
    assert main(["export", str(posted()), "--gcode", str(ngc), "--tolerance", "0"]) == 2


def test_three_axis_export_uses_x_y_z():
    rec3 = load(posted("biglide3", THREE_AXIS))
    prog = joint_gcode(rec3)
    g1 = next(line for line in prog.text.splitlines() if line.startswith("G1 "))
    assert [w[0] for w in g1.split()[1:]] == ["X", "Y", "Z", "F"]
    assert replay_gcode(rec3, prog.text).deviation <= rec3.machine.path_tolerance + 1e-4


def test_the_header_says_how_far_the_tip_leaves_the_path_when_the_samples_are_too_sparse():
    # At 7.5 Hz two servo samples are already further apart than 0.01 mm of path allows: the program
    # says the deviation it has, not the tolerance it was asked for.
    sparse = joint_gcode(load(posted(servo_rate=7.5)), 0.01)
    assert sparse.deviation > 0.01
    header = sparse.text.splitlines()[2]
    assert f"leaves the path by up to {sparse.deviation:.4g} mm" in header and "stays within" not in header
    assert "stays within 0.01 mm" in joint_gcode(load(posted()), 0.01).text.splitlines()[2]


TOOL5 = """G21 G90 G64 P0.01
G0 X0 Y0 Z10 A0 B0
G1 A10 B15 F2000
G1 X10 Y5 F1000
G43.1 Z20
G1 X20 Y0 F1000
G4 P0.2
G49
G1 X0 Y0 A0 B0 F1500
M2
"""

HOLDS = """G21 G90 G64 P0.01
G0 X0 Y0 Z5
G1 X10 F1200
G4 P0.3
G1 Y10
G4 P0.25
G0 Z10
G1 X0 Y0 F600
M2
"""


def _brute_force_deviation(rec, keep, intervals=64):
    """Reference: the worst tip distance from the commanded path of the FK of every exported straight
    joint-space segment at ``intervals`` + 1 points, leaving out the segments inside a recorded
    tool-length move (joint lines by design)."""
    from modpkm_cnc.output.verify import rebuild_runs, tool_poses

    mach = rec.machine
    poses, _, pmap = tool_poses(rec, rebuild_runs(rec))
    i, j = keep[:-1], keep[1:]
    use = np.any(rec.q[j] != rec.q[i], axis=1)
    for t0, t1, _line in rec.summary.get("tool_moves", ()):
        use &= ~((rec.t[i] > t0) & (rec.t[j] < t1))
    i, j = i[use], j[use]
    u = np.linspace(0.0, 1.0, intervals + 1)
    q = (rec.q[i][:, None] + u[None, :, None] * (rec.q[j] - rec.q[i])[:, None]).reshape(-1, rec.q.shape[1])
    seed = poses[np.round(i[:, None] + u[None, :] * (j - i)[:, None]).astype(int).ravel()]
    err = pmap.locate(mach.forward(q, seed=seed, check=False)).error
    lin = [c for c, a in enumerate(mach.axes) if a in "XYZ"]
    return float(np.linalg.norm(err[:, lin], axis=1).max())


def test_the_claimed_deviation_bounds_every_segment_densely_checked():
    # simultaneous5 at 0.01 mm: the old check at u = 1/4, 1/2, 3/4 said 0.009974 mm where a segment's
    # chord reaches 0.010456 mm at u = 0.625
    text = (Path(__file__).parents[1] / "gcode_samples" / "simultaneous5.ngc").read_text()
    rec5 = load(posted("biglide5", text))
    prog = joint_gcode(rec5, 0.01)
    true = _brute_force_deviation(rec5, prog.keep)
    # the file's joint values are rounded to 1e-5 mm: the bound holds for the chords as written too
    written = _brute_force_deviation(dataclasses.replace(rec5, q=np.round(rec5.q, 5)), prog.keep)
    assert max(true, written) <= prog.deviation <= 0.01
    assert "stays within 0.01 mm" in prog.text.splitlines()[2]


def test_a_sparse_stream_reports_at_least_its_real_deviation():
    # at 1 Hz the old header said "up to 2.823 mm" where the segments reach 3.4 mm
    rec1 = load(posted("biglide3", HOLDS, servo_rate=1.0))
    prog = joint_gcode(rec1, 0.01)
    true = _brute_force_deviation(rec1, prog.keep, intervals=512)
    assert true <= prog.deviation <= true * 1.05
    assert f"leaves the path by up to {prog.deviation:.4g} mm" in prog.text.splitlines()[2]


def test_a_tool_length_move_is_one_joint_line_and_no_warning(tmp_path, capsys):
    path = posted("biglide5", TOOL5)
    rec5 = load(path)
    moves = rec5.summary["tool_moves"]
    assert len(moves) == 2
    ngc = tmp_path / "t.ngc"
    assert main(["export", str(path), "--gcode", str(ngc)]) == 0
    assert "warning" not in capsys.readouterr().err
    prog = joint_gcode(rec5)
    assert prog.deviation <= rec5.machine.path_tolerance
    for t0, t1, _line in moves:
        inside = (rec5.t[prog.keep] > t0) & (rec5.t[prog.keep] < t1)
        assert inside.sum() == 2  # the first and last sample of the move: one G1 between them
    assert _brute_force_deviation(rec5, prog.keep) <= prog.deviation
    back = replay_gcode(rec5, ngc.read_text())
    assert back.tool_move_deviation <= 1e-5  # the stream's samples lie on the program's joint lines
    assert back.deviation <= rec5.machine.path_tolerance + 1e-4
    assert back.duration_s == pytest.approx(rec5.t[-1] - rec5.t[0], abs=1e-4)


def test_the_same_output_for_csv_and_gcode_is_refused(tmp_path, capsys):
    same = tmp_path / "same.out"
    assert main(["export", str(posted()), "--csv", str(same), "--gcode", str(same)]) == 2
    assert not same.exists() and "different paths" in capsys.readouterr().err
    same.write_text("keep me")
    link = tmp_path / "link.out"
    link.symlink_to(same)
    assert main(["export", str(posted()), "--csv", str(same), "--gcode", str(link)]) == 2
    assert main(["export", str(posted()), "--csv", str(link), "--gcode", str(same)]) == 2
    dangling = tmp_path / "dangling.out"
    dangling.symlink_to(tmp_path / "new.out")
    assert main(["export", str(posted()), "--csv", str(tmp_path / "new.out"), "--gcode", str(dangling)]) == 2
    assert same.read_text() == "keep me" and not (tmp_path / "new.out").exists()
    assert not list(tmp_path.glob(".*.part"))
