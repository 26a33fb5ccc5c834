"""Exact pieces: arcs stay on their radius, helices keep their pitch, derivatives match finite
differences, every piece ends where the program says."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_path_reference import RIGHT_HANDED, Seg

from modpkm_cnc.interpreter.moves import Move
from modpkm_cnc.path import PathOptions, Run, build_path

AX5 = ("X", "Y", "Z", "A", "B")
OPT = PathOptions(path_tolerance=0.01, orientation_tolerance=0.05)


def runs_of(moves, axes=AX5, options=OPT, start=None):
    return [r for r in build_path(moves, axes=axes, options=options, start=start) if isinstance(r, Run)]


def arc(line, end, center, plane="XY", turns=1, feed=600.0):
    return Move(line, "arc", tuple(float(v) for v in end), center=center, plane=plane, turns=turns,
                feed=feed)


def feed(line, *end, f=600.0, **kw):
    e = tuple(float(v) for v in end) + (0.0,) * (6 - len(end))
    return Move(line, "feed", e, feed=f, **kw)


@pytest.mark.parametrize("plane", ["XY", "XZ", "YZ"])
@pytest.mark.parametrize("turns", [1, -1, 2, -3])
def test_arc_stays_on_radius_and_ends_on_program(plane, turns):
    i1, i2, nrm = RIGHT_HANDED[plane]
    R = 7.0
    start = np.zeros(6)
    start[i1] = R
    end = np.zeros(6)
    end[i1], end[i2] = R * np.cos(2.0), R * np.sin(2.0)
    (run,) = runs_of([arc(1, end, (0.0, 0.0), plane, turns)], start=start)
    assert run.kinds == ("arc",)
    s = np.linspace(0, run.length, 2001)
    P = run.evaluate(s)
    assert np.allclose(np.hypot(P[:, i1], P[:, i2]), R, atol=1e-12)
    assert np.allclose(P[:, nrm], 0.0)
    assert np.allclose(P[-1], end[:5], atol=1e-12)
    # Sweep sign and size against the independent reference, through the arc length.
    ref = Seg(1, "arc", start, end, (0.0, 0.0), plane, turns)
    assert run.length == pytest.approx(ref.tip_length(), rel=1e-6)
    # The middle of the arc is the reference's middle (direction of travel).
    assert np.allclose(run.evaluate(np.array([run.length / 2]))[0, :3], ref.sample(3)[1, :3], atol=1e-9)
    # Unit tip speed: the parameter is tip arc length.
    assert np.allclose(np.linalg.norm(run.evaluate(s, 1)[:, :3], axis=1), 1.0)


def test_full_circle_when_start_equals_end():
    (run,) = runs_of([arc(1, (10, 0, 0, 0, 0, 0), (5.0, 0.0), "XY", -1)], start=(10, 0, 0, 0, 0, 0))
    assert run.length == pytest.approx(2 * np.pi * 5)
    assert run.evaluate(np.array([run.length / 2]))[0, 0] == pytest.approx(0.0, abs=1e-12)


def test_helix_keeps_its_pitch_and_rotary_is_linear_in_progress():
    R, h, turns = 3.0, 6.0, 3
    end = (R, 0, h, 30.0, 0, 0)
    (run,) = runs_of([arc(1, end, (0.0, 0.0), "XY", turns)], start=(R, 0, 0, 0, 0, 0))
    assert run.kinds == ("helix",)
    s = np.linspace(0, run.length, 3001)
    P = run.evaluate(s)
    ang = np.unwrap(np.arctan2(P[:, 1], P[:, 0]))
    assert np.allclose(np.hypot(P[:, 0], P[:, 1]), R, atol=1e-12)
    pitch = h / turns  # mm of Z per turn
    assert np.allclose(P[:, 2], ang / (2 * np.pi) * pitch, atol=1e-9)
    assert np.allclose(P[:, 3], 30.0 * s / run.length, atol=1e-9)
    assert run.length == pytest.approx(np.hypot(2 * np.pi * R * turns, h))


def test_radius_mismatch_is_absorbed_and_end_is_exact():
    # The end radius is 1e-4 mm larger than the start radius, as CAM output often has.
    (run,) = runs_of([arc(1, (0, 5.0001, 0, 0, 0, 0), (0.0, 0.0), "XY", 1)], start=(5, 0, 0, 0, 0, 0))
    P = run.evaluate(np.linspace(0, run.length, 501))
    assert np.allclose(P[-1, :2], (0, 5.0001), atol=1e-12)
    assert np.abs(np.hypot(P[:, 0], P[:, 1]) - 5.0).max() < 2e-4


def _fd_check(run: Run, n: int = 400) -> None:
    """Derivatives of evaluate against central differences inside every piece (step a small fraction
    of the piece, so that micron-long blends are resolved too)."""
    for k in range(run.n_pieces):
        a, b = run.breaks[k], run.breaks[k + 1]
        h = min(1e-5, 1e-3 * (b - a))
        if h < 1e-9:
            continue
        s = np.linspace(a + 2 * h, b - 2 * h, max(3, n // run.n_pieces))
        pp, pm = run.evaluate(s + h), run.evaluate(s - h)
        d1, d2 = run.evaluate(s, 1), run.evaluate(s, 2)
        assert np.allclose((pp - pm) / (2 * h), d1, atol=1e-6 * (1 + np.abs(d1).max()))
        fd2 = (run.evaluate(s + h, 1) - run.evaluate(s - h, 1)) / (2 * h)
        assert np.allclose(fd2, d2, atol=1e-5 * (1 + np.abs(d2).max()))


def test_derivatives_match_finite_differences_on_every_kind():
    moves = [
        feed(1, 10, 0, 0, 0, 0),
        feed(2, 10, 10, 1, 5, -3),            # line with rotary motion
        arc(3, (0, 20, 1, 5, -3, 0), (0.0, 10.0), "XY", 1),
        arc(4, (0, 20, 5, 8, -3, 0), (5.0, 20.0), "XY", -2),  # helix: arcs with axial motion
        feed(5, 4, 24, 5, 10, 0),
    ]
    runs = runs_of(moves)
    kinds = {k for r in runs for k in r.kinds}
    assert {"line", "arc", "helix", "blend"} <= kinds
    for r in runs:
        _fd_check(r)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-20, 20)] * 3, st.floats(-30, 30), st.floats(-30, 30)),
                min_size=2, max_size=8))
def test_derivatives_match_finite_differences_on_random_5axis_polylines(pts):
    moves = [feed(i + 1, *p) for i, p in enumerate(pts)]
    for r in runs_of(moves):
        _fd_check(r, 200)


def test_rotary_only_move_uses_angle_as_parameter():
    moves = [feed(1, 0, 0, 0, 30, 40, f=600)]
    (run,) = runs_of(moves)
    assert run.kinds == ("rotary",)
    assert run.length == pytest.approx(50.0)     # deg, the rotary norm
    assert np.allclose(run.evaluate(np.array([25.0]))[0], (0, 0, 0, 15, 20))
    assert np.allclose(run.speed_limit(np.array([10.0])), 10.0)  # 600 deg/min on the rotary norm
    assert np.all(np.isfinite(run.evaluate(np.linspace(0, 50, 11), 1)))


def test_line_at_and_piece_index():
    moves = [feed(3, 10, 0), feed(7, 10, 10)]
    (run,) = runs_of(moves)
    assert run.breaks[0] == 0 and run.breaks[-1] == pytest.approx(run.length)
    assert np.all(np.diff(run.breaks) > 0)
    assert list(run.line_at(np.array([0.0, 5.0, run.length]))) == [3, 3, 7]
    assert run.piece_index(np.array([run.length]))[0] == run.n_pieces - 1
