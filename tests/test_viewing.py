"""Foxglove viewing channels: official schemas, messages valid against them, contents checked against
the joint stream and independent rotation matrices, read back with the plain mcap reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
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
    np.testing.assert_allclose(pos, rec.q[k] / 1000.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(vel, rec.qd[k] / 1000.0, rtol=0, atol=1e-15)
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
    np.testing.assert_allclose(tip * 1000.0, poses[:, :3], atol=1e-9)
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
