"""Exports: CSV round trip; joint-space G-code replayed through our own interpreter and forward
kinematics stays within the tolerance of the commanded path and keeps the timing; atomic writes."""

from __future__ import annotations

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
    assert "worst tip deviation" in capsys.readouterr().out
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
