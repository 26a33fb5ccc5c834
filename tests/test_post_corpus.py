"""A handful of real 3-axis CAM programs on biglide3, placed with ``fit_origin``: they fit the workspace
and must post (the stream re-checked like the samples'); placed where they do not fit, they must fail
naming the file and a line, and write nothing."""

from __future__ import annotations

import re

import numpy as np
import pytest
from test_samples import recheck_stream

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.kinematics import load_machine
from modpkm_cnc.planning import PostOptions, post
from modpkm_cnc.planning.post import fit_origin

pytestmark = [pytest.mark.corpus, pytest.mark.slow]

FITTING = [
    "cam3/scorpion.nc",                    # 206 x 235 mm sign, G61-free, deep Z steps
    "cam3/fusion_3018_adaptive_slot.nc",   # Fusion 360 adaptive clearing, many short arcs
    "cam3/camotics_tpl_engrave.ngc",       # engraving with many retracts
    "cam3/jscut_tball.gcode",              # jscut pocket, 180 x 180 mm
    "cam3/openvoronoi_vcarve.ngc",         # V-carve, dense short feeds
]


@pytest.fixture(scope="module")
def biglide3():
    return load_machine("biglide3")


@pytest.mark.parametrize("rel", FITTING)
def test_fitting_corpus_program_posts(corpus_dir, tmp_path, biglide3, rel):
    path = corpus_dir / rel
    origin = fit_origin(path, biglide3)
    out = tmp_path / "out.mcap"
    summary = post(path, biglide3, out, options=PostOptions(origin=origin))
    s = recheck_stream(out, biglide3, summary)
    assert summary.runs >= 1 and summary.cycle_time_s > 1.0
    # The stream starts at the program zero placed by the origin.
    np.testing.assert_allclose(biglide3.forward(s.q[:1])[0], origin, atol=1e-6)


@pytest.mark.parametrize(("rel", "machine", "origin"), [
    ("cam3/scorpion.nc", "orthoglide", None),   # 206 x 235 mm does not fit a 200 mm cube
    ("cam3/scorpion.nc", "biglide3", (0.0, 0.0, 0.0)),  # program zero at a corner: runs off +X +Y
])
def test_program_that_does_not_fit_fails_with_its_line(corpus_dir, tmp_path, rel, machine, origin):
    path = corpus_dir / rel
    out = tmp_path / "out.mcap"
    with pytest.raises(ModpkmError) as err:
        post(path, machine, out, options=PostOptions(origin=origin))
    line = int(re.match(rf"{re.escape(str(path))}:(\d+):", str(err.value)).group(1))
    text = path.read_text(errors="replace").splitlines()
    assert 1 <= line <= len(text) and re.search(r"[XYZ]", text[line - 1].upper())
    assert list(tmp_path.iterdir()) == []
