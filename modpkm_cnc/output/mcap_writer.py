"""Write a job's full-rate joint stream to MCAP, atomically.

Layout (documented in ``docs/post.md``):

- channel ``/joint_stream``, message encoding ``json``, schema ``modpkm.JointStreamBatch``
  (``jsonschema``, :data:`JOINT_BATCH_SCHEMA`): one message per at most ``batch_size`` consecutive servo
  samples. The arrays travel as base64 of raw little-endian float64 (``t``: count values in s since the
  start of the job; ``q``/``qd``/``qdd``: count × joints values, row-major, in joint units, per s, per s²),
  so that any MCAP or JSON tool decodes a message while the file stays about as small as raw binary.
  Each message's log time is its first sample's time in ns.
- metadata ``modpkm.job`` (program, machine, options, versions) written first and ``modpkm.summary``
  written last, every value JSON-encoded; attachments: the machine file, the G-code program and the
  subroutine files it called (``subroutines/NAME.ngc``), verbatim.

Nothing appears at ``path`` until :meth:`JointStreamWriter.close` succeeds: the file is written next to
it under a temporary name and moved into place with :func:`os.replace`; on any failure the temporary
file is removed and a pre-existing ``path`` is left untouched.
"""

from __future__ import annotations

import binascii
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

_F8 = {"type": "string", "contentEncoding": "base64"}

JOINT_BATCH_SCHEMA: dict = {
    "title": JOINT_SCHEMA_NAME,
    "description": (
        "Consecutive servo-rate samples of every actuator. Arrays are base64 of little-endian float64; "
        "q, qd and qdd are row-major count x len(joint_names)."
    ),
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "description": "time of the first sample since the start of the job",
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
        },
        "first_index": {"type": "integer", "minimum": 0, "description": "index of the first sample"},
        "count": {"type": "integer", "minimum": 1, "description": "number of samples in this batch"},
        "joint_names": {"type": "array", "items": {"type": "string"}},
        "t": {**_F8, "description": "count sample times, s since the start of the job"},
        "q": {**_F8, "description": "joint positions, mm (prismatic) or deg (revolute)"},
        "qd": {**_F8, "description": "joint velocities, per s"},
        "qdd": {**_F8, "description": "joint accelerations, per s^2"},
    },
    "required": ["timestamp", "first_index", "count", "joint_names", "t", "q", "qd", "qdd"],
}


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


def _b64(a: np.ndarray) -> bytes:
    return binascii.b2a_base64(np.ascontiguousarray(a, dtype="<f8"), newline=False)


# A batch message is json.dumps of the documented dict (default separators, keys in this order),
# written as a bytes template: base64 text needs no JSON escaping, and json.dumps of the four long
# strings cost twice the base64 encoding itself (tests/test_output_speed.py keeps the dict as the
# reference).
_BATCH = (b'{"timestamp": {"sec": %d, "nsec": %d}, "first_index": %d, "count": %d, "joint_names": %s, '
          b'"t": "%s", "q": "%s", "qd": "%s", "qdd": "%s"}')


def joint_batches(
    first_index: int, t: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
    joint_names: Sequence[str], batch_size: int = BATCH_SIZE, *, names_json: bytes | None = None,
) -> tuple[list[int], list[bytes], list[int]]:
    """The ``/joint_stream`` messages of consecutive samples ``first_index`` ... : ``t`` (n,) s,
    ``q``/``qd``/``qdd`` (n, joints), as (log times ns, data, sequences) lists; a batch's sequence is its
    first sample's index (modulo 2**32, the field's range)."""
    nj, n = len(joint_names), len(t)
    for name, a in (("q", q), ("qd", qd), ("qdd", qdd)):
        if np.shape(a) != (n, nj):
            raise ValueError(f"{name} has shape {np.shape(a)}, expected {(n, nj)}")
    names = json.dumps(list(joint_names)).encode() if names_json is None else names_json
    stamps, datas, firsts = [], [], []
    for i in range(0, n, batch_size):
        sl = slice(i, i + batch_size)
        ns = round(float(t[i]) * 1e9)
        count = len(t[sl])
        index = first_index + i
        datas.append(_BATCH % (ns // 1_000_000_000, ns % 1_000_000_000, index, count, names,
                               _b64(t[sl]), _b64(q[sl]), _b64(qd[sl]), _b64(qdd[sl])))
        stamps.append(ns)
        firsts.append(index & 0xFFFFFFFF)
    return stamps, datas, firsts


def _strings(d: Mapping[str, object]) -> dict[str, str]:
    """MCAP metadata values are strings: every value is stored JSON-encoded (so a round trip is exact)."""
    return {str(k): json.dumps(v) for k, v in d.items()}


class JointStreamWriter:
    """Context manager writing one job to ``path`` (see the module docstring for the layout).

    ``joint_names`` fixes the column order of every batch; ``servo_rate`` (Hz) is recorded on the
    channel. Use ``with JointStreamWriter(...) as w: w.write(t, q, qd, qdd); w.finish(summary)``;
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
        self._names = json.dumps(self.joint_names).encode()
        self.batch_size = int(batch_size)
        self.samples = 0
        self._finished = False
        self._target, fd, self._tmp = temporary_beside(path, inputs)
        self._file = os.fdopen(fd, "wb")
        try:
            self._writer = McapWriter(self._file, level=ZSTD_LEVEL)
            self._writer.start(profile=PROFILE, library=f"modpkm-cnc/{_version()}")
            schema = self._writer.register_schema(
                JOINT_SCHEMA_NAME, "jsonschema", json.dumps(JOINT_BATCH_SCHEMA).encode()
            )
            self._channel = self._writer.register_channel(
                JOINT_TOPIC, "json", schema,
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

    def write(self, t: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        """Append consecutive samples: ``t`` (n,) in s, ``q``/``qd``/``qdd`` (n, joints)."""
        stamps, datas, firsts = joint_batches(self.samples, t, q, qd, qdd, self.joint_names, self.batch_size,
                                              names_json=self._names)
        self._writer.add_messages(self._channel, stamps, datas, firsts)
        self.samples += len(t)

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
