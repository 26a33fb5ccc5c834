"""Planning core on the real catalog machines and the real tool path stage.

The optimality reference is an independent textbook phase-plane integration (forward with the largest,
backward with the smallest admissible s̈ on a fine grid, take the lower envelope), written here in plain
numpy, not toppra.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from modpkm_cnc.errors import PlanningError
from modpkm_cnc.interpreter.moves import Move

kinematics = pytest.importorskip("modpkm_cnc.kinematics")
path = pytest.importorskip("modpkm_cnc.path")

from modpkm_cnc.planning.joint_path import JointSpace  # noqa: E402
from modpkm_cnc.planning.sampling import new_report, sample_run, verify_run  # noqa: E402
from modpkm_cnc.planning.topp import PlanOptions  # noqa: E402
from modpkm_cnc.planning.window import feed_caps, plan_run, run_gridpoints  # noqa: E402


def runs_of(machine, program, **options):
    start, moves = program
    items = path.build_path(moves, axes=machine.axes, options=path.PathOptions(**options), start=start)
    return [r for r in items if isinstance(r, path.Run)]


def moves_from(machine, points, kind="feed", feed=600.0, **kw):
    """(start, moves): G1 (or G0) from the first of ``points`` (rows over the machine axes) through the
    others, one move per line from line 2 on."""
    axes = frozenset(machine.axes)
    full = []
    for p in points:
        d = dict(zip(machine.axes, p, strict=True))
        full.append(tuple(float(d.get(a, 0.0)) for a in ("X", "Y", "Z", "A", "B", "C")))
    out = [Move(line=k + 2, kind=kind, end=e, axes=axes, feed=feed, **kw) for k, e in enumerate(full[1:])]
    return full[0], out + [Move(line=len(full) + 1, kind="end")]


def cam_loop5(n: int) -> np.ndarray:
    """``n`` points (n, 5) of a closed CAM-like 5-axis loop: X Y Z mm, A B deg."""
    t = np.linspace(0, 2 * np.pi, n)
    return np.column_stack([60 * np.cos(t), 45 * np.sin(2 * t), 5 * np.sin(t), 8 * np.sin(3 * t),
                            8 * np.cos(t) - 8])


def bang_bang(distance, v, a):
    return distance / v + v / a if distance > v * v / a else 2 * np.sqrt(distance / a)


def reference_time(space, vmax, amax, override=1.0, n=20_001):
    """Phase-plane integration on ``n`` points: the time-optimal rest-to-rest time, seconds."""
    s = np.linspace(0.0, space.length, n)
    _, dq, ddq = space.derivatives(s)
    with np.errstate(divide="ignore"):
        xcap = np.minimum(np.min(vmax / np.abs(dq), axis=1), feed_caps(space.run, s, override)) ** 2
    ds = np.diff(s)

    def sweep(order, sign):
        x = np.zeros(n)
        for i, j in zip(order[:-1], order[1:], strict=True):
            # bounds on u from -amax <= dq u + ddq x <= amax, per joint
            with np.errstate(divide="ignore", invalid="ignore"):
                lo = (-amax - ddq[i] * x[i]) / dq[i]
                hi = (amax - ddq[i] * x[i]) / dq[i]
            upper = np.where(dq[i] > 0, hi, np.where(dq[i] < 0, lo, np.inf)).min()
            lower = np.where(dq[i] > 0, lo, np.where(dq[i] < 0, hi, -np.inf)).max()
            u = upper if sign > 0 else lower
            x[j] = min(xcap[j], max(x[i] + 2 * sign * ds[min(i, j)] * u, 0.0))
        return x

    idx = np.arange(n)
    x = np.minimum(sweep(idx, 1), sweep(idx[::-1], -1))
    sd = np.sqrt(x)
    return float(np.sum(2 * ds / (sd[:-1] + sd[1:])))


@pytest.fixture(scope="module")
def biglide2():
    return kinematics.load_machine("biglide2")


@pytest.fixture(scope="module")
def biglide5():
    return kinematics.load_machine("biglide5")


def test_rapid_along_y_is_bang_bang_on_the_real_biglide(biglide2):
    # q2 = y + sqrt(L² - x²) is linear along x = 0: the rest-to-rest time is q2's bang-bang time
    m = biglide2
    (run,) = runs_of(m, moves_from(m, [(0, -100), (0, 100)], kind="rapid"))
    plan = plan_run(run, m, np.zeros(2), PlanOptions(ds_max=0.5))
    ref = bang_bang(200.0, m.vmax[1] * 0.98, m.amax[1] * 0.98)
    assert ref * (1 - 1e-9) <= plan.duration <= ref * (1 + 2e-3)  # 1e-3 of it is the grid slack


def test_pure_rotation_matches_the_phase_plane_reference(biglide5):
    m = biglide5
    (run,) = runs_of(m, moves_from(m, [(0, 0, 0, 0, 0), (0, 0, 0, 0, 20)], kind="rapid"))
    assert run.kinds == ("rotary",)
    plan = plan_run(run, m, np.zeros(5))
    space = JointSpace(run, m, np.zeros(5))
    keep = 0.98 * (1 - PlanOptions().grid_slack)
    ref = reference_time(space, m.vmax * keep, m.amax * keep)
    assert plan.duration == pytest.approx(ref, rel=5e-3)
    verify_run(plan)


def test_blended_program_matches_the_phase_plane_reference(biglide5):
    m = biglide5
    pts = [(0, 0, 0, 0, 0), (40, 0, 0, 0, 5), (40, 30, 10, 5, 5), (-20, 50, 0, 10, -5), (-30, -10, 0, 0, 0)]
    (run,) = runs_of(m, moves_from(m, pts, feed=3000.0), path_tolerance=0.5, stop_rapid_feed=False)
    plan = plan_run(run, m, np.zeros(5))
    keep = 0.98 * (1 - PlanOptions().grid_slack)
    ref = reference_time(JointSpace(run, m, np.zeros(5)), m.vmax * keep, m.amax * keep)
    # the reference uses collocation on a fine grid; TOPP-RA on its coarser grid may only be slower
    assert plan.duration == pytest.approx(ref, rel=5e-3)
    report = verify_run(plan)
    assert report.max_feed_ratio <= 1 + 1e-6


def test_windowed_equals_single_solve_on_a_cam_like_path(biglide5):
    m = biglide5
    pts = cam_loop5(400)
    (run,) = runs_of(m, moves_from(m, pts, feed=6000.0, p_tol=0.02))
    single = plan_run(run, m, np.zeros(5), PlanOptions(window_stages=100_000))
    windowed = plan_run(run, m, np.zeros(5), PlanOptions(window_stages=50))
    assert windowed.solves > 5 * single.solves
    assert abs(windowed.duration / single.duration - 1) <= 0.005
    verify_run(windowed)


def test_inverse_time_feed_sets_the_move_time(biglide2):
    m = biglide2
    # G93 F0.5: the 100 mm move must take 1 / 0.5 min = 120 s (acceleration is negligible at 0.83 mm/s)
    (run,) = runs_of(m, moves_from(m, [(0, 0), (100, 0)], feed=0.5, feed_mode="inverse_time"))
    plan = plan_run(run, m, np.zeros(2))
    assert plan.duration == pytest.approx(120.0, rel=1e-3)
    assert plan.duration >= 120.0 * (1 - 1e-9)


def test_feed_and_override_on_the_tool_tip(biglide5):
    m = biglide5
    (run,) = runs_of(m, moves_from(m, [(0, 0, 0, 0, 0), (50, 20, 0, 0, 0)], feed=1200.0))
    for override in (1.0, 0.5):
        plan = plan_run(run, m, np.zeros(5), PlanOptions(feed_override=override))
        report = verify_run(plan)
        assert report.max_tip_speed == pytest.approx(20.0 * override, rel=1e-3)  # 1200 mm/min
        assert report.max_tip_speed <= 20.0 * override * (1 + 1e-6)


def test_out_of_workspace_move_names_its_line(biglide2):
    m = biglide2
    # line k + 1 moves to point k: line 5 goes to X 500, far outside the ±200 mm workspace
    runs = runs_of(m, moves_from(m, [(0, 0), (50, 0), (50, 50), (60, 50), (500, 50), (0, 0)]))
    with pytest.raises(PlanningError) as err:
        for run in runs:
            plan_run(run, m, np.zeros(2), file="prog.ngc")
    assert err.value.line == 5 and str(err.value).startswith("prog.ngc:5:")


@pytest.mark.parametrize("far", [1e37, 1e300])
def test_a_move_too_far_out_to_compute_is_out_of_reach_without_warnings(biglide2, far):
    # Coordinates this large overflow the kinematics: the move is still out of reach at its line, with
    # no numpy warning printed before the error and no attempt to check it every 0.5 mm.
    import warnings

    m = biglide2
    runs = runs_of(m, moves_from(m, [(0, 0), (50, 0), (far, 0)]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(PlanningError) as err:
            for run in runs:
                plan_run(run, m, np.zeros(2), file="prog.ngc")
    assert err.value.line == 3 and "out of reach" in str(err.value)
    assert "nan" not in str(err.value) and "e+" in str(err.value)


def test_sampled_positions_alone_respect_the_limits(biglide5):
    m = biglide5
    pts = [(0, 0, 0, 0, 0), (40, 0, 0, 0, 5), (40, 30, 10, 5, 5), (-20, 50, 0, 10, -5)]
    (run,) = runs_of(m, moves_from(m, pts, kind="rapid"), path_tolerance=0.5)
    plan = plan_run(run, m, np.zeros(5))
    h = 1e-3
    q = np.concatenate([b.q for b in sample_run(plan, 1000.0)])
    np.testing.assert_allclose(q[0], m.inverse(run.evaluate(np.array([0.0])))[0], atol=1e-9)
    assert np.all(np.abs(np.diff(q, axis=0)) / h <= m.vmax * (1 + 1e-6))
    assert np.all(np.abs(np.diff(q, 2, axis=0)) / h**2 <= m.amax * (1 + 1e-4))


def random_program(machine, seed, n=25):
    """A random walk over the machine's declared workspace (G0 or G1, random feed and tolerance)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(machine.workspace_lo), np.asarray(machine.workspace_hi)
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    pts = mid + np.cumsum(rng.normal(0, 0.06, size=(n, len(machine.axes))), axis=0) * half
    pts = np.clip(pts, mid - 0.9 * half, mid + 0.9 * half)
    kind = "rapid" if seed % 3 == 0 else "feed"
    feed = float(rng.choice([300.0, 3000.0, 20000.0]))
    tol = float(rng.choice([0.002, 0.05, 0.5]))
    return moves_from(machine, pts, kind=kind, feed=feed, p_tol=tol)


def _check_random_program(name, seed, margin, n=25):
    m = kinematics.load_machine(name)
    origin = np.zeros(len(m.axes))
    for run in runs_of(m, random_program(m, seed, n)):
        single = plan_run(run, m, origin, PlanOptions(margin=margin, window_stages=100_000))
        windowed = plan_run(run, m, origin, PlanOptions(margin=margin, window_stages=25))
        assert windowed.sd[0] == 0 and windowed.sd[-1] == 0
        assert abs(windowed.duration / single.duration - 1) <= 0.005
        for plan in (single, windowed):
            report = verify_run(plan)  # raises on any sampled excess over the limits or the feed
            keep = (1 - margin) * (1 + 1e-6)
            assert report.vel_ratio <= keep and report.acc_ratio <= keep


@pytest.mark.parametrize("name,seed,margin", [("biglide5", 1, 0.02), ("orthoglide", 2, 0.0)])
def test_random_programs_plan_within_limits_windowed_as_single(name, seed, margin):
    _check_random_program(name, seed, margin, n=12)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["biglide2", "biglide3", "biglide4", "biglide5", "orthoglide"])
@pytest.mark.parametrize("seed", range(6))
def test_random_programs_on_every_machine(name, seed):
    _check_random_program(name, seed, (0.0, 0.02, 0.005)[seed % 3])


CORPUS = Path(__file__).resolve().parents[1] / ".." / "shared" / "gcode-corpus"


@pytest.mark.corpus
@pytest.mark.slow
@pytest.mark.parametrize("name", ["cam3/fusion_3018_adaptive_slot.nc", "cam3/camotics_tpl_engrave.ngc"])
def test_corpus_programs_plan_and_sample_within_limits(name):
    source = CORPUS / name
    if not source.is_file():
        pytest.skip("shared G-code corpus not available")
    interpreter = pytest.importorskip("modpkm_cnc.interpreter")
    m = kinematics.load_machine("biglide3")
    origin = np.array([(lo + hi) / 2 if a in "XYZ" else 0.0
                       for a, lo, hi in zip(m.axes, m.workspace_lo, m.workspace_hi, strict=True)])
    report, t0, runs = new_report(m), 0.0, 0
    items = path.build_path(interpreter.interpret(source), axes=m.axes, options=path.PathOptions(),
                            source=str(source))
    for run in (r for r in items if isinstance(r, path.Run)):
        plan = plan_run(run, m, origin, file=str(source))
        for _ in sample_run(plan, 1000.0, t0=t0, report=report):
            pass
        t0 += plan.duration
        runs += 1
    assert runs > 0 and report.samples >= int(t0 * 1000) - runs
    assert report.vel_ratio <= 0.98 * (1 + 1e-6) and report.acc_ratio <= 0.98 * (1 + 1e-6)
    assert report.max_feed_ratio <= 1 + 1e-6


def test_blends_where_acceleration_binds_get_enough_stages(biglide5):
    # A CAM-like 5-axis path of short blended chords. Fast, the blends' curvature limits the speed: one
    # stage per blend costs 2.5 % against a 4x finer grid (the affine ṡ² of a stage cannot follow the
    # dip of the optimum across a blend); the blend stages bring it under 1 %. Slow, the feed binds and
    # the grid is left as it was.
    m = biglide5
    pts = cam_loop5(300)
    origin = np.zeros(5)
    for feed, limited in ((30_000.0, True), (600.0, False)):
        (run,) = runs_of(m, moves_from(m, pts, feed=feed, p_tol=0.05))
        space = JointSpace(run, m, origin)
        one = PlanOptions(stages_per_limited_blend=1)
        assert (run_gridpoints(space, PlanOptions()).size > run_gridpoints(space, one).size) == limited
        if limited:
            base = PlanOptions()
            fine = PlanOptions(ds_max=base.ds_max / 4, dtheta=base.dtheta / 4,
                               stages_per_limited_blend=4 * base.stages_per_limited_blend)
            t_fine = plan_run(run, m, origin, fine).duration
            t_one = plan_run(run, m, origin, one).duration
            t_ours = plan_run(run, m, origin, base).duration
            assert t_one / t_fine - 1 > 0.01 > t_ours / t_fine - 1 >= -1e-6


def test_feed_cap_sag_in_blends_is_planned_for_not_refined(monkeypatch):
    # On a blend |d tip/ds| is not quite 1, so the feed cap sags a little between gridpoints. Taking the
    # sag off the gridpoints' cap keeps the samples under the feed without splitting stages and solving
    # again, for a negligible cost in time.
    from modpkm_cnc.planning import window

    m = kinematics.load_machine("biglide3")
    t = np.linspace(0, 2 * np.pi, 200)
    pts = np.column_stack([60 * np.cos(t), 45 * np.sin(2 * t), 5 * np.sin(t)])
    (run,) = runs_of(m, moves_from(m, pts, feed=600.0, p_tol=0.05))
    ours = plan_run(run, m, np.zeros(3))
    monkeypatch.setattr(window, "FEED_SAG", 0.0)
    refined = plan_run(run, m, np.zeros(3))
    initial = run_gridpoints(JointSpace(run, m, np.zeros(3)), PlanOptions()).size
    assert ours.solves < refined.solves
    assert ours.gridpoints - initial < 0.5 * (refined.gridpoints - initial)
    assert 0 <= ours.duration / refined.duration - 1 < 1e-4
    assert verify_run(ours).max_feed_ratio <= 1.0


def test_a_stalled_plan_names_the_line(monkeypatch):
    # A plan whose speed reached zero inside a run cannot be timed; the error says where, not just that.
    from modpkm_cnc.planning import window
    from modpkm_cnc.planning.topp import ToppFailure

    def stalled(s, sd):
        raise ToppFailure("the path speed stalls at zero inside a run")

    m = kinematics.load_machine("biglide3")
    pts = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 10.0, 0.0]])
    (run,) = runs_of(m, moves_from(m, pts, p_tol=0.05))
    monkeypatch.setattr(window, "stage_times", stalled)
    with pytest.raises(PlanningError) as err:
        plan_run(run, m, np.zeros(3), file="prog.ngc")
    assert err.value.line in (2, 3) and "stalls at zero" in str(err.value)


def test_stage_geometry_is_kept_across_a_refinement_and_equals_a_fresh_evaluation(biglide5):
    # The check between gridpoints looks its per-stage geometry up by the stage's two gridpoints: after
    # two stages are split, only the four new stages are evaluated, and every value is what a fresh
    # evaluation of the refined grid gives, bit for bit.
    from modpkm_cnc.planning.checks import StageGeometry

    m = biglide5
    pts = cam_loop5(60)
    (run,) = runs_of(m, moves_from(m, pts, feed=3000.0, p_tol=0.05))
    space = JointSpace(run, m, np.zeros(5))
    evaluated = []

    class Counting:
        dof = space.dof

        def derivatives(self, s):
            evaluated.append(s.size)
            return space.derivatives(s)

    def geometry(counting=False):
        return StageGeometry(Counting() if counting else space, lambda s: feed_caps(run, s, 1.0))

    s = run_gridpoints(space, PlanOptions())[:300]
    ours = geometry(counting=True)
    ours.bind(s)
    every = np.arange(s.size - 1)
    ours.get("sparse", every, also=("dense", every[::3]))
    ours.get("caps", every)
    assert evaluated == [(s.size - 1) * 2 + every[::3].size * 9]
    split = np.array([10, 150])
    refined = np.union1d(s, 0.5 * (s[split] + s[split + 1]))
    ours.bind(refined)
    fresh = geometry()
    fresh.bind(refined)
    all_stages = np.arange(refined.size - 1)
    for kind, stages in (("sparse", all_stages), ("caps", all_stages), ("dense", all_stages[::5])):
        for a, b in zip(ours.get(kind, stages), fresh.get(kind, stages), strict=True):
            np.testing.assert_array_equal(a, b)
    new_stages = 2 * split.size
    before = set(zip(s[:-1][every[::3]], s[1:][every[::3]], strict=True))
    dense_missing = sum(pair not in before for pair in zip(refined[:-1][all_stages[::5]],
                                                         refined[1:][all_stages[::5]], strict=True))
    assert evaluated[1:] == [new_stages * 2, dense_missing * 9]
