"""McapWriter writes the bytes mcap's Writer writes for the same operations (its bulk messages as one
``Writer.add_message`` each), and the files read back with mcap's seeking and non-seeking readers."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.writer import Writer

from modpkm_cnc.output.mcap_file import McapWriter, add_messages
from modpkm_cnc.output.viewing import ViewingChannels

CHUNK_SIZES = (1, 64, 300, 4096, 1024 * 1024)
U64 = st.integers(0, 2**64 - 1)
TIMES = st.one_of(st.integers(0, 10**6), U64)  # close together (shuffled) or anywhere
TEXTS = st.text(max_size=8)
DATA = st.one_of(st.binary(max_size=40), st.binary(max_size=400), st.just(b""))


def _ops(draw, chunk_size: int) -> list[tuple]:
    """A random sequence of writer operations as (method, args) over registered schemas and channels;
    ``bulk`` is add_messages, ``data`` sizes reach beyond ``chunk_size``."""
    schemas, channels = 0, 0
    ops: list[tuple] = []
    data = st.one_of(DATA, st.binary(min_size=chunk_size + 1, max_size=chunk_size + 50)) \
        if chunk_size < 10_000 else DATA
    for _ in range(draw(st.integers(0, 25))):
        kind = draw(st.sampled_from(["schema", "channel", "message", "bulk", "bulk", "bulk", "attachment",
                                     "metadata"]))
        if kind == "schema":
            schemas += 1
            ops.append(("register_schema", (draw(TEXTS), draw(TEXTS), draw(st.binary(max_size=50)))))
        elif kind == "channel":
            channels += 1
            meta = draw(st.dictionaries(TEXTS, TEXTS, max_size=3))
            ops.append(("register_channel", (draw(TEXTS), draw(TEXTS), draw(st.integers(0, schemas)), meta)))
        elif kind == "message" and channels:
            ops.append(("add_message", (draw(st.integers(1, channels)), draw(TIMES), draw(data), draw(TIMES),
                                        draw(st.integers(0, 2**32 - 1)))))
        elif kind == "bulk" and channels:
            n = draw(st.integers(0, 30))
            ids = draw(st.one_of(st.integers(1, channels), st.lists(st.integers(1, channels), min_size=n,
                                                                     max_size=n)))
            publish = draw(st.one_of(st.none(), st.lists(TIMES, min_size=n, max_size=n)))
            ops.append(("bulk", (ids, draw(st.lists(TIMES, min_size=n, max_size=n)),
                                 draw(st.lists(data, min_size=n, max_size=n)),
                                 draw(st.lists(st.integers(0, 2**32 - 1), min_size=n, max_size=n)), publish)))
        elif kind == "attachment":
            ops.append(("add_attachment", (draw(U64), draw(U64), draw(TEXTS), draw(TEXTS), draw(data))))
        elif kind == "metadata":
            ops.append(("add_metadata", (draw(TEXTS), draw(st.dictionaries(TEXTS, TEXTS, max_size=3)))))
    return ops


def _expand(ops: list[tuple]) -> list[tuple]:
    """The operations with each bulk add as one add_message per message."""
    out = []
    for name, args in ops:
        if name != "bulk":
            out.append((name, args))
            continue
        ids, times, datas, seqs, publish = args
        ids = [ids] * len(datas) if isinstance(ids, int) else ids
        publish = times if publish is None else publish
        out += [("add_message", m) for m in zip(ids, times, datas, publish, seqs, strict=True)]
    return out


def _write(writer, ops: list[tuple], out: io.BytesIO) -> bytes:
    writer.start(profile="prof", library="lib")
    for name, args in ops:
        if name == "bulk":
            writer.add_messages(*args)
        else:
            getattr(writer, name)(*args)
    writer.finish()
    return out.getvalue()


class _Unseekable(io.BytesIO):
    def seekable(self) -> bool:
        return False


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_bytes_are_those_of_mcaps_writer_and_read_back(data):
    chunk_size = data.draw(st.sampled_from(CHUNK_SIZES))
    ops = _ops(data.draw, chunk_size)
    ours, theirs = io.BytesIO(), io.BytesIO()
    got = _write(McapWriter(ours, chunk_size=chunk_size), ops, ours)
    want = _write(Writer(theirs, chunk_size=chunk_size), _expand(ops), theirs)
    assert got == want
    expected = [args for name, args in _expand(ops) if name == "add_message"]  # in file order
    for reader in (SeekingReader(io.BytesIO(got), validate_crcs=True),
                   NonSeekingReader(_Unseekable(got), validate_crcs=True)):
        read = [(c.id, m.log_time, m.data, m.publish_time, m.sequence)
                for _, c, m in reader.iter_messages(log_time_order=False)]
        assert read == expected
    stats = SeekingReader(io.BytesIO(got)).get_summary().statistics
    assert stats.message_count == len(expected)


def test_every_chunk_size_across_the_records():
    """Chunk sizes from below the first record to beyond the whole file: every place a chunk can fill
    up exactly or by one byte, after a message or a schema or channel registration."""
    ops = [("register_schema", ("s", "jsonschema", b"{}")),
           ("register_channel", ("/a", "json", 1, {"k": "v"})),
           ("bulk", (1, [5, 3, 4], [b"ab", b"", b"c" * 40], [0, 1, 2], None)),
           ("register_channel", ("/b", "json", 0, {})), ("register_schema", ("t", "", b"")),
           ("add_metadata", ("m", {"a": "b"})),
           ("bulk", ([2, 1, 2], [7, 1, 9], [b"d" * 17, b"e", b"f" * 90], [0, 3, 1], [1, 2, 3])),
           ("add_message", (2, 2, b"g" * 5, 2, 2)), ("register_channel", ("/c", "x", 2, {}))]
    for chunk_size in range(1, 700):
        ours, theirs = io.BytesIO(), io.BytesIO()
        assert _write(McapWriter(ours, chunk_size=chunk_size), ops, ours) == \
            _write(Writer(theirs, chunk_size=chunk_size), _expand(ops), theirs), chunk_size


def test_chunks_close_after_the_message_that_fills_them():
    """Messages of 31 + 69 bytes in chunks of 250: mcap closes a chunk after the third (300 > 250);
    a message larger than a chunk gets one of its own. Read with mcap's reader, not compared bytes."""
    out = io.BytesIO()
    w = McapWriter(out, chunk_size=250)
    w.start()
    ch = w.register_channel("/a", "json", 0)
    w.add_messages(ch, list(range(7)), [b"x" * 69] * 7, list(range(7)))
    w.add_messages(ch, [100, 50], [b"y" * 400, b"z"], [7, 8])  # out of order, a huge one
    w.finish()
    summary = SeekingReader(io.BytesIO(out.getvalue())).get_summary()
    spans = [(c.message_start_time, c.message_end_time) for c in summary.chunk_indexes]
    assert spans == [(0, 2), (3, 5), (6, 100), (50, 50)]
    assert summary.statistics.message_start_time == 0 and summary.statistics.message_end_time == 100


def test_another_zstd_level_changes_only_the_compressed_chunks():
    """Level 1 (what post uses): the same messages and summary read back, other chunk bytes."""
    rng = np.random.default_rng(1)
    datas = [rng.integers(0, 8, rng.integers(1, 3000)).astype(np.uint8).tobytes() for _ in range(3000)]
    files = {}
    for level in (3, 1):
        out = io.BytesIO()
        w = McapWriter(out, chunk_size=100_000, level=level)
        w.start()
        ch = w.register_channel("/a", "raw", 0)
        w.add_messages(ch, list(range(len(datas))), datas, list(range(len(datas))))
        w.finish()
        files[level] = out.getvalue()
    reads = {level: [(m.log_time, m.data) for _, _, m in SeekingReader(io.BytesIO(f), validate_crcs=True)
                     .iter_messages(log_time_order=False)] for level, f in files.items()}
    assert reads[1] == reads[3] == [(i, d) for i, d in enumerate(datas)]
    sizes = {level: [c.compressed_size for c in SeekingReader(io.BytesIO(f)).get_summary().chunk_indexes]
             for level, f in files.items()}
    assert len(sizes[1]) == len(sizes[3]) > 10 and sizes[1] != sizes[3]


def test_bad_values_raise_before_anything_is_written():
    out = io.BytesIO()
    w = McapWriter(out)
    w.start()
    ch = w.register_channel("/a", "json", 0)
    with pytest.raises(struct.error):
        w.add_messages(ch, [1, -1], [b"a", b"b"], [0, 1])
    with pytest.raises(ValueError, match="differ in length"):
        w.add_messages([ch], [1, 2], [b"a", b"b"], [0, 1])
    w.add_message(ch, 5, b"c", 5, 2)
    w.finish()
    reader = SeekingReader(io.BytesIO(out.getvalue()))
    assert [m.data for _, _, m in reader.iter_messages()] == [b"c"]
    assert reader.get_summary().statistics.message_start_time == 5


@pytest.mark.parametrize("cls", [McapWriter, Writer])
def test_add_messages_on_either_writer(cls):
    """The module function takes mcap's Writer too (one add_message each): the same bytes."""
    files = []
    for writer_cls in (McapWriter, cls):
        out = io.BytesIO()
        w = writer_cls(out)
        w.start()
        a, b = w.register_channel("/a", "json", 0), w.register_channel("/b", "json", 0)
        add_messages(w, [a, b, a], [3, 1, 2], [b"1", b"", b"3"], [0, 0, 1])
        add_messages(w, b, [9], [b"4"], [1], publish_times=[11])
        w.finish()
        files.append(out.getvalue())
    assert files[0] == files[1]


def test_viewing_channels_write_what_they_write_on_mcaps_writer():
    """Blocks of interleaved /tool_pose and /tf messages, joint states and logs through the bulk
    path: the same file as one Writer.add_message per message."""
    rng = np.random.default_rng(3)
    n = 3000
    t = np.arange(n) / 1000.0
    q = rng.normal(size=(n, 2)) * 100
    poses = np.column_stack([q, rng.normal(size=(n, 3))])
    files = []
    for cls in (McapWriter, Writer):
        out = io.BytesIO()
        w = cls(out, chunk_size=20_000)
        w.start()
        view = ViewingChannels(w, ("q1", "q2"), 1000.0, axes=("X", "Y", "Z", "A", "B"), rate=200.0,
                               program="p.ngc", source_lines=["G0 X1"] * 40)
        for a, b in ((0, 1), (1, 700), (700, 3000)):
            view.write(t[a:b], q[a:b], q[a:b], q[a:b], poses=poses[a:b])
            view.gcode_lines(t[a:b], np.arange(a, b) // 97)
        view.add_path(poses[::50])
        view.finish(t[-1])
        w.finish()
        files.append(out.getvalue())
    assert files[0] == files[1]
    assert len(files[0]) > 100_000  # several chunks
