"""The fast output side of ``post`` writes exactly what the straightforward one does.

The reference is one ``mcap.writer.Writer.add_message`` per message (mcap's writer, not
:class:`~modpkm_cnc.output.mcap_file.McapWriter`), in the order ``post`` has always written them: the
joint-stream batches (serialised by Google's protobuf) and the viewing channels (the documented dicts
through ``json.dumps`` (joint states of a block, then tool pose and frame per kept sample, a log message per
executed G-code line).
"""

from __future__ import annotations

import io
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from jsonref import Measured, dumps
from mcap.reader import make_reader
from mcap.writer import Writer
from mcapcontent import batch_class, content

from modpkm_cnc.output import JointStreamWriter, read_joint_stream
from modpkm_cnc.output.mcap_file import McapWriter
from modpkm_cnc.output.mcap_writer import JOINT_TOPIC
from modpkm_cnc.output.viewing import (
    JOINT_STATES_TOPIC,
    LOG_LEVELS,
    LOG_TOPIC,
    PATH_TOPIC,
    TF_TOPIC,
    TOOL_POSE_TOPIC,
    ViewingChannels,
    tool_quaternions,
)
from modpkm_cnc.planning.post import post

POST = sys.modules["modpkm_cnc.planning.post"]  # the module (the package exports the function as post)
STREAM = sys.modules["modpkm_cnc.planning.stream"]
SAMPLES = Path(__file__).resolve().parents[1] / "gcode_samples"


def _plain_batches(first_index, q, qd, qdd, rate, batch_size=1000):
    """:func:`~modpkm_cnc.output.mcap_writer.joint_batches` as Google's protobuf serialises the message."""
    cls = batch_class()
    stamps, datas, seqs = [], [], []
    for i in range(0, len(q), batch_size):
        sl = slice(i, i + batch_size)
        ns = round((first_index + i) / rate * 1e9)
        msg = cls(first_index=first_index + i, count=len(q[sl]), q=np.ravel(q[sl]), qd=np.ravel(qd[sl]),
                  qdd=np.ravel(qdd[sl]))
        stamps.append(ns)
        datas.append(msg.SerializeToString())
        seqs.append(first_index + i)
    return stamps, datas, seqs


def _stamp(t) -> tuple[int, dict]:
    ns = max(0, round(float(t) * 1e9))
    return ns, {"sec": ns // 10**9, "nsec": ns % 10**9}


class _PlainView(ViewingChannels):
    """The per-sample channels and the log as dicts through ``json.dumps``, one message at a time."""

    def _put(self, topic, ns, msg, tick) -> None:
        """One message; its sequence is ``tick``, the servo tick of its log time."""
        self.writer.add_message(self._channels[topic], ns, dumps(msg).encode(), ns, tick)

    def write(self, t, q, qd, qdd, poses=None) -> None:
        first = self.samples  # the servo tick of t[0]
        keep = [i for i in range(len(t)) if (first + i) % self.step == 0]
        self.samples += len(t)
        for i in keep:
            self._put(JOINT_STATES_TOPIC, _stamp(t[i])[0], {"timestamp": _stamp(t[i])[1], "joints": [
                {"name": n, "position": Measured(float(q[i, j]) * 1e-3),
                 "velocity": Measured(float(qd[i, j]) * 1e-3),
                 "acceleration": Measured(float(qdd[i, j]) * 1e-3)} for j, n in enumerate(self.joint_names)]},
                      first + i)
        if not keep:
            return
        poses = self.machine.forward(q[keep], check=False) if poses is None else poses[keep]
        for i, pose in zip(keep, poses, strict=True):
            ns, stamp = _stamp(t[i])
            axis = dict(zip(self.axes, pose.tolist(), strict=True))
            xyz = {c: Measured(axis.get(c.upper(), 0.0) * 1e-3) for c in "xyz"}
            quaternion = tool_quaternions(pose[None], self.axes)[0].tolist()
            rot = dict(zip("xyzw", map(Measured, quaternion), strict=True))
            self._put(TOOL_POSE_TOPIC, ns, {"timestamp": stamp, "frame_id": "machine",
                                            "pose": {"position": xyz, "orientation": rot}}, first + i)
            frame = {"timestamp": stamp, "parent_frame_id": "machine", "child_frame_id": "tool",
                     "translation": xyz, "rotation": rot}
            self._put(TF_TOPIC, ns, frame, first + i)

    def gcode_lines(self, t, lines) -> None:
        for ti, line in zip(t, np.asarray(lines).tolist(), strict=True):
            if line != self._last_line:
                self.log(ti, self._line_text(line), name="gcode", line=line)
            self._last_line = line

    def log(self, t, message, *, level="info", name="job", line=0) -> None:
        ns, stamp = _stamp(t)
        self._put(LOG_TOPIC, ns, {"timestamp": stamp, "level": LOG_LEVELS[level],
                                  "message": message, "name": name, "file": self.program, "line": line},
                  max(0, math.ceil(float(t) * self.servo_rate - 1e-6)))

    def path(self, poses, **kwargs) -> None:
        out = io.BytesIO()  # the path message as ViewingChannels formats it (tests/test_viewing.py checks it)
        w = McapWriter(out)
        w.start()
        ViewingChannels(w, self.joint_names, self.servo_rate, axes=self.axes, program=self.program).path(
            poses, **kwargs)
        w.finish()
        for _, _, m in make_reader(io.BytesIO(out.getvalue())).iter_messages():
            self.writer.add_message(self._channels[PATH_TOPIC], m.log_time, m.data, m.publish_time,
                                    m.sequence)


@pytest.mark.parametrize(("program", "machine"), [("contour3", "biglide3"), ("simultaneous5", "biglide5")])
def test_post_writes_the_messages_of_the_plain_path(tmp_path, monkeypatch, program, machine):
    """Segments of 1777 ticks: runs and holds cut across segments, each rendered on its own."""
    monkeypatch.setattr(STREAM, "SEGMENT_TICKS", 1777)
    fast = post(SAMPLES / f"{program}.ngc", machine, tmp_path / "fast.mcap")
    monkeypatch.setattr(STREAM, "joint_batches", _plain_batches)
    monkeypatch.setattr(STREAM, "ViewingChannels", _PlainView)
    monkeypatch.setattr(POST, "ViewingChannels", _PlainView)
    plain = post(SAMPLES / f"{program}.ngc", machine, tmp_path / "plain.mcap")
    assert fast.samples == plain.samples > 1000
    got, want = content(tmp_path / "fast.mcap"), content(tmp_path / "plain.mcap")
    topics = {m[0] for m in want[0]}
    assert {JOINT_TOPIC, JOINT_STATES_TOPIC, TOOL_POSE_TOPIC, TF_TOPIC, LOG_TOPIC} <= topics
    assert got == want
    # the clock's peaks are those of every sample written, exactly (the jerk from rest at 0)
    stream = read_joint_stream(tmp_path / "fast.mcap")
    jerk = np.abs(np.diff(stream.qdd, axis=0, prepend=0.0)).max(axis=0) * 1000.0
    assert [(a.velocity, a.acceleration, a.jerk) for a in fast.actuators] == list(
        zip(np.abs(stream.qd).max(axis=0).tolist(), np.abs(stream.qdd).max(axis=0).tolist(), jerk.tolist(),
            strict=True))


@pytest.mark.parametrize("batch", [1, 7, 1000])
def test_batches_are_what_protobuf_serialises(tmp_path, batch):
    """Whatever the arrays' dtype, byte order and layout; names that JSON must escape."""
    rng = np.random.default_rng(batch)
    names = ['q"1', "j%2", "\u00e93"]
    n = 2345
    q = rng.normal(0.0, 100.0, (n, 3)) * rng.choice([1.0, 0.0, -0.0], (n, 3))
    qd = np.asfortranarray(rng.normal(size=(n, 3)))
    qdd = rng.normal(size=(n, 3)).astype(">f8")
    cuts = [0, 1, 999, 1500, n]
    with JointStreamWriter(tmp_path / "a.mcap", names, 1000.0, batch_size=batch) as w:
        for a, b in itertools.pairwise(cuts):
            w.write(q[a:b], qd[a:b], qdd[a:b].astype(np.float32) if a == 999 else qdd[a:b])
        w.finish()
    want = []
    for a, b in itertools.pairwise(cuts):
        acc = qdd[a:b].astype(np.float32).astype(float) if a == 999 else qdd[a:b].astype(float)
        for ns, data, seq in zip(*_plain_batches(a, q[a:b], qd[a:b].copy(), acc, 1000.0, batch), strict=True):
            want.append((ns, ns, seq, data))
    with open(tmp_path / "a.mcap", "rb") as f:
        reader = make_reader(f)
        got = [(m.log_time, m.publish_time, m.sequence, m.data)
               for _, _, m in reader.iter_messages(log_time_order=False)]
        (channel,) = reader.get_summary().channels.values()
    assert got == want
    assert json.loads(channel.metadata["joint_names"]) == names


def _view_messages(cls, poses: np.ndarray) -> list[tuple]:
    out = io.BytesIO()
    w = (Writer if cls is _PlainView else McapWriter)(out)
    w.start()
    view = cls(w, ["q1"], 1000.0, axes=("X", "Y", "Z", "A", "B"), rate=1000.0)
    n = len(poses)
    view.write(np.arange(n) / 1000.0, np.zeros((n, 1)), np.zeros((n, 1)), np.zeros((n, 1)), poses=poses)
    w.finish()
    return [(c.topic, m.log_time, m.sequence, m.data)
            for _, c, m in make_reader(io.BytesIO(out.getvalue())).iter_messages(log_time_order=False)]


def test_poses_are_written_in_fixed_point():
    """Repeated poses, -0.0 beside 0.0 (the same text: 0.0), values below 1e-9 of a unit (0.0)."""
    poses = np.zeros((7, 5))
    poses[2:4, 3] = 10.0
    poses[5, 4] = -0.0
    poses[6, 0] = -0.0
    poses[6, 1] = 4e-7  # mm: 4e-10 m
    poses[4, 2] = 1234.5678901234  # mm
    got = _view_messages(ViewingChannels, poses)
    assert got == _view_messages(_PlainView, poses)
    frames = [json.loads(m[3]) for m in got if m[0] == TF_TOPIC]
    rot = [m[3].split(b'"rotation": ')[1] for m in got if m[0] == TF_TOPIC]
    assert rot[0] == rot[1] == rot[4] == rot[5] == b'{"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}'
    assert rot[2] == rot[3] != rot[0]
    assert b'"translation": {"x": 0.0, "y": 0.0, "z": 0.0}' in [m[3] for m in got if m[0] == TF_TOPIC][6]
    assert frames[4]["translation"]["z"] == 1.234567890  # m, to 1e-9
    assert math.isclose(frames[2]["rotation"]["x"], math.sin(math.radians(5.0)), abs_tol=5e-10)
