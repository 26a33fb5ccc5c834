"""``modpkm-cnc plot``: a PNG report with the five panels, the limits drawn and the verdict in the title."""

from __future__ import annotations

import numpy as np
from test_verify_support import posted, rewrite

from modpkm_cnc.cli import main
from modpkm_cnc.output.plot import figure, plot
from modpkm_cnc.output.verify import check, replay


def test_figure_has_the_panels_and_the_limits():
    rp = replay(posted())
    fig = figure(rp, check(rp))
    axes = fig.get_axes()
    titles = [ax.get_title(loc="left") for ax in axes]
    assert len(axes) == 5
    assert titles[0].startswith("actuator position") and "velocity" in titles[1]
    assert "acceleration" in titles[2] and "feed" in titles[3] and "conditioning" in titles[4]
    for ax, limits in zip(axes[:3], ((0, 1), (-1, 1), (-1, 1)), strict=True):
        flat = {tuple(line.get_ydata()) for line in ax.get_lines() if len(set(line.get_ydata())) == 1}
        assert {(limits[0], limits[0]), (limits[1], limits[1])} <= flat
    # velocities are drawn as fractions of the machine limits: within ±1 for a valid job
    for line in axes[1].get_lines():
        assert np.nanmax(np.abs(line.get_ydata())) <= 1.0
    assert "PASSED" in fig._suptitle.get_text()


def test_plot_writes_a_png_and_shows_a_failure(tmp_path, capsys):
    out = tmp_path / "report.png"
    assert main(["plot", str(posted()), "-o", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 50_000
    assert "verify: PASSED" in capsys.readouterr().out

    def move(s):
        t, q, qd, qdd = s
        q[len(t) // 2, 0] += 0.05
        return t, q, qd, qdd

    bad = rewrite(posted(), tmp_path / "moved.mcap", stream=move)
    verdict = plot(bad, tmp_path / "bad.png")
    assert not verdict.ok and (tmp_path / "bad.png").exists()
    assert main(["plot", str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
    assert main(["plot", str(posted()), "-o", str(tmp_path / "report.txt")]) == 2  # a PNG under that name
    assert not (tmp_path / "report.txt").exists()
