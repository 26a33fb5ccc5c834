"""Read back what :mod:`modpkm_cnc.output.mcap_writer` wrote (tests, replay, verification).

Every chunk read and every attachment is checked against its CRC: a flipped bit in a file is a clear
error, never a quietly different number (zstd frames carry no checksum of their own here)."""

from __future__ import annotations

import base64
import json
import os
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import CRCValidationError

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.output.mcap_writer import JOINT_TOPIC


@dataclass(frozen=True)
class JointBatch:
    """One message of the joint stream: ``t`` (n,) s; ``q``/``qd``/``qdd`` (n, joints)."""

    first_index: int
    joint_names: tuple[str, ...]
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray


@dataclass(frozen=True)
class JointStream:
    """The whole joint stream of a file, concatenated."""

    joint_names: tuple[str, ...]
    servo_rate: float  # Hz
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[pos]  # IndexError past the end: a truncated message
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise ValueError("a varint longer than 10 bytes")


_ARRAYS = {3: "q", 4: "qd", 5: "qdd"}  # field numbers of JOINT_BATCH_PROTO's float64 arrays


def _decode_protobuf(data: bytes, names: tuple[str, ...], rate: float) -> JointBatch:
    """A ``modpkm.JointStreamBatch`` (:data:`~modpkm_cnc.output.mcap_writer.JOINT_BATCH_PROTO`); unknown
    fields are skipped, and arrays may come packed or not, in parts, as protobuf allows."""
    view, pos, ints = memoryview(data), 0, {1: 0, 2: 0}
    parts: dict[str, list] = {name: [] for name in _ARRAYS.values()}
    while pos < len(data):
        key, pos = _varint(data, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            ints[number], pos = _varint(data, pos)
            continue
        if wire == 2:
            size, pos = _varint(data, pos)
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
        else:
            raise ValueError(f"protobuf wire type {wire} at byte {pos}")
        if pos + size > len(data):
            raise ValueError("a message cut short")
        if number in _ARRAYS and wire != 5:
            parts[_ARRAYS[number]].append(view[pos:pos + size])
        pos += size
    first, n, nj = ints[1], ints[2], len(names)

    def arr(key: str) -> np.ndarray:
        raw = parts[key][0] if len(parts[key]) == 1 else b"".join(parts[key])
        return np.frombuffer(raw, dtype="<f8").reshape(n, nj)  # ValueError when the count disagrees

    return JointBatch(first, names, np.arange(first, first + n) / rate, arr("q"), arr("qd"), arr("qdd"))


def _decode_json(data: bytes) -> JointBatch:
    """A batch of the JSON encoding of files posted before protobuf (base64 arrays, ``t`` included)."""
    msg = json.loads(data)
    n, names = int(msg["count"]), tuple(msg["joint_names"])

    def arr(key: str, shape: tuple[int, ...]) -> np.ndarray:
        return np.frombuffer(base64.b64decode(msg[key]), dtype="<f8").reshape(shape)

    nj = len(names)
    return JointBatch(int(msg["first_index"]), names, arr("t", (n,)), arr("q", (n, nj)),
                      arr("qd", (n, nj)), arr("qdd", (n, nj)))


MAGIC = b"\x89MCAP0\r\n"
_SMALLEST = 2 * len(MAGIC) + 29  # both magics and the footer record (opcode, length, 2 offsets, CRC)


def check_mcap(path: str | os.PathLike) -> None:
    """Raise a clear :class:`ModpkmError` unless ``path`` begins and ends with the MCAP magic (mcap's
    reader fails on a short file with a struct error or a failed seek, and says nothing of why)."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            size = f.seek(0, os.SEEK_END)
            f.seek(max(size - len(MAGIC), 0))
            tail = f.read(len(MAGIC))
    except OSError as exc:
        raise ModpkmError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    if size == 0:
        raise ModpkmError(f"{path}: empty file, expected an MCAP file")
    if head != MAGIC:
        raise ModpkmError(f"{path}: not an MCAP file (it does not begin with the MCAP magic)")
    if size < _SMALLEST or tail != MAGIC:
        what = "too short to hold a footer" if tail == MAGIC else "no closing MCAP magic"
        raise ModpkmError(f"{path}: not a complete MCAP file ({size} bytes, {what}: cut short while "
                          "written or copied?)")


def iter_joint_batches(
    path: str | os.PathLike, *, start: float | None = None, end: float | None = None, reverse: bool = False
) -> Iterator[JointBatch]:
    """Batches in time order (last first with ``reverse``); with ``start``/``end`` (s), those holding a
    sample in [start, end), found through the chunk index (looking back :data:`LOOK_BACK` samples for
    a batch begun before ``start``)."""
    check_mcap(path)
    kwargs = {}
    if start is not None:
        kwargs["starting_at"] = max(0, round((start - LOOK_BACK / _servo_rate(path)) * 1e9))
    if end is not None:
        kwargs["ending_before"] = max(0, round(end * 1e9))
    decoders: dict[int, Callable[[bytes], JointBatch]] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for _schema, channel, message in reader.iter_messages(topics=[JOINT_TOPIC], reverse=reverse,
                                                                  **kwargs):
                if channel.id not in decoders:
                    decoders[channel.id] = _decoder(channel)
                batch = decoders[channel.id](message.data)
                if start is None or (batch.t.size and batch.t[-1] >= start):
                    yield batch
    except CRCValidationError as exc:
        raise ModpkmError(f"{path}: corrupt file: {exc} (the data is not what was written)") from exc
    except (OSError, McapError, ValueError, KeyError, IndexError, TypeError) as exc:
        raise ModpkmError(f"{path}: not a readable modpkm-cnc joint stream: {exc}") from exc


LOOK_BACK = 10_000  # samples: the longest batch a time window looks back for (post writes 1000)


def _servo_rate(path: str | os.PathLike) -> float:
    """The joint stream channel's servo rate (Hz), or inf when the file does not say (no look-back)."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        (channel,) = [c for c in summary.channels.values() if c.topic == JOINT_TOPIC] if summary else [None]
        rate = float(channel.metadata["servo_rate_hz"])
    except (OSError, McapError, ValueError, KeyError, TypeError, AttributeError):
        return np.inf
    return rate if rate > 0 else np.inf


def _decoder(channel) -> Callable[[bytes], JointBatch]:
    if channel.message_encoding == "json":
        return _decode_json
    if channel.message_encoding != "protobuf":
        raise ValueError(f"message encoding {channel.message_encoding!r}, expected protobuf")
    names = tuple(json.loads(channel.metadata["joint_names"]))
    if not (names and all(isinstance(n, str) for n in names)):
        raise ValueError("the channel's joint_names are not a list of names")
    rate = float(channel.metadata["servo_rate_hz"])
    if not rate > 0:
        raise ValueError(f"servo_rate_hz {rate}, expected a positive rate")
    return lambda data: _decode_protobuf(data, names, rate)


def read_joint_stream(path: str | os.PathLike) -> JointStream:
    """Every sample of the file's joint stream as arrays."""
    batches = list(iter_joint_batches(path))
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except (OSError, McapError) as exc:
        raise ModpkmError(f"{path}: not a readable MCAP file: {exc}") from exc
    channels = [c for c in (summary.channels.values() if summary else ()) if c.topic == JOINT_TOPIC]
    if not channels:
        raise ModpkmError(f"{path}: no {JOINT_TOPIC} channel")
    meta = channels[0].metadata
    names = tuple(json.loads(meta["joint_names"]))
    nj = len(names)

    def cat(key: str, shape: tuple[int, ...]) -> np.ndarray:
        parts = [getattr(b, key) for b in batches]
        return np.concatenate(parts) if parts else np.empty(shape)

    return JointStream(names, float(meta["servo_rate_hz"]), cat("t", (0,)), cat("q", (0, nj)),
                       cat("qd", (0, nj)), cat("qdd", (0, nj)))


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, object]]:
    """Metadata records by name, their JSON-encoded values decoded."""
    check_mcap(path)
    try:
        with open(path, "rb") as f:
            return {m.name: {k: json.loads(v) for k, v in m.metadata.items()}
                    for m in make_reader(f).iter_metadata()}
    except (OSError, McapError, ValueError) as exc:
        raise ModpkmError(f"{path}: not a readable MCAP file: {exc}") from exc


def read_attachments(path: str | os.PathLike) -> dict[str, tuple[str, bytes]]:
    """Attachments by name: (media type, data), each checked against its CRC."""
    check_mcap(path)
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            out = {a.name: (a.media_type, bytes(a.data)) for a in reader.iter_attachments()}
            summary = reader.get_summary()
            for index in summary.attachment_indexes if summary else ():
                f.seek(index.offset)
                record = f.read(index.length)
                stored = int.from_bytes(record[-4:], "little")
                if stored and zlib.crc32(record[9:-4]) != stored:  # 0: no CRC written
                    raise ModpkmError(f"{path}: corrupt file: attachment {index.name!r} does not match "
                                      "its CRC (the data is not what was written)")
            return out
    except (OSError, McapError) as exc:
        raise ModpkmError(f"{path}: not a readable MCAP file: {exc}") from exc
