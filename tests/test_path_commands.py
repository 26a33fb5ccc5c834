"""``modpkm-cnc path``: the picture is written, errors are messages, not tracebacks."""

from __future__ import annotations

import pytest

from modpkm_cnc.cli import main

PROGRAM = """G21 G90 G64 P0.02
G0 X0 Y0 Z1
G1 Z0 F300
G1 X10 Y0
G1 X10 Y10 A5
G2 X20 Y10 I5 J0
G1 X20 Y0
G1 X30 Y0
G1 X20 Y0
G4 P0.5
G1 X20 Y-5
M2
"""


@pytest.mark.slow
def test_path_picture_is_written(tmp_path, capsys):
    prog = tmp_path / "part.ngc"
    prog.write_text(PROGRAM)
    out = tmp_path / "path.png"
    assert main(["path", str(prog), "-o", str(out), "--machine", "biglide5"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    assert "blends" in text and "reversal 1" in text and "zoom" in text
    zoomed = tmp_path / "zoom.png"
    assert main(["path", str(prog), "-o", str(zoomed), "--zoom", "10,0,0.2"]) == 0
    assert zoomed.stat().st_size > 0


def test_path_errors_are_messages(tmp_path, capsys):
    assert main(["path", str(tmp_path / "missing.ngc"), "-o", str(tmp_path / "x.png")]) == 2
    assert "no such file" in capsys.readouterr().err
    prog = tmp_path / "c.ngc"
    prog.write_text("G1 X1 C5 F100\nM2\n")
    assert main(["path", str(prog), "-o", str(tmp_path / "x.png"), "--machine", "biglide5"]) == 2
    assert "axis C is not on machine biglide5 (axes X Y Z A B)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["path", str(prog), "-o", str(tmp_path / "x.png"), "--zoom", "1,2"])
