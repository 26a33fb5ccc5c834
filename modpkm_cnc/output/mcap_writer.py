"""Write a job's full-rate joint stream to MCAP, atomically.

Layout (documented in ``docs/post.md``):

- channel ``/joint_stream``, message encoding ``protobuf``, schema ``modpkm.JointStreamBatch``
  (:data:`JOINT_BATCH_PROTO`; the schema data is its ``FileDescriptorSet``): one message per at most
  ``batch_size`` consecutive servo samples, the arrays as packed little-endian float64 (``q``/``qd``/``qdd``:
  count × joints values, row-major, in joint units, per s, per s²). Sample k is at k / ``servo_rate_hz``
  s (channel metadata, with ``joint_names``); a message's log time is its first sample's time in ns.
- metadata ``modpkm.job`` (program, machine, options, versions) written first and ``modpkm.summary``
  written last, every value JSON-encoded; attachments: the machine file, the G-code program and the
  subroutine files it called (``subroutines/NAME.ngc``), verbatim.

Nothing appears at ``path`` until :meth:`JointStreamWriter.close` succeeds: the file is written next to
it under a temporary name and moved into place with :func:`os.replace`; on any failure the temporary
file is removed and a pre-existing ``path`` is left untouched.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

import numpy as np

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.output.mcap_file import BuiltChunk, McapWriter

JOINT_TOPIC = "/joint_stream"
JOINT_SCHEMA_NAME = "modpkm.JointStreamBatch"
JOB_METADATA = "modpkm.job"
SUBROUTINE_MEDIA = "text/x-gcode-subroutine"  # attachments "subroutines/NAME.ngc": called files
SUMMARY_METADATA = "modpkm.summary"
PROFILE = "modpkm-cnc"
BATCH_SIZE = 1000
# zstd level 1, not mcap's 3: compression was a sixth of a whole post on long-line programs and level 1
# halves it, for files 2-16 % larger (measured on corpus CAM programs; see docs/post.md)
ZSTD_LEVEL = 1

JOINT_BATCH_PROTO = """\
syntax = "proto3";
package modpkm;

// Consecutive servo-rate samples of every actuator, in the order of the channel's joint_names.
message JointStreamBatch {
  uint64 first_index = 1;  // index k of the first sample: sample k is at k / servo_rate_hz s
  uint32 count = 2;        // samples in this batch
  repeated double q = 3;   // count x joints, row-major: mm (prismatic) or deg (revolute)
  repeated double qd = 4;  // per s
  repeated double qdd = 5; // per s^2
}
"""
# (name, number, label: 1 optional / 3 repeated, type: 4 uint64 / 13 uint32 / 1 double) of each field
_FIELDS = (("first_index", 1, 1, 4), ("count", 2, 1, 13), ("q", 3, 3, 1), ("qd", 4, 3, 1), ("qdd", 5, 3, 1))


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _pb(number: int, value: int | str | bytes) -> bytes:
    """One protobuf field: an integer as a varint, text or bytes length-delimited."""
    if isinstance(value, int):
        return _varint(number << 3) + _varint(value)
    raw = value.encode() if isinstance(value, str) else value
    return _varint(number << 3 | 2) + _varint(len(raw)) + raw


def joint_batch_descriptor() -> bytes:
    """The ``FileDescriptorSet`` of :data:`JOINT_BATCH_PROTO` (the schema data MCAP and Foxglove expect
    for ``protobuf``), written out by hand: one fixed message does not need protoc or the protobuf
    package (the tests check it against both)."""
    fields = b"".join(_pb(2, _pb(1, name) + _pb(3, number) + _pb(4, label) + _pb(5, kind))
                      for name, number, label, kind in _FIELDS)
    message = _pb(1, "JointStreamBatch") + fields
    file = _pb(1, "modpkm/joint_stream_batch.proto") + _pb(2, "modpkm") + _pb(4, message) + _pb(12, "proto3")
    return _pb(1, file)


def file_mode() -> int:
    """The mode ``open()`` would give a new file here (0666 less the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def output_target(path: str | os.PathLike, inputs: Sequence[str | os.PathLike] = ()) -> tuple[Path, int]:
    """Where an output named ``path`` is written (through a temporary file renamed onto it) and the mode
    it gets: a symlink's target (the link stays), the mode of a file already there, else what ``open()``
    would give. Refuses a path that is something other than a regular file (renaming onto /dev/null or
    a FIFO would replace it) and one that is the same file as any of ``inputs``."""
    target = Path(os.path.realpath(path))
    try:
        st = os.stat(target)
    except OSError:  # nothing there yet (or unreadable: creating the temporary file says why)
        return target, file_mode()
    if stat.S_ISDIR(st.st_mode):
        raise ModpkmError(f"{path or '.'}: is a folder; expected the path of a file to write")
    if not stat.S_ISREG(st.st_mode):
        raise ModpkmError(f"{path}: not a regular file (a device, FIFO or socket); expected the path of "
                          "a file to write")
    for source in inputs:
        try:
            same = os.path.samefile(target, source)
        except OSError:
            same = False
        if same:
            raise ModpkmError(f"{path}: is the input {source}; give another output path")
    return target, stat.S_IMODE(st.st_mode)


def temporary_beside(path: str | os.PathLike,
                     inputs: Sequence[str | os.PathLike] = ()) -> tuple[Path, int, Path]:
    """(target, fd, temporary path): a new temporary file beside the :func:`output_target` of ``path``,
    with the mode the output is to have, to be renamed onto the target once complete."""
    target, mode = output_target(path, inputs)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part", dir=target.parent)
    except OSError as exc:
        raise ModpkmError(f"{path}: cannot write here: {exc.strerror or exc}") from exc
    os.chmod(fd, mode)  # mkstemp makes 0600
    return target, fd, Path(tmp)


def joint_batches(
    first_index: int, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, rate: float,
    batch_size: int = BATCH_SIZE,
) -> tuple[list[int], list[bytes], list[int]]:
    """The ``/joint_stream`` messages of consecutive samples ``first_index`` ... at ``rate`` Hz:
    ``q``/``qd``/``qdd`` (n, joints), as (log times ns, data, sequences) lists; a batch's sequence is its
    first sample's index (modulo 2**32, the field's range). The data is what protobuf serialises (a zero
    first_index left out, as proto3 does), byte for byte (tests/test_mcap.py)."""
    if np.ndim(q) != 2:
        raise ValueError(f"q has shape {np.shape(q)}, expected (samples, joints)")
    n, nj = np.shape(q)
    arrays = []
    for name, a in (("q", q), ("qd", qd), ("qdd", qdd)):
        if np.shape(a) != (n, nj):
            raise ValueError(f"{name} has shape {np.shape(a)}, expected {(n, nj)}")
        arrays.append(np.ascontiguousarray(a, dtype="<f8"))
    q, qd, qdd = arrays
    stamps, datas, firsts = [], [], []
    for i in range(0, n, batch_size):
        count = min(batch_size, n - i)
        index = first_index + i
        size = _varint(8 * count * nj)
        datas.append(b"".join((b"\x08" + _varint(index) if index else b"", b"\x10", _varint(count),
                               b"\x1a", size, q[i:i + count], b"\x22", size, qd[i:i + count],
                               b"\x2a", size, qdd[i:i + count])))
        stamps.append(round(index / rate * 1e9))
        firsts.append(index & 0xFFFFFFFF)
    return stamps, datas, firsts


def _strings(d: Mapping[str, object]) -> dict[str, str]:
    """MCAP metadata values are strings: every value is stored JSON-encoded (so a round trip is exact)."""
    return {str(k): json.dumps(v) for k, v in d.items()}


class JointStreamWriter:
    """Context manager writing one job to ``path`` (see the module docstring for the layout).

    ``joint_names`` fixes the column order of every batch; ``servo_rate`` (Hz) is recorded on the
    channel. Use ``with JointStreamWriter(...) as w: w.write(q, qd, qdd); w.finish(summary)``;
    leaving the block without :meth:`finish` (or by an exception) discards everything. The file goes
    where :func:`output_target` says (never onto one of ``inputs``).
    """

    def __init__(
        self, path: str | os.PathLike, joint_names: Sequence[str], servo_rate: float, *,
        job: Mapping[str, object] | None = None, batch_size: int = BATCH_SIZE,
        inputs: Sequence[str | os.PathLike] = (),
    ) -> None:
        self.path = Path(path)
        self.joint_names = list(joint_names)
        self.servo_rate = float(servo_rate)
        self.batch_size = int(batch_size)
        self.samples = 0
        self._finished = False
        self._target, fd, self._tmp = temporary_beside(path, inputs)
        self._file = os.fdopen(fd, "wb")
        try:
            self._writer = McapWriter(self._file, level=ZSTD_LEVEL)
            self._writer.start(profile=PROFILE, library=f"modpkm-cnc/{_version()}")
            schema = self._writer.register_schema(JOINT_SCHEMA_NAME, "protobuf", joint_batch_descriptor())
            self._channel = self._writer.register_channel(
                JOINT_TOPIC, "protobuf", schema,
                metadata={"joint_names": json.dumps(self.joint_names),
                          "servo_rate_hz": repr(float(servo_rate))},
            )
            if job is not None:
                self._writer.add_metadata(JOB_METADATA, _strings(job))
        except BaseException:
            self.abort()
            raise

    def __enter__(self) -> JointStreamWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if not self._finished:
            self.abort()
        if isinstance(exc, OSError):  # the disk filled up or failed while writing: an error, not a crash
            raise ModpkmError(f"{self.path}: cannot write: {exc.strerror or exc}") from exc

    @property
    def mcap(self) -> McapWriter:
        """The underlying MCAP writer, for extra channels (the Foxglove viewing channels)."""
        return self._writer

    def attach(self, name: str, data: bytes | str, media_type: str = "text/plain") -> None:
        """Embed a file verbatim (the machine file, the program)."""
        raw = data.encode() if isinstance(data, str) else data
        now = time.time_ns()
        self._writer.add_attachment(create_time=now, log_time=0, name=name, media_type=media_type, data=raw)

    def write(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        """Append the next samples: ``q``/``qd``/``qdd`` (n, joints); sample k is at k / servo_rate s."""
        stamps, datas, firsts = joint_batches(self.samples, q, qd, qdd, self.servo_rate, self.batch_size)
        self._writer.add_messages(self._channel, stamps, datas, firsts)
        self.samples += len(q)

    @property
    def channel(self) -> int:
        """The id of the ``/joint_stream`` channel (for :func:`joint_batches` written elsewhere)."""
        return self._channel

    def add_chunks(self, chunks: Sequence[BuiltChunk]) -> None:
        """Chunks built elsewhere on this file's channels (:meth:`McapWriter.add_chunks`); ``samples``
        is not counted for them."""
        self._writer.add_chunks(chunks)

    def finish(self, summary: Mapping[str, object] | None = None) -> Path:
        """Write ``summary`` as metadata, close the file and move it into place; returns the path."""
        try:
            if summary is not None:
                self._writer.add_metadata(SUMMARY_METADATA, _strings(summary))
            self._writer.finish()
            self._file.close()
            os.replace(self._tmp, self._target)
        except OSError as exc:
            self.abort()
            raise ModpkmError(f"{self.path}: cannot write: {exc.strerror or exc}") from exc
        except BaseException:
            self.abort()
            raise
        self._finished = True
        return self.path

    def abort(self) -> None:
        """Discard the temporary file; ``path`` is left as it was."""
        self._finished = True
        self._file.close()
        self._tmp.unlink(missing_ok=True)


def _version() -> str:
    from modpkm_cnc import __version__

    return __version__
