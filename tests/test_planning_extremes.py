"""What the planner reports besides the plan: the conditioning extremes of its dense pose check (the
job summary's worst psi/kappa), and the feed caps it plans under."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from modpkm_cnc.interpreter import interpret
from modpkm_cnc.kinematics import load_machine
from modpkm_cnc.path import PathOptions, Run, build_path
from modpkm_cnc.path.run import ARC, BLEND, LINE
from modpkm_cnc.planning.checks import dense_parameters
from modpkm_cnc.planning.joint_path import JointSpace
from modpkm_cnc.planning.post import machine_origin
from modpkm_cnc.planning.topp import PlanOptions
from modpkm_cnc.planning.window import plan_run

SAMPLES = Path(__file__).resolve().parents[1] / "gcode_samples"


def _runs(program: str, machine):
    """The runs of a sample program, or of program text (a string with newlines)."""
    opts = PathOptions(path_tolerance=machine.path_tolerance,
                       orientation_tolerance=machine.orientation_tolerance, machine=machine.name)
    moves = interpret("inline.ngc", text=program) if "\n" in program else interpret(str(SAMPLES / program))
    items = build_path(moves, axes=machine.axes, options=opts)
    return [r for r in items if isinstance(r, Run) and r.length > 0]


@pytest.mark.parametrize(("program", "machine"), [("simultaneous5.ngc", "biglide5"),
                                                  ("contour3.ngc", "orthoglide")])
def test_extremes_are_those_of_the_checked_poses(program, machine):
    m = load_machine(machine)
    origin = machine_origin(m, None)
    for run in _runs(program, m)[:3]:
        plan = plan_run(run, m, origin, PlanOptions(), file=program)
        space = JointSpace(run, m, origin)
        s = dense_parameters(run, PlanOptions().check_step)
        cond = m.conditioning(space.poses(s))
        worst = plan.conditioning
        for (value, at), values, pick in ((worst.psi_max, cond.psi.max(axis=1), np.argmax),
                                          (worst.psi_min, cond.psi.min(axis=1), np.argmin),
                                          (worst.kappa_max, cond.kappa, np.argmax)):
            assert value == pytest.approx(values[pick(values)], rel=1e-12)
            assert at == s[pick(values)]
        assert 0.5 <= worst.psi_min[0] <= worst.psi_max[0] <= 2.0
        assert 1.0 <= worst.kappa_max[0] <= worst.psi_max[0] / worst.psi_min[0] * (1 + 1e-12)


DRIFTING_ARC = "G21 G90 G17 G64 P0.02 F1500\nG0 X0 Y0 Z0\nG1 X10 Y0\nG2 X20 Y10 I0 J10.01\nG1 X20 Y30\nM2\n"


@pytest.mark.parametrize(("program", "machine"), [("simultaneous5.ngc", "biglide5"),
                                                  ("contour3.ngc", "orthoglide"),
                                                  ("pocket3.ngc", "orthoglide"),
                                                  (DRIFTING_ARC, "biglide3")])
def test_feed_cap_is_the_tip_feed_over_the_tip_speed_per_mm_of_path(program, machine):
    # The tip speed per mm of path is taken as 1 on lines only: an arc whose end radius differs from
    # its start radius (0.01 mm here) drifts, and its cap must follow (0.02 % here, 0.27 % in a corpus
    # program).
    m = load_machine(machine)
    kinds = set()
    for run in _runs(program, m):
        s = np.linspace(0.0, run.length, 3001)
        piece = run.piece_index(s)
        tip = np.linalg.norm(run.evaluate(s, 1)[:, list(run.tip_cols)], axis=1)
        expected = np.where(run.per_tip[piece], run.cap[piece] / np.maximum(tip, 1e-12), run.cap[piece])
        np.testing.assert_allclose(run.speed_limit(s), expected, rtol=1e-12)
        kinds |= set(run.codes[piece[run.per_tip[piece]]].tolist())
    assert (kinds & {BLEND, ARC}) and LINE in kinds  # pieces evaluated and lines taken as unit speed
