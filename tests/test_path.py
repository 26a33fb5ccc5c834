"""build_path: stops, runs, blending within tolerance, continuity, feed caps, errors, streaming."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_path_reference import Reference, blend_deviations, programmed

from modpkm_cnc.errors import GCodeError
from modpkm_cnc.interpreter.moves import Move
from modpkm_cnc.path import PathOptions, Run, Stop, build_path

AX5 = ("X", "Y", "Z", "A", "B")
P, OT = 0.01, 0.05
OPT = PathOptions(path_tolerance=P, orientation_tolerance=OT)


def feed(line, *end, f=600.0, **kw):
    e = tuple(float(v) for v in end) + (0.0,) * (6 - len(end))
    return Move(line, "feed", e, feed=f, **kw)


def rapid(line, *end, **kw):
    e = tuple(float(v) for v in end) + (0.0,) * (6 - len(end))
    return Move(line, "rapid", e, **kw)


def arc(line, end, center, plane="XY", turns=1, f=600.0, **kw):
    return Move(line, "arc", tuple(float(v) for v in end), center=center, plane=plane, turns=turns, feed=f,
                **kw)


def items(moves, axes=AX5, options=OPT, **kw):
    out = list(build_path(moves, axes=axes, options=options, **kw))
    if len(out) == 1:  # nothing moved: the start and end stops are one
        assert out[0].reason == "end" and "start" in out[0].reasons
        return out
    # The contract: stop, run, stop, ..., run, stop.
    assert isinstance(out[0], Stop) and out[0].reason == "start"
    assert isinstance(out[-1], Stop) and out[-1].reason == "end"
    assert all(isinstance(x, Stop) == (i % 2 == 0) for i, x in enumerate(out))
    return out


def runs(moves, **kw):
    return [x for x in items(moves, **kw) if isinstance(x, Run)]


def stops(moves, **kw):
    return [x for x in items(moves, **kw) if isinstance(x, Stop)]


def check_continuity(run: Run) -> None:
    """Pose, d/ds and d²/ds² continuous across every piece boundary.

    One-sided limits are extrapolated to the boundary from points just inside each piece (a first-order
    Taylor step, with a one-sided difference for the third derivative), so the residual is O(eps²).
    """
    inner = run.breaks[1:-1]
    if inner.size == 0:
        return
    lens = np.diff(run.breaks)
    # Step off each boundary by a small fraction of the shorter neighbour (blends can be microns long).
    e = np.maximum(1e-6 * np.minimum(lens[:-1], lens[1:]), 1e-13 * (1 + inner))
    for order, tol in ((0, 1e-9), (1, 1e-7), (2, 1e-5)):
        lo1, lo2 = run.evaluate(inner - e, order), run.evaluate(inner - 2 * e, order)
        hi1, hi2 = run.evaluate(inner + e, order), run.evaluate(inner + 2 * e, order)
        left, right = 2 * lo1 - lo2, 2 * hi1 - hi2
        # Relative to the size of the derivative over the two neighbouring pieces.
        frac = np.linspace(0, 1, 9)
        sl = (run.breaks[:-2, None] + frac * lens[:-1, None]).ravel()
        sr = (run.breaks[1:-1, None] + frac * lens[1:, None]).ravel()
        mag = np.maximum(np.abs(run.evaluate(sl, order)).reshape(inner.size, -1).max(axis=1),
                         np.abs(run.evaluate(sr, order)).reshape(inner.size, -1).max(axis=1))
        jump = np.abs(left - right).max(axis=1) / (1 + mag)
        assert jump.max() <= tol, (order, jump.max(), int(jump.argmax()))


def ends_match_program(all_runs, moves, axes=AX5) -> None:
    """Each run starts and ends exactly on programmed points (rest-to-rest)."""
    pts = np.array([m.end for m in moves if m.end is not None] + [(0.0,) * 6])[:, :len(axes)]
    for r in all_runs:
        for q in (r.evaluate(np.array([0.0]))[0], r.evaluate(np.array([r.length]))[0]):
            assert np.abs(pts - q).max(axis=1).min() < 1e-9


# -- blending ---------------------------------------------------------------------------------------

def square(n=4, size=10.0):
    pts = [(size, 0), (size, size), (0, size), (0, 0)] * n
    return [feed(i + 1, x, y) for i, (x, y) in enumerate(pts)]


def test_square_corners_are_blended_within_tolerance_and_continuous():
    moves = square()
    (run,) = runs(moves)
    assert run.kinds.count("blend") == len(moves) - 1
    check_continuity(run)
    ref = Reference(programmed(moves), AX5, P, OT)
    worst_tip, worst_rot = blend_deviations([run], ref)
    assert worst_tip <= P * (1 + 1e-3)
    assert worst_tip > 0.9 * P  # the blends use the tolerance, they are not needlessly tight
    ends_match_program([run], moves)


@pytest.mark.parametrize("ptol", [0.001, 0.05, 0.5])
def test_g64_p_overrides_the_default_tolerance(ptol):
    moves = [feed(1, 10, 0, p_tol=ptol), feed(2, 10, 10, p_tol=ptol), feed(3, 20, 10, p_tol=ptol)]
    (run,) = runs(moves)
    ref = Reference(programmed(moves), AX5, ptol, OT)
    worst_tip, _ = blend_deviations([run], ref)
    assert worst_tip <= ptol * (1 + 1e-3) and worst_tip > 0.9 * ptol


def test_five_axis_corner_blends_the_rotary_axes_within_orientation_tolerance():
    # The tip goes straight on; only the rotary rate changes: a corner in 5-D that LinuxCNC would not blend.
    moves = [feed(1, 10, 0, 0, 20, 0), feed(2, 20, 0, 0, 20, 10)]
    (run,) = runs(moves)
    assert "blend" in run.kinds
    check_continuity(run)
    ref = Reference(programmed(moves), AX5, P, OT)
    worst_tip, worst_rot = blend_deviations([run], ref)
    assert worst_tip <= 1e-12 and OT * 0.9 < worst_rot <= OT * (1 + 1e-3)
    k = run.kinds.index("blend")
    X = run.evaluate(np.linspace(run.breaks[k], run.breaks[k + 1], 500))
    # Independent check of the orientation alone: distance to the programmed rotary polyline at the
    # programmed point with the same X (the tip moves along X only).
    x = X[:, 0]
    prog_a = np.interp(x, [0, 10, 20], [0, 20, 20])
    prog_b = np.interp(x, [0, 10, 20], [0, 0, 10])
    assert np.hypot(X[:, 3] - prog_a, X[:, 4] - prog_b).max() <= OT * (1 + 1e-3)
    assert np.abs(X[:, 1:3]).max() < 1e-12


def test_line_to_tangent_arc_gets_a_curvature_blend():
    moves = [feed(1, 10, 0), arc(2, (20, 10, 0, 0, 0, 0), (10.0, 10.0), "XY", 1), feed(3, 20, 20)]
    (run,) = runs(moves)
    assert run.kinds.count("blend") == 2
    check_continuity(run)
    ref = Reference(programmed(moves), AX5, P, OT)
    assert blend_deviations([run], ref)[0] <= P * (1 + 1e-3)


def test_arc_arc_corner_is_blended_within_tolerance():
    # Two arcs meeting at 90 degrees (a scallop), in XZ and with a helix in between.
    moves = [arc(1, (10, 0, 0, 0, 0, 0), (5.0, 0.0), "XZ", -1),
             arc(2, (20, 0, 0, 0, 0, 0), (15.0, 0.0), "XZ", -1),
             arc(3, (20, 5, 2, 0, 0, 0), (20.0, 2.5), "XY", 1)]
    all_runs = runs(moves)
    ref = Reference(programmed(moves), AX5, P, OT)
    assert blend_deviations(all_runs, ref)[0] <= P * (1 + 1e-3)
    for r in all_runs:
        check_continuity(r)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-20, 20)] * 3, st.floats(-20, 20), st.floats(-20, 20)),
                min_size=3, max_size=10),
       st.sampled_from([0.001, 0.01, 0.2]))
def test_random_5axis_polylines_stay_within_tolerance_and_are_c2(pts, ptol):
    moves = [feed(i + 1, *p, p_tol=ptol) for i, p in enumerate(pts)]
    all_runs = runs(moves)
    ref = Reference(programmed(moves), AX5, ptol, OT)
    worst_tip, worst_rot = blend_deviations(all_runs, ref, samples=120)
    assert worst_tip <= ptol * (1 + 1e-3) and worst_rot <= OT * (1 + 1e-3)
    for r in all_runs:
        check_continuity(r)
        assert np.all(np.diff(r.breaks) > 0)
    ends_match_program(all_runs, moves)


def test_blend_never_takes_more_than_half_a_neighbour():
    # A 0.002 mm step between two long lines: the blends are limited by the short piece, not by P.
    moves = [feed(1, 10, 0), feed(2, 10, 0.002), feed(3, 20, 0.002)]
    (run,) = runs(moves, options=PathOptions(path_tolerance=1.0, orientation_tolerance=OT))
    b = [k for k, kind in enumerate(run.kinds) if kind == "blend"]
    assert len(b) == 2
    for k in b:
        assert (run.breaks[k + 1] - run.breaks[k]) / 2 <= 0.5 * 0.002 + 1e-12
    check_continuity(run)


# -- stops ------------------------------------------------------------------------------------------

def test_reversal_becomes_a_stop_not_a_loop():
    moves = [feed(1, 10, 0), feed(2, 0, 0), feed(3, 0, 5)]
    out = items(moves)
    kinds = [x.reason for x in out if isinstance(x, Stop)]
    assert kinds == ["start", "reversal", "end"]
    first = out[1]
    X = first.evaluate(np.linspace(0, first.length, 2001))
    assert X[:, 0].max() <= 10.0 + 1e-12 and np.abs(X[:, 1]).max() == 0.0
    assert out[2].line == 1


def test_near_reversal_also_stops():
    moves = [feed(1, 10, 0), feed(2, 0, 0.1), feed(3, -5, 0.1)]
    assert [s.reason for s in stops(moves)] == ["start", "reversal", "end"]


def test_g61_stops_at_every_block_and_g61_1_at_every_corner():
    pts = [(10, 0), (20, 0), (20, 10), (30, 10)]
    g61 = [feed(i + 1, x, y, path_mode="exact_stop") for i, (x, y) in enumerate(pts)]
    assert [s.reason for s in stops(g61)] == ["start"] + ["exact_stop"] * 3 + ["end"]
    assert all(r.n_pieces == 1 for r in runs(g61))
    g611 = [feed(i + 1, x, y, path_mode="exact_path") for i, (x, y) in enumerate(pts)]
    # Collinear 1 -> 2 continues; the two 90 degree corners stop.
    assert [s.reason for s in stops(g611)] == ["start", "corner", "corner", "end"]
    assert all("blend" not in r.kinds for r in runs(g611))


def test_events_stop_and_merge_into_one_stop():
    moves = [feed(1, 10, 0), Move(2, "dwell", value=1.5), Move(3, "spindle", value=1000.0),
             Move(4, "dwell", value=0.5), feed(5, 20, 0), Move(6, "spindle", value=2000.0), feed(7, 30, 0),
             Move(8, "spindle", value=-2000.0), feed(9, 40, 0), Move(10, "tool_change", value=2),
             feed(11, 50, 0), Move(12, "coolant", value=8), feed(13, 60, 0), Move(14, "pause"),
             feed(15, 70, 0), Move(16, "end")]
    ss = stops(moves)
    assert [s.reason for s in ss] == ["start", "spindle", "spindle", "tool_change", "pause", "end"]
    assert ss[1].dwell_s == pytest.approx(2.0) and set(ss[1].reasons) == {"dwell", "spindle"}
    # Speed changes while turning and coolant do not stop the motion: 20 -> 30 and 50 -> 70 are runs.
    rr = runs(moves)
    assert [r.length for r in rr] == pytest.approx([10, 20, 10, 20, 10])


def test_tool_offset_and_feed_mode_changes_stop():
    moves = [feed(1, 10, 0), Move(2, "tool_offset", tool_offset=(0, 0, 5.0)),
             feed(3, 20, 0, tool_offset=(0, 0, 5.0)), Move(4, "feed_mode", feed_mode="inverse_time"),
             feed(5, 30, 0, f=2.0, feed_mode="inverse_time", tool_offset=(0, 0, 5.0))]
    assert [s.reason for s in stops(moves)] == ["start", "tool_offset", "feed_mode", "end"]
    rr = runs(moves)
    assert rr[0].tool_offset == (0, 0, 0) and rr[1].tool_offset == (0, 0, 5.0)
    assert rr[2].feed_mode == "inverse_time"
    # A move carrying another offset without an explicit event still splits the run.
    moves = [feed(1, 10, 0), feed(2, 20, 0, tool_offset=(0, 0, 1.0))]
    assert [s.reason for s in stops(moves)] == ["start", "tool_offset", "end"]


def test_rapid_feed_transitions_stop_unless_disabled():
    moves = [rapid(1, 0, 0, 10), rapid(2, 10, 0, 10), feed(3, 10, 0, 0), feed(4, 20, 0, 0),
             rapid(5, 20, 0, 10)]
    ss = stops(moves)
    assert [s.reason for s in ss] == ["start", "rapid_feed", "rapid_feed", "end"]
    rr = runs(moves)
    assert rr[0].rapid.all() and "blend" in rr[0].kinds and not rr[1].rapid.any()
    opt = PathOptions(path_tolerance=P, orientation_tolerance=OT, stop_rapid_feed=False)
    (one,) = runs(moves, options=opt)
    assert one.rapid.any() and not one.rapid.all()


def test_rotary_only_moves_stop_on_both_sides_unless_collinear():
    moves = [feed(1, 10, 0), feed(2, 10, 0, 0, 10), feed(3, 10, 0, 0, 20), feed(4, 10, 0, 0, 20, 5),
             feed(5, 20, 0, 0, 20, 5)]
    ss = stops(moves)
    assert [s.reason for s in ss] == ["start", "corner", "corner", "corner", "end"]
    rr = runs(moves)
    assert rr[1].kinds == ("rotary", "rotary") and rr[1].length == pytest.approx(20.0)
    check_continuity(rr[1])
    for r in rr:
        assert np.all(np.isfinite(r.evaluate(np.linspace(0, r.length, 50), 2)))


def test_zero_length_and_tiny_moves():
    moves = [feed(1, 10, 0), feed(2, 10, 0), feed(3, 10, 0), feed(4, 10 + 1e-12, 0), feed(5, 10, 10)]
    (run,) = runs(moves)
    assert set(run.lines) == {1, 5}  # the zero-length moves left no piece
    zig = [feed(i + 1, 1e-5 * (i + 1), 2e-6 * (i % 2)) for i in range(50)]
    rr = runs(zig)
    for r in rr:
        s = np.linspace(0, r.length, 500)
        for order in (0, 1, 2):
            assert np.all(np.isfinite(r.evaluate(s, order)))
        assert np.all(np.isfinite(r.speed_limit(s)))
        assert np.all(np.diff(r.breaks) > 0)
    ref = Reference(programmed(zig), AX5, P, OT)
    assert blend_deviations(rr, ref)[0] <= P * (1 + 1e-3)


def test_axis_not_on_machine_is_refused():
    moves = [feed(1, 10, 0), Move(2, "feed", (10, 5, 0, 0, 0, 15.0), feed=100.0)]
    opt = PathOptions(path_tolerance=P, orientation_tolerance=OT, machine="biglide5")
    with pytest.raises(GCodeError) as ei:
        list(build_path(moves, axes=AX5, options=opt, source="prog.ngc"))
    e = ei.value
    assert (e.file, e.line, e.col) == ("prog.ngc", 2, 1)
    assert e.message == "axis C is not on machine biglide5 (axes X Y Z A B)"
    # A zero value on the missing axis is fine.
    assert runs([Move(1, "feed", (1, 0, 0, 0, 0, 0.0), axes=frozenset("XC"), feed=1.0)])


# -- feed caps --------------------------------------------------------------------------------------

def test_speed_limits_per_feed_mode():
    rr = runs([rapid(1, 0, 0, 5), feed(2, 0, 0, 0, f=1200), feed(3, 10, 0, 0, f=600)])
    assert np.isinf(rr[0].speed_limit(np.array([1.0]))).all()
    lim = rr[1].speed_limit(np.linspace(0, rr[1].length, 2001))
    assert lim[0] == pytest.approx(20.0) and lim[-1] == pytest.approx(10.0)
    # The blend takes the smaller neighbour's feed, on the tip: cap * |d tip/ds| <= 10 mm/s there.
    run = rr[1]
    k = run.kinds.index("blend")
    s = np.linspace(run.breaks[k], run.breaks[k + 1], 101)
    tip = np.linalg.norm(run.evaluate(s, 1)[:, :3], axis=1)
    assert np.allclose(run.speed_limit(s) * tip, 10.0)
    # Inverse time: 1/F minutes per move whatever its length.
    (g93,) = runs([Move(1, "feed", (30, 0, 0, 0, 0, 0), feed=4.0, feed_mode="inverse_time")])
    assert g93.speed_limit(np.array([3.0]))[0] == pytest.approx(30 / 15.0)


# -- G64 Q ------------------------------------------------------------------------------------------

def test_naive_cam_merges_nearly_collinear_points_within_q():
    wiggle = [feed(i + 1, i + 1.0, 0.004 * (-1) ** i, q_tol=0.01) for i in range(20)]
    (run,) = runs(wiggle)
    assert run.n_pieces == 1 and run.lines[0] == 20
    (run,) = runs([feed(i + 1, i + 1.0, 0.004 * (-1) ** i, q_tol=0.003) for i in range(20)])
    assert run.n_pieces > 20  # off by more than Q: every corner kept (and blended)
    rot = [feed(i + 1, i + 1.0, 0.0, 0.0, float(i), q_tol=0.01) for i in range(5)]
    assert runs(rot)[0].kinds.count("line") == 5  # rotary motion is never merged


def test_naive_cam_keeps_inverse_time_moves_and_their_times():
    """G93: 1/F minutes per move; a merged chain would take only its last move's time (a bug hunt's
    case: 3 moves of 10 mm at F60 ran in 1 s instead of 3)."""
    g93 = [feed(i + 1, 10.0 * (i + 1), 0.005 * (i == 1), f=60.0, feed_mode="inverse_time", q_tol=0.01)
           for i in range(3)]
    (run,) = runs(g93)
    assert run.kinds.count("line") == 3
    s = np.linspace(0.0, run.length, 3001)
    seconds = np.trapezoid(1.0 / run.speed_limit(s), s)  # at the cap all along: the moves' times add up
    assert seconds == pytest.approx(3.0, rel=0.02)


# -- streaming ---------------------------------------------------------------------------------------

def test_build_path_streams_run_by_run():
    def endless():
        for i in itertools.count():
            yield feed(2 * i + 1, 10.0 * (i % 2), 0.0)
            yield Move(2 * i + 2, "dwell", value=0.1)
    first = list(itertools.islice(build_path(endless(), axes=AX5, options=OPT), 5))
    assert [type(x).__name__ for x in first] == ["Stop", "Run", "Stop", "Run", "Stop"]


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-2, 2), st.floats(-3, 3),
                          st.sampled_from([0, 0, 1, -1, 2]), st.sampled_from(["XY", "XZ", "YZ"])),
                min_size=2, max_size=7))
def test_random_lines_arcs_and_helices_stay_within_tolerance_and_are_c2(steps):
    """Arcs with consistent centres (on the bisector of start and end, offset by k) mixed with lines."""
    moves, pos = [], np.zeros(6)
    axis = {"X": 0, "Y": 1, "Z": 2}
    for i, (x, y, z, k, turns, plane) in enumerate(steps):
        end = np.array([x, y, z, 0.0, 0.0, 0.0])
        if turns == 0 or np.linalg.norm(end[:3] - pos[:3]) < 1e-3:
            moves.append(feed(i + 1, *end))
        else:
            c1, c2 = (axis[a] for a in plane)
            mid = (pos[[c1, c2]] + end[[c1, c2]]) / 2
            chord = end[[c1, c2]] - pos[[c1, c2]]
            if np.linalg.norm(chord) < 1e-3:
                moves.append(feed(i + 1, *end))
            else:
                centre = mid + k * np.array([-chord[1], chord[0]])
                moves.append(arc(i + 1, end, tuple(float(v) for v in centre), plane, turns))
        pos = end
    all_runs = runs(moves)
    ref = Reference(programmed(moves), AX5, P, OT)
    worst_tip, _ = blend_deviations(all_runs, ref, samples=120)
    assert worst_tip <= P * (1 + 1e-3)
    for r in all_runs:
        check_continuity(r)
    ends_match_program(all_runs, moves)


def test_partial_flushes_of_long_runs_change_nothing(monkeypatch):
    """Emitting a long candidate run in parts (up to its last corner stop) gives the same path."""
    import modpkm_cnc.path.build as build

    rng = np.random.default_rng(3)
    pts = np.cumsum(rng.normal(0, 1, (300, 5)), axis=0)
    pts[::17, :3] = pts[::17, :3] * 0  # returns to the origin: reversals and sharp corners on the way
    moves = [feed(i + 1, *p) for i, p in enumerate(pts)]
    whole = items(moves)
    monkeypatch.setattr(build, "_PARTIAL_EVERY", 7)
    parts = items(moves)
    assert [type(x) for x in whole] == [type(x) for x in parts]
    for a, b in zip(whole, parts, strict=True):
        if isinstance(a, Stop):
            assert (a.line, a.reason) == (b.line, b.reason)
        else:
            assert np.array_equal(a.breaks, b.breaks) and a.kinds == b.kinds
            s = np.linspace(0, a.length, 500)
            assert np.array_equal(a.evaluate(s, 2), b.evaluate(s, 2))
