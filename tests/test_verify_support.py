"""Shared helpers of the output-stage tests (no tests here): a real post output, made once per test
session, and a rewriter that builds corrupted copies of it with the plain mcap reader and writer."""

from __future__ import annotations

import atexit
import functools
import json
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from modpkm_cnc.output import iter_joint_batches
from modpkm_cnc.output.mcap_writer import JOINT_TOPIC, joint_batches

# 5 axes: a plunge and its retract on one line (two passes over the same points), blended corners with
# rotation, an arc and a dwell; posts in about two seconds.
SMALL5 = """( test program: 5 axes )
G21 G90 G17 G94
G64 P0.01
G0 Z10
G0 X-20 Y-10 Z2
G1 Z0 F600
G1 X-5 Y-10 A5 B-5 F1500
G1 X10 Y0 A0 B8
G2 X20 Y10 I0 J10
G4 P0.2
G1 X0 Y10 A-5 B0 F2000
G1 Z2 F600
G0 Z10
M2
"""

THREE_AXIS = """( 3 axes )
G21 G90 G17 G94
G64 P0.005
G0 Z5
G0 X-10 Y-10
G1 Z0 F600
G1 X10 Y-10 F1500
G3 X10 Y10 I0 J10
G1 X-10 Y10
G0 Z5
M2
"""



def vcarve_inch() -> str:
    """Inch V-carving in the style of OpenVoronoi's output: a 45° descent in 0.0002 in steps with a null
    move (the point repeated) every third step, then plunges (G0 Z0, a null G1 to the same point, G1
    down) each 0.0025 in beside it, where the descent crosses their line, and rapid retracts up that
    line: every plunge and retract passes 0.06 mm from dozens of the descent's dense path points."""
    out = ["G20 F6", "G64 P0.001", "G0 X0 Y0 Z0", "G0 Z0.1", "G0 X0 Y0", "G0 Z0", "G1 X0 Y0 Z0"]
    for i in range(201):
        x = 0.0002 * i
        out += [f"G1 X{x:.4f} Y0 Z{-x:.4f}"] * (2 if i % 3 == 0 else 1)
    for x in (0.005, 0.010, 0.015, 0.020, 0.025, 0.030, 0.035):
        out += ["G0 Z0.1", f"G0 X{x:.4f} Y0.0025", "G0 Z0", f"G1 X{x:.4f} Y0.0025 Z0", "G1 Z-0.04"]
    return "\n".join([*out, "G0 Z0.1", "M2"]) + "\n"


VCARVE_INCH = vcarve_inch()

@functools.cache
def _folder() -> Path:
    folder = Path(tempfile.mkdtemp(prefix="modpkm-output-tests-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    return folder


@functools.cache
def posted(machine: str = "biglide5", text: str = SMALL5, servo_rate: float = 1000.0) -> Path:
    """A real ``post`` output of ``text`` on ``machine`` (made once; do not modify it)."""
    from modpkm_cnc.planning.post import PostOptions, post

    folder = _folder()
    name = f"{machine}-{abs(hash((text, servo_rate)))}"
    program = folder / f"{name}.ngc"
    program.write_text(text)
    out = folder / f"{name}.mcap"
    post(program, machine, out, options=PostOptions(servo_rate=servo_rate))
    return out


Stream = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def rewrite(src: Path, dst: Path, *, stream: Callable[[Stream], Stream] | None = None,
            drop: tuple[int, ...] = (), repeat: tuple[int, ...] = (),
            metadata: Callable[[str, dict], dict] | None = None,
            attachment: Callable[[str, bytes], bytes] | None = None,
            channel: Callable[[dict], dict] | None = None) -> Path:
    """Copy ``src`` to ``dst`` record by record, changing what the callbacks change: ``stream`` maps
    the whole (t, q, qd, qdd) of the joint stream (re-batched from index 0 as written; the times it
    returns are not stored, sample k being at k / the channel's rate), ``drop`` removes joint-stream
    messages by index and ``repeat`` writes them twice, ``metadata(name, decoded dict)``,
    ``attachment(name, data)`` and ``channel`` (the joint channel's metadata) return replacements."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        records = list(reader.iter_messages(log_time_order=False))
        metas = [(m.name, {k: json.loads(v) for k, v in m.metadata.items()}) for m in reader.iter_metadata()]
        atts = [(a.name, a.media_type, bytes(a.data)) for a in reader.iter_attachments()]
    joint = [(s, c, m) for s, c, m in records if c.topic == JOINT_TOPIC]
    batches = list(iter_joint_batches(src))
    kept = [b for i, b in enumerate(batches) if i not in drop for _ in range(2 if i in repeat else 1)]
    if stream is None:
        parts = [(b.first_index, b.q, b.qd, b.qdd) for b in kept]
    else:
        cat = [np.concatenate([getattr(b, k) for b in kept]).copy() for k in ("t", "q", "qd", "qdd")]
        _, q, qd, qdd = stream(tuple(cat))
        parts = [(i, q[i:i + 1000], qd[i:i + 1000], qdd[i:i + 1000]) for i in range(0, len(q), 1000)]
    schema, chan = joint[0][0], joint[0][1]
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="modpkm-cnc", library="test rewrite")
        sid = w.register_schema(schema.name, schema.encoding, schema.data)
        meta = channel(dict(chan.metadata)) if channel else dict(chan.metadata)
        cid = w.register_channel(JOINT_TOPIC, chan.message_encoding, sid, metadata=meta)
        for index, q, qd, qdd in parts:
            (ns,), (data,), (seq,) = joint_batches(index, q, qd, qdd, float(meta["servo_rate_hz"]), len(q))
            w.add_message(cid, ns, data, ns, seq)
        for name, d in metas:
            d = metadata(name, d) if metadata else d
            w.add_metadata(name, {k: json.dumps(v) for k, v in d.items()})
        for name, media, data in atts:
            w.add_attachment(0, 0, name, media, attachment(name, data) if attachment else data)
        w.finish()
    return dst
