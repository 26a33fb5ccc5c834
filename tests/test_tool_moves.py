"""A tool length change between runs: the actuators move on a synchronised joint line (no jump), and
verify accepts exactly that and nothing else."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from test_verify_support import rewrite

from modpkm_cnc.kinematics import load_machine
from modpkm_cnc.output import read_joint_stream
from modpkm_cnc.output.verify import verify
from modpkm_cnc.planning import post
from modpkm_cnc.planning.transition import joint_move, sample_joint_move

# The tool is tilted (B10) at both changes: G43.1 shifts the programmed tip along Z, the new tool's tip
# moves along the tool axis, so the actuators must move before the next run (a vertical tool needs not).
PROGRAM = """G21 G90 G17 G94
G0 X0 Y0 Z5 B10
G1 X20 F3000
G43.1 Z5
G1 X40
G49
G1 X0 Y10
M2
"""


@pytest.fixture(scope="module")
def posted(tmp_path_factory):
    out = tmp_path_factory.mktemp("tool") / "g43.mcap"
    summary = post("g43.ngc", "biglide4", out, text=PROGRAM)
    return out, summary


def test_every_view_tick_has_a_tool_pose_also_in_dwells_and_joint_moves(tmp_path):
    """Holds (a dwell before the first motion, between runs) and the joint moves of a tool change get
    their poses too: the rest pose, and the forward kinematics of the tool whose length is moved to."""
    text = PROGRAM.replace("G0 X0 Y0 Z5 B10\n", "G4 P0.2\nG0 X0 Y0 Z5 B10\nG4 P0.3\n")
    out = tmp_path / "dwell.mcap"
    post("g43.ngc", "biglide4", out, text=text)
    with open(out, "rb") as f:
        times: dict[str, list[int]] = {}
        for _, channel, message in make_reader(f).iter_messages():
            times.setdefault(channel.topic, []).append(message.log_time)
    assert len(times["/joint_states"]) > 10
    assert times["/tool_pose"] == times["/tf"] == times["/joint_states"]
    stream = read_joint_stream(out)
    assert np.all(stream.qd[: 150] == 0.0)  # the dwell before the first motion holds still


def test_single_joint_move_has_the_bang_bang_time():
    v, a = np.array([500.0, 1e9]), np.array([5000.0, 1e9])
    long = joint_move(np.zeros(2), np.array([100.0, 0.0]), v, a)  # cruises: D > v²/a = 50
    assert long.duration == pytest.approx(100.0 / 500.0 + 500.0 / 5000.0, rel=1e-12)
    short = joint_move(np.zeros(2), np.array([5.0, 0.0]), v, a)  # triangle: 2 sqrt(D/a)
    assert short.duration == pytest.approx(2 * np.sqrt(5.0 / 5000.0), rel=1e-12)


def test_joint_move_is_synchronised_within_limits_and_continuous():
    v, a = np.array([1500.0, 1500.0, 500.0]), np.array([15000.0, 15000.0, 5000.0])
    q0, q1 = np.array([450.0, 450.0, 0.0]), np.array([452.0, 449.0, 5.0])
    move = joint_move(q0, q1, v, a)
    k0, t, q, qd, qdd = sample_joint_move(move, 10_000.0, t0=0.123)
    assert np.all(np.abs(qd) <= v * (1 + 1e-12)) and np.all(np.abs(qdd) <= a * (1 + 1e-12))
    assert np.abs(qdd[:, 2]).max() == pytest.approx(5000.0)  # the slowest joint sets the pace
    sigma, rate, _ = move.progress(np.array([0.0, move.duration]))
    np.testing.assert_allclose(sigma, [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(rate, [0.0, 0.0], atol=1e-12)
    # positions integrate the velocities (exactly, except in the one step holding the triangle apex)
    np.testing.assert_allclose(np.diff(q, axis=0) * 1e4, 0.5 * (qd[1:] + qd[:-1]), atol=a.max() * 1e-4)
    assert k0 == 1230


def test_tool_length_change_moves_the_actuators_without_a_jump(posted):
    out, summary = posted
    assert [line for _, _, line in summary.tool_moves] == [5, 7]
    stream = read_joint_stream(out)
    rate = summary.servo_rate_hz
    vel = np.abs(np.diff(stream.q, axis=0)) * rate
    mach = load_machine("biglide4")
    assert np.all(vel <= mach.vmax * (1 + 1e-6))
    assert verify(out).ok


def test_verify_catches_a_detour_inside_a_tool_move(posted, tmp_path):
    out, summary = posted
    t0, t1, _ = summary.tool_moves[0]

    def detour(stream):
        t, q, qd, qdd = stream
        mid = np.flatnonzero((t > t0) & (t < t1))
        q[mid[mid.size // 2], 0] += 0.01  # 10 µm off the joint line, tiny for the limits
        return t, q, qd, qdd

    bad = rewrite(out, tmp_path / "bad.mcap", stream=detour)
    failed = {c.name for c in verify(bad).failed}
    assert "tool-length moves are joint lines between rests" in failed


def test_outputs_get_the_umask_mode_not_mkstemps_0600(posted):
    import os
    import stat

    from modpkm_cnc.output.mcap_writer import file_mode

    out, _ = posted
    assert stat.S_IMODE(os.stat(out).st_mode) == file_mode()


def test_a_tool_length_offset_moves_nothing_and_the_next_move_starts_from_the_shifted_tip(tmp_path):
    # G43 H1 with a 50 mm longer tool, tool vertical: LinuxCNC's tip is now 50 mm lower where the spindle
    # was, and G1 X40 cuts straight along X at that depth (it used to rise 50 mm, then ramp down).
    text = "G21 G90 G94 G49\nG10 L1 P1 Z50\nG0 X0 Y0 Z10\nT1 M6\nG43 H1\nG1 X40 F600\nM2\n"
    out = tmp_path / "g43.mcap"
    summary = post("g43.ngc", "biglide3", out, text=text, planners=1)
    assert summary.tool_moves == () and summary.path_length_mm == pytest.approx(50.0)
    stream = read_joint_stream(out)
    cut = stream.t > stream.t[np.flatnonzero(stream.q[:, 2] >= 10.0 - 1e-9)[0]]
    assert np.ptp(stream.q[cut, 2]) < 1e-9  # the spindle height (the serial Z) never moves again
    assert summary.cycle_time_s < 40 / 10 + 1.0  # 40 mm at 10 mm/s, not a 64 mm ramp after a lift
    assert verify(out).ok


@pytest.mark.parametrize("length", [50.0, -30.0])
def test_verify_measures_the_tip_speed_of_the_tool_in_use(tmp_path, length):
    # A tilted tool 50 mm longer (30 mm shorter) than the machine file's: the machine file's tip moves
    # faster (slower) than the real one; the feed check must see the real 10 mm/s.
    text = (f"G21 G90 G94\nG10 L1 P1 Z{length:g}\nT1 M6\nG0 G43 H1 Z0\nG1 X10 B10 F600\nM2\n")
    out = tmp_path / "tilted.mcap"
    post("t.ngc", "biglide4", out, text=text, planners=1)
    result = verify(out)
    (feed,) = [c for c in result.checks if c.name == "tool-tip speed / programmed feed"]
    assert result.ok and 0.99 < feed.value <= 1.0


# A longer tool (G43.1 Z50) while B turns: the machine file's tip and the tool in use move differently.
TILTING = """G21 G90 G64 P0.01
G0 X0 Y0 Z10 A0 B0
G43.1 Z50
G1 X10 Y0 Z10 A0 B20 F600
G1 X0 Y0 Z10 A0 B0 F600
G49
M2
"""


def test_plot_and_view_show_the_tip_of_the_tool_in_use(tmp_path):
    import json

    from test_verify_support import posted as post_once

    from modpkm_cnc.output.plot import figure
    from modpkm_cnc.output.verify import replay
    from modpkm_cnc.output.viewing import TOOL_POSE_TOPIC, add_viewing

    out = post_once("biglide5", TILTING)
    rp = replay(out)
    panel = figure(rp).axes[3]
    speed, feed = (np.asarray(line.get_ydata(), float) for line in panel.lines[:2])  # mm/min
    cut = np.isfinite(feed) & (feed > 0)
    assert speed[cut].max() <= 600.0 * (1 + 1e-3)  # the machine file's tip would run 2.7 times that
    assert speed[cut].max() > 590.0

    def tool_poses(path):
        with open(path, "rb") as f:
            return {m.log_time: json.loads(m.data)["pose"]["position"]
                    for _, c, m in make_reader(f).iter_messages(topics=[TOOL_POSE_TOPIC])}

    add_viewing(out, tmp_path / "view.mcap")
    mine, posts = tool_poses(tmp_path / "view.mcap"), tool_poses(out)
    assert mine.keys() == posts.keys() and len(mine) > 50
    worst = max(abs(mine[k][c] - posts[k][c]) for k in mine for c in "xyz")
    assert worst < 1e-8  # m: the same tip as post's, to the JSON's nm
