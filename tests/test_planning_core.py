"""Planning core: TOPP-RA along the exact joint path, windows, dense checks, servo-rate samples.

References are independent of the code under test: closed-form bang-bang times, finite differences of
sampled positions, and a single solve for the windowed plan.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_planning_core_fakes import FakeBiglide, FakeRun, straight

from modpkm_cnc.errors import PlanningError
from modpkm_cnc.planning.checks import piece_breaks
from modpkm_cnc.planning.joint_path import JointSpace
from modpkm_cnc.planning.sampling import sample_run, state_at, verify_run
from modpkm_cnc.planning.topp import PlanOptions, ToppFailure, solve_stages, speed_caps
from modpkm_cnc.planning.window import plan_run, run_gridpoints


def bang_bang(distance: float, v: float, a: float) -> float:
    """Rest-to-rest time of one axis over ``distance`` under |v| <= v, |a| <= a."""
    return distance / v + v / a if distance > v * v / a else 2 * np.sqrt(distance / a)


def curvy_run(feed: float = 120.0) -> FakeRun:
    """Line, tangent arc, line, tangent arc (about 330 mm), one program line per piece."""
    a0 = np.arctan2(-30, 40)
    c1 = np.array([30 - 40, 40 + 30])
    end1 = c1 + 50 * np.array([np.cos(a0 + 1.2), np.sin(a0 + 1.2)])
    d1 = np.array([-np.sin(a0 + 1.2), np.cos(a0 + 1.2)])
    p2 = end1 + 80 * d1
    n2 = np.array([d1[1], -d1[0]])  # right-hand normal: clockwise arc
    c2 = p2 + 30 * n2
    a2 = np.arctan2(*(p2 - c2)[::-1])
    return FakeRun([
        ("line", (0, 0), (30, 40), feed, 10),
        ("arc", c1, 50.0, a0, 1.2, feed, 11),
        ("line", end1, p2, np.inf, 12),
        ("arc", c2, 30.0, a2, -2.5, feed / 2, 13),
    ])


ORIGIN2 = np.zeros(2)


# --- analytic cases -------------------------------------------------------------------------------

@pytest.mark.parametrize("distance", [200.0, 20.0])
def test_straight_line_matches_bang_bang_time(distance):
    # Along y at x = 0 the biglide's q2 = y + L is exactly linear and q1 hardly moves: q2 alone binds.
    m = FakeBiglide()
    plan = plan_run(straight((0, -distance / 2), (0, distance / 2)), m, ORIGIN2, PlanOptions(ds_max=0.5))
    ref = bang_bang(distance, m.vmax[1] * 0.98, m.amax[1] * 0.98)
    assert ref * (1 - 1e-9) <= plan.duration <= ref * (1 + 2e-3)  # 1e-3 of it is the grid slack


def test_pure_rotation_matches_bang_bang_time():
    m = FakeBiglide(rotary=True)
    run = straight((10, 20, 0), (10, 20, 60), naxes=3)  # only B moves: 60 deg
    plan = plan_run(run, m, np.zeros(3), PlanOptions(ds_max=0.5))
    ref = bang_bang(60.0, m.vmax[2] * 0.98, m.amax[2] * 0.98)
    assert ref * (1 - 1e-9) <= plan.duration <= ref * (1 + 2e-3)  # 1e-3 of it is the grid slack
    report = verify_run(plan)
    assert report.max_vel[:2].max() < 1e-9  # the legs stay put


def test_margin_is_applied_to_both_limits_and_holds_on_every_sample():
    m = FakeBiglide()
    run = straight((0, -100), (0, 100))
    for margin in (0.1, 0.0):
        plan = plan_run(run, m, ORIGIN2, PlanOptions(ds_max=0.5, margin=margin))
        keep = 1 - margin
        np.testing.assert_allclose(plan.vmax, m.vmax * keep)
        ref = bang_bang(200.0, m.vmax[1] * keep, m.amax[1] * keep)
        # planned a further 0.1 % (grid_slack) below, for the overshoot between gridpoints
        assert ref <= plan.duration <= ref * (1 + 2e-3)
        report = verify_run(plan)
        assert report.vel_ratio <= keep * (1 + 1e-6) and report.acc_ratio <= keep * (1 + 1e-6)
        assert report.acc_ratio >= keep * (1 - 2e-3)  # and it does use the limits


# --- exact constant-acceleration model --------------------------------------------------------------

def test_plan_is_exact_constant_acceleration_and_rest_to_rest():
    plan = plan_run(curvy_run(), FakeBiglide(), ORIGIN2)
    assert plan.sd[0] == 0 and plan.sd[-1] == 0
    np.testing.assert_allclose(plan.sd[1:] ** 2, plan.sd[:-1] ** 2 + 2 * plan.sdd * np.diff(plan.s),
                               atol=1e-9 * plan.sd.max() ** 2)
    # the stage times of the constant-acceleration model, recomputed from ṡ and s̈ alone
    dt = np.diff(plan.t)
    np.testing.assert_allclose(plan.sd[:-1] + plan.sdd * dt, plan.sd[1:], atol=1e-6 * plan.sd.max())
    s, sd, _ = state_at(plan, plan.t)
    np.testing.assert_allclose(s, plan.s, atol=1e-9)


def test_gridpoints_include_every_break_and_densify_on_arcs():
    run = curvy_run()
    space = JointSpace(run, FakeBiglide(), ORIGIN2)
    opts = PlanOptions(ds_max=5.0, dtheta=0.05)
    grid = run_gridpoints(space, opts)
    assert np.all(np.diff(grid) > 0)
    assert np.isin(piece_breaks(run), grid).all()
    per_piece = np.diff(np.searchsorted(grid, piece_breaks(run)))
    # piece 3 is a 2.5 rad arc of radius 30: at least 2.5 / 0.05 stages; piece 2 (80 mm line): 16
    assert per_piece[3] >= 50 and 16 <= per_piece[2] <= 17


# --- caps ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("override", [1.0, 0.5])
def test_feed_cap_and_override_are_honoured(override):
    m = FakeBiglide()
    feed = 40.0
    plan = plan_run(straight((0, -100), (0, 100), feed=feed), m, ORIGIN2, PlanOptions(feed_override=override))
    cap = feed * override
    assert plan.sd.max() <= cap * (1 + 1e-9)
    assert plan.sd.max() >= cap * (1 - 3e-4)  # cruises at the cap (less the 2e-4 feed margin)
    assert plan.duration == pytest.approx(bang_bang(200.0, cap, m.amax[1] * 0.98), rel=2e-3)
    report = verify_run(plan)
    assert report.max_feed_ratio <= 1 + 1e-9


def test_rapids_limited_by_the_machine_only():
    m = FakeBiglide()
    plan = plan_run(straight((0, -100), (0, 100)), m, ORIGIN2, PlanOptions(feed_override=0.1))
    assert plan.sd.max() == pytest.approx(m.vmax[1] * 0.98 * (1 - PlanOptions().grid_slack), rel=1e-6)


# --- windows ------------------------------------------------------------------------------------

def test_windowed_plan_is_within_half_a_percent_of_a_single_solve():
    m = FakeBiglide()
    run = curvy_run()
    single = plan_run(run, m, ORIGIN2, PlanOptions(ds_max=0.5, window_stages=100_000))
    windowed = plan_run(run, m, ORIGIN2, PlanOptions(ds_max=0.5, window_stages=60))
    assert single.solves >= 1 and windowed.solves >= 8
    assert abs(windowed.duration / single.duration - 1) <= 0.005
    assert windowed.duration >= single.duration * (1 - 1e-3)
    verify_run(windowed)


def test_windows_meet_with_continuous_speed():
    plan = plan_run(curvy_run(), FakeBiglide(), ORIGIN2, PlanOptions(ds_max=0.5, window_stages=40))
    # ṡ² affine per stage everywhere, including where windows were stitched
    np.testing.assert_allclose(plan.sd[1:] ** 2, plan.sd[:-1] ** 2 + 2 * plan.sdd * np.diff(plan.s),
                               atol=1e-9 * plan.sd.max() ** 2)


# --- limits between gridpoints ------------------------------------------------------------------

def test_coarse_grid_is_refined_until_samples_respect_the_limits():
    m = FakeBiglide()
    # tight arc, a grid far too coarse for it: the planner must refine or tighten, never emit a violation
    run = FakeRun([("arc", (0.0, 0.0), 20.0, 0.0, 2 * np.pi, np.inf, 7)])
    opts = PlanOptions(ds_max=50.0, dtheta=1.0, margin=0.02, min_stages_per_run=1)
    plan = plan_run(run, m, ORIGIN2, opts)
    assert plan.solves > 1
    report = verify_run(plan)
    assert report.vel_ratio <= 1 + 1e-6 and report.acc_ratio <= 1 + 1e-6
    fine = plan_run(run, m, ORIGIN2, PlanOptions(ds_max=1.0, dtheta=0.02))
    assert fine.duration <= plan.duration <= fine.duration * 1.05


# --- samples ------------------------------------------------------------------------------------

def _all_samples(plan, rate, block=100_000):
    blocks = list(sample_run(plan, rate, block=block))
    return {k: np.concatenate([getattr(b, k) for b in blocks]) for k in ("t", "s", "q", "dq", "ddq")}


def test_samples_agree_with_finite_differences_of_positions():
    m = FakeBiglide()
    plan = plan_run(curvy_run(), m, ORIGIN2)
    rate = 1000.0
    h = 1 / rate
    smp = _all_samples(plan, rate)
    q = smp["q"]
    fd_v = np.diff(q, axis=0) / h             # mean velocity over each sample interval
    fd_a = np.diff(q, 2, axis=0) / h**2       # mean acceleration over two intervals
    assert np.all(np.abs(fd_v) <= m.vmax * (1 + 1e-6))
    assert np.all(np.abs(fd_a) <= m.amax * (1 + 1e-4))
    mid_v = 0.5 * (smp["dq"][1:] + smp["dq"][:-1])
    assert np.abs(fd_v - mid_v).max() <= 0.25 * m.amax.max() * h  # trapezoid error under a step in q̈
    central = (q[2:] - q[:-2]) / (2 * h)
    assert np.median(np.abs(central - smp["dq"][1:-1])) <= 1e-3
    # acceleration from velocities, away from the few steps of s̈
    fd_acc = np.diff(smp["dq"], axis=0) / h
    close = np.abs(fd_acc - 0.5 * (smp["ddq"][1:] + smp["ddq"][:-1])) <= 1e-2 * m.amax.max()
    assert close.mean() > 0.95


def test_sample_blocks_are_a_partition_and_start_and_end_at_rest():
    plan = plan_run(curvy_run(), FakeBiglide(), ORIGIN2)
    one = _all_samples(plan, 1000.0)
    small = _all_samples(plan, 1000.0, block=333)
    for k in one:
        np.testing.assert_array_equal(one[k], small[k])
    assert np.all(np.diff(one["t"]) > 0) and one["t"][0] == 0.0
    assert one["t"][-1] <= plan.duration < one["t"][-1] + 1e-3
    np.testing.assert_allclose(one["dq"][0], 0.0, atol=1e-12)
    assert np.abs(one["dq"][-1]).max() <= FakeBiglide().amax.max() * 1e-3  # within one sample of rest


def test_samples_follow_a_global_clock():
    plan = plan_run(straight((0, -10), (0, 10)), FakeBiglide(), ORIGIN2)
    blocks = list(sample_run(plan, 1000.0, t0=1.2345))
    t = np.concatenate([b.t for b in blocks])
    np.testing.assert_allclose(t * 1000.0, np.round(t * 1000.0), atol=1e-9)
    assert t[0] >= 1.2345 and t[0] - 1.2345 < 1e-3 and blocks[0].k0 == 1235


# --- checks before planning ---------------------------------------------------------------------

def test_stroke_error_names_the_line_the_actuator_the_value_and_the_bound():
    m = FakeBiglide()
    run = FakeRun([("line", (0, 0), (0, 100), 50.0, 21), ("line", (0, 100), (0, 300), 50.0, 22)])
    with pytest.raises(PlanningError) as err:
        plan_run(run, m, ORIGIN2, file="part.ngc")
    e = err.value
    assert e.file == "part.ngc" and e.line == 22
    msg = str(e)
    assert msg.startswith("part.ngc:22:") and "q2" in msg and "700" in msg


def test_reach_error_fires_at_the_first_bad_line_even_if_brief():
    m = FakeBiglide(stroke=np.array([[-1e4, 1e4], [-1e4, 1e4]]))
    # the arc of line 6 leaves the reach (|y| < 450) only in its middle: dense sampling must catch it
    run = FakeRun([("line", (-50, 260), (0, 260), np.inf, 5),
                   ("arc", (0, 360), 100.0, -np.pi / 2, 1.5 * np.pi, np.inf, 6)])
    assert np.abs(run.evaluate(run.breaks)).max() < 450
    with pytest.raises(PlanningError) as err:
        plan_run(run, m, ORIGIN2, file="x.ngc")
    assert err.value.line == 6 and "out of reach" in str(err.value) and "450" in str(err.value)


def test_unblended_corner_is_rejected_with_its_line():
    run = FakeRun([("line", (0, 0), (50, 0), 50.0, 3), ("line", (50, 0), (50, 50), 50.0, 4)])
    with pytest.raises(PlanningError) as err:
        plan_run(run, FakeBiglide(), ORIGIN2, file="c.ngc")
    assert err.value.line in (3, 4) and "corner" in str(err.value)


# --- the closed-form reachability solve against one LP per stage ---------------------------------

def lp_topp(s, dq, ddq, amax, xcap, sd0, dq_left, ddq_left):
    """Textbook TOPP-RA (Pham & Pham 2018), one LP in (u, x) per stage and pass (scipy's HiGHS): the
    controllable sets K_i = max x, then the greedy forward pass max x_{i+1}. Returns (K, x)."""
    from scipy.optimize import linprog

    n = s.size - 1
    amax = np.broadcast_to(amax, dq.shape)

    def rows(i, bound):
        d = s[i + 1] - s[i]
        a = np.concatenate([dq[i] / amax[i], (dq_left[i + 1] + 2 * d * ddq_left[i + 1]) / amax[i + 1]])
        b = np.concatenate([ddq[i] / amax[i], ddq_left[i + 1] / amax[i + 1]])
        g = np.vstack([np.column_stack([a, b]), -np.column_stack([a, b]), [[2 * d, 1]], [[-2 * d, -1]]])
        return g, np.concatenate([np.ones(2 * a.size), [bound, 0.0]]), d

    K = np.zeros(n + 1)
    for i in range(n - 1, -1, -1):
        g, h, _ = rows(i, K[i + 1])
        K[i] = -linprog([0, -1], A_ub=g, b_ub=h, bounds=[(None, None), (0, xcap[i])], method="highs").fun
    x = np.zeros(n + 1)
    x[0] = min(sd0**2, K[0])
    for i in range(n):
        g, h, d = rows(i, K[i + 1])
        u = linprog([-1, 0], A_ub=g, b_ub=h, bounds=[(None, None), (x[i], x[i])], method="highs").x[0]
        x[i + 1] = x[i] + 2 * d * u
    return K, x


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reachability_solve_matches_one_lp_per_stage(seed):
    # A real joint path (curvy run on the fake biglide: lines, arcs, a rapid), an uneven grid with the
    # piece breaks (where q'' jumps: left limits differ), random local tightening of the limits.
    rng = np.random.default_rng(seed)
    space = JointSpace(curvy_run(), FakeBiglide(), ORIGIN2)
    s = np.unique(np.concatenate([piece_breaks(space.run), rng.uniform(0, space.length, 60)]))
    _, dq, ddq = space.derivatives(s)
    dq_left, ddq_left = space.derivatives(s - 1e-9)[1:]
    machine = FakeBiglide()
    amax = np.asarray(machine.amax, float) * rng.uniform(0.5, 1.0, (s.size, 1))
    xcap = speed_caps(dq, np.asarray(machine.vmax, float), np.full(s.size, np.inf))
    K, x = lp_topp(s, dq, ddq, amax, xcap, 0.0, dq_left, ddq_left)
    sd, sdd, _ = solve_stages(s, dq, ddq, amax, xcap, 0.0, dq_left=dq_left, ddq_left=ddq_left)
    scale = x.max()
    assert np.count_nonzero(np.abs(np.diff(x)) > 1e-3 * scale) > 20  # not a trivial profile
    np.testing.assert_allclose(sd**2, x, rtol=0, atol=1e-7 * scale)
    # From a start inside the controllable set, and rejected (not clipped) well above it.
    k = 20
    _, x_mid = lp_topp(s[k:], dq[k:], ddq[k:], amax[k:], xcap[k:], 0.9 * np.sqrt(K[k]), dq_left[k:],
                       ddq_left[k:])
    sd_mid, _, _ = solve_stages(s[k:], dq[k:], ddq[k:], amax[k:], xcap[k:], 0.9 * np.sqrt(K[k]),
                             dq_left=dq_left[k:], ddq_left=ddq_left[k:])
    np.testing.assert_allclose(sd_mid**2, x_mid, rtol=0, atol=1e-7 * scale)
    with pytest.raises(ToppFailure, match="start speed"):
        solve_stages(s[k:], dq[k:], ddq[k:], amax[k:], xcap[k:], 1.01 * np.sqrt(K[k]),
                     dq_left=dq_left[k:], ddq_left=ddq_left[k:])


def test_speeds_before_the_free_index_do_not_depend_on_what_follows():
    # Cut the grid short (stop at gridpoint k instead of the end): the speeds up to ``free`` are those of
    # the whole run, while the last gridpoints before the cut brake for it.
    space = JointSpace(curvy_run(feed=400.0), FakeBiglide(), ORIGIN2)
    s = np.linspace(0.0, space.length, 400)
    _, dq, ddq = space.derivatives(s)
    machine = FakeBiglide()
    amax = np.asarray(machine.amax, float)
    xcap = speed_caps(dq, np.asarray(machine.vmax, float), np.full(s.size, 400.0))
    whole, _, _ = solve_stages(s, dq, ddq, amax, xcap, 0.0)
    for k in (100, 250, 330):
        part, _, free = solve_stages(s[:k + 1], dq[:k + 1], ddq[:k + 1], amax, xcap[:k + 1], 0.0)
        assert 0 < free < k
        np.testing.assert_array_equal(part[:free + 1], whole[:free + 1])
        assert part[free + 1:].max() < whole[free + 1:k + 1].max()  # the braking the cut forces


class _Wrapped:
    """A fake machine whose ``check`` reports errors like the real one: reach over the whole batch first."""

    def __init__(self, base, errors):
        self.base, self.errors = base, errors  # errors: list of (predicate on poses -> bool array, factory)

    def __getattr__(self, name):
        return getattr(self.base, name)

    def check(self, poses):
        for predicate, make in self.errors:
            hit = np.flatnonzero(predicate(poses))
            if hit.size:
                raise make(int(hit[0]))


def test_conditioning_error_is_reported_with_index_value_and_bound():
    from modpkm_cnc.errors import ConditioningError

    run = FakeRun([("line", (0, 0), (0, 50), 50.0, 31), ("line", (0, 50), (0, 120), 50.0, 32)])
    m = _Wrapped(FakeBiglide(), [(lambda p: p[:, 1] > 100.0, lambda k: ConditioningError(
        f"pose {k}: kappa 3.4 > 3", index=k, what="kappa", value=3.4, bound=3.0))])
    with pytest.raises(PlanningError) as err:
        plan_run(run, m, ORIGIN2, file="k.ngc")
    msg = str(err.value)
    assert err.value.line == 32 and "kappa = 3.4" in msg and "bound 3" in msg
    assert "s = 100.5" in msg or "s = 100.0" in msg  # the first dense pose past y = 100 (0.5 mm spacing)


def test_the_earliest_violation_wins_even_if_check_reports_reach_first():
    from modpkm_cnc.errors import ReachError, StrokeError

    run = FakeRun([("line", (0, 0), (0, 50), 50.0, 41), ("line", (0, 50), (0, 120), 50.0, 42)])
    m = _Wrapped(FakeBiglide(), [
        (lambda p: p[:, 1] > 110.0, lambda k: ReachError("reach", index=k, what="leg q1", value=1, bound=0)),
        (lambda p: p[:, 1] > 20.0,
         lambda k: StrokeError("stroke", index=k, what="q2", value=470.5, bound=470)),
    ])
    with pytest.raises(PlanningError) as err:
        plan_run(run, m, ORIGIN2, file="e.ngc")
    assert err.value.line == 41 and "actuator stroke" in str(err.value)


def test_tight_blend_on_a_long_run_is_not_mistaken_for_a_corner():
    from modpkm_cnc.planning.checks import check_corners

    # a quarter circle of radius 0.01 mm between two long lines: tangent continuous, curvature 100 /mm
    r = 0.01
    run = FakeRun([("line", (-150, -100), (-150, 100 - r), np.inf, 1),
                   ("arc", (-150 + r, 100 - r), r, np.pi, -np.pi / 2, np.inf, 2),
                   ("line", (-150 + r, 100), (150, 100), np.inf, 3)])
    check_corners(JointSpace(run, FakeBiglide(), ORIGIN2), "b.ngc")
    corner = FakeRun([("line", (-150, -100), (-150, 100), np.inf, 1), ("line", (-150, 100), (150, 100),
                                                                       np.inf, 2)])
    with pytest.raises(PlanningError):
        check_corners(JointSpace(corner, FakeBiglide(), ORIGIN2), "b.ngc")


def test_zero_length_run_gives_an_empty_plan_and_no_samples():
    run = straight((10, 10), (10, 10))
    assert run.length == 0
    plan = plan_run(run, FakeBiglide(), ORIGIN2)
    assert plan.duration == 0 and plan.sdd.size == 0
    assert list(sample_run(plan, 1000.0)) == []
