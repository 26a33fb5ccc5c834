"""The MCAP joint stream: round trip, plain-reader compatibility, schema, atomic writing."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.output import (
    JointStreamWriter,
    iter_joint_batches,
    read_attachments,
    read_joint_stream,
    read_metadata,
)
from modpkm_cnc.output.mcap_writer import JOINT_BATCH_SCHEMA, JOINT_SCHEMA_NAME, JOINT_TOPIC

NAMES = ("q1", "q2", "q3")


def _signals(n: int, nj: int = 3, rate: float = 1000.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    q, qd, qdd = (rng.normal(size=(n, nj)) * s for s in (100.0, 10.0, 1000.0))
    return t, q, qd, qdd


def _write(path, blocks, names=NAMES, **kw):
    with JointStreamWriter(path, names, 1000.0, job={"program": "p.ngc", "options": {"a": 1}}, **kw) as w:
        for block in blocks:
            w.write(*block)
        w.attach("machine.toml", "name = 'x'\n", "application/toml")
        w.attach("p.ngc", b"G0 X1\n", "text/x-gcode")
        w.finish({"cycle_time_s": 1.5, "samples": 3})


@settings(max_examples=20, deadline=None)
@given(sizes=st.lists(st.integers(1, 2500), min_size=1, max_size=4), batch=st.integers(1, 1200))
def test_round_trip_is_exact_whatever_the_blocking(tmp_path_factory, sizes, batch):
    path = tmp_path_factory.mktemp("rt") / "out.mcap"
    t, q, qd, qdd = _signals(sum(sizes))
    edges = np.cumsum([0, *sizes])
    _write(path, [(t[a:b], q[a:b], qd[a:b], qdd[a:b]) for a, b in zip(edges[:-1], edges[1:], strict=True)],
           batch_size=batch)
    s = read_joint_stream(path)
    assert s.joint_names == NAMES and s.servo_rate == 1000.0
    for got, want in ((s.t, t), (s.q, q), (s.qd, qd), (s.qdd, qdd)):
        np.testing.assert_array_equal(got, want)
    batches = list(iter_joint_batches(path))
    assert max(len(b.t) for b in batches) <= batch
    assert [b.first_index for b in batches] == list(np.cumsum([0] + [len(b.t) for b in batches[:-1]]))


def test_plain_mcap_reader_sees_schema_messages_metadata_and_attachments(tmp_path):
    import jsonschema

    path = tmp_path / "out.mcap"
    t, q, qd, qdd = _signals(2345)
    _write(path, [(t, q, qd, qdd)])
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages = list(reader.iter_messages())
        assert reader.get_header().profile == "modpkm-cnc"
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a for a in reader.iter_attachments()}
    assert len(messages) == 3  # 1000 + 1000 + 345
    schema, channel, message = messages[-1]
    assert channel.topic == JOINT_TOPIC and channel.message_encoding == "json"
    assert schema.name == JOINT_SCHEMA_NAME and schema.encoding == "jsonschema"
    assert json.loads(schema.data) == JOINT_BATCH_SCHEMA
    body = json.loads(message.data)
    jsonschema.validate(body, JOINT_BATCH_SCHEMA)
    # Decode by hand from the documented layout, not through our reader.
    q_last = np.frombuffer(base64.b64decode(body["q"]), dtype="<f8").reshape(body["count"], 3)
    np.testing.assert_array_equal(q_last, q[2000:])
    assert message.log_time == round(t[2000] * 1e9)
    assert set(metadata) == {"modpkm.job", "modpkm.summary"}
    assert json.loads(metadata["modpkm.summary"]["cycle_time_s"]) == 1.5
    assert attachments["p.ngc"].data == b"G0 X1\n"
    assert attachments["machine.toml"].media_type == "application/toml"


def test_metadata_and_attachments_round_trip(tmp_path):
    path = tmp_path / "out.mcap"
    _write(path, [_signals(10)])
    meta = read_metadata(path)
    assert meta["modpkm.job"] == {"program": "p.ngc", "options": {"a": 1}}
    assert meta["modpkm.summary"] == {"cycle_time_s": 1.5, "samples": 3}
    assert read_attachments(path)["p.ngc"] == ("text/x-gcode", b"G0 X1\n")


def test_time_window_read_uses_log_times(tmp_path):
    path = tmp_path / "out.mcap"
    t, q, qd, qdd = _signals(10_000)
    _write(path, [(t, q, qd, qdd)], batch_size=100)
    batches = list(iter_joint_batches(path, start=2.0, end=3.0))
    got = np.concatenate([b.t for b in batches])
    assert got[0] == pytest.approx(2.0) and got[-1] < 3.0
    assert len(got) == 1000


def test_failure_inside_the_block_leaves_nothing_and_keeps_an_old_file(tmp_path):
    path = tmp_path / "out.mcap"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError), JointStreamWriter(path, NAMES, 1000.0) as w:
        w.write(*_signals(5000))
        raise RuntimeError("boom")
    assert path.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [path]


def test_leaving_without_finish_discards(tmp_path):
    path = tmp_path / "out.mcap"
    with JointStreamWriter(path, NAMES, 1000.0) as w:
        w.write(*_signals(10))
    assert list(tmp_path.iterdir()) == []


def test_finish_replaces_an_old_file(tmp_path):
    path = tmp_path / "out.mcap"
    path.write_bytes(b"old")
    _write(path, [_signals(10)])
    assert len(read_joint_stream(path).t) == 10
    assert list(tmp_path.iterdir()) == [path]


def test_bad_shapes_and_bad_places_are_clear(tmp_path):
    with JointStreamWriter(tmp_path / "x.mcap", NAMES, 1000.0) as w:
        t, q, qd, qdd = _signals(4)
        with pytest.raises(ValueError, match="qd has shape"):
            w.write(t, q, qd[:, :2], qdd)
    with pytest.raises(ModpkmError, match="cannot write here"):
        JointStreamWriter(tmp_path / "missing" / "x.mcap", NAMES, 1000.0)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(ModpkmError, match="junk.mcap"):
        read_joint_stream(tmp_path / "junk.mcap")
