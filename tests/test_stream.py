"""The output stream in segments (:mod:`modpkm_cnc.planning.stream`): windows of runs and plans sample as
the whole does, chunks built apart append into a valid file, and neither the segment size nor the
processes that render the segments change a byte of what a post writes."""

from __future__ import annotations

import functools
import io
import json
import os
import struct
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, SeekingReader, breakup_chunk, make_reader
from mcap.records import Channel, Chunk, Message, MessageIndex, Schema
from mcap.stream_reader import StreamReader
from mcapcontent import batch_class, content
from processes import planners_left

from modpkm_cnc.errors import PlanningError
from modpkm_cnc.interpreter import interpret
from modpkm_cnc.kinematics import load_machine
from modpkm_cnc.output import read_joint_stream
from modpkm_cnc.output.mcap_file import ChunkBuilder, McapWriter
from modpkm_cnc.output.mcap_writer import JOINT_TOPIC
from modpkm_cnc.output.viewing import JOINT_STATES_TOPIC, LOG_TOPIC, PATH_TOPIC, TF_TOPIC, TOOL_POSE_TOPIC
from modpkm_cnc.path import PathOptions, Stop, build_path
from modpkm_cnc.planning import PostOptions, post
from modpkm_cnc.planning.checks import fail
from modpkm_cnc.planning.post import default_origin
from modpkm_cnc.planning.sampling import new_report, plan_window, sample_indices, sample_run
from modpkm_cnc.planning.topp import PlanOptions
from modpkm_cnc.planning.window import plan_run

POST = sys.modules["modpkm_cnc.planning.post"]  # the module (the package exports the function as post)
SAMPLING = sys.modules["modpkm_cnc.planning.sampling"]
STREAM = sys.modules["modpkm_cnc.planning.stream"]
SAMPLES = Path(__file__).resolve().parents[1] / "gcode_samples"
VIEW_TOPICS = (JOINT_STATES_TOPIC, TOOL_POSE_TOPIC, TF_TOPIC, PATH_TOPIC, LOG_TOPIC)
PATHS = (("contour3", "biglide3"), ("simultaneous5", "biglide5"), ("pocket3", "biglide3"))


def _pocket_with_dwells() -> str:
    """pocket3 with a dwell before the first motion and one mid-program, neither a whole number of ticks."""
    text = (SAMPLES / "pocket3.ngc").read_text()
    text = text.replace("\nM3 S18000\n", "\nM3 S18000\nG4 P0.0371\n", 1)
    return text.replace("\nF2400\n", "\nG4 P0.2503\nF2400\n", 1)


# (display name, machine, text): real samples, and one with dwells (holds inside and at the start)
PROGRAMS = {
    "contour3": ("contour3.ngc", "biglide3", (SAMPLES / "contour3.ngc").read_text()),
    "simultaneous5": ("simultaneous5.ngc", "biglide5", (SAMPLES / "simultaneous5.ngc").read_text()),
    "pocket3_dwells": ("pocket3_dwells.ngc", "biglide3", _pocket_with_dwells()),
    "tiny_dwells": ("tiny.ngc", "biglide3", "G21 G90 G94 G64\nG4 P0.0507\nG1 X5 Y2 F3000\nG4 P0.1234\n"
                                            "G1 Y6 Z1\nG2 X9 Y6 I2 J0\nM2\n"),
    # tool length changes: synchronised joint moves between the runs
    "tool_moves": ("g43.ngc", "biglide3", "G21 G90 G17 G94\nG0 X0 Y0 Z5\nG1 X20 F3000\nG43.1 Z5\nG1 X40\n"
                                         "G49\nG4 P0.0123\nG1 X0 Y10\nM2\n"),
}


@functools.cache
def _machine(name: str):
    return load_machine(name)


@functools.cache
def _runs(program: str, machine: str) -> tuple:
    mach = _machine(machine)
    options = PathOptions(path_tolerance=mach.path_tolerance,
                          orientation_tolerance=mach.orientation_tolerance, machine=mach.name)
    items = build_path(interpret(program, text=(SAMPLES / f"{program}.ngc").read_text()), axes=mach.axes,
                       options=options, source=program)
    return tuple(item for item in items if not isinstance(item, Stop))


@functools.cache
def _plans(program: str, machine: str) -> tuple:
    mach = _machine(machine)
    return tuple(plan_run(run, mach, default_origin(mach), PlanOptions(), program)
                 for run in _runs(program, machine))


def _post(tmp_path: Path, key: str, name: str, **kwargs):
    display, machine, text = PROGRAMS[key]
    out = tmp_path / name
    summary = post(display, machine, out, text=text, **kwargs)
    return summary, out


def _comparable(summary) -> dict:
    """The summary less what differs between two posts of the same job (wall time, output path)."""
    d = summary.to_dict()
    d.pop("compute_time_s"), d.pop("output")
    return d


# --- 1. Run.window -------------------------------------------------------------------------------------

@settings(max_examples=150, deadline=None)
@given(path=st.sampled_from(PATHS), a=st.floats(0, 1), b=st.floats(0, 1),
       inside=st.lists(st.floats(0, 1), min_size=1, max_size=20), data=st.data())
def test_a_window_of_a_run_is_the_run_bit_for_bit_on_its_range(path, a, b, inside, data):
    runs = _runs(*path)
    run = runs[data.draw(st.integers(0, len(runs) - 1), label="run")]
    s_lo, s_hi = sorted((a * run.length, b * run.length))
    window = run.window(s_lo, s_hi)
    # the boundaries in the range are where a piece look-up goes wrong first
    breaks = run.breaks[(run.breaks >= s_lo) & (run.breaks <= s_hi)]
    s = np.concatenate([[s_lo, s_hi], s_lo + np.array(inside) * (s_hi - s_lo), breaks])
    s = np.clip(s, s_lo, s_hi)
    for got, want in zip(window.evaluate_jet(s), run.evaluate_jet(s), strict=True):
        assert np.array_equal(got, want)
    assert np.array_equal(window.line_at(s), run.line_at(s))
    assert np.array_equal(window.speed_limit(s), run.speed_limit(s))
    tangent = run.evaluate_jet(s)[1]
    assert np.array_equal(window.speed_limit(s, tangent), run.speed_limit(s, tangent))
    # only the pieces needed: it covers the range, its first piece ends after s_lo (or is its only one)
    # and its last piece starts at or before s_hi
    assert window.breaks[0] <= s_lo and s_hi <= window.length
    assert window.breaks[1] > s_lo or window.n_pieces == 1
    assert window.breaks[-2] <= s_hi
    assert window.n_pieces <= run.n_pieces


@pytest.mark.parametrize(("program", "machine"), [("simultaneous5", "biglide5"), ("pocket3", "biglide3")])
def test_a_short_window_of_a_long_run_holds_a_few_pieces(program, machine):
    run = max(_runs(program, machine), key=lambda r: r.n_pieces)
    assert run.n_pieces > 90
    mid = run.length / 2
    window = run.window(mid, mid + 0.5)
    assert window.n_pieces <= 3
    assert window.circlin.P0.shape[0] + window.blend_coef.shape[0] == window.n_pieces
    s = np.linspace(mid, mid + 0.5, 101)
    for got, want in zip(window.evaluate_jet(s), run.evaluate_jet(s), strict=True):
        assert np.array_equal(got, want)


# --- 2. plan_window + sample_run(ticks=...) ------------------------------------------------------------

T0S = (0.0, 0.0004, 1.2345678, 987.654321)
RATES = (1000.0, 333.0)


@functools.cache
def _sampled(which: tuple, rate: float, t0: float) -> dict[str, np.ndarray]:
    plan = _plans(which[0], which[1])[which[2]]
    blocks = list(sample_run(plan, rate, t0, block=4096))
    return {key: np.concatenate([getattr(b, key) for b in blocks])
            for key in ("t", "s", "sd", "sdd", "q", "dq", "ddq", "poses")}


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path=st.sampled_from(PATHS[:2]), t0=st.sampled_from(T0S), rate=st.sampled_from(RATES), data=st.data())
def test_the_samples_of_a_plan_window_are_those_of_the_whole_plan(path, t0, rate, data):
    which = (*path, data.draw(st.integers(0, len(_plans(*path)) - 1), label="run"))
    plan = _plans(*path)[which[2]]
    k0, k1 = sample_indices(t0, plan.duration, rate)
    k_a = data.draw(st.integers(k0, k1 - 1), label="k_a")
    k_b = data.draw(st.integers(k_a + 1, k1), label="k_b")
    window = plan_window(plan, k_a / rate - t0, (k_b - 1) / rate - t0)
    assert window.sdd.size <= plan.sdd.size and window.space.run.n_pieces <= plan.space.run.n_pieces
    blocks = list(sample_run(window, rate, t0, block=997, report=new_report(plan.space.machine),
                             ticks=(k_a, k_b)))
    assert [b.k0 for b in blocks] == list(range(k_a, k_b, 997))
    whole = _sampled(which, rate, t0)
    for key, want in whole.items():
        got = np.concatenate([getattr(b, key) for b in blocks])
        assert np.array_equal(got, want[k_a - k0:k_b - k0]), key


def test_a_window_of_one_tick_in_a_long_plan_is_a_stage_or_two():
    plan = max(_plans("simultaneous5", "biglide5"), key=lambda p: p.sdd.size)
    k0, k1 = sample_indices(0.0, plan.duration, 1000.0)
    k = (k0 + k1) // 2
    window = plan_window(plan, k / 1000.0, k / 1000.0)
    assert plan.sdd.size > 100 and window.sdd.size <= 2 and window.space.run.n_pieces <= 3


# --- 3. ChunkBuilder + McapWriter.add_chunks -----------------------------------------------------------

TOPICS = ("/a", "/b", "/c")
MESSAGES = st.lists(st.tuples(st.integers(1, 3), st.integers(0, 10**7), st.binary(max_size=300),
                              st.integers(0, 2**32 - 1)), max_size=60, unique_by=lambda m: m[1])


def _open_writer(out: io.BytesIO, chunk_size: int) -> McapWriter:
    writer = McapWriter(out, chunk_size=chunk_size)
    writer.start()
    schemas = [writer.register_schema(f"s{i}", "jsonschema", b"{}") for i in range(2)]
    for i, topic in enumerate(TOPICS):
        writer.register_channel(topic, "json", schemas[i % 2], {"n": str(i)})
    return writer


def _add(target, part: list[tuple], one_by_one: bool) -> None:
    if one_by_one:
        for channel, log_time, data, seq in part:
            target.add_message(channel, log_time, data, log_time + 1, seq)
    elif part:
        channels, times, datas, seqs = (list(c) for c in zip(*part, strict=True))
        target.add_messages(channels, times, datas, seqs, [t + 1 for t in times])


def _read_back(data: bytes) -> dict:
    def rows(messages):
        return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data) for _, c, m in messages]

    seeking = SeekingReader(io.BytesIO(data))
    return {
        "log order": rows(seeking.iter_messages(log_time_order=True)),
        "file order": rows(seeking.iter_messages(log_time_order=False)),
        "stream order": rows(NonSeekingReader(io.BytesIO(data)).iter_messages(log_time_order=False)),
        "summary": seeking.get_summary(),
    }


def _record_at(data: bytes, offset: int, length: int):
    """The record of ``length`` bytes at ``offset`` of an MCAP file, parsed by mcap's stream reader."""
    assert struct.unpack_from("<Q", data, offset + 1)[0] + 9 == length
    return next(iter(StreamReader(io.BytesIO(data[offset:offset + length]), skip_magic=True,
                                  emit_chunks=True).records))


def _check_indexes(data: bytes, summary) -> None:
    """Every chunk index points at its chunk record and every message index offset at a message index
    record of that channel; the statistics count what the indexes hold."""
    counts: Counter = Counter()
    assert summary.statistics.chunk_count == len(summary.chunk_indexes)
    for index in summary.chunk_indexes:
        assert data[index.chunk_start_offset] == Opcode.CHUNK
        chunk = _record_at(data, index.chunk_start_offset, index.chunk_length)
        assert isinstance(chunk, Chunk)
        assert (chunk.message_start_time, chunk.message_end_time, len(chunk.data),
                chunk.uncompressed_size) == (index.message_start_time, index.message_end_time,
                                             index.compressed_size, index.uncompressed_size)
        for channel, offset in index.message_index_offsets.items():
            assert data[offset] == Opcode.MESSAGE_INDEX
            length = struct.unpack_from("<Q", data, offset + 1)[0] + 9
            record = _record_at(data, offset, length)
            assert isinstance(record, MessageIndex) and record.channel_id == channel
            counts[channel] += len(record.records)
            assert all(index.message_start_time <= t <= index.message_end_time for t, _ in record.records)
    assert dict(counts) == dict(summary.statistics.channel_message_counts)


@settings(max_examples=200, deadline=None)
@given(messages=MESSAGES, cuts=st.lists(st.integers(0, 60), max_size=6), builder_first=st.booleans(),
       one_by_one=st.booleans(), chunk_size=st.sampled_from([1, 64, 500, 4096, 1 << 20]))
def test_chunks_built_apart_make_the_file_one_writer_makes(messages, cuts, builder_first, one_by_one,
                                                          chunk_size):
    edges = [0, *sorted(min(c, len(messages)) for c in cuts), len(messages)]
    parts = [messages[a:b] for a, b in zip(edges, edges[1:], strict=False)]
    split, whole = io.BytesIO(), io.BytesIO()
    writer = _open_writer(split, chunk_size)
    for i, part in enumerate(parts):
        if (i % 2 == 0) == builder_first:  # built "elsewhere", appended whole
            builder = ChunkBuilder(chunk_size)
            _add(builder, part, one_by_one)
            builder.close()
            writer.add_chunks(builder.take())
        else:
            _add(writer, part, one_by_one)
    writer.finish()
    reference = _open_writer(whole, chunk_size)
    _add(reference, messages, False)
    reference.finish()

    got, want = _read_back(split.getvalue()), _read_back(whole.getvalue())
    expected = [(TOPICS[c - 1], t, t + 1, seq, data) for c, t, data, seq in messages]
    assert got["file order"] == got["stream order"] == want["file order"] == expected
    assert got["log order"] == want["log order"] == sorted(expected, key=lambda m: m[1])
    stats, ref = got["summary"].statistics, want["summary"].statistics
    assert dict(stats.channel_message_counts) == dict(ref.channel_message_counts) == dict(
        Counter(c for c, *_ in messages))
    times = [t for _, t, _, _ in messages] or [0]
    assert (stats.message_count, stats.message_start_time, stats.message_end_time) == (
        ref.message_count, ref.message_start_time, ref.message_end_time) == (len(messages), min(times),
                                                                             max(times))
    assert (stats.schema_count, stats.channel_count) == (2, 3)
    _check_indexes(split.getvalue(), got["summary"])


def test_the_open_chunk_of_schemas_and_channels_is_written_before_added_chunks():
    out = io.BytesIO()
    writer = McapWriter(out)
    writer.start()
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channel = writer.register_channel("/a", "json", schema)
    builder = ChunkBuilder()
    builder.add_messages(channel, [5, 7, 9], [b"x", b"y", b"z"], [1, 2, 3])
    builder.close()
    writer.add_chunks(builder.take())
    writer.finish()
    data = out.getvalue()
    chunks = [r for r in StreamReader(io.BytesIO(data), emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == 2
    assert [type(r) for r in breakup_chunk(chunks[0], validate_crc=True)] == [Schema, Channel]
    assert [type(r) for r in breakup_chunk(chunks[1], validate_crc=True)] == [Message] * 3
    # a reader that goes through the file once meets the channel before its messages
    got = [(c.topic, m.log_time, m.data)
           for _, c, m in NonSeekingReader(io.BytesIO(data)).iter_messages(log_time_order=False)]
    assert got == [("/a", 5, b"x"), ("/a", 7, b"y"), ("/a", 9, b"z")]
    summary = SeekingReader(io.BytesIO(data)).get_summary()
    _check_indexes(data, summary)
    assert summary.statistics.chunk_count == 2 and summary.statistics.message_count == 3


# --- 4. the segment size does not change the stream ----------------------------------------------------

def _stream_and_view(path: Path) -> tuple:
    """The joint stream's arrays; the viewing messages stably sorted by log time (where a block's G-code
    line messages fall between the 50 Hz messages in the file depends on where the blocks are cut)."""
    reader = make_reader(io.BytesIO(path.read_bytes()))
    view = [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in reader.iter_messages(
        topics=list(VIEW_TOPICS), log_time_order=False)]
    return read_joint_stream(path), sorted(view, key=lambda m: m[1])


@pytest.mark.parametrize(("key", "sizes"), [
    ("contour3", (997, 4093)), ("simultaneous5", (997, 61)), ("pocket3_dwells", (997, 1500)),
    ("tiny_dwells", (1, 2, 37)), ("tool_moves", (1, 13, 97)),
])
def test_the_segment_size_does_not_change_the_stream(tmp_path, monkeypatch, key, sizes):
    reference, ref_out = _post(tmp_path, key, "ref.mcap")  # SEGMENT_TICKS as shipped
    assert reference.samples > 2 * max(sizes)  # several segments at every size
    ref_stream, ref_view = _stream_and_view(ref_out)
    for size in sizes:
        monkeypatch.setattr(STREAM, "SEGMENT_TICKS", size)
        summary, out = _post(tmp_path, key, f"{size}.mcap")
        stream, view = _stream_and_view(out)
        for name in ("t", "q", "qd", "qdd"):
            assert np.array_equal(getattr(stream, name), getattr(ref_stream, name)), (size, name)
        assert view == ref_view, size
        assert _comparable(summary) == _comparable(reference)
        # the /joint_stream batches are cut where the segments are: the samples above, not the messages
        assert content(out)[1:] == content(ref_out)[1:]  # metadata and attachments


@pytest.mark.slow
@pytest.mark.parametrize(("key", "size"), [("simultaneous5", 1), ("contour3", 7), ("pocket3_dwells", 7)])
def test_tiny_segments_do_not_change_the_stream(tmp_path, monkeypatch, key, size):
    reference, ref_out = _post(tmp_path, key, "ref.mcap")
    monkeypatch.setattr(STREAM, "SEGMENT_TICKS", size)
    summary, out = _post(tmp_path, key, "tiny.mcap")
    assert _stream_and_view(out)[1] == _stream_and_view(ref_out)[1]
    assert np.array_equal(read_joint_stream(out).qdd, read_joint_stream(ref_out).qdd)
    assert _comparable(summary) == _comparable(reference)


# --- 5. two planner processes write the file one does --------------------------------------------------

_PIDS = "MODPKM_TEST_RENDER_PIDS"


def _render_noting_the_process(spec, segment):
    """render, leaving the id of the process that ran it in the folder named by $MODPKM_TEST_RENDER_PIDS."""
    (Path(os.environ[_PIDS]) / str(os.getpid())).touch()
    return STREAM.render(spec, segment)


@pytest.mark.parametrize("key", ["contour3", "pocket3_dwells"])
def test_two_planners_write_the_file_one_does_rendering_segments_on_the_processes(tmp_path, monkeypatch, key):
    monkeypatch.setattr(STREAM, "SEGMENT_TICKS", 500)
    pids = tmp_path / "pids"
    pids.mkdir()
    monkeypatch.setenv(_PIDS, str(pids))
    monkeypatch.setattr(POST, "render", _render_noting_the_process)
    one, out1 = _post(tmp_path, key, "one.mcap", planners=1)
    assert {p.name for p in pids.iterdir()} == {str(os.getpid())}
    two, out2 = _post(tmp_path, key, "two.mcap", planners=2)
    assert not planners_left()
    assert one.runs >= 5 and one.samples > 40 * 500
    assert {p.name for p in pids.iterdir()} - {str(os.getpid())}, "no segment rendered on a planner process"
    got, want = content(out2), content(out1)
    assert {m[0] for m in want[0]} == {JOINT_TOPIC, *VIEW_TOPICS}
    assert got == want
    assert _comparable(two) == _comparable(one)


# --- 6. the first error in program order is the one reported -------------------------------------------

# bad_out_of_workspace with dwells between: runs to line 12 (G1 X100), line 14, then line 16 (G1 X300)
# fails planning (stroke)
BAD = (SAMPLES / "bad_out_of_workspace.ngc").read_text().replace(
    "\nG1 X300\n", "\nG4 P0.1\nG1 X100 Y20\nG4 P0.1\nG1 X300\n")
VIOLATED_LINE = 12


def _one_thread(timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while threading.active_count() > 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert threading.active_count() == 1


@pytest.mark.parametrize("segment_ticks", [None, 150])
@pytest.mark.parametrize("planners", [1, 2])
def test_a_post_check_violation_before_a_failing_run_is_the_error(tmp_path, monkeypatch, planners,
                                                                 segment_ticks):
    assert BAD.splitlines()[VIOLATED_LINE - 1] == "G1 X100 F3000"
    checked = SAMPLING.check_block

    def violated(report, run, file, s, *args, **kwargs):
        on_line = np.flatnonzero(run.line_at(s) == VIOLATED_LINE)
        if on_line.size:
            raise fail(run, file, float(s[on_line[0]]), "injected violation")
        return checked(report, run, file, s, *args, **kwargs)

    # the planner processes are forked after this, at the first runs, and inherit it (forked only while
    # this process has one thread: wait for the threads of earlier tests' pools to end)
    monkeypatch.setattr(SAMPLING, "check_block", violated)
    _one_thread()
    if segment_ticks is not None:
        monkeypatch.setattr(STREAM, "SEGMENT_TICKS", segment_ticks)
    out = tmp_path / "bad.mcap"
    with pytest.raises(PlanningError) as info:
        post("bad.ngc", "biglide3", out, text=BAD, planners=planners)
    assert "injected violation" in str(info.value) and f":{VIOLATED_LINE}:" in str(info.value)
    assert info.value.line == VIOLATED_LINE
    assert list(tmp_path.iterdir()) == []  # nothing written, no partial file left
    assert not planners_left()


def test_without_the_violation_the_later_run_is_the_error(tmp_path):
    with pytest.raises(PlanningError) as info:
        post("bad.ngc", "biglide3", tmp_path / "bad.mcap", text=BAD, planners=2)
    assert ":16:" in str(info.value) and "injected" not in str(info.value)
    assert list(tmp_path.iterdir()) == []
    assert not planners_left()


# --- 7. every message's sequence is its servo tick -----------------------------------------------------

@pytest.mark.parametrize(("key", "rate", "segment_ticks"), [
    ("pocket3_dwells", 1000.0, 777), ("simultaneous5", 1000.0, None), ("tiny_dwells", 1234.0, 50),
    ("tool_moves", 1000.0, 29),
])
def test_every_sequence_is_the_servo_tick(tmp_path, monkeypatch, key, rate, segment_ticks):
    if segment_ticks is not None:
        monkeypatch.setattr(STREAM, "SEGMENT_TICKS", segment_ticks)
    summary, out = _post(tmp_path, key, "seq.mcap", options=PostOptions(servo_rate=rate))
    reader = make_reader(io.BytesIO(out.read_bytes()))
    seen: Counter = Counter()
    last_log = None
    for _, channel, m in reader.iter_messages(log_time_order=False):
        topic, ticks = channel.topic, m.log_time * rate / 1e9
        seen[topic] += 1
        if topic == JOINT_TOPIC:
            first = batch_class().FromString(m.data).first_index
            assert m.sequence == first == round(ticks)
        elif topic == LOG_TOPIC:
            # the first tick at or after its time
            assert (m.sequence - 1) / rate * 1e9 < m.log_time <= m.sequence / rate * 1e9 + 0.5
            last_log = (json.loads(m.data)["message"], m.sequence)
        else:
            assert m.sequence == round(ticks), topic
            if topic != PATH_TOPIC:
                assert m.sequence % round(rate / 50.0) == 0, topic
    assert set(seen) == {JOINT_TOPIC, *VIEW_TOPICS} and seen[LOG_TOPIC] > 3
    # the job ends on the stream's last tick
    assert last_log == ("job end", summary.samples - 1)


# --- 8. peaks across segments --------------------------------------------------------------------------

@pytest.mark.parametrize(("key", "segment_ticks"), [
    ("contour3", 613), ("pocket3_dwells", 999), ("tiny_dwells", 1), ("tiny_dwells", 3), ("tool_moves", 7),
])
def test_the_peaks_are_those_of_the_samples_written(tmp_path, monkeypatch, key, segment_ticks):
    monkeypatch.setattr(STREAM, "SEGMENT_TICKS", segment_ticks)
    summary, out = _post(tmp_path, key, "peaks.mcap")
    stream = read_joint_stream(out)
    assert stream.t.size == summary.samples > 10 * segment_ticks
    rate = summary.servo_rate_hz
    vel, acc = np.abs(stream.qd).max(axis=0), np.abs(stream.qdd).max(axis=0)
    jerk = np.abs(np.diff(stream.qdd, axis=0, prepend=0.0)).max(axis=0) * rate  # from rest at the start
    got = np.array([(a.velocity, a.acceleration, a.jerk) for a in summary.actuators])
    assert np.array_equal(got, np.column_stack([vel, acc, jerk]))
    assert summary.max_jerk == jerk.max() > 0


def test_a_timeline_tiles_the_clock_in_aligned_segments():
    plan = _plans("contour3", "biglide3")[1]
    t0, size, rate = 0.0371, 250, 1000.0
    timeline = STREAM.Timeline(rate, (SAMPLES / "contour3.ngc").read_text().splitlines(), segment_ticks=size)
    pose, q = (a[0] for a in plan.space.jet(plan.s[:1])[:2])
    timeline.rest_at(q, pose)
    timeline.run(plan, t0)
    segments = timeline.take(final=True)
    k0, k1 = sample_indices(t0, plan.duration, rate)
    assert k0 == 38 and k1 > 20 * size
    assert [(s.k_a, s.k_b) for s in segments] == [(k, min(k + size, k1)) for k in range(0, k1, size)]
    events = [e for s in segments for e in s.events]
    assert [(type(e), e.k_a, e.k_b) for e in events] == [(STREAM.Hold, 0, k0)] + [
        (STREAM.RunPart, k, min(k1, (k // size + 1) * size)) for k in [k0, *range(size, k1, size)]]
    # each segment knows the line of the run's sample before it
    whole = _sampled(("contour3", "biglide3", 1), rate, t0)
    lines = plan.space.run.line_at(whole["s"])
    assert [s.last_line for s in segments] == [-1] + [int(lines[s.k_a - 1 - k0]) for s in segments[1:]]
    assert len(set(lines.tolist())) > 3
