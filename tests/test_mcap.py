"""The MCAP joint stream: round trip, plain-reader compatibility, schema, atomic writing.

The protobuf messages and their schema are checked against Google's protobuf package and mcap's own
protobuf decoder (``mcap-protobuf-support``), what a user reading the files elsewhere would use."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcapcontent import batch_class

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.output import (
    JointStreamWriter,
    iter_joint_batches,
    read_attachments,
    read_joint_stream,
    read_metadata,
)
from modpkm_cnc.output.mcap_writer import (
    JOINT_BATCH_PROTO,
    JOINT_SCHEMA_NAME,
    JOINT_TOPIC,
    joint_batch_descriptor,
    joint_batches,
)

NAMES = ("q1", "q2", "q3")


def _signals(n: int, nj: int = 3, rate: float = 1000.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    q, qd, qdd = (rng.normal(size=(n, nj)) * s for s in (100.0, 10.0, 1000.0))
    return t, q, qd, qdd


def _write(path, blocks, names=NAMES, **kw):
    with JointStreamWriter(path, names, 1000.0, job={"program": "p.ngc", "options": {"a": 1}}, **kw) as w:
        for block in blocks:
            w.write(*block[-3:])  # (t,) q, qd, qdd: the writer keeps the clock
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


def test_schema_is_the_documented_proto():
    descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")
    (file,) = descriptor_pb2.FileDescriptorSet.FromString(joint_batch_descriptor()).file
    assert (file.package, file.syntax) == ("modpkm", "proto3")
    assert batch_class().DESCRIPTOR.full_name == "modpkm.JointStreamBatch"
    (message,) = file.message_type
    F = descriptor_pb2.FieldDescriptorProto
    fields = [(f.name, f.number, f.type, f.label) for f in message.field]
    assert fields == [("first_index", 1, F.TYPE_UINT64, F.LABEL_OPTIONAL),
                      ("count", 2, F.TYPE_UINT32, F.LABEL_OPTIONAL),
                      ("q", 3, F.TYPE_DOUBLE, F.LABEL_REPEATED), ("qd", 4, F.TYPE_DOUBLE, F.LABEL_REPEATED),
                      ("qdd", 5, F.TYPE_DOUBLE, F.LABEL_REPEATED)]
    for name, number, _label, _kind in fields:  # the documented proto says the same
        assert re.search(rf"\b{name} = {number};", JOINT_BATCH_PROTO)


@settings(max_examples=50, deadline=None)
@given(first=st.sampled_from([0, 1, 127, 128, 2**32 + 5, 2**63]), n=st.integers(1, 300),
       nj=st.integers(1, 6), batch=st.integers(1, 200))
def test_messages_are_what_protobuf_serialises(first, n, nj, batch):
    cls = batch_class()
    _, q, qd, qdd = _signals(n, nj)
    stamps, datas, seqs = joint_batches(first, q, qd, qdd, 250.0, batch)
    for i, (stamp, data, seq) in enumerate(zip(stamps, datas, seqs, strict=True)):
        rows = slice(i * batch, (i + 1) * batch)
        want = cls(first_index=first + i * batch, count=len(q[rows]), q=q[rows].ravel(),
                   qd=qd[rows].ravel(), qdd=qdd[rows].ravel())
        assert data == want.SerializeToString()
        assert stamp == round((first + i * batch) / 250.0 * 1e9) and seq == (first + i * batch) % 2**32
    assert len(datas) == -(-n // batch)


def test_plain_mcap_reader_sees_schema_messages_metadata_and_attachments(tmp_path):
    decoder = pytest.importorskip("mcap_protobuf.decoder")
    path = tmp_path / "out.mcap"
    t, q, qd, qdd = _signals(2345)
    _write(path, [(q, qd, qdd)])
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[decoder.DecoderFactory()])
        messages = list(reader.iter_decoded_messages())
        assert reader.get_header().profile == "modpkm-cnc"
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a for a in reader.iter_attachments()}
    assert len(messages) == 3  # 1000 + 1000 + 345
    schema, channel, message, body = messages[-1]
    assert channel.topic == JOINT_TOPIC and channel.message_encoding == "protobuf"
    assert schema.name == JOINT_SCHEMA_NAME and schema.encoding == "protobuf"
    assert json.loads(channel.metadata["joint_names"]) == list(NAMES)
    assert float(channel.metadata["servo_rate_hz"]) == 1000.0
    assert (body.first_index, body.count) == (2000, 345)
    np.testing.assert_array_equal(np.reshape(body.q, (345, 3)), q[2000:])
    np.testing.assert_array_equal(np.reshape(body.qdd, (345, 3)), qdd[2000:])
    assert message.log_time == round(t[2000] * 1e9)
    assert set(metadata) == {"modpkm.job", "modpkm.summary"}
    assert json.loads(metadata["modpkm.summary"]["cycle_time_s"]) == 1.5
    assert attachments["p.ngc"].data == b"G0 X1\n"
    assert attachments["machine.toml"].media_type == "application/toml"


def _b64(a) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f8").tobytes()).decode()


def _write_json_era(path, t, q, qd, qdd, batch=1000):
    """A file in the JSON encoding ``post`` wrote before protobuf (base64 arrays, ``t`` included)."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start("modpkm-cnc", "test")
        schema = w.register_schema(JOINT_SCHEMA_NAME, "jsonschema", b"{}")
        channel = w.register_channel(JOINT_TOPIC, "json", schema, metadata={
            "joint_names": json.dumps(list(NAMES)), "servo_rate_hz": "1000.0"})
        for i in range(0, len(t), batch):
            rows = slice(i, i + batch)
            ns = round(t[i] * 1e9)
            msg = {"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9}, "first_index": i,
                   "count": len(t[rows]), "joint_names": list(NAMES), "t": _b64(t[rows]), "q": _b64(q[rows]),
                   "qd": _b64(qd[rows]), "qdd": _b64(qdd[rows])}
            w.add_message(channel, ns, json.dumps(msg).encode(), ns, i)
        w.finish()


def test_files_of_the_json_era_still_read(tmp_path):
    t, q, qd, qdd = _signals(2500)
    _write_json_era(tmp_path / "old.mcap", t, q, qd, qdd)
    _write(tmp_path / "new.mcap", [(q, qd, qdd)])
    old, new = read_joint_stream(tmp_path / "old.mcap"), read_joint_stream(tmp_path / "new.mcap")
    for key in ("t", "q", "qd", "qdd"):
        np.testing.assert_array_equal(getattr(old, key), getattr(new, key))
        np.testing.assert_array_equal(getattr(new, key), {"t": t, "q": q, "qd": qd, "qdd": qdd}[key])


def _rewrite_messages(src, dst, change) -> None:
    """``src`` with every /joint_stream message's data replaced by ``change(data)``."""
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as out:
        w = Writer(out)
        w.start("modpkm-cnc", "test")
        ids: dict[int, int] = {}
        for schema, channel, m in make_reader(f).iter_messages():
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid,
                                                     dict(channel.metadata))
            w.add_message(ids[channel.id], m.log_time, change(m.data), m.publish_time, m.sequence)
        w.finish()


def test_protobuf_variants_are_read_and_damage_is_a_clear_error(tmp_path):
    _, q, qd, qdd = _signals(7)
    _write(tmp_path / "a.mcap", [(q, qd, qdd)])

    def unpacked(data: bytes) -> bytes:  # what a writer without packing sends, plus an unknown field
        out = b"\x10\x07" + b"".join(b"\x19" + v.tobytes() for v in q.ravel())
        for tag, a in ((b"\x22", qd), (b"\x2a", qdd)):
            out += tag + bytes([8 * a.size & 0x7F | 0x80, 8 * a.size >> 7]) + a.tobytes()  # 128..16383
        return out + b"\x30\x05"

    _rewrite_messages(tmp_path / "a.mcap", tmp_path / "b.mcap", unpacked)
    np.testing.assert_array_equal(read_joint_stream(tmp_path / "b.mcap").q, q)
    for name, change in (("cut", lambda d: d[:-5]), ("count", lambda d: d.replace(b"\x10\x07", b"\x10\x08")),
                         ("wire", lambda d: d + b"\x0b")):
        _rewrite_messages(tmp_path / "a.mcap", tmp_path / f"{name}.mcap", change)
        with pytest.raises(ModpkmError, match=f"{name}.mcap: not a readable modpkm-cnc joint stream"):
            read_joint_stream(tmp_path / f"{name}.mcap")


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
    _write(path, [(q, qd, qdd)], batch_size=100)
    batches = list(iter_joint_batches(path, start=2.0, end=3.0))
    got = np.concatenate([b.t for b in batches])
    assert got[0] == pytest.approx(2.0) and got[-1] < 3.0
    assert len(got) == 1000


@pytest.mark.parametrize("batch", [700, 1000])
def test_time_window_holds_every_sample_in_it(tmp_path, batch):
    """Batches begun before the window's start are found too (a bug hunt's case: [2.5, 3.0) s of a
    stream cut at 2.172 and 3.172 s gave nothing)."""
    path = tmp_path / "out.mcap"
    t, q, qd, qdd = _signals(10_000)
    _write(path, [(q[:172], qd[:172], qdd[:172]), (q[172:], qd[172:], qdd[172:])], batch_size=batch)
    for start, end in ((2.5, 3.0), (0.0, 0.001), (9.9985, 20.0), (2.172, 2.173)):
        got = np.concatenate([b.t for b in iter_joint_batches(path, start=start, end=end)])
        inside = t[(t >= start) & (t < end)]
        assert set(inside) <= set(got) and inside.size > 0
        assert got.min() > start - batch / 1000.0 and got.max() < end + batch / 1000.0


def test_failure_inside_the_block_leaves_nothing_and_keeps_an_old_file(tmp_path):
    path = tmp_path / "out.mcap"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError), JointStreamWriter(path, NAMES, 1000.0) as w:
        w.write(*_signals(5000)[1:])
        raise RuntimeError("boom")
    assert path.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [path]


def test_leaving_without_finish_discards(tmp_path):
    path = tmp_path / "out.mcap"
    with JointStreamWriter(path, NAMES, 1000.0) as w:
        w.write(*_signals(10)[1:])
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
            w.write(q, qd[:, :2], qdd)
    with pytest.raises(ModpkmError, match="cannot write here"):
        JointStreamWriter(tmp_path / "missing" / "x.mcap", NAMES, 1000.0)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(ModpkmError, match="junk.mcap"):
        read_joint_stream(tmp_path / "junk.mcap")


def test_a_flipped_bit_is_a_corrupt_file_not_other_numbers(tmp_path):
    """The chunk CRC (of the uncompressed records) and the attachment CRC are checked on every read."""
    _, q, qd, qdd = _signals(3000)
    _write(tmp_path / "a.mcap", [(q, qd, qdd)])
    data = bytearray((tmp_path / "a.mcap").read_bytes())
    with open(tmp_path / "a.mcap", "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    crc_at = chunk.chunk_start_offset + 9 + 24  # opcode, length, start and end times, uncompressed size
    bad = bytearray(data)
    bad[crc_at] ^= 0x01
    (tmp_path / "chunk.mcap").write_bytes(bad)
    with pytest.raises(ModpkmError, match="chunk.mcap: corrupt file"):
        read_joint_stream(tmp_path / "chunk.mcap")
    bad = bytearray(data)
    bad[bytes(data).index(b"G0 X1\n") + 3] ^= 0x01  # "G0 X0": the attached program
    (tmp_path / "att.mcap").write_bytes(bad)
    with pytest.raises(ModpkmError, match="att.mcap: corrupt file: attachment 'p.ngc'"):
        read_attachments(tmp_path / "att.mcap")
    np.testing.assert_array_equal(read_joint_stream(tmp_path / "att.mcap").q, q)  # the stream is intact
