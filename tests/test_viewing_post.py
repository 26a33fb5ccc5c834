"""The wiring proposed for ``post``: the viewing channels written on the JointStreamWriter's own mcap
writer while the stream is written block by block; the file stays a valid, verifiable job."""

from __future__ import annotations

import json

import numpy as np
from mcap.reader import make_reader
from test_verify_support import posted

from modpkm_cnc.output import JointStreamWriter, read_attachments, read_metadata
from modpkm_cnc.output.verify import replay, verify
from modpkm_cnc.output.viewing import ViewingChannels


def test_viewing_written_alongside_the_stream(tmp_path):
    rp = replay(posted())
    rec, mach = rp.rec, rp.rec.machine
    meta, atts = read_metadata(posted()), read_attachments(posted())
    lines = np.zeros(rec.t.size, dtype=int)
    for i, run in enumerate(rp.runs):
        sel = rp.located.run == i
        lines[sel] = run.line_at(rp.located.s[sel])
    out = tmp_path / "wired.mcap"
    with JointStreamWriter(out, mach.joint_names, rec.servo_rate, job=meta["modpkm.job"]) as w:
        view = ViewingChannels(w._writer, mach.joint_names, rec.servo_rate, machine=mach,
                               program=rec.program_name, source_lines=rec.program.splitlines())
        view.log(0.0, "job start")
        for a in range(0, rec.t.size, 777):  # blocks as the planner's sampler emits them
            sl = slice(a, a + 777)
            w.write(rec.q[sl], rec.qd[sl], rec.qdd[sl])
            view.write(rec.t[sl], rec.q[sl], rec.qd[sl], rec.qdd[sl])
            view.gcode_lines(rec.t[sl], lines[sl])
        for run in rp.runs:
            view.add_path(run.evaluate(np.linspace(0, run.length, 50)) + rec.origin)
        view.finish(float(rec.t[-1]))
        for name, (media, data) in atts.items():
            w.attach(name, data, media)
        w.finish(meta["modpkm.summary"])
    assert verify(out).ok
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
    assert counts["/joint_states"] == counts["/tool_pose"] == counts["/tf"] == -(-rec.t.size // 20)
    assert counts["/tool_path"] == 1 and counts["/log"] >= 7
    with open(out, "rb") as f:
        poses = [json.loads(m.data)["pose"]["position"] for _, _, m in
                 make_reader(f).iter_messages(topics=["/tool_pose"])]
    # unseeded forward kinematics of the kept samples (what post would write) is the seeded one
    tip = np.array([[p[c] for c in "xyz"] for p in poses]) * 1000.0
    np.testing.assert_allclose(tip, rp.poses[::20, :3], rtol=0, atol=5e-7)  # mm: written to 1e-9 m
