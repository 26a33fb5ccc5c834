"""MCAP benchmark: the batched joint stream against one JSON message per sample, side by side.

    python benchmarks/mcap_stream.py [--samples 200000] [--repeat 5] [-o benchmarks/mcap.md]

Same data for both: a smooth 5-joint stream (position, velocity, acceleration as float64) at 1 kHz.

- **batched** (what ``post`` writes): :class:`~modpkm_cnc.output.JointStreamWriter`, 1000 samples per
  message as packed float64 in protobuf, zstd chunks; read back with ``read_joint_stream``.
- **per-sample JSON** (the baseline of ``notes/mcap.md``): one ``json.dumps`` message per sample
  (``{"t", "q": [...], "qd": [...], "qdd": [...]}``), zstd chunks; read back with ``json.loads`` per
  message into the same arrays.

Also measured on real ``post`` outputs of the sample programs: ``verify`` (FK of every sample, path
rebuild, all checks) and ``view`` (the Foxglove viewing channels at 50 Hz: time and bytes added per
sample of the stream). Times are CPU seconds of this process
(``time.process_time``, the machine is shared), medians over ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would shadow the mcap package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
REPO = _HERE.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap.writer import Writer  # noqa: E402

from modpkm_cnc.output import JointStreamWriter, read_joint_stream  # noqa: E402
from modpkm_cnc.output.verify import verify  # noqa: E402
from modpkm_cnc.output.viewing import add_viewing  # noqa: E402
from modpkm_cnc.planning import post  # noqa: E402

NAMES = ("q1", "q2", "q3", "q4", "q5")
REAL = (("pocket3", "biglide3"), ("contour3", "biglide3"), ("simultaneous4", "biglide4"),
        ("simultaneous5", "biglide5"))


def stream(n: int, rate: float = 1000.0):
    t = np.arange(n) / rate
    w = np.array([0.7, 1.1, 0.3, 1.7, 2.3])
    q = 400.0 + 50.0 * np.sin(np.outer(t, w))
    qd = 50.0 * w * np.cos(np.outer(t, w))
    qdd = -50.0 * w**2 * np.sin(np.outer(t, w))
    return t, q, qd, qdd


def cpu(fn) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def write_batched(path: Path, data) -> None:
    t, q, qd, qdd = data
    with JointStreamWriter(path, NAMES, 1000.0) as w:
        for i in range(0, len(t), 10_000):
            sl = slice(i, i + 10_000)
            w.write(q[sl], qd[sl], qdd[sl])
        w.finish({})


def write_per_sample(path: Path, data) -> None:
    t, q, qd, qdd = data
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="modpkm-cnc", library="benchmark")
        sid = w.register_schema("modpkm.JointSample", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/joint_sample", "json", sid)
        for i in range(0, len(t), 10_000):  # rows as Python lists once per block, not per value
            sl = slice(i, i + 10_000)
            for k, (tk, a, b, c) in enumerate(zip(t[sl].tolist(), q[sl].tolist(), qd[sl].tolist(),
                                                  qdd[sl].tolist(), strict=True)):
                ns = round(tk * 1e9)
                w.add_message(cid, ns, json.dumps({"t": tk, "q": a, "qd": b, "qdd": c}).encode(), ns, i + k)
        w.finish()


def read_per_sample(path: Path):
    rows = []
    with open(path, "rb") as f:
        for _, _, m in make_reader(f).iter_messages():
            d = json.loads(m.data)
            rows.append([d["t"], *d["q"], *d["qd"], *d["qdd"]])
    return np.array(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("-o", "--output", type=Path)
    args = ap.parse_args()
    n = args.samples
    data = stream(n)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        batched, single = folder / "batched.mcap", folder / "single.mcap"
        results = {}
        for label, path, write, read in (
            ("batched (JointStreamWriter, 1000 / message)", batched, write_batched, read_joint_stream),
            ("per-sample JSON (json.dumps per sample)", single, write_per_sample, read_per_sample),
        ):
            w = statistics.median(cpu(lambda path=path, write=write: write(path, data))
                                  for _ in range(args.repeat))
            r = statistics.median(cpu(lambda path=path, read=read: read(path)) for _ in range(args.repeat))
            results[label] = (n / w, n / r, path.stat().st_size / n)
        got = read_joint_stream(batched)
        assert np.array_equal(got.q, data[1]) and np.allclose(read_per_sample(single)[:, 1:6], data[1])
        base = results["per-sample JSON (json.dumps per sample)"]
        for label, (w, r, b) in results.items():
            rows.append(f"| {label} | {w / 1e3:,.0f} k | {r / 1e3:,.0f} k | {b:.1f} | "
                        f"{w / base[0]:.1f}× / {r / base[1]:.1f}× |")

        real_rows = []
        for name, machine in REAL:
            real = folder / f"{name}.mcap"
            post(REPO / "gcode_samples" / f"{name}.ngc", machine, real)
            samples = read_joint_stream(real).t.size
            v = statistics.median(cpu(lambda real=real: verify(real)) for _ in range(args.repeat))
            viewed = folder / f"{name}.view.mcap"
            a = statistics.median(cpu(lambda real=real, viewed=viewed: add_viewing(real, viewed))
                                  for _ in range(args.repeat))
            extra = (viewed.stat().st_size - real.stat().st_size) / samples
            size = real.stat().st_size / samples
            real_rows.append(f"| {name}.ngc on {machine} | {samples:,} | {size:.1f} | "
                             f"{samples / v / 1e3:,.0f} k ({v:.2f} s) | {samples / a / 1e3:,.0f} k | "
                             f"+{extra:.1f} |")

    table = [
        f"MCAP joint stream, {n:,} samples × 5 joints (q, qd, qdd float64), zstd; CPU time, median of "
        f"{args.repeat}.",
        "",
        "| encoding | write samples/s | read samples/s | bytes/sample | vs per-sample JSON (write / read) |",
        "|---|---:|---:|---:|---:|",
        *rows,
        "",
        "Real post outputs (`gcode_samples/`, 1 kHz): `verify` = read, FK of every sample, path rebuild, "
        "all checks; `view` = copy + Foxglove channels at 50 Hz.",
        "",
        "| program | samples | bytes/sample (file) | verify samples/s (CPU) | view samples/s "
        "| view bytes/sample |",
        "|---|---:|---:|---:|---:|---:|",
        *real_rows,
    ]
    text = "\n".join(table) + "\n"
    print(text)
    if args.output:
        args.output.write_text(text)


if __name__ == "__main__":
    main()
