"""Our closed-form TOPP-RA solve against the toppra library (the reference solver, ``solver="toppra"``):
the same problems, the same speeds; and whole programs planned by both."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_planning_core import ORIGIN2, FakeBiglide, curvy_run

from modpkm_cnc.cli import main
from modpkm_cnc.output import read_joint_stream
from modpkm_cnc.planning import PostOptions, post
from modpkm_cnc.planning.checks import piece_breaks
from modpkm_cnc.planning.joint_path import JointSpace
from modpkm_cnc.planning.reference import solve_stages_toppra
from modpkm_cnc.planning.topp import PlanOptions, ToppFailure, solve_stages, speed_caps

SAMPLES = Path(__file__).resolve().parents[1] / "gcode_samples"


def _problem(seed: int, points: int = 80):
    rng = np.random.default_rng(seed)
    space = JointSpace(curvy_run(), FakeBiglide(), ORIGIN2)
    s = np.unique(np.concatenate([piece_breaks(space.run), rng.uniform(0, space.length, points)]))
    _, dq, ddq = space.derivatives(s)
    dq_left, ddq_left = space.derivatives(s - 1e-9)[1:]
    machine = FakeBiglide()
    amax = np.asarray(machine.amax, float) * rng.uniform(0.5, 1.0, (s.size, 1))
    feed = np.where(rng.uniform(size=s.size) < 0.3, rng.uniform(20, 200, s.size), np.inf)
    xcap = speed_caps(dq, np.asarray(machine.vmax, float), feed)
    return s, dq, ddq, amax, xcap, dq_left, ddq_left


@pytest.mark.parametrize("seed", range(6))
def test_closed_form_equals_toppra_on_random_problems(seed):
    s, dq, ddq, amax, xcap, dq_left, ddq_left = _problem(seed)
    ours = solve_stages(s, dq, ddq, amax, xcap, 0.0, dq_left=dq_left, ddq_left=ddq_left)
    ref = solve_stages_toppra(s, dq, ddq, amax, xcap, 0.0, dq_left=dq_left, ddq_left=ddq_left)
    scale = float(np.max(ours[0] ** 2))
    assert np.count_nonzero(np.abs(np.diff(ours[0])) > 1e-3 * np.sqrt(scale)) > 20  # a real profile
    np.testing.assert_allclose(ours[0] ** 2, ref[0] ** 2, rtol=0, atol=1e-7 * scale)
    np.testing.assert_allclose(ours[1], ref[1], rtol=0, atol=1e-5 * np.abs(ref[1]).max())
    # Where the speeds stop depending on the stop at the end: the same gridpoint, up to LP rounding.
    assert abs(ours[2] - ref[2]) <= 2


def test_both_refuse_an_uncontrollable_start():
    s, dq, ddq, amax, xcap, dq_left, ddq_left = _problem(7)
    k = 20
    sd_max = solve_stages(s[k:], dq[k:], ddq[k:], amax[k:], xcap[k:], 0.0, dq_left=dq_left[k:],
                          ddq_left=ddq_left[k:])[0]
    too_fast = 10 * float(np.sqrt(xcap[k:].max())) + 10 * float(sd_max.max())
    for solver in (solve_stages, solve_stages_toppra):
        with pytest.raises(ToppFailure, match="start speed"):
            solver(s[k:], dq[k:], ddq[k:], amax[k:], xcap[k:], too_fast, dq_left=dq_left[k:],
                   ddq_left=ddq_left[k:])


def test_unknown_solver_is_refused():
    with pytest.raises(ValueError, match="solver"):
        PlanOptions(solver="gurobi")
    from modpkm_cnc.errors import PlanningError

    with pytest.raises(PlanningError, match="solver"):
        PostOptions(solver="gurobi")


@pytest.mark.slow
@pytest.mark.parametrize("sample, machine", [("simultaneous5", "biglide5"), ("contour3", "biglide3")])
def test_whole_programs_plan_the_same_with_toppra(tmp_path, sample, machine):
    program = SAMPLES / f"{sample}.ngc"
    ours = post(program, machine, tmp_path / "ours.mcap")
    ref = post(program, machine, tmp_path / "ref.mcap", options=PostOptions(solver="toppra"))
    assert ours.cycle_time_s == pytest.approx(ref.cycle_time_s, rel=1e-8)
    a, b = read_joint_stream(tmp_path / "ours.mcap"), read_joint_stream(tmp_path / "ref.mcap")
    n = min(a.t.size, b.t.size)
    assert abs(a.t.size - b.t.size) <= 1
    np.testing.assert_allclose(a.q[:n], b.q[:n], rtol=0, atol=1e-5)  # mm


def test_cli_solver_option(tmp_path, capsys):
    text = "G21 G90 G94\nG1 X10 Y5 F3000\nG1 X20 Y0\nM2\n"
    program = tmp_path / "p.ngc"
    program.write_text(text)
    assert main(["post", str(program), "-m", "biglide2", "-o", str(tmp_path / "o.mcap"), "--solver", "toppra",
                 "--json"]) == 0
    assert '"cycle_time_s"' in capsys.readouterr().out
