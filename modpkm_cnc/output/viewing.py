"""Viewing channels for Foxglove beside the full-rate batched joint stream.

Foxglove plots scalar fields of per-sample messages, not arrays packed in a batch, so a job file also
gets a decimated per-sample view (JSON messages with Foxglove's well-known schema names and official
schema data):

- ``/joint_states`` ``foxglove.JointStates``: every actuator's position, velocity and acceleration at
  ``rate`` Hz (plot ``/joint_states.joints[0].position``). SI units as the schema says: m, m/s, m/s².
- ``/tool_pose`` ``foxglove.PoseInFrame``: the tool-tip pose in frame ``machine`` (m, quaternion).
- ``/tf`` ``foxglove.FrameTransform``: frame ``tool`` (origin at the tip, z along the tool axis from the
  tip towards the spindle) in frame ``machine``, for the 3D panel.
- ``/tool_path`` ``foxglove.SceneUpdate``: the tool path as one 3-D line strip, once (log time 0).
- ``/log`` ``foxglove.Log``: the G-code line being executed (name ``gcode``, with file and line) and
  job events (name ``job``).

Poses come in machine-frame mm/deg over the machine's axes (X Y Z A B); the tool orientation is
R = R_y(B)·R_x(A) (the kinematics' convention). Log times are ns since the start of the job.
"""

from __future__ import annotations

import base64
import functools
import json
import os
import re
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.output.mcap_file import ChunkBuilder, McapWriter, add_messages
from modpkm_cnc.output.text import Template

JOINT_STATES_TOPIC = "/joint_states"
TOOL_POSE_TOPIC = "/tool_pose"
TF_TOPIC = "/tf"
PATH_TOPIC = "/tool_path"
LOG_TOPIC = "/log"
FRAME = "machine"
TOOL_FRAME = "tool"
VIEW_RATE = 50.0  # Hz
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}

_SCHEMA_NAMES = {
    JOINT_STATES_TOPIC: "foxglove.JointStates", TOOL_POSE_TOPIC: "foxglove.PoseInFrame",
    TF_TOPIC: "foxglove.FrameTransform", PATH_TOPIC: "foxglove.SceneUpdate", LOG_TOPIC: "foxglove.Log",
}
_MM = 1e-3  # m per mm


@functools.cache
def foxglove_schemas() -> dict[str, dict]:
    """The official JSON Schemas by name (``foxglove.JointStates`` ...), see :data:`_SCHEMAS_ZLIB_B64`."""
    raw = json.loads(zlib.decompress(base64.b64decode("".join(_SCHEMAS_ZLIB_B64))))
    return {schema["title"]: schema for schema in raw.values()}


def _ns(t: float) -> int:
    return max(0, round(float(t) * 1e9))


def _stamps(t: np.ndarray) -> np.ndarray:
    """Log times (n,) int64 ns of times ``t`` (n,) s, as :func:`_ns` of each (ties to even, >= 0)."""
    return np.maximum(np.rint(np.asarray(t, dtype=float) * 1e9), 0.0).astype(np.int64)


def _literal(value: str) -> str:
    """``value`` as a JSON string literal inside a :class:`~modpkm_cnc.output.text.Template`: a brace
    that would start a slot is escaped (the same string to a JSON reader)."""
    return re.sub(r"\{(?=[if]\d+\})", r"\\u007b", json.dumps(value))


# The messages are json.dumps of the documented dicts, byte for byte (default separators), but for
# the measured numbers (positions, velocities, accelerations, quaternions, path points), written in
# fixed point to 1e-9 of their SI unit (nm on a metre; modpkm_cnc.output.text): far below what a plot
# or a 3D panel shows. A block's messages are filled by one compiled pass over templates, not a
# json.dumps of nested dicts per message (tests/test_viewing.py keeps the dicts as the reference);
# formatting the numbers one by one was most of the cost of the view.
_STAMP = '{"timestamp": {"sec": {i0}, "nsec": {i1}}, '


def _fields(keys: str, first: int) -> str:
    """A JSON object of ``keys`` whose values are the measured columns ``first`` ... in turn."""
    return "{" + ", ".join(f'"{k}": {{f{first + i}}}' for i, k in enumerate(keys)) + "}"


# /tool_pose, then /tf, of one kept sample: columns sec, nsec, the tip (3, m), the quaternion (4)
_POSES = Template(
    f'{_STAMP}"frame_id": {json.dumps(FRAME)}, "pose": {{"position": {_fields("xyz", 2)}, '
    f'"orientation": {_fields("xyzw", 5)}}}}}\n'
    f'{_STAMP}"parent_frame_id": {json.dumps(FRAME)}, "child_frame_id": {json.dumps(TOOL_FRAME)}, '
    f'"translation": {_fields("xyz", 2)}, "rotation": {_fields("xyzw", 5)}}}')
_POINT = Template(_fields("xyz", 0))
_LOG = ('{"timestamp": {"sec": %d, "nsec": %d}, "level": %d, "message": %s, "name": %s, "file": %s, '
        '"line": %d}')


def _seconds(ns: np.ndarray) -> tuple[list[int], list[int]]:
    """The sec and nsec of log times ``ns`` (n,) as lists."""
    sec, nsec = np.divmod(ns, 1_000_000_000)
    return sec.tolist(), nsec.tolist()


def tool_quaternions(poses: np.ndarray, axes: Sequence[str]) -> np.ndarray:
    """Quaternions (n, 4) x y z w of R = R_y(B)·R_x(A) for poses (n, naxes) in deg (missing axes: 0)."""
    def col(letter: str) -> np.ndarray:
        return np.radians(poses[:, list(axes).index(letter)]) if letter in axes else np.zeros(len(poses))

    half_a, half_b = col("A") / 2, col("B") / 2
    ca, sa, cb, sb = np.cos(half_a), np.sin(half_a), np.cos(half_b), np.sin(half_b)
    return np.stack([cb * sa, sb * ca, -sb * sa, cb * ca], axis=-1)


def tip_positions(poses: np.ndarray, axes: Sequence[str]) -> np.ndarray:
    """Tip positions (n, 3) in m from poses in mm (a missing linear axis is 0)."""
    cols = [poses[:, list(axes).index(a)] if a in axes else np.zeros(len(poses)) for a in "XYZ"]
    return np.stack(cols, axis=-1) * _MM


class ViewingChannels:
    """Registers the viewing channels on an open :class:`~modpkm_cnc.output.mcap_file.McapWriter` (or
    ``mcap.writer.Writer``) and writes them as a job streams.

    ``joint_names`` in stream order; ``servo_rate`` (Hz) of the samples given to :meth:`write`, of which
    every ``round(servo_rate / rate)``-th is kept (sample indices counted over all calls, so blocks of
    any size give the same view). ``axes`` are the machine's pose axes; with ``machine`` the tool poses
    of the kept samples come from its forward kinematics when :meth:`write` gets none. ``source_lines``
    (the program's lines, or the texts by line number) give the text of the G-code line messages.
    Every message's sequence is the servo tick at its log time (the first at or after it).

    A part of a job written elsewhere (:mod:`modpkm_cnc.planning.stream`) continues one on the same file:
    ``channels`` (topic: id, :attr:`channels` of the first) instead of registering new ones, ``start``
    the tick of its first sample and ``last_line`` the G-code line of the last sample before it.
    """

    def __init__(self, writer: McapWriter | Writer | ChunkBuilder, joint_names: Sequence[str],
                 servo_rate: float, *, axes: Sequence[str] = ("X", "Y", "Z"), machine=None,
                 rate: float = VIEW_RATE, program: str = "",
                 source_lines: Sequence[str] | Mapping[int, str] = (),
                 channels: Mapping[str, int] | None = None, start: int = 0, last_line: int = -1) -> None:
        self.writer, self.joint_names = writer, list(joint_names)
        self.axes = tuple(machine.axes) if machine is not None else tuple(axes)
        self.machine = machine
        self.servo_rate = float(servo_rate)
        self.step = max(1, round(servo_rate / rate))
        self.program = program
        self._texts = source_lines if isinstance(source_lines, Mapping) else None
        self.source_lines = [] if self._texts is not None else list(source_lines)
        self.samples = int(start)  # servo tick of the next sample given to write
        if channels is None:
            schemas = foxglove_schemas()
            channels = {}
            for topic, name in _SCHEMA_NAMES.items():
                sid = writer.register_schema(name, "jsonschema", json.dumps(schemas[name]).encode())
                channels[topic] = writer.register_channel(topic, "json", sid)
        self._channels: dict[str, int] = dict(channels)
        self._last_line = int(last_line)
        self._path: list[np.ndarray] = []
        # columns sec, nsec, then position, velocity, acceleration of each joint in turn (m, m/s, m/s²)
        self._joints = Template(_STAMP + '"joints": [' + ", ".join(
            f'{{"name": {_literal(n)}, "position": {{f{2 + 3 * j}}}, "velocity": {{f{3 + 3 * j}}}, '
            f'"acceleration": {{f{4 + 3 * j}}}}}' for j, n in enumerate(self.joint_names)) + "]}")

    @property
    def channels(self) -> dict[str, int]:
        """Channel id by topic (to write more of the same job elsewhere, see ``channels``)."""
        return dict(self._channels)

    def _add(self, topics: Sequence[str], ns: np.ndarray, data: list[bytes], ticks: np.ndarray) -> None:
        """Messages ``data`` cycling through ``topics``, the i-th round at log time ``ns[i]`` and servo
        tick ``ticks[i]`` (the messages' sequence, modulo 2**32)."""
        if not data:
            return
        seqs = np.repeat(np.asarray(ticks, dtype=np.int64) & 0xFFFFFFFF, len(topics)).tolist()
        add_messages(self.writer, [self._channels[topic] for topic in topics] * len(ns),
                     np.repeat(ns, len(topics)).tolist(), data, seqs)

    def _tick(self, t: np.ndarray) -> np.ndarray:
        """The servo tick at or first after each time ``t`` (s; a sample's own tick for sample times)."""
        ticks = np.ceil(np.asarray(t, dtype=float) * self.servo_rate - 1e-6)
        return np.maximum(ticks, 0.0).astype(np.int64)

    def write(self, t: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
              poses: np.ndarray | None = None) -> None:
        """Consecutive samples (as given to the joint stream): ``t`` (n,) s, ``q``/``qd``/``qdd`` (n, nj)
        mm, mm/s, mm/s²; optional tool ``poses`` (n, naxes) mm/deg in M."""
        keep = np.arange(-self.samples % self.step, len(t), self.step)
        ticks = keep + self.samples
        self.samples += len(t)
        if keep.size == 0:
            return
        ns = _stamps(np.asarray(t)[keep])
        stamps = np.column_stack(np.divmod(ns, 1_000_000_000))
        joints = np.stack([np.asarray(a)[keep] * _MM for a in (q, qd, qdd)], axis=-1).reshape(len(keep), -1)
        self._add([JOINT_STATES_TOPIC], ns, self._joints.fill(np.column_stack([stamps, joints])), ticks)
        if poses is not None:
            poses = np.asarray(poses)[keep]
        elif self.machine is not None:
            poses = self.machine.forward(np.asarray(q)[keep], check=False)
        if poses is not None:
            rows = [stamps, tip_positions(poses, self.axes), tool_quaternions(poses, self.axes)]
            self._add([TOOL_POSE_TOPIC, TF_TOPIC], ns, _POSES.fill(np.column_stack(rows)), ticks)

    def gcode_lines(self, t: np.ndarray, lines: np.ndarray) -> None:
        """Source line (n,) of each sample at ``t`` (n,) s: one ``gcode`` log message wherever the line
        changes (also across calls)."""
        lines = np.asarray(lines, dtype=int)
        if lines.size == 0:
            return
        changes = np.flatnonzero(np.diff(lines, prepend=self._last_line) != 0)
        self._last_line = int(lines[-1])
        if changes.size == 0:
            return
        at = np.asarray(t)[changes]
        ns = _stamps(at)
        texts = [self._log_text(sec, nsec, "info", self._line_text(line), "gcode", line)
                 for sec, nsec, line in zip(*_seconds(ns), lines[changes].tolist(), strict=True)]
        self._add([LOG_TOPIC], ns, texts, self._tick(at))

    def _line_text(self, line: int) -> str:
        if self._texts is not None:  # the texts as given (a segment's lines, see planning.stream)
            return self._texts.get(line) or f"line {line}"
        text = self.source_lines[line - 1].strip() if 0 < line <= len(self.source_lines) else ""
        return text or f"line {line}"

    def _log_text(self, sec: int, nsec: int, level: str, message: str, name: str, line: int) -> bytes:
        return (_LOG % (sec, nsec, LOG_LEVELS[level], json.dumps(message), json.dumps(name),
                        json.dumps(self.program), int(line))).encode()

    def log(self, t: float, message: str, *, level: str = "info", name: str = "job", line: int = 0) -> None:
        """A job event at ``t`` (s) on ``/log``; ``level`` one of :data:`LOG_LEVELS`."""
        stamp = _ns(t)
        self._add([LOG_TOPIC], np.array([stamp]), [self._log_text(*divmod(stamp, 1_000_000_000), level,
                                                                  message, name, line)], self._tick([t]))

    def add_path(self, poses: np.ndarray) -> None:
        """Collect commanded poses (n, naxes) mm/deg in M for the path drawn by :meth:`finish`."""
        self._path.append(np.asarray(poses, dtype=float))

    def finish(self, t_end: float) -> None:
        """Draw the collected path (if any) and log the end of the job at ``t_end`` (s)."""
        if self._path:
            self.path(np.concatenate(self._path))
            self._path = []
        self.log(t_end, "job end")

    def path(self, poses: np.ndarray, *, t: float = 0.0, max_points: int = 200_000) -> None:
        """The tool path through ``poses`` (n, naxes) mm in M as one line strip (thinned evenly to
        ``max_points``), at log time ``t`` (s; 0 so that it shows from the start)."""
        poses = np.asarray(poses, dtype=float)
        if len(poses) > max_points:
            poses = poses[np.linspace(0, len(poses) - 1, max_points).round().astype(int)]
        stamp = _ns(t)
        identity = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
        line = {"type": 0, "pose": identity, "thickness": 2.0, "scale_invariant": True, "points": [],
                "color": {"r": 0.1, "g": 0.6, "b": 1.0, "a": 1.0}, "colors": [], "indices": []}
        entity = {"timestamp": {"sec": stamp // 1_000_000_000, "nsec": stamp % 1_000_000_000},
                  "frame_id": FRAME, "id": "tool_path", "lifetime": {"sec": 0, "nsec": 0},
                  "frame_locked": True, "metadata": [{"key": "program", "value": self.program}],
                  "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [line],
                  "triangles": [], "texts": [], "models": []}
        # The points (most of the message) go in by one format operation; the last '"points": []' is
        # the line's (nothing after it holds text of the program).
        head, points, tail = json.dumps({"deletions": [], "entities": [entity]}).rpartition('"points": ')
        xyz = tip_positions(poses, self.axes)
        strip = b", ".join(_POINT.fill(xyz))
        self._add([PATH_TOPIC], np.array([stamp]),
                  [(head + points + "[").encode() + strip + ("]" + tail[len("[]"):]).encode()],
                  self._tick([t]))


def write_viewing(writer: McapWriter | Writer, machine, t: np.ndarray, q: np.ndarray, qd: np.ndarray,
                  qdd: np.ndarray, *, poses: np.ndarray | None = None, lines: np.ndarray | None = None,
                  path: np.ndarray | None = None, program: str = "", source_lines: Sequence[str] = (),
                  servo_rate: float | None = None, rate: float = VIEW_RATE) -> ViewingChannels:
    """Every viewing channel of a whole job at once on an open ``writer``: ``t`` (n,) s; ``q``, ``qd``,
    ``qdd`` (n, nj); ``poses`` (n, naxes) mm/deg in M (forward kinematics of ``q`` when None);
    ``lines`` (n,) the G-code line of each sample; ``path`` the commanded poses to draw (the decimated
    tool poses when None)."""
    if servo_rate is None:
        servo_rate = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else VIEW_RATE
    view = ViewingChannels(writer, machine.joint_names, servo_rate, machine=machine, rate=rate,
                           program=program, source_lines=source_lines)
    if poses is None:
        poses = machine.forward(q, check=False)
    t0, t1 = (float(t[0]), float(t[-1])) if len(t) else (0.0, 0.0)
    view.log(t0, f"job start: {program} on {machine.name}")
    view.write(t, q, qd, qdd, poses=poses)
    if lines is not None:
        view.gcode_lines(t, lines)
    view.add_path(poses[::view.step] if path is None else path)
    view.finish(t1)
    return view


def add_viewing(src: str | os.PathLike, dst: str | os.PathLike, *, rate: float = VIEW_RATE) -> Path:
    """Copy the posted file ``src`` to ``dst`` (atomically) with the viewing channels added: tool poses by
    seeded forward kinematics (the tip of the tool in use, G43 included), the G-code line of every
    sample from the rebuilt path, the commanded path as drawn. Every record of ``src`` is kept as it
    was."""
    from modpkm_cnc.output.export import atomic_write
    from modpkm_cnc.output.mcap_writer import ZSTD_LEVEL
    from modpkm_cnc.output.verify import replay

    rp = replay(src)
    rec = rp.rec
    lines = np.zeros(rec.t.size, dtype=int)
    for i, run in enumerate(rp.runs):
        sel = rp.located.run == i
        lines[sel] = run.line_at(rp.located.s[sel])
    commanded = [r.evaluate(np.linspace(0.0, r.length, int(r.length / 0.5) + 2)) + rec.origin
                 for r in rp.runs]  # every 0.5 mm
    try:
        with open(src, "rb") as f_in, atomic_write(dst, "wb", (src,)) as f_out:
            reader = make_reader(f_in)
            header = reader.get_header()
            writer = McapWriter(f_out, level=ZSTD_LEVEL)  # as post writes its files
            writer.start(profile=header.profile, library=header.library)
            _copy_messages(reader, writer)
            write_viewing(writer, rec.machine, rec.t, rec.q, rec.qd, rec.qdd, poses=rp.tips(), lines=lines,
                          path=np.concatenate(commanded) if commanded else None, program=rec.program_name,
                          source_lines=rec.program.splitlines(), servo_rate=rec.servo_rate, rate=rate)
            for m in reader.iter_metadata():
                writer.add_metadata(m.name, dict(m.metadata))
            for att in reader.iter_attachments():
                writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
            writer.finish()
    except (McapError, ValueError) as exc:
        raise ModpkmError(f"{src}: cannot copy: {exc}") from exc
    return Path(dst)


def _copy_messages(reader, writer: McapWriter) -> None:
    """Every schema, channel and message of ``reader`` into ``writer`` (ids remapped), except the
    viewing channels, which are written anew (post already writes them)."""
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    viewing = {JOINT_STATES_TOPIC, TOOL_POSE_TOPIC, TF_TOPIC, PATH_TOPIC, LOG_TOPIC}
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        if channel.topic in viewing:
            continue
        if schema is not None and schema.id not in schemas:
            schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
        if channel.id not in channels:
            channels[channel.id] = writer.register_channel(
                channel.topic, channel.message_encoding, schemas.get(channel.schema_id, 0),
                metadata=dict(channel.metadata))
        writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                           message.sequence)


# The official JSON Schemas of foxglove.JointStates, PoseInFrame, FrameTransform, SceneUpdate and Log
# from the npm package @foxglove/schemas 2.1.0 (MIT licence, (c) Foxglove; see
# tests/data/foxglove/LICENSE.md): json.dumps({name: schema}, separators=(",", ":"), sort_keys=True),
# zlib level 9, base64. tests/test_viewing.py checks that it decodes to the vendored files unchanged.
_SCHEMAS_ZLIB_B64 = (
    "eNrtHV1z2zbyr2A8N1N7TpLtpL1OM5MHJ3ZaXx3bZzvNzLUdCyIhCQ1IsARpSen0v9/ugqBIEZSlOp7znZmHxAaBxWKx37tk/th5"
    "l/JI3KQ8NmOdRjuv/tj5W6CjSMTZzqud70UsUp6JkI0WbJpliXm1vz+R2TQfDWDW/ljPJ0rfifKHvgk/7fR2QmGCVCaZ1DFAOWKZ"
    "g89GIpsJEbNsplkqxiIVcSDYGJEwTMbs5TEzCQ/EgN1MRWVdKMYyhikZjCbaSATNeBwynUrAldPvesw4C6ZShRYimwGqAJSzhMNG"
    "mR0F0AhW2TURYG3BAqSJJCD4WxVMKnDyHeCjLQIWml1gMU11gUMw5fFkCbGK2ypYnuocTiAz40D9Ev8Sn8x5lChhXuEvffYRjmDp"
    "UCC8O3992GOL1wc99vn1wR4RQYawj8wWSzRg1sFyVo/NXh/u9ZAQWgLmPFuZsIe0X8Uv4onBI6/uWEyt0fQeZF9UkOXsu4N+KCap"
    "qJCtoAXC/dznc2lWEBx8e/AtnoJ+aJzkcPOT9GnuyzVHAf5NUp2INJPCoEAQpFt6eCtDHKnz9zlu0bxfgJMtEgETTJbKeLLzJwCm"
    "jTaEVcXKB8wRrwnlquRGHSU6Jma1MEuJ6gFXJ6kwyDjxZBN29dCqQapZE5cZu+MqrxwgzqORSPEA8+bsefvsRXP2on325+bsz22z"
    "kZbi91ymAm7kZ0ALN0MQPTjQrzBdZgrnOy03+FcOSjGNEWwJTI9+E0GGW2cSlFkGUtxE4cY9IgKXWneVjLERAf4bgSREOWjl79yf"
    "3k4kYzt2UG4NgiAm9thu4ZpJfy4PhJh6T7AUYc8ZKvK9FX+VervJXF85FbiZRHoZp8RlY+ZZu8LLQGtWtDKRj4F+AkLr9GWT9itQ"
    "lqzU1B29VcVUv7eKfvBhsGL3PUzwT1Sw1wDC0vyLuwVoNg2Ct3bbCGKi33BXg3qdswnYXGAH6WMBO695R4S1hWtgkcxE5Jm1ujew"
    "qBJ2b7abijutcnyWsiSVJgIqBntNFHgQCIWE8IqJRaQ6Z8CueLhvfskPDkYvGJCdlTvZ0/RYVHtcbl48H/j4VIxhata2v33KduHv"
    "gA4EbPd7LvYG7Dzyo3C++dYxmoCWjeM2C1gogbZ17jkRSwJ7thBKgAI2m6N6J5QOwENq29Y9L+6o9XY23XFFjokaPjFcCplXD9sB"
    "nqZ8sZVlmTpmLgXhKRmYNUquEOv1pDI+Wp3pySNFL0pPgN+M4ZOmwzOWyiMC72C0TQCUAF5rLgH0mX3U2wELczEGyoDrqWOTEZHr"
    "sz/En2I9iwk1t8oR7MP5j+cXH89hr3L94er6YzHKJ97VxydvPnxfXftide1pPNbepafn7y6qK1+urvzIwWeK/ft+PLo6Pz2v7fz1"
    "6vqTNAXp860+ubq6uKqu/WZ17TueceVd++7o5uhs508fy8GlnNFsvDeIPz3XBqPMCr1zXYgl7hMjx09ePlgyW4N7/Cr3MtUBrEH9"
    "HutQtCrfTfXHOo5/sqrD3esS8YIMxYXQBbbcsk+hXGojTmPykx4rLeKwB0hg9wQZFw7+MeHAyATVUiTVDElTFbUGlXQGvNcKODRj"
    "uGVbMqXFdvuYD8GsQ6wKtbF6GUqxUMSagoVqILoOcBdtrnWoLskDKKla3vQ6kj6byKokW6/Gnz6QyOAPifMTu/5/RI1WwklCvI0i"
    "TjV6CHMdgIL8kITo1T6K5oxZTtBdQpayn0BYFkqTKL4A+JT2RTZHXBrUDyEoQ2Ce0JCQX0KEHWiyaA8m38LxUHtmmNLGfDIECOJO"
    "6tyoBUvykZJmChg5kA1kfCr7lDK6YwluxWwqgymLcpMxCDrgRzlmQ6T5kEnDhu+Pbt7+AJ7T7enxcPAQo4+EdHQZsIsYkKf9UHeU"
    "5BA8VYhUNuXo7QACJXg2k0qxUQFEhIOnl9aigQYRYBTP784OMTv9A9cJuBfZkftd8mM6tWXHuTRZSbYF09YxNGiFM51A3Ajky9iU"
    "F/WMVN/JEDhkKMNhxTGt3Ow9zjztzIH69Z3xwhp7VzY4Omvxe0kGTgj544IqSKW1eoOI20Nm3hDiJgFvKTMbiCkPQ+sygQYI1ojr"
    "EbuTJodgAPBAtVRXFQMG2qW4t4gvkJ/JNBm4H2CSKFeZTBRemowkFoVMIaBIfjPlqVjSe9zwuzxJJIhpZj4scbyyy7rzlLPqOVeO"
    "ZRWA0ixoaKVTnx6DYacJ/Cu5Z3uVTLn1dcrq3gF5k4c+4z9qQniDSzcGMGkC+D7FNRtD8Bz9Cm53w/UrIpDuIEp4rh5Qx8f6RFYf"
    "s08FD29DySmX1cTpuHhSuxGGi3yHImBKxJNs6gkqaXwzQK1Ofi13TzC+ArnjUvnqsOWcATt1xcnqlEhgam+JTWLTvkUI/fc5WPJU"
    "kB4edPFEF088i3gCrMc421oh0CofWSy4bVRCC6jmSRH9GvgG8nWFtKrreoUJ8lGHDN+ls2ibOAlBPvJ5CG9h+IEGlCFo61QEGY8n"
    "ueJF9v8v2VSE1pnUxzSpmxkv8PMqYkR33GLCvDfW2Z/O/vxf2h/52SM81zBaFxWlMcDkGPNAuPmsSU6GEMm2zqKhIdrOoC2UjEOR"
    "+oxa8ejBhq2A04MoWOGCoDKEbQJpHgeUqAu0J3820lmmo1sTcF/58wCb7Kjnocwrrbgubi+IICwoNgbpZbsRyPLnPZfWKx4Va0bY"
    "IYjYj/TcxxMbWeBi384KPzkr7Bi7zRIXz2277VjxjFhm1+wxzLnAVSYC2CMgF63gH9tJ2gWQnQHvDLhH79bU6XOhOgzo5IsYLoDj"
    "rBafV6wWjm9ksta6EzULW0V6radRYLeVt7FN34CvvmTXKx18Eh4YH6cCKJEuy3QLZqY6VyH7JERCLz/A0lK12gaauXBN57tjrozY"
    "Q5dkrJXSMzuDnplEBFgio2Lf0B1jyLgBsMWLHauvbtRgg5Mj9pZHGmmtBI/xTPeU5LB7YnmgATtyR6MSWFGBAEu2QAcM5rbWgWb0"
    "woQbw/qPt4Sn5FhQUWtdGkfikarnHZblmSEYyXFW1hKbd4FufQ78hk2NXKlFUcgMB+zfItWFByHRvmL7nQcAzOdwC3fSyJESLIeH"
    "Cm9BGkcOKs48XmlwTTkwzFPeVnDCpiDT0tb1QBfbiJQKcGOX3AZPOoZtbfHbbrxhFulaK4meuKIGXpYXrUJ4DbMpMC1BG7DTSaxT"
    "FIcxG9JkQyXiWMd9ESXAqJ3b+5huryW5x+0Rad++rWRnsF24oPJSera0P+V3lcqhzZuiJhta5hlS/3krE1rWAAG8+v7NEfIGSHJ3"
    "2Y952atWlJSjT5Wc2gdwOYUJcjdKOJZyyjPQ9iPsNieQplfo6oDHqJ1zrD9jkftOgyYI80ShKiZFUy4MecbpRbzTMdOgkzKrcwsu"
    "Q8dgjgvIRoEL7sBiRAVaIhRjniscBVZEowVjSCqgLBbJYW9rbxcI4+eDHgNXaTAY9Nh5//DXUh0VZGC7MzD6gp0jFBwvWmRBGZbH"
    "d20Pdc5er+xXqZ60vAVyWbxFQqkq3J+aP9dpcZLPFQ3+kABFp+D4YYtSxa/f1GneaG2L+7zB2q0caaLky00kwB/1X5Rv1ZLFqzlk"
    "K92tXZzexenPI07HQO5Wxnc8lTzOWmwGedqzInwaZmANPoEAWZeOF4EMBot4LbAY7V4Cg8oUgQ3lcWsx0kynKqzoCEMmiLAxNhQJ"
    "JcQLViB1ZANeEMyUuzjMGyyVqLX40cvnnjv19+Qdp3xGrFc61xW317nO9/fkvS09blwDHvkEG77MK0aB/mH/RWHCduP+4V4/rrTG"
    "nZ2en9xe31ydXq5tvXurqDEs0Wox0XEb3B6L+werwM8uLi7vec8mlGAgsVPNh/2L/sse+7r/DW3VAH56fdPySguA8vfy2f69IgtR"
    "vbNVdi3NrktFlK7v0g1q23qrzEQkMo5OjcdghyEJIdAGuALca9dC6ZaA62x0IKmCUQbZLlz/USyM9brRBYrl77lY611/EgsLBLMV"
    "FcBOT9c1IcxuAoEtfYG9hdCY/VPdALj5Kzf2iWBaED56w54E6JLLjVzYSEN47iHAexx/aDQMhoPg0+tRTGkeUh4GtAw4uGKOdgou"
    "88PVmXVZRyLECXT7XypItvtjcAzUSVPgl1uaTRoVVWYXHz9qyOREGRReBnxxEgcak6NoTLgR//i60ed/4tiAbg570ikbOcxTNUQ2"
    "GSLEYSWHtcx0MIiBisfVDEiPDSMRSn5r++edDsB3z4FlXILLpnGLtnDKAmNk5ZPfJbAmjX9+jw8Jzq+77l2HEF9SQw4bRPozBGJ8"
    "oNPJvoj7H673Qx2Y/Y9itP/Dzc3l/htuZGBu9fiWfn1/+v6ENjJ7iJWokYbtisFkAGfDX/YnKhv3R2Dh08Vwb8Cuitsjzi9JUmpM"
    "CdZH8LAkLJC5kA5TRHTgpKekWt1xCBJdQgWQlz51QVuTHbbySg4HCXA9t+vEdIkq5lYj9G4l+CVLahQZZPstCdAnlnG8Xst94Yol"
    "bBeudOFKF654i2XXOIwVsMwaXJ4kauHqLFZ6nm+rUG8H9GNzZ/RvyHmmb+Loiku0lXW71zV0tcRaxbChji2SNStWWGnfWckN3Mp/"
    "NwkmAX0v79CDBxdYLBT0F7GHyWj70uLWbbkWTuf7PbWWoOJ+WxqCWm6tM8KdEX5mvT27rkllb1Vyuk7d7Tp1rV3aysZlYu4rQN3A"
    "8EPtG4Jmio/oqyYr/bcQOo40T+9puCEIZYcGxlQZ1t+MGFTYcFhtsuFqxhfG9jVV07/trTKbWFjEo7Ovj2lfxzrObv064p3G74CR"
    "opgKOZnSZ/ZA+mxWGW8Ibmfvr78KWjfaxHIjPW8z2/j83ndCCYg0xdNlXD9f9BPFY+sTjJWeGZtC7M/Rmf77vGv17dyBroTYVkIs"
    "dcQTLCGigfAa0U1D3aVFrCpDX/HKxb60p4/muO12PsAWX1ixeu8JfvEXqDNRvmD9pngE9sJkD2+KtJ8KdtuRz8FMnlqPQyrbHblE"
    "50sVf8yUJ12L5FNukbwDmot5tUey1Dxdj2TXI9n1SH7hHsmfkOsD++2kUl86vYu0AMcPdDdSiKO7QOrf6m78/ynY7kGfOl1e9l0X"
    "yl7XYflf7bBcWtWubNmFSM87RPJHCX+tcc15wGegAbcIDDb7yCb9Vb7gtfI6XaUHruc+Fec+eLOsr1W/GOBeaaq69C5LWbZ43fOF"
    "vq2PtvycZuWTfa2bFF8GbV7ZfwBDY7N4"
)
