"""Viewing-channel benchmark: this tree's ``ViewingChannels`` against those of a git revision, side by side.

    python benchmarks/viewing.py [--program ../shared/gcode-corpus/cam3/openvoronoi_vcarve.ngc]
                                 [--machine biglide3] [--against main] [--repeat 3] [-o FILE.md]

The peer is ``modpkm_cnc/output/viewing.py`` as of ``--against`` (``git show``), imported beside this
tree's. Measured, alternating peer and this tree, medians over ``--repeat`` runs of CPU time
(``time.process_time``, the machine is shared):

- **viewing alone**: the program's posted joint stream fed to ``ViewingChannels`` in blocks as ``post``
  does (forward kinematics of the kept samples, the G-code line of every sample, the drawn path), on a
  writer to memory.
- **whole post**: ``post`` of the program (origin from ``fit_origin``) with either ``ViewingChannels``.

Every message of both (viewing alone, and all of the posted files) is checked to be equal byte for byte.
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
from pathlib import Path

# Run as a script: this tree's package first on sys.path (not an installed one), this folder off it.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
REPO = _HERE.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap.writer import Writer  # noqa: E402

from modpkm_cnc.output.verify import replay  # noqa: E402
from modpkm_cnc.output.viewing import ViewingChannels  # noqa: E402
from modpkm_cnc.planning.post import PostOptions, fit_origin  # noqa: E402

POST = sys.modules["modpkm_cnc.planning.post"]  # the module (the package exports the function as post)
DEFAULT = REPO / ".." / "shared" / "gcode-corpus" / "cam3" / "openvoronoi_vcarve.ngc"
BLOCK = 7_000  # samples per write, about a run of the program as post samples it


def peer_viewing(rev: str, folder: Path):
    """``modpkm_cnc/output/viewing.py`` of git revision ``rev`` as a module."""
    text = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:modpkm_cnc/output/viewing.py"],
                          check=True, capture_output=True, text=True).stdout
    path = folder / "viewing_peer.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("viewing_peer", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def cpu(fn) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def view_job(cls, job) -> bytes:
    """The viewing channels of a replayed job as ``post`` writes them, into an in-memory MCAP file."""
    rp, lines, program = job
    rec = rp.rec
    out = io.BytesIO()
    w = Writer(out)
    w.start()
    view = cls(w, rec.machine.joint_names, rec.servo_rate, machine=rec.machine, program=rec.program_name,
               source_lines=program)
    view.log(0.0, "job start")
    for a in range(0, rec.t.size, BLOCK):
        sl = slice(a, a + BLOCK)
        view.write(rec.t[sl], rec.q[sl], rec.qd[sl], rec.qdd[sl])
        view.gcode_lines(rec.t[sl], lines[sl])
        view.add_path(rp.poses[sl][::100])
    view.finish(float(rec.t[-1]))
    w.finish()
    return out.getvalue()


def messages(data: bytes) -> list[tuple]:
    return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, c, m in make_reader(io.BytesIO(data)).iter_messages(log_time_order=False)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--program", type=Path, default=DEFAULT)
    ap.add_argument("--machine", default="biglide3")
    ap.add_argument("--against", default="main", help="git revision of the peer (main)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("-o", "--output", type=Path)
    args = ap.parse_args()
    options = PostOptions(origin=fit_origin(args.program, args.machine))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        peer = peer_viewing(args.against, folder)
        classes = {args.against: peer.ViewingChannels, "this tree": ViewingChannels}
        posted = folder / "job.mcap"
        summary = POST.post(args.program, args.machine, posted, options=options)
        rp = replay(posted)
        lines = np.zeros(rp.rec.t.size, dtype=int)
        for i, run in enumerate(rp.runs):
            sel = rp.located.run == i
            lines[sel] = run.line_at(rp.located.s[sel])
        job = (rp, lines, rp.rec.program.splitlines())

        out = {label: messages(view_job(cls, job)) for label, cls in classes.items()}
        same = out[args.against] == out["this tree"]
        alone: dict[str, list[float]] = {label: [] for label in classes}
        whole: dict[str, list[float]] = {label: [] for label in classes}
        for _ in range(args.repeat):
            for label, cls in classes.items():
                alone[label].append(cpu(lambda cls=cls: view_job(cls, job)))
        for _ in range(args.repeat):
            for label, cls in classes.items():
                POST.ViewingChannels = cls
                try:
                    whole[label].append(cpu(lambda label=label: POST.post(
                        args.program, args.machine, folder / f"{label}.mcap", options=options)))
                finally:
                    POST.ViewingChannels = ViewingChannels
        files = [messages((folder / f"{label}.mcap").read_bytes()) for label in classes]
        same = same and files[0] == files[1]

    def row(name: str, times: dict[str, list[float]]) -> str:
        a, b = (statistics.median(times[label]) for label in classes)
        return f"| {name} | {a:.2f} | {b:.2f} | {a / b:.1f}× |"

    n_msgs = len(out["this tree"])
    table = [
        f"`{args.program.name}` on {args.machine}: {summary.samples:,} samples, {n_msgs:,} viewing "
        f"messages (these and the posted files' equal to {args.against}'s byte for byte: "
        f"{'yes' if same else 'NO'}); CPU s, median of "
        f"{args.repeat}.",
        "",
        f"| stage | {args.against} | this tree | speed-up |",
        "|---|---:|---:|---:|",
        row("viewing channels alone", alone),
        row("whole post", whole),
    ]
    text = "\n".join(table) + "\n"
    print(text)
    if args.output:
        args.output.write_text(text)
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
