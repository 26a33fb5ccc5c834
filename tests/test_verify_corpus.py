"""verify and the joint-space export on real CAM programs of the shared corpus (skip when absent)."""

from __future__ import annotations

import pytest

from modpkm_cnc.kinematics import load_machine
from modpkm_cnc.output.export import joint_gcode, replay_gcode
from modpkm_cnc.output.verify import load, verify
from modpkm_cnc.planning import PostOptions, post
from modpkm_cnc.planning.post import fit_origin

pytestmark = [pytest.mark.corpus, pytest.mark.slow]

PROGRAMS = [
    "cam3/scorpion.nc",                   # deep Z steps, retracts over plunges
    "cam3/fusion_3018_adaptive_slot.nc",  # many short arcs
    "cam3/camotics_tpl_engrave.ngc",      # engraving, many retracts
    "cam3/gcmc_trochoidal.ngc",           # trochoidal milling, 150 k samples
]


@pytest.mark.parametrize("rel", PROGRAMS)
def test_corpus_program_verifies_and_exports(corpus_dir, tmp_path, rel):
    machine = load_machine("biglide3")
    path = corpus_dir / rel
    out = tmp_path / "out.mcap"
    post(path, machine, out, options=PostOptions(origin=fit_origin(path, machine)))
    result = verify(out)
    assert result.ok, result.table()
    rec = load(out)
    prog = joint_gcode(rec)
    back = replay_gcode(rec, prog.text)
    assert back.deviation <= machine.path_tolerance + 1e-4
    assert back.duration_s == pytest.approx(rec.t[-1], abs=1e-3)


def test_vcarve_with_revisited_places_verifies(corpus_dir, tmp_path):
    """Inch V-carving in tiny steps with null moves, plunges and retracts beside earlier passes."""
    path = corpus_dir / "cam3/openvoronoi_vcarve.ngc"
    out = tmp_path / "out.mcap"
    post(path, "biglide3", out, options=PostOptions(origin=fit_origin(path, "biglide3")))
    result = verify(out)
    assert result.ok, result.table()
