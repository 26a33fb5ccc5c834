"""Output-side benchmark of ``post``: this tree's sampling and writers against those of a git revision.

    python benchmarks/output.py [--against main] [--repeat 5] [--machine biglide3] [-o FILE.md]

The per-sample side of ``post`` is ``sample_run`` (servo-rate samples, post-checked), the joint
stream (``JointStreamWriter``), the Foxglove viewing channels (``ViewingChannels``: 50 Hz poses and
joint states, a log message per executed G-code line, the drawn path) and the clock that feeds both
(``_Clock``: hold samples, peaks). The peer is ``modpkm_cnc/planning/sampling.py``,
``modpkm_cnc/output/mcap_writer.py``, ``modpkm_cnc/output/viewing.py`` and the ``_Clock`` of
``modpkm_cnc/planning/post.py`` as of ``--against`` (``git show``), put into ``post`` in place of this
tree's; everything else (interpreting, planning) is shared. Each program is posted alternately with the
peer and with this tree, ``--repeat`` times, after one warm-up post each; printed are medians of CPU
seconds (``time.process_time``, the machine is shared) of the output side (time inside ``sample_run``,
the clock's writes to both writers, ``gcode_lines`` and the two finishes) and of the whole post.
Programs (origin from ``fit_origin``): ``vcarve_cereal.ngc`` (long lines),
``fusion_3018_adaptive_slot.nc`` (short lines) and the first 4000 lines of ``cameo_iso_nnumbered.nc``
(long runs, 2.4 M samples; the whole program is 11.6 M samples, 40 s a post).

Every message (topic, log time, publish time, sequence, data), the metadata (less the compute time
and the output's name) and the attachments' data of the two posted files are checked to be equal.

A second table: µs per message of ``McapWriter.add_messages`` (blocks of 1 to 1000 messages on two
channels, interleaved, as ``/tool_pose`` and ``/tf``) against one ``mcap.writer.Writer.add_message``
each, 100,000 messages of ~250 bytes, chunks compressed as they fill (the same work on both sides; the
last chunk and the summary are not timed); the two files are checked to be equal byte for byte.
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from collections import Counter
from pathlib import Path

# Run as a script: this tree's package first on sys.path (not an installed one), this folder off it.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
REPO = _HERE.parent
sys.path.insert(0, str(REPO))

import zstandard  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap.writer import Writer  # noqa: E402

from modpkm_cnc.output import mcap_writer, viewing  # noqa: E402
from modpkm_cnc.output.mcap_file import McapWriter  # noqa: E402
from modpkm_cnc.planning import sampling  # noqa: E402
from modpkm_cnc.planning.post import PostOptions, fit_origin  # noqa: E402

POST = sys.modules["modpkm_cnc.planning.post"]  # the module (the package exports the function as post)
CAM3 = REPO / ".." / "shared" / "gcode-corpus" / "cam3"
PROGRAMS = (("vcarve_cereal.ngc", None), ("fusion_3018_adaptive_slot.nc", None),
            ("cameo_iso_nnumbered.nc", 4000))
SOURCES = {"sampling": "modpkm_cnc/planning/sampling.py", "mcap_writer": "modpkm_cnc/output/mcap_writer.py",
           "viewing": "modpkm_cnc/output/viewing.py", "post": "modpkm_cnc/planning/post.py"}


def peer_module(rev: str, name: str, folder: Path):
    """The file of module ``name`` (:data:`SOURCES`) at git revision ``rev``, imported as a module."""
    text = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{SOURCES[name]}"], check=True,
                          capture_output=True, text=True).stdout
    path = folder / f"{name}_peer.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location(f"{name}_peer", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _timed(fn, acc: Counter):
    def call(*args, **kwargs):
        start = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            acc["output"] += time.process_time() - start
    return call


def _timed_iter(fn, acc: Counter):
    def call(*args, **kwargs):
        it = fn(*args, **kwargs)
        while True:
            start = time.process_time()
            try:
                item = next(it)
            except StopIteration:
                return
            finally:
                acc["output"] += time.process_time() - start
            yield item
    return call


class Side:
    """One implementation of the output side, put into ``post`` while posting; CPU seconds in ``acc``."""

    def __init__(self, machine: str, sample_run, writer_cls, view_cls, clock_cls) -> None:
        self.machine = machine
        self.acc: Counter = Counter()
        self.sample_run = _timed_iter(sample_run, self.acc)
        self.writer_cls = type("JointStreamWriter", (writer_cls,),
                               {"finish": _timed(writer_cls.finish, self.acc)})
        self.view_cls = type("ViewingChannels", (view_cls,),
                             {m: _timed(getattr(view_cls, m), self.acc) for m in ("gcode_lines", "finish")})
        # the clock's writes hold both writers' per-sample work (and the peaks it keeps)
        self.clock_cls = type("_Clock", (clock_cls,), {"_emit": _timed(clock_cls._emit, self.acc)})

    def post(self, program: Path, text: str, output: Path, options: PostOptions) -> tuple[float, float, int]:
        """(output-side, whole post) CPU seconds of one post, and its samples."""
        saved = POST.sample_run, POST.JointStreamWriter, POST.ViewingChannels, POST._Clock
        POST.sample_run, POST.JointStreamWriter, POST.ViewingChannels, POST._Clock = (
            self.sample_run, self.writer_cls, self.view_cls, self.clock_cls)
        try:
            self.acc.clear()
            start = time.process_time()
            summary = POST.post(program, self.machine, output, text=text, options=options)
            return self.acc["output"], time.process_time() - start, summary.samples
        finally:
            POST.sample_run, POST.JointStreamWriter, POST.ViewingChannels, POST._Clock = saved


def content(path: Path) -> tuple:
    """What must not change: every message, the metadata (less the compute time and the output's
    name), the attachments' data."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                    for _, c, m in reader.iter_messages(log_time_order=False)]
    with open(path, "rb") as f:
        reader = make_reader(io.BytesIO(f.read()))
        metadata = [(m.name, {k: v for k, v in m.metadata.items() if k not in ("compute_time_s", "output")})
                    for m in reader.iter_metadata()]
        attachments = [(a.name, a.media_type, a.data) for a in reader.iter_attachments()]
    return messages, metadata, attachments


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
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("-o", "--output", type=Path)
    args = ap.parse_args()
    rows, same_all = [], True
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        peer = {name: peer_module(args.against, name, folder) for name in SOURCES}
        sides = {args.against: Side(args.machine, peer["sampling"].sample_run,
                                    peer["mcap_writer"].JointStreamWriter, peer["viewing"].ViewingChannels,
                                    peer["post"]._Clock),
                 "this tree": Side(args.machine, sampling.sample_run, mcap_writer.JointStreamWriter,
                                   viewing.ViewingChannels, POST._Clock)}
        for name, first_lines in PROGRAMS:
            program = CAM3 / name
            text = program.read_text(errors="replace")
            if first_lines is not None:
                text = "\n".join(text.splitlines()[:first_lines] + ["M2", ""])
            options = PostOptions(origin=fit_origin(program, args.machine, text=text))
            out: dict[str, list[float]] = {label: [] for label in sides}
            whole: dict[str, list[float]] = {label: [] for label in sides}
            for rep in range(args.repeat + 1):  # the first round warms up
                for label, side in sides.items():
                    o, w, samples = side.post(program, text, folder / f"{label}.mcap", options)
                    if rep:
                        out[label].append(o)
                        whole[label].append(w)
            same = content(folder / f"{args.against}.mcap") == content(folder / "this tree.mcap")
            same_all = same_all and same
            a, b = (statistics.median(out[label]) for label in sides)
            wa, wb = (statistics.median(whole[label]) for label in sides)
            shown = name if first_lines is None else f"{name} (first {first_lines} lines)"
            rows.append(f"| `{shown}` | {samples:,} | {a:.2f} | {b:.2f} | "
                        f"{a / b:.2f}× | {wa:.2f} | {wb:.2f} | {'yes' if same else 'NO'} |")
    table = [
        f"Output side of `post` on {args.machine} ({args.against} vs this tree): CPU s, median of "
        f"{args.repeat}, alternating.",
        "",
        f"| program | samples | output {args.against} | output this tree | speed-up | post {args.against} "
        "| post this tree | same file content |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
        *rows,
        "",
        f"MCAP messages: µs per message (CPU), median of {args.repeat}.",
        "",
        *message_table(args.repeat),
    ]
    text = "\n".join(table) + "\n"
    print(text)
    if args.output:
        args.output.write_text(text)
    if not same_all or "| NO |" in text:
        sys.exit(1)


if __name__ == "__main__":
    main()
