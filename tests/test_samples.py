"""Every program in ``gcode_samples/`` posts on its machine (or fails as its header says), and the joint
stream it writes passes an independent re-check: finite differences against the actuator limits, the
servo clock, rest at both ends, forward kinematics of the end pose, and the plain ``mcap`` reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcapcontent import batch_class

from modpkm_cnc.errors import PlanningError
from modpkm_cnc.kinematics import load_machine
from modpkm_cnc.output import read_attachments, read_joint_stream, read_metadata
from modpkm_cnc.planning import post

SAMPLES = Path(__file__).resolve().parents[1] / "gcode_samples"

# program, machine, final tool pose in program coordinates (from the program's last motion blocks)
GOOD = [
    ("pocket3.ngc", "biglide3", (0, -2, 10)),
    ("pocket3.ngc", "orthoglide", (0, -2, 10)),
    ("contour3.ngc", "biglide3", (8, 0, 10)),
    ("contour3.ngc", "orthoglide", (8, 0, 10)),
    ("simultaneous4.ngc", "biglide4", (0, 0, 10, 0)),
    ("simultaneous5.ngc", "biglide5", (0, 0, 10, 0, 0)),
]
BAD = [  # program, machine, line the header names, what the error must say
    ("bad_out_of_workspace.ngc", "biglide3", 13, "stroke"),
    ("bad_near_singularity.ngc", "biglide3", 16, "psi"),
]


def recheck_stream(out: Path, m, summary):
    """Independent checks of a written joint stream; returns it. The servo clock has every tick once
    and the cycle time is the end of the last motion; finite differences stay within the true limits
    (the mean velocity over a tick is a velocity the actuator had, and so is the mean acceleration); the
    streamed velocity is the derivative of the streamed position (|Δq/Δt - mean q̇| <= amax·Δt)."""
    s = read_joint_stream(out)
    rate = summary.servo_rate_hz
    dt = 1.0 / rate
    np.testing.assert_array_equal(s.t, np.arange(s.t.size) / rate)
    assert s.t[-1] - dt < summary.cycle_time_s <= s.t[-1]
    assert summary.samples == s.t.size and s.joint_names == m.joint_names
    fd_v = np.diff(s.q, axis=0) / dt
    fd_a = np.diff(s.qd, axis=0) / dt
    assert np.all(np.abs(fd_v) <= m.vmax * (1 + 1e-6))
    assert np.all(np.abs(fd_a) <= m.amax * (1 + 1e-6))
    mean_v = 0.5 * (s.qd[1:] + s.qd[:-1])
    assert np.all(np.abs(fd_v - mean_v) <= m.amax * dt * (1 + 1e-6))
    assert np.all(np.abs(s.qd) <= m.vmax) and np.all(np.abs(s.qdd) <= m.amax * (1 + 1e-9))
    np.testing.assert_array_equal(s.qd[[0, -1]], 0.0)
    return s


def test_every_sample_is_covered_and_documents_its_machine():
    files = sorted(p.name for p in SAMPLES.glob("*.ngc"))
    assert files == sorted({g[0] for g in GOOD} | {b[0] for b in BAD})
    for name, machine, *_ in GOOD + BAD:
        head = (SAMPLES / name).read_text().splitlines()[:8]
        assert head[0].startswith(f"( {name}") and any(machine in line for line in head)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "machine", "end"), GOOD, ids=[f"{g[0]}-{g[1]}" for g in GOOD])
def test_sample_posts_and_its_stream_rechecks(tmp_path, name, machine, end):
    m = load_machine(machine)
    out = tmp_path / "out.mcap"
    summary = post(SAMPLES / name, machine, out)
    s = recheck_stream(out, m, summary)

    # Rest at both ends, at the programmed poses (program zero = workspace centre by default).
    origin = np.array(summary.origin)
    np.testing.assert_allclose(m.forward(s.q[:1])[0], origin, atol=1e-6)
    np.testing.assert_allclose(m.forward(s.q[-1:])[0], origin + np.array(end, dtype=float), atol=1e-6)

    # The summary describes this stream.
    for a, j in zip(summary.actuators, range(len(m.joint_names)), strict=True):
        assert a.velocity == pytest.approx(np.abs(s.qd[:, j]).max())
        assert a.acceleration == pytest.approx(np.abs(s.qdd[:, j]).max())
    assert m.psi_bounds[0] <= summary.psi_min.value <= summary.psi_max.value <= m.psi_bounds[1]
    assert summary.lines == len((SAMPLES / name).read_text().splitlines())

    # Plain mcap reader: schema, metadata, attachments as written.
    with open(out, "rb") as f:
        reader = make_reader(f)
        batches = reader.iter_messages(topics=["/joint_stream"])
        counts = sum(batch_class().FromString(msg.data).count for _, _, msg in batches)
        metadata = {r.name for r in reader.iter_metadata()}
    assert counts == s.t.size and {"modpkm.job", "modpkm.summary"} <= metadata
    attachments = read_attachments(out)
    assert attachments[name][1] == (SAMPLES / name).read_bytes()
    assert attachments[Path(m.source).name][1] == m.text.encode()
    job = read_metadata(out)["modpkm.job"]
    assert job["machine"] == machine and job["options"]["servo_rate"] == 1000.0


@pytest.mark.parametrize(("name", "machine", "line", "what"), BAD, ids=[b[0] for b in BAD])
def test_bad_sample_fails_at_its_line_and_writes_nothing(tmp_path, name, machine, line, what):
    out = tmp_path / "out.mcap"
    out.write_bytes(b"keep me")
    with pytest.raises(PlanningError) as err:
        post(SAMPLES / name, machine, out)
    assert err.value.line == line
    assert f"{name}:{line}:" in str(err.value) and what in str(err.value).lower()
    assert out.read_bytes() == b"keep me" and [p.name for p in tmp_path.iterdir()] == ["out.mcap"]
    # The actuator or index, the value and the bound are said once, not once per layer.
    message = str(err.value)
    assert message.count(" = ") == 2 and message.count(" by ") == 1, message  # the value, and "at s = "
