"""``modpkm-cnc verify``: a real post output passes; corrupted copies of it (built with the plain mcap
reader and writer) fail on the check that their corruption breaks; unreadable input exits 2."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_verify_support import THREE_AXIS, VCARVE_INCH, posted, rewrite

from modpkm_cnc.cli import main
from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.output.verify import load, rebuild_runs, replay, verify


def _failed(result) -> set[str]:
    return {c.name for c in result.failed}


def test_real_post_output_passes_every_check():
    result = verify(posted())
    assert result.ok, result.table()
    names = {c.name for c in result.checks}
    for expected in ("tool tip on the commanded path", "tool orientation on the commanded path",
                     "tool-tip speed / programmed feed", "psi max", "kappa",
                     "q1 acceleration (finite differences)", "q5 stroke margin",
                     "sample indices contiguous from 0"):
        assert expected in names
    tip = next(c for c in result.checks if c.name == "tool tip on the commanded path")
    assert tip.value < 1e-6  # forward kinematics puts every sample back on the rebuilt path


def test_forward_kinematics_of_the_samples_inverts_back_to_them():
    rp = replay(posted())
    q = rp.rec.machine.inverse(rp.poses, check=False)
    np.testing.assert_allclose(q, rp.rec.q, atol=1e-9)


def test_finite_difference_limits_match_an_independent_computation():
    rec = load(posted())
    result = verify(posted())
    by_name = {c.name: c for c in result.checks}
    dt = np.diff(rec.t)
    for j, name in enumerate(rec.joint_names):
        v = np.abs(np.diff(rec.q[:, j]) / dt).max()
        assert by_name[f"{name} velocity (finite differences)"].value == pytest.approx(v, rel=1e-9)
        # the sampled derivative and the difference of positions agree up to one servo period of acceleration
        assert v <= np.abs(rec.qd[:, j]).max() + rec.machine.amax[j] / rec.servo_rate


def test_cli_exit_status_and_json(capsys):
    assert main(["verify", str(posted())]) == 0
    assert "verification PASSED" in capsys.readouterr().out
    assert main(["verify", str(posted()), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is True and out["samples"] == load(posted()).t.size
    assert all(c["ok"] for c in out["checks"])


def test_a_moved_sample_fails(tmp_path, capsys):
    def move(s):
        t, q, qd, qdd = s
        q[len(t) // 2, 0] += 0.05  # mm, one actuator, one sample
        return t, q, qd, qdd

    bad = rewrite(posted(), tmp_path / "moved.mcap", stream=move)
    failed = _failed(verify(bad))
    assert "tool tip on the commanded path" in failed
    assert "q1 acceleration (finite differences)" in failed
    assert main(["verify", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "verification FAILED" in out


def test_a_tiny_moved_sample_still_fails_the_path(tmp_path):
    def move(s):
        t, q, qd, qdd = s
        q[len(t) // 3, 3] += 0.005  # mm: far inside every limit
        return t, q, qd, qdd

    failed = _failed(verify(rewrite(posted(), tmp_path / "tiny.mcap", stream=move)))
    assert "tool tip on the commanded path" in failed or "tool orientation on the commanded path" in failed


def test_a_dropped_batch_fails(tmp_path):
    bad = rewrite(posted(), tmp_path / "dropped.mcap", drop=(2,))
    failed = _failed(verify(bad))
    assert {"sample indices contiguous from 0", "sample times at k / servo rate",
            "time monotone (no gaps, no repeats)"} <= failed
    assert "metadata agrees with the machine file and the stream" in failed  # summary sample count


def test_a_repeated_batch_fails(tmp_path):
    failed = _failed(verify(rewrite(posted(), tmp_path / "repeated.mcap", repeat=(1,))))
    assert {"sample indices contiguous from 0", "time monotone (no gaps, no repeats)"} <= failed


def test_samples_replayed_under_new_indices_fail(tmp_path):
    def replay(s):
        return tuple(np.concatenate([a[:1500], a[1000:]]) for a in s)

    failed = _failed(verify(rewrite(posted(), tmp_path / "replayed.mcap", stream=replay)))
    assert "q1 velocity (finite differences)" in failed  # the positions jump back 0.5 s of motion


def test_a_limit_raised_in_the_metadata_fails(tmp_path):
    def raise_limit(name, d):
        if name == "modpkm.summary":
            d["actuators"][0]["velocity_limit"] *= 2
        return d

    result = verify(rewrite(posted(), tmp_path / "limit.mcap", metadata=raise_limit))
    assert _failed(result) == {"metadata agrees with the machine file and the stream"}
    detail = next(c.detail for c in result.failed)
    assert "velocity limits" in detail


def test_a_limit_raised_in_the_attached_machine_file_fails(tmp_path):
    def faster(name, data):
        return data.replace(b"vmax = 1500.0", b"vmax = 3000.0", 1) if name.endswith(".toml") else data

    result = verify(rewrite(posted(), tmp_path / "machine.mcap", attachment=faster))
    assert "metadata agrees with the machine file and the stream" in _failed(result)


def test_a_faster_clock_breaks_the_acceleration_limits(tmp_path):
    """The same positions at twice the servo rate (consistently in every record): only the limits see it."""
    def fast_stream(s):
        t, q, qd, qdd = s
        return t / 2, q, qd * 2, qdd * 4

    def fast_meta(name, d):
        if name == "modpkm.job":
            d["options"]["servo_rate"] = 2000.0
        else:
            d["servo_rate_hz"] = 2000.0
            d["cycle_time_s"] /= 2
            for a in d["actuators"]:
                a["velocity"] *= 2
                a["acceleration"] *= 4
        return d

    bad = rewrite(posted(), tmp_path / "fast.mcap", stream=fast_stream, metadata=fast_meta,
                  channel=lambda m: {**m, "servo_rate_hz": "2000.0"})
    failed = _failed(verify(bad))
    assert any(name.endswith("acceleration (finite differences)") for name in failed)
    assert "tool-tip speed / programmed feed" in failed
    assert "tool tip on the commanded path" not in failed


def test_a_corrupt_chunk_exits_2(tmp_path, capsys):
    from mcap.reader import make_reader

    data = bytearray(posted().read_bytes())
    with open(posted(), "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    data[chunks[len(chunks) // 2].chunk_start_offset + 9 + 24] ^= 0x10  # its uncompressed CRC
    (tmp_path / "bad.mcap").write_bytes(data)
    assert main(["verify", str(tmp_path / "bad.mcap")]) == 2
    err = capsys.readouterr().err
    assert "bad.mcap: corrupt file" in err and "Traceback" not in err


def test_two_magics_and_a_file_without_summary_are_named_as_such(tmp_path):
    from mcap.reader import make_reader
    from mcap.writer import IndexType, Writer

    magic = b"\x89MCAP0\r\n"
    (tmp_path / "magics.mcap").write_bytes(magic * 2)
    with pytest.raises(ModpkmError, match="magics.mcap: not a complete MCAP file .16 bytes, too short"):
        verify(tmp_path / "magics.mcap")
    with open(posted(), "rb") as f, open(tmp_path / "nosum.mcap", "wb") as out:
        reader = make_reader(f)
        w = Writer(out, index_types=IndexType.NONE, repeat_channels=False, repeat_schemas=False,
                   use_statistics=False, use_summary_offsets=False)
        w.start()
        ids = {}
        for schema, channel, m in reader.iter_messages():
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid,
                                                     dict(channel.metadata))
            w.add_message(ids[channel.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    with pytest.raises(ModpkmError, match="nosum.mcap: no MCAP summary section"):
        verify(tmp_path / "nosum.mcap")


def test_unreadable_input_exits_2(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert main(["verify", str(junk)]) == 2
    assert main(["verify", str(tmp_path / "missing.mcap")]) == 2
    err = capsys.readouterr().err
    assert "modpkm-cnc: error:" in err and "Traceback" not in err
    with pytest.raises(ModpkmError):
        verify(junk)


def test_a_file_without_attachments_is_unreadable(tmp_path):
    bad = rewrite(posted(), tmp_path / "noatt.mcap", attachment=lambda name, data: data)
    assert verify(bad).ok  # the rewriter itself keeps the file valid
    from modpkm_cnc.output import JointStreamWriter

    out = tmp_path / "bare.mcap"
    with JointStreamWriter(out, ("q1",), 1000.0, job={"program": "p.ngc"}) as w:
        w.write(np.zeros((3, 1)), np.zeros((3, 1)), np.zeros((3, 1)))
        w.finish({})
    with pytest.raises(ModpkmError, match="attached"):
        verify(out)


@settings(max_examples=40, deadline=None)
@given(a=st.floats(-60, 60), b=st.floats(-60, 60), da=st.floats(-2, 2), db=st.floats(-2, 2))
def test_tool_axis_derivative_matches_finite_differences(a, b, da, db):
    from modpkm_cnc.output.verify import _tool_axis

    axes = ("X", "Y", "Z", "A", "B")
    pose = np.array([[0.0, 0.0, 0.0, a, b]])
    step = np.array([[0.0, 0.0, 0.0, da, db]])
    h = 1e-6
    numeric = (_tool_axis(pose + h * step, axes) - _tool_axis(pose - h * step, axes)) / (2 * h)
    np.testing.assert_allclose(_tool_axis(pose, axes, derivative=step), numeric, atol=1e-8)
    assert np.linalg.norm(_tool_axis(pose, axes)) == pytest.approx(1.0)




def test_three_axis_machine_passes_and_has_no_orientation_check():
    result = verify(posted("biglide3", THREE_AXIS))
    assert result.ok, result.table()
    names = {c.name for c in result.checks}
    assert "tool orientation on the commanded path" not in names and "q3 stroke margin" in names


def test_malformed_metadata_is_unreadable_not_a_traceback(tmp_path, capsys):
    def break_options(name, d):
        if name == "modpkm.job":
            d["options"] = "fast"
        return d

    bad = rewrite(posted(), tmp_path / "options.mcap", metadata=break_options)
    assert main(["verify", str(bad)]) == 2
    assert "malformed" in capsys.readouterr().err


def test_nearest_points_match_a_brute_force_reference():
    """PathMap.locate against the minimum over a 2 µm sampling of the same path (3 axes)."""
    from scipy.spatial import cKDTree

    from modpkm_cnc.interpreter import interpret
    from modpkm_cnc.output.verify import PathMap
    from modpkm_cnc.path import PathOptions, Run, build_path

    runs = [r for r in build_path(interpret("p.ngc", text=THREE_AXIS), axes=("X", "Y", "Z"),
                                  options=PathOptions(path_tolerance=0.005)) if isinstance(r, Run)]
    origin = np.array([1.0, 2.0, 3.0])
    pmap = PathMap(runs, origin, ("X", "Y", "Z"), 1.0)
    dense = np.concatenate([r.evaluate(np.linspace(0, r.length, int(r.length / 0.002) + 2)) + origin
                            for r in runs])
    rng = np.random.default_rng(7)
    base = dense[rng.integers(0, len(dense), 400)]
    poses = base + rng.normal(scale=0.2, size=base.shape)  # within about half a millimetre of the path
    loc = pmap.locate(poses)
    got = np.linalg.norm(loc.error, axis=1)
    ref, _ = cKDTree(dense).query(poses)
    assert np.all(got <= ref + 1e-9)            # never farther than a point of the path
    # and as near as the sampling can tell: its nearest point is within one spacing along the path
    assert np.all(ref <= np.sqrt(got**2 + 0.002**2) + 1e-8)
    # the located parameters reproduce the located points
    for i, r in enumerate(runs):
        sel = loc.run == i
        np.testing.assert_allclose(r.evaluate(loc.s[sel]) + origin - poses[sel], loc.error[sel], atol=1e-12)


def test_passes_beside_each_other_in_inch_verify():
    """Plunges and rapid retracts 0.06 mm beside a dense earlier pass (null moves, inch units): each
    sample is found on its own pass, so neither the path nor the feed check fails (both did when the
    nearest-point search tried only the 8 nearest seeds, all on the other pass)."""
    result = verify(posted("biglide3", VCARVE_INCH))
    assert result.ok, result.table()
    by_name = {c.name: c for c in result.checks}
    assert by_name["tool tip on the commanded path"].value < 1e-6
    assert by_name["tool-tip speed / programmed feed"].value > 0.99  # the F6 feed is reached and checked


def test_points_of_the_path_are_located_on_it_where_passes_crowd():
    """Every point of the rebuilt path, however many other passes lie near it, is found at distance 0."""
    from modpkm_cnc.interpreter import interpret
    from modpkm_cnc.output.verify import PathMap
    from modpkm_cnc.path import PathOptions, Run, build_path

    runs = [r for r in build_path(interpret("v.ngc", text=VCARVE_INCH), axes=("X", "Y", "Z"),
                                  options=PathOptions(path_tolerance=0.005)) if isinstance(r, Run)]
    pmap = PathMap(runs, np.zeros(3), ("X", "Y", "Z"), 1.0)
    rng = np.random.default_rng(3)
    poses = np.concatenate([r.evaluate(rng.uniform(0.0, r.length, 300)) for r in runs])
    loc = pmap.locate(poses)
    assert np.linalg.norm(loc.error, axis=1).max() < 1e-6  # Newton stops within 1e-7 (weighted mm)


def test_a_program_that_never_moves_verifies_against_its_program_zero(tmp_path):
    """No motion, no path to rebuild: the stream must hold the program zero (post's rest pose); a
    stream moved off it fails the path check."""
    from modpkm_cnc.planning import PostOptions, post

    out = tmp_path / "still.mcap"
    post("still.ngc", "biglide3", out, text="G21 G90\nM3 S1000\nG4 P0.5\nM5\nM2\n",
         options=PostOptions(origin=(10.0, 20.0, -5.0)))
    verdict = verify(out)
    assert verdict.ok, _failed(verdict)

    def off(s):
        t, q, qd, qdd = s
        q[:, 0] += 0.01  # mm: every sample off the program zero, yet smooth
        return t, q, qd, qdd

    moved = rewrite(out, tmp_path / "off.mcap", stream=off)
    assert "tool tip on the commanded path" in _failed(verify(moved))


def test_the_called_subroutine_files_travel_with_the_stream(tmp_path, monkeypatch):
    # post attaches the subroutine files the program called; verify interprets the program again with
    # those, wherever it runs and whatever files lie there.
    from modpkm_cnc.output import read_attachments
    from modpkm_cnc.planning import post

    prog = tmp_path / "prog"
    (prog / "lib").mkdir(parents=True)
    (prog / "side.ngc").write_text("o<side> sub\nG1 X#1 F1000\no<link> call [#1 / 2]\no<side> endsub\nM2\n")
    (prog / "lib" / "target.ngc").write_text("o<link> sub\nG1 Y#1\no<link> endsub\nM2\n")
    (prog / "link.ngc").symlink_to(prog / "lib" / "target.ngc")  # attached by the name it is called as
    (prog / "main.ngc").write_text("G21 G90\nG1 X5 F500\no<side> call [20]\nG1 X0\nM2\n")
    out = tmp_path / "out.mcap"
    post(prog / "main.ngc", "biglide3", out, planners=1)
    attached = read_attachments(out)
    assert attached["subroutines/side.ngc"] == ("text/x-gcode-subroutine", (prog / "side.ngc").read_bytes())
    assert attached["subroutines/link.ngc"][1] == (prog / "lib" / "target.ngc").read_bytes()
    assert len([k for k in attached if k.startswith("subroutines/")]) == 2
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "side.ngc").write_text("o<side> sub\nG1 X#1 Y3 F1000\no<side> endsub\nM2\n")  # a decoy
    monkeypatch.chdir(elsewhere)
    assert verify(out).ok
    # A file posted before the called files were attached: they are looked for beside the program.
    rec = load(out)
    old = dataclasses.replace(rec, subroutines={})
    assert [r.length for r in rebuild_runs(old)] == [r.length for r in rebuild_runs(rec)]


# -- the stream must carry the program out, with rates that are the motion's -----------------------


def _with_peaks(summary: dict, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, rate: float) -> dict:
    """The summary edited to agree with a changed stream (so that only the checks of the motion see it)."""
    summary["samples"] = len(q)
    summary["cycle_time_s"] = (len(q) - 1) / rate
    for j, a in enumerate(summary["actuators"]):
        a["velocity"], a["acceleration"] = float(np.abs(qd[:, j]).max()), float(np.abs(qdd[:, j]).max())
    return summary


@pytest.mark.parametrize("change", ["cut", "frozen"])
def test_a_stream_that_does_not_finish_the_program_fails(tmp_path, change):
    rec = load(posted())
    n = len(rec.t) * 2 // 3 if change == "cut" else len(rec.t)
    q = rec.q[:n].copy() if change == "cut" else np.broadcast_to(rec.q[0], rec.q.shape).copy()
    qd = rec.qd[:n].copy() if change == "cut" else np.zeros_like(rec.qd)
    qdd = rec.qdd[:n].copy() if change == "cut" else np.zeros_like(rec.qdd)
    bad = rewrite(posted(), tmp_path / f"{change}.mcap", stream=lambda s: (s[0][:n], q, qd, qdd),
                  metadata=lambda name, d: _with_peaks(d, q, qd, qdd, rec.servo_rate)
                  if name == "modpkm.summary" else d)
    result = verify(bad)
    assert "the stream carries out every run in order, to its end, at rest" in _failed(result)
    assert "metadata agrees with the machine file and the stream" not in _failed(result)  # edited to agree


@pytest.mark.parametrize("change", ["velocity", "acceleration"])
def test_recorded_rates_must_be_those_of_the_motion(tmp_path, change):
    def edit(s):
        t, q, qd, qdd = s
        if change == "velocity":
            qd[1000:1400] *= -1.0  # the same speeds backwards: the peaks do not change
        else:
            qdd[1000:1400] = 0.0
        return t, q, qd, qdd

    failed = _failed(verify(rewrite(posted(), tmp_path / f"{change}.mcap", stream=edit)))
    assert f"{change.replace('velocity', 'velocities').replace('acceleration', 'accelerations')} along the " \
        "commanded path" in failed
    assert "tool tip on the commanded path" not in failed


def test_a_tool_move_listed_where_no_tool_changes_fails(tmp_path):
    """A detour inside a listed interval would escape the path check: the interval must be a tool change."""
    rec = load(posted())
    k0, k1 = 1200, 1300
    t0, t1 = float(rec.t[k0]), float(rec.t[k1])

    def detour(s):
        t, q, qd, qdd = s
        q[k0 + 50, 0] += 0.3
        return t, q, qd, qdd

    def listed(name, d):
        if name == "modpkm.summary":
            d["tool_moves"] = [[t0, t1, 7]]
        return d

    result = verify(rewrite(posted(), tmp_path / "listed.mcap", stream=detour, metadata=listed))
    check = next(c for c in result.checks if c.name == "tool-length moves are joint lines between rests")
    assert not check.ok and "not between two runs whose tool length offsets differ" in check.detail


def test_a_long_step_over_a_faster_piece_is_judged_by_its_feed(tmp_path):
    """At 2 Hz one step goes over the whole fast middle move: its chord speed is far above the slow feeds
    at both ends, and legitimately so."""
    out = posted("biglide3", "G21 G90 G64 P0.01\nG0 X0 Y0 Z0\nG1 X2 F120\nG1 X12 F6000\nG1 X14 F120\nM2\n",
                 servo_rate=2.0)
    result = verify(out)
    assert result.ok, result.table()


def test_recorded_rates_scaled_with_the_summary_fail_their_sizes(tmp_path):
    """A reviewer's case: q̇ × 3 and q̈ × 9 (a faster clock's rates on the same positions), summary
    edited to match, fit the directions of the path but not the positions' advance or the limits."""
    rec = load(posted())
    q, qd, qdd = rec.q, rec.qd * 3.0, rec.qdd * 9.0
    bad = rewrite(posted(), tmp_path / "scaled.mcap", stream=lambda s: (s[0], q, qd, qdd),
                  metadata=lambda name, d: _with_peaks(d, q, qd, qdd, rec.servo_rate)
                  if name == "modpkm.summary" else d)
    failed = _failed(verify(bad))
    assert {"recorded velocities agree with the positions",
            "recorded velocities and accelerations within the limits"} <= failed
    assert "velocities along the commanded path" not in failed  # the directions are right
