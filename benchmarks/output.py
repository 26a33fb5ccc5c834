"""End-to-end ``post`` of this tree against a git revision, side by side, and the MCAP message path.

    python benchmarks/output.py [--against main] [--repeat 3] [--machine biglide3] [--jobs N] [-o FILE.md]

The revision's tree comes from ``git archive`` into a temporary folder; each post runs in a fresh
subprocess of either tree (one warm-up post, then ``--repeat`` timed), alternating between the trees,
on the same programs and options (origin from ``fit_origin``):

- **CPU s, one process** (``planners=1``): the machine is shared, so this is the cost measure; CPU of
  the posting process;
- **wall s, N processes** (``planners=--jobs``, default one per CPU): what a user waits for, with the
  planner processes' CPU counted in "CPU s, N processes".

Printed are medians, G-code lines per second and whether the two trees' files have the same joint
stream (every sample, bit for bit) and the same summary (less compute time and output name).

Programs: ``vcarve_cereal.ngc`` and ``openvoronoi_vcarve.ngc`` (long lines: bound by the 1 kHz output),
``fusion_3018_adaptive_slot.nc`` (short lines), ``LHchips4_generic_iso.ngc`` (dense CAM: bound by
planning, one 4228-piece run) and the first 4000 lines of ``cameo_iso_nnumbered.nc`` (long runs, 2.4 M
samples; the whole program is 11.6 M samples).

A second table: µs per message of ``McapWriter.add_messages`` (blocks of 1 to 1000 messages on two
channels, interleaved, as ``/tool_pose`` and ``/tf``) against one ``mcap.writer.Writer.add_message``
each, 100,000 messages of ~250 bytes, chunks compressed as they fill (the same work on both sides; the
last chunk and the summary are not timed); the two files are checked to be equal byte for byte.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
import zlib
from pathlib import Path

# Run as a script: this tree's package first on sys.path (not an installed one), this folder off it.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
REPO = _HERE.parent
sys.path.insert(0, str(REPO))

import zstandard  # noqa: E402
from mcap.writer import Writer  # noqa: E402

from modpkm_cnc.output.mcap_file import McapWriter  # noqa: E402

CAM3 = REPO / ".." / "shared" / "gcode-corpus" / "cam3"
PROGRAMS = (("vcarve_cereal.ngc", None), ("openvoronoi_vcarve.ngc", None),
            ("fusion_3018_adaptive_slot.nc", None), ("LHchips4_generic_iso.ngc", None),
            ("cameo_iso_nnumbered.nc", 4000))

# One subprocess: post a program with a tree's package, a warm-up then ``repeat`` timed posts; prints
# {"lines", "samples", "cpu": [...], "wall": [...], "stream": digest of the joint stream, "summary"}.
_POST = r'''
import hashlib, json, os, sys, time
root, program, machine, planners, repeat, out = sys.argv[1:7]
sys.path.insert(0, root)
from modpkm_cnc.planning.post import PostOptions, fit_origin, post
from modpkm_cnc.output import read_joint_stream
text = open(program, errors="replace").read()
if len(sys.argv) > 7:
    text = "\n".join(text.splitlines()[:int(sys.argv[7])] + ["M2", ""])
options = PostOptions(origin=fit_origin(program, machine, text=text))
post(program, machine, out, text=text, options=options, planners=int(planners))
cpu, wall = [], []
for _ in range(int(repeat)):
    before, start = os.times(), time.perf_counter()
    summary = post(program, machine, out, text=text, options=options, planners=int(planners))
    wall.append(time.perf_counter() - start)
    after = os.times()
    cpu.append(sum(after[:4]) - sum(before[:4]))  # user, system, and of the joined planner processes
s = read_joint_stream(out)
digest = hashlib.sha256(b"".join(a.tobytes() for a in (s.t, s.q, s.qd, s.qdd))).hexdigest()
d = summary.to_dict()
d.pop("compute_time_s"), d.pop("output")
print(json.dumps({"lines": summary.lines, "samples": summary.samples, "cpu": cpu, "wall": wall,
                  "stream": digest, "summary": d}))
'''


def peer_tree(rev: str, folder: Path) -> Path:
    """The package and machine files of git revision ``rev`` unpacked under ``folder`` (``git archive``)."""
    data = subprocess.run(["git", "-C", str(REPO), "archive", rev, "modpkm_cnc", "machines"], check=True,
                          capture_output=True).stdout
    root = folder / "peer"
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(root, filter="data")
    return root


def run_post(root: Path, program: Path, machine: str, planners: int, repeat: int, out: Path,
             first_lines: int | None) -> dict:
    args = [sys.executable, "-c", _POST, str(root), str(program), machine, str(planners), str(repeat),
            str(out)]
    if first_lines is not None:
        args.append(str(first_lines))
    done = subprocess.run(args, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"post of {program.name} with {root} failed:\n{done.stderr}")
    return json.loads(done.stdout)


def post_table(args: argparse.Namespace, folder: Path) -> tuple[list[str], bool]:
    trees = {args.against: peer_tree(args.against, folder), "this tree": REPO}
    rows, same_all = [], True
    for name, first_lines in PROGRAMS:
        program = CAM3 / name
        runs: dict[tuple[str, int], list[dict]] = {}
        for _ in range(args.repeat):
            for planners in (1, args.jobs):
                for label, root in trees.items():  # alternating: both trees see the same machine load
                    runs.setdefault((label, planners), []).append(
                        run_post(root, program, args.machine, planners, 1, folder / "out.mcap", first_lines))
        med = {key: (statistics.median(r["cpu"][0] for r in rs), statistics.median(r["wall"][0] for r in rs))
               for key, rs in runs.items()}
        first = {key: rs[0] for key, rs in runs.items()}
        a, b = (first[(label, 1)] for label in trees)
        same = all(first[(label, p)]["stream"] == a["stream"] and first[(label, p)]["summary"] == a["summary"]
                   for label in trees for p in (1, args.jobs))
        same_all = same_all and same
        lines = a["lines"]
        shown = name if first_lines is None else f"{name} (first {first_lines} lines)"
        (ca, _), (cb, _) = med[(args.against, 1)], med[("this tree", 1)]
        (cna, wa), (cnb, wb) = med[(args.against, args.jobs)], med[("this tree", args.jobs)]
        rows.append(f"| `{shown}` | {lines:,} | {b['samples']:,} | {ca:.3f} | {cb:.3f} | {ca / cb:.2f}× | "
                    f"{cna:.3f} | {cnb:.3f} | {wa:.3f} | {wb:.3f} | {wa / wb:.2f}× | "
                    f"{lines / wa:,.0f} → {lines / wb:,.0f} | {'yes' if same else 'NO'} |")
    return [
        f"`post` on {args.machine}, {args.against} against this tree: medians of {args.repeat} posts in "
        f"fresh processes, alternating; CPU s with 1 process, and CPU s and wall s with {args.jobs}.",
        "",
        f"| program | lines | samples | CPU 1 {args.against} | CPU 1 this | speed-up | CPU {args.jobs} "
        f"{args.against} | CPU {args.jobs} this | wall {args.jobs} {args.against} | wall {args.jobs} this | "
        f"speed-up | lines per wall s | same stream and summary |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
        *rows,
    ], same_all


def _messages(n: int) -> tuple[list[int], list[int], list[bytes]]:
    """Channels (1, 2, 1, 2, ...), log times (ns, two messages each 20 ms) and ~250-byte JSON texts."""
    template = (b'{"timestamp": {"sec": %d, "nsec": %d}, "parent_frame_id": "machine", '
                b'"child_frame_id": "tool", "translation": {"x": %r, "y": %r, "z": %r}, '
                b'"rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}')
    texts = [template % (i // 100, i % 100 * 10_000_000, i * 1e-4, i * 2e-4 + 0.1, 0.05 - i * 1e-5)
             for i in range(n)]
    return [1 + i % 2 for i in range(n)], [i // 2 * 20_000_000 for i in range(n)], texts


def _add_time(block: int | None, channels, times, datas) -> tuple[float, bytes]:
    """CPU s of adding the messages (by ``add_messages`` in blocks of ``block``, or one
    ``Writer.add_message`` each when None), and the file."""
    out = io.BytesIO()
    w = Writer(out) if block is None else McapWriter(out)
    w.start()
    for topic in ("/tool_pose", "/tf"):
        w.register_channel(topic, "json", 0)
    seqs = [i // 2 for i in range(len(datas))]
    start = time.process_time()
    if block is None:
        for args in zip(channels, times, datas, times, seqs, strict=True):
            w.add_message(*args)
    else:
        for i in range(0, len(datas), block):
            sl = slice(i, i + block)
            w.add_messages(channels[sl], times[sl], datas[sl], seqs[sl])
    took = time.process_time() - start
    w.finish()
    return took, out.getvalue()


def message_table(repeat: int, n: int = 100_000) -> list[str]:
    """Rows of µs per message of the bulk path against ``Writer.add_message``, medians of ``repeat``."""
    messages = _messages(n)
    rows = ["| messages per add_messages call | add_message µs | add_messages µs | speed-up | same bytes |",
            "|---:|---:|---:|---:|---|"]
    for block in (1, 10, 100, 1000):
        ref, bulk, same = [], [], True
        for _ in range(repeat):
            (a, want), (b, got) = _add_time(None, *messages), _add_time(block, *messages)
            ref.append(a / n * 1e6)
            bulk.append(b / n * 1e6)
            same = same and got == want
        a, b = statistics.median(ref), statistics.median(bulk)
        rows.append(f"| {block} | {a:.2f} | {b:.2f} | {a / b:.1f}× | {'yes' if same else 'NO'} |")
    blob = b"".join(messages[2])
    start = time.process_time()
    zlib.crc32(blob)
    zstandard.compress(blob)
    shared = (time.process_time() - start) / n * 1e6
    return [*rows, "", f"Of each: {shared:.2f} µs compressing the chunks (zstd) and their CRC, the same work "
                       "on both sides."]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", default="main", help="git revision of the peer (main)")
    ap.add_argument("--machine", default="biglide3")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="processes for the wall time")
    ap.add_argument("-o", "--output", type=Path)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        posts, same = post_table(args, Path(tmp))
    table = [*posts, "", f"MCAP messages: µs per message (CPU), median of {args.repeat}.", "",
             *message_table(args.repeat)]
    text = "\n".join(table) + "\n"
    print(text)
    if args.output:
        args.output.write_text(text)
    if not same or "| NO |" in text:
        sys.exit(1)


if __name__ == "__main__":
    main()
