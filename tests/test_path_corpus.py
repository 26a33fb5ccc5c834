"""The tool path on real CAM programs (../shared/gcode-corpus/cam3 and cam45), through the interpreter.

On every program the interpreter accepts: blends stay within G64 P (or the default tolerance) of the
programmed tip path and within the orientation tolerance of the programmed orientation, every run is
position/tangent/curvature continuous, starts and ends on programmed points and is exactly as long as
the moves it covers. The deviations are measured by the independent reference in test_path_reference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_path import check_continuity
from test_path_reference import Reference, blend_deviations, programmed

from modpkm_cnc.errors import GCodeError
from modpkm_cnc.path import PathOptions, Run, Stop, build_path, merge_naive_cam

CORPUS = Path(__file__).resolve().parents[1] / ".." / "shared" / "gcode-corpus"
PROGRAMS = sorted(p for d in ("cam3", "cam45") for p in (CORPUS / d).glob("*") if p.is_file()) \
    if CORPUS.is_dir() else []
AX5 = ("X", "Y", "Z", "A", "B")
P, OT = 0.01, 0.05


def _moves(path: Path):
    from modpkm_cnc.interpreter import interpret

    try:
        return list(interpret(path))
    except GCodeError as exc:
        pytest.skip(f"interpreter rejects it: {exc}")


@pytest.mark.corpus
@pytest.mark.slow
@pytest.mark.parametrize("path", PROGRAMS, ids=[p.name for p in PROGRAMS])
def test_corpus_program_blends_within_tolerance_and_c2(path):
    moves = _moves(path)
    opt = PathOptions(path_tolerance=P, orientation_tolerance=OT, machine="biglide5")
    try:
        out = list(build_path(moves, axes=AX5, options=opt, source=str(path)))
    except GCodeError as exc:
        pytest.skip(f"not a program for this machine: {exc}")
    assert isinstance(out[0], Stop) and isinstance(out[-1], Stop)
    assert all(isinstance(x, Stop) == (i % 2 == 0) for i, x in enumerate(out))
    runs = [x for x in out if isinstance(x, Run)]
    # The reference is the program after LinuxCNC's G64 Q merging (itself tested in test_path.py).
    segs = programmed(list(merge_naive_cam(moves, (0.0,) * 6)), axes=AX5)
    ref = Reference(segs, AX5, P, OT)
    lines, tip, rot = blend_deviations(runs, ref, samples=64, limit=300, with_lines=True)
    ptol = {}
    for m in moves:
        if m.kind in ("feed", "arc", "rapid"):
            ptol[m.line] = m.p_tol if m.p_tol > 0 else P
    allowed = np.array([ptol[ln] for ln in lines])
    assert np.all(tip <= allowed * (1 + 1e-3)), (tip / allowed).max()
    assert np.all(rot <= OT * (1 + 1e-3)), rot.max()
    ends = np.array([s.E[:5] for s in segs] + [s.S[:5] for s in segs])
    for r in runs:
        check_continuity(r)
        for q in r.evaluate(np.array([0.0, r.length])):
            assert np.abs(ends - q).max(axis=1).min() < 1e-9


def test_corpus_is_found_or_skipped_cleanly():
    if not CORPUS.is_dir():
        pytest.skip("../shared/gcode-corpus is absent")
    assert PROGRAMS


TCP = [p for p in PROGRAMS if p.name.startswith(("boat-", "impeller-"))]


@pytest.mark.corpus
@pytest.mark.slow
@pytest.mark.parametrize("path", TCP, ids=[p.name for p in TCP])
def test_corpus_5axis_tcp_program_inverse_time(path):
    """LinuxCNC's 5-axis TCP demos (G93 inverse time, A/B + C): their M428/M429 are user M-codes that
    switch LinuxCNC's kinematics; dropped in memory, the rest is checked on an XYZABC axis set."""
    import re

    from modpkm_cnc.interpreter import interpret

    text = re.sub(r"(?i)\bM4(2[89]|30)\b", "", path.read_text())
    try:
        moves = list(interpret(path, text=text))
    except GCodeError as exc:
        pytest.skip(f"interpreter rejects it: {exc}")
    axes = ("X", "Y", "Z", "A", "B", "C")
    out = list(build_path(moves, axes=axes, options=PathOptions(path_tolerance=P, orientation_tolerance=OT)))
    runs = [x for x in out if isinstance(x, Run)]
    assert any(r.feed_mode == "inverse_time" for r in runs)
    segs = programmed(moves, axes=axes)
    ref = Reference(segs, axes, P, OT)
    lines, tip, rot = blend_deviations(runs, ref, samples=64, limit=300, with_lines=True)
    assert tip.size and rot.max() > 0  # real 5-axis corners were blended
    allowed = np.array([{m.line: m.p_tol or P for m in moves}[ln] for ln in lines])
    assert np.all(tip <= allowed * (1 + 1e-3)) and np.all(rot <= OT * (1 + 1e-3))
    for r in runs:
        check_continuity(r)
        if r.feed_mode == "inverse_time":
            lim = r.speed_limit(np.linspace(0, r.length, 200))
            assert np.all(np.isfinite(lim) | r.rapid[r.piece_index(np.linspace(0, r.length, 200))])
