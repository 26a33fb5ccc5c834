"""The compiled path evaluation (path/kernels.py) against the numpy piece formulas (path/pieces.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from modpkm_cnc.interpreter import interpret
from modpkm_cnc.kinematics import load_machine
from modpkm_cnc.path import PathOptions, Run, build_path
from modpkm_cnc.path.pieces import circlin_eval, quintic_eval
from modpkm_cnc.path.run import ARC, BLEND, HELIX, LINE

SAMPLES = Path(__file__).resolve().parents[1] / "gcode_samples"
ARCS = """G21 G90 G17 G64 P0.02 F1500
G0 X0 Y0 Z0
G1 X10 Y0
G2 X20 Y10 I0 J10
G3 X30 Y20 Z-2 I10 J0
G18 G2 X40 Z-2 I5 K0
G19 G3 Y30 Z3 J5 K2.5
G17 G1 X0 Y0 Z0
M2
"""


def reference(run: Run, s: np.ndarray, order: int) -> np.ndarray:
    sc = np.clip(s, 0.0, run.length)
    i = run.piece_index(sc)
    u = sc - run.breaks[i]
    blend = run.codes[i] == BLEND
    out = np.empty((s.size, len(run.axes)))
    out[~blend] = circlin_eval(run.circlin.take(run.sub[i[~blend]]), u[~blend], order)
    j = run.sub[i[blend]]
    out[blend] = quintic_eval(run.blend_coef[j], run.blend_T[j], u[blend], order)
    return out


def runs(program: str, machine: str, text: str | None = None) -> list[Run]:
    m = load_machine(machine)
    opts = PathOptions(path_tolerance=m.path_tolerance, orientation_tolerance=m.orientation_tolerance)
    items = build_path(interpret(program, text=text), axes=m.axes, options=opts)
    return [r for r in items if isinstance(r, Run)]


@pytest.mark.parametrize(("program", "machine", "text"), [
    (str(SAMPLES / "contour3.ngc"), "biglide3", None), (str(SAMPLES / "simultaneous5.ngc"), "biglide5", None),
    (str(SAMPLES / "simultaneous4.ngc"), "biglide4", None), ("arcs.ngc", "biglide3", ARCS),
])
def test_compiled_jet_is_the_piece_formulas(program, machine, text):
    found = runs(program, machine, text)
    codes = np.concatenate([r.codes for r in found])
    assert (codes == BLEND).any() and (codes != BLEND).any()
    if text is not None:
        assert np.isin(codes, (ARC, HELIX)).any()
    rng = np.random.default_rng(7)
    for run in found:
        # random points, every break, and points outside the run (clipped to its ends)
        s = np.concatenate([rng.uniform(-1.0, run.length + 1.0, 2000), run.breaks, [-5.0, run.length + 5.0]])
        jet = run.evaluate_jet(s)
        blend = run.codes[run.piece_index(np.clip(s, 0, run.length))] == BLEND
        for order in range(3):
            ref = reference(run, s, order)
            assert np.array_equal(jet[order][blend], ref[blend])  # same operations, same bits
            np.testing.assert_allclose(jet[order], ref, rtol=1e-13, atol=1e-12)  # libm vs numpy sin/cos
            assert np.array_equal(run.evaluate(s, order), jet[order])


# An arc whose end radius differs from its start radius by 0.01 mm (accepted, as LinuxCNC does): the
# path gives it a linear drift, so its tip speed per mm of path is not 1 (0.9998-1.0002).
DRIFTING_ARC = "G21 G90 G17 G64 P0.02 F1500\nG0 X0 Y0 Z0\nG1 X10 Y0\nG2 X20 Y10 I0 J10.01\nG1 X20 Y30\nM2\n"


@pytest.mark.parametrize(("program", "machine", "text"), [
    (str(SAMPLES / "contour3.ngc"), "orthoglide", None),
    (str(SAMPLES / "simultaneous5.ngc"), "biglide5", None), ("drift.ngc", "biglide3", DRIFTING_ARC)])
def test_compiled_feed_caps_are_the_tip_feed_over_the_tip_speed(program, machine, text):
    # The compiled pass evaluates |d tip/ds| except on lines: the same bits as the tangent's norm on
    # blends (libm's sin/cos may differ from numpy's in the last place on arcs), the feed on lines.
    rng = np.random.default_rng(3)
    evaluated = 0  # samples on tip-feed pieces other than lines
    for run in runs(program, machine, text):
        s = np.concatenate([rng.uniform(0.0, run.length, 3000), run.breaks])
        i = run.piece_index(s)
        tip = np.linalg.norm(run.evaluate(s, 1)[:, list(run.tip_cols)], axis=1)
        expected = np.where(run.per_tip[i], run.cap[i] / np.maximum(tip, 1e-12), run.cap[i])
        fast = run.speed_limit(s)
        blend = (run.codes[i] == BLEND) & run.per_tip[i]
        evaluated += int(np.sum((run.codes[i] != LINE) & run.per_tip[i]))
        assert np.array_equal(fast[blend], expected[blend])
        np.testing.assert_allclose(fast, expected, rtol=1e-12)
        assert np.array_equal(run.speed_limit(s, run.evaluate(s, 1)), expected)  # the post-check's
    assert evaluated > 100


def test_evaluate_rejects_a_third_derivative():
    (run, *_) = runs(str(SAMPLES / "contour3.ngc"), "biglide3")
    with pytest.raises(ValueError, match="order must be 0, 1 or 2"):
        run.evaluate(np.zeros(1), 3)
