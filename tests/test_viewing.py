"""Foxglove viewing channels: official schemas, messages valid against them, contents checked against
the joint stream and independent rotation matrices, read back with the plain mcap reader."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jsonref import Measured, dumps
from mcap.reader import make_reader
from mcap.writer import Writer
from test_verify_support import posted

from modpkm_cnc.cli import main
from modpkm_cnc.output.verify import load, replay, verify
from modpkm_cnc.output.viewing import (
    ViewingChannels,
    add_viewing,
    foxglove_schemas,
    tool_quaternions,
    write_viewing,
)

VENDORED = Path(__file__).resolve().parent / "data" / "foxglove"
TOPICS = {"/joint_states": "foxglove.JointStates", "/tool_pose": "foxglove.PoseInFrame",
          "/tf": "foxglove.FrameTransform", "/tool_path": "foxglove.SceneUpdate", "/log": "foxglove.Log"}


@pytest.fixture(scope="module")
def viewed(tmp_path_factory) -> Path:
    return add_viewing(posted(), tmp_path_factory.mktemp("view") / "view.mcap")


def _messages(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append((schema, channel, message))
    return out


def test_embedded_schemas_are_the_vendored_official_ones():
    schemas = foxglove_schemas()
    for name in TOPICS.values():
        official = json.loads((VENDORED / f"{name.split('.')[1]}.json").read_text())
        assert schemas[name] == official


def test_plain_reader_sees_well_known_schemas_and_json(viewed):
    msgs = _messages(viewed)
    for topic, name in TOPICS.items():
        schema, channel, _ = msgs[topic][0]
        assert schema.name == name and schema.encoding == "jsonschema"
        assert channel.message_encoding == "json"
        assert json.loads(schema.data) == json.loads((VENDORED / f"{name.split('.')[1]}.json").read_text())
    assert "/joint_stream" in msgs  # the full-rate stream is still there, unchanged
    assert verify(viewed).ok


def test_messages_validate_against_the_official_schemas(viewed):
    jsonschema = pytest.importorskip("jsonschema")
    for topic, items in _messages(viewed).items():
        if topic not in TOPICS:
            continue
        validator = jsonschema.Draft7Validator(json.loads(items[0][0].data))
        for _, _, message in items[:: max(1, len(items) // 50)]:
            msg = json.loads(message.data)
            validator.validate(msg)
            for key in json.loads(items[0][0].data).get("required", []):
                assert key in msg  # every required field is present (also without jsonschema)


def test_joint_states_are_the_decimated_stream_in_si_units(viewed):
    rec = load(posted())
    items = _messages(viewed)["/joint_states"]
    step = round(rec.servo_rate / 50.0)
    k = np.arange(0, rec.t.size, step)
    assert len(items) == k.size
    pos = np.array([[j["position"] for j in json.loads(m.data)["joints"]] for _, _, m in items])
    vel = np.array([[j["velocity"] for j in json.loads(m.data)["joints"]] for _, _, m in items])
    names = [j["name"] for j in json.loads(items[0][2].data)["joints"]]
    assert tuple(names) == rec.joint_names
    np.testing.assert_allclose(pos, rec.q[k] / 1000.0, rtol=1e-15, atol=5e-10)  # fixed point to 1e-9
    np.testing.assert_allclose(vel, rec.qd[k] / 1000.0, rtol=1e-15, atol=5e-10)
    times = np.array([m.log_time for _, _, m in items])
    np.testing.assert_array_equal(times, np.round(rec.t[k] * 1e9).astype(np.int64))
    stamp = json.loads(items[3][2].data)["timestamp"]
    assert stamp["sec"] * 10**9 + stamp["nsec"] == items[3][2].log_time


def _rot_y(b):
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _quat_matrix(x, y, z, w):
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@settings(max_examples=50, deadline=None)
@given(a=st.floats(-89, 89), b=st.floats(-89, 89))
def test_quaternion_is_ry_b_times_rx_a(a, b):
    quat = tool_quaternions(np.array([[0.0, 0.0, 0.0, a, b]]), ("X", "Y", "Z", "A", "B"))[0]
    assert np.linalg.norm(quat) == pytest.approx(1.0)
    np.testing.assert_allclose(_quat_matrix(*quat), _rot_y(np.radians(b)) @ _rot_x(np.radians(a)), atol=1e-12)


def test_tool_pose_and_frame_follow_forward_kinematics(viewed):
    rp = replay(posted())
    msgs = _messages(viewed)
    step = round(rp.rec.servo_rate / 50.0)
    poses = rp.poses[::step]
    tip = np.array([[m["pose"]["position"][c] for c in "xyz"] for m in
                    (json.loads(x.data) for _, _, x in msgs["/tool_pose"])])
    np.testing.assert_allclose(tip * 1000.0, poses[:, :3], rtol=0, atol=5e-7)  # mm: written to 1e-9 m
    tf = [json.loads(x.data) for _, _, x in msgs["/tf"]]
    assert {f["parent_frame_id"] for f in tf} == {"machine"} and {f["child_frame_id"] for f in tf} == {"tool"}
    # the tool frame's z axis is the tool axis: R_y(B) R_x(A) e_z
    f = tf[len(tf) // 2]
    axis = _quat_matrix(*(f["rotation"][c] for c in "xyzw"))[:, 2]
    a, b = np.radians(poses[len(tf) // 2, 3:5])
    np.testing.assert_allclose(axis, _rot_y(b) @ _rot_x(a) @ [0, 0, 1], atol=1e-12)


def test_tool_path_is_one_line_on_the_commanded_path(viewed):
    rp = replay(posted())
    items = _messages(viewed)["/tool_path"]
    assert len(items) == 1 and items[0][2].log_time == 0
    line = json.loads(items[0][2].data)["entities"][0]["lines"][0]
    pts = np.array([[p[c] for c in "xyz"] for p in line["points"]]) * 1000.0
    assert len(pts) > 10
    lo, hi = rp.poses[:, :3].min(axis=0), rp.poses[:, :3].max(axis=0)
    assert np.all(pts >= lo - 1e-6) and np.all(pts <= hi + 1e-6)


def test_log_has_job_events_and_the_gcode_lines_in_order(viewed):
    rec = load(posted())
    logs = [json.loads(m.data) for _, _, m in _messages(viewed)["/log"]]
    assert logs[0]["name"] == "job" and logs[0]["message"].startswith("job start")
    assert logs[-1]["message"] == "job end"
    gcode = [m for m in logs if m["name"] == "gcode"]
    source = rec.program.splitlines()
    assert len(gcode) >= 5
    for m in gcode:
        assert m["message"] == source[m["line"] - 1].strip() and m["file"] == rec.program_name
    assert [m["line"] for m in gcode] == sorted(m["line"] for m in gcode)


@settings(max_examples=15, deadline=None)
@given(cuts=st.lists(st.integers(1, 299), max_size=5))
def test_blocking_does_not_change_the_view(tmp_path_factory, cuts):
    """Feeding the samples in blocks of any size gives the same messages as one call."""
    n = 300
    t = np.arange(n) / 1000.0
    q = np.column_stack([np.sin(t), np.cos(t)]) * 100
    edges = [0, *sorted(set(cuts)), n]

    def run(blocks):
        path = tmp_path_factory.mktemp("blk") / "v.mcap"
        with open(path, "wb") as f:
            w = Writer(f)
            w.start()
            view = ViewingChannels(w, ("q1", "q2"), 1000.0, axes=("X", "Y"))
            for a, b in blocks:
                view.write(t[a:b], q[a:b], q[a:b], q[a:b], poses=q[a:b])
                view.gcode_lines(t[a:b], np.arange(a, b) // 50)
            w.finish()
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(open(path, "rb")).iter_messages()]

    assert run(zip(edges[:-1], edges[1:], strict=True)) == run([(0, n)])


def test_write_viewing_on_a_raw_writer(tmp_path):
    rec = load(posted())
    out = tmp_path / "raw.mcap"
    with open(out, "wb") as f:
        w = Writer(f)
        w.start()
        write_viewing(w, rec.machine, rec.t, rec.q, rec.qd, rec.qdd, program=rec.program_name,
                      servo_rate=rec.servo_rate, rate=100.0)
        w.finish()
    msgs = _messages(out)
    assert set(msgs) == set(TOPICS)
    assert len(msgs["/joint_states"]) == -(-rec.t.size // 10)


def test_cli_view(tmp_path, capsys):
    out = tmp_path / "v.mcap"
    assert main(["view", str(posted()), "-o", str(out), "--rate", "25"]) == 0
    assert len(_messages(out)["/joint_states"]) == -(-load(posted()).t.size // 40)
    assert main(["view", str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "x.mcap")]) == 2
    assert not (tmp_path / "x.mcap").exists()


class _Reference:
    """The messages of the viewing channels as the documented dicts through ``json.dumps`` one by one,
    measured numbers in 9 digits (:mod:`jsonref`; the straightforward implementation that
    ViewingChannels' formatted text must equal byte for byte):
    (topic, log time, sequence, data) in writing order."""

    def __init__(self, joint_names, servo_rate, axes, machine=None, program="", source_lines=()):
        self.names, self.axes, self.machine = list(joint_names), tuple(axes), machine
        self.step, self.program, self.source = max(1, round(servo_rate / 50.0)), program, list(source_lines)
        self.rate, self.samples, self.last_line, self.out = servo_rate, 0, -1, []

    def add(self, topic, ns, msg, tick):
        """A message whose sequence is ``tick``, the servo tick of its log time."""
        self.out.append((topic, ns, tick, dumps(msg).encode()))

    def tick(self, t):
        """The first servo tick at or after ``t`` (a sample time is its own tick), never before 0."""
        return max(0, math.ceil(float(t) * self.rate - 1e-6))

    @staticmethod
    def stamp(t):
        ns = max(0, round(float(t) * 1e9))
        return ns, {"sec": ns // 10**9, "nsec": ns % 10**9}

    def write(self, t, q, qd, qdd, poses=None):
        first = self.samples  # the servo tick of t[0]
        keep = [i for i in range(len(t)) if (first + i) % self.step == 0]
        self.samples += len(t)
        for i in keep:
            ns, stamp = self.stamp(t[i])
            self.add("/joint_states", ns, {"timestamp": stamp, "joints": [
                {"name": n, "position": Measured(float(q[i, j]) * 1e-3),
                 "velocity": Measured(float(qd[i, j]) * 1e-3),
                 "acceleration": Measured(float(qdd[i, j]) * 1e-3)} for j, n in enumerate(self.names)]},
                     first + i)
        if poses is None and self.machine is not None and keep:
            poses = np.full((len(t), len(self.axes)), np.nan)
            poses[keep] = self.machine.forward(q[keep], check=False)
        for i in keep if poses is not None else ():
            ns, stamp = self.stamp(t[i])
            pose = dict(zip(self.axes, poses[i].tolist(), strict=True))
            xyz = {c: Measured(pose.get(c.upper(), 0.0) * 1e-3) for c in "xyz"}
            rot = dict(zip("xyzw", map(Measured, tool_quaternions(poses[i : i + 1], self.axes)[0].tolist()),
                           strict=True))
            self.add("/tool_pose", ns, {"timestamp": stamp, "frame_id": "machine",
                                        "pose": {"position": xyz, "orientation": rot}}, first + i)
            self.add("/tf", ns, {"timestamp": stamp, "parent_frame_id": "machine", "child_frame_id": "tool",
                                 "translation": xyz, "rotation": rot}, first + i)

    def gcode_lines(self, t, lines):
        for ti, line in zip(t, lines, strict=True):
            if line != self.last_line:
                text = self.source[line - 1].strip() if 0 < line <= len(self.source) else ""
                self.log(ti, text or f"line {line}", name="gcode", line=int(line))
            self.last_line = line

    def log(self, t, message, name="job", line=0):
        ns, stamp = self.stamp(t)
        self.add("/log", ns, {"timestamp": stamp, "level": 2, "message": message, "name": name,
                              "file": self.program, "line": line}, self.tick(t))

    def path(self, poses):
        points = [{c: Measured(dict(zip(self.axes, p, strict=True)).get(c.upper(), 0.0) * 1e-3)
                   for c in "xyz"} for p in poses.tolist()]
        identity = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
        line = {"type": 0, "pose": identity, "thickness": 2.0, "scale_invariant": True, "points": points,
                "color": {"r": 0.1, "g": 0.6, "b": 1.0, "a": 1.0}, "colors": [], "indices": []}
        entity = {"timestamp": {"sec": 0, "nsec": 0}, "frame_id": "machine", "id": "tool_path",
                  "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": True,
                  "metadata": [{"key": "program", "value": self.program}], "arrows": [], "cubes": [],
                  "spheres": [], "cylinders": [], "lines": [line], "triangles": [], "texts": [], "models": []}
        self.add("/tool_path", 0, {"deletions": [], "entities": [entity]}, 0)


def _written(path: Path) -> list[tuple]:
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in
                make_reader(f).iter_messages(log_time_order=False)]


def _feed(view, t, q, lines, blocks, poses=None):
    """Both implementations get the same calls: a job start, the samples in ``blocks``, the end."""
    view.log(0.0, "job start")
    for a, b in blocks:
        view.write(t[a:b], q[a:b], 2 * q[a:b], -q[a:b], poses=None if poses is None else poses[a:b])
        view.gcode_lines(t[a:b], lines[a:b])


@settings(max_examples=25, deadline=None)
@given(n=st.integers(0, 400), cuts=st.lists(st.integers(1, 399), max_size=4),
       rate=st.sampled_from([1e3, 250.0]), scale=st.sampled_from([1.0, 1e-7, 3e5]),
       axes=st.sampled_from(["XY", "XYZAB", "YZA"]),
       program=st.sampled_from(["job.ngc", 'we "%s" ird\n\u00e9.nc']))
def test_messages_equal_the_straightforward_json_byte_for_byte(tmp_path_factory, n, cuts, rate, scale, axes,
                                                              program):
    rng = np.random.default_rng(n)
    t = np.cumsum(rng.uniform(0.0, 2.0 / rate, n)) - 1e-4  # also a negative time: logged at 0
    q = rng.normal(0.0, scale, (n, 3)) * rng.choice([1.0, -1.0, 0.0, -0.0], (n, 3))
    poses = rng.normal(0.0, 30.0, (n, len(axes)))
    lines = np.cumsum(rng.random(n) < 0.2)
    source = ["G1 X1 %d", "  (comment \"quoted\") ", "", "M2"]
    blocks = [(a, b) for a, b in itertools.pairwise([0, *sorted({c for c in cuts if c < n}), n])]
    path = tmp_path_factory.mktemp("ref") / "v.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        view = ViewingChannels(w, ("q1", "j%2", 'q"3'), rate, axes=axes, program=program, source_lines=source)
        _feed(view, t, q, lines, blocks, poses)
        view.path(poses)
        view.log(float(t[-1]) if n else 0.0, "job end")
        w.finish()
    ref = _Reference(("q1", "j%2", 'q"3'), rate, axes, program=program, source_lines=source)
    _feed(ref, t, q, lines, blocks, poses)
    ref.path(poses)
    ref.log(float(t[-1]) if n else 0.0, "job end")
    assert _written(path) == ref.out


def test_post_like_view_equals_the_straightforward_json(tmp_path):
    """On a real job, poses by forward kinematics of the kept samples as post writes them."""
    rec = load(posted())
    source = rec.program.splitlines()
    lines = np.minimum(np.arange(rec.t.size) // 97, len(source) + 1)
    blocks = [(a, min(a + 777, rec.t.size)) for a in range(0, rec.t.size, 777)]
    out = tmp_path / "v.mcap"
    with open(out, "wb") as f:
        w = Writer(f)
        w.start()
        view = ViewingChannels(w, rec.machine.joint_names, rec.servo_rate, machine=rec.machine,
                               program=rec.program_name, source_lines=source)
        _feed(view, rec.t, rec.q, lines, blocks)
        w.finish()
    ref = _Reference(rec.machine.joint_names, rec.servo_rate, rec.machine.axes, machine=rec.machine,
                     program=rec.program_name, source_lines=source)
    _feed(ref, rec.t, rec.q, lines, blocks)
    assert len(ref.out) > 100 and _written(out) == ref.out
