"""Tool path benchmark: moves/s to build the blended path, poses/s to evaluate it, memory at 1x vs 4x.

    python benchmarks/toolpath.py [--repeat 3] [--deviation] [--quick]

Programs: the ``large/`` corpus (``../shared/gcode-corpus``) through the interpreter; without corpus or
interpreter a generated long 5-axis program. Memory: tracemalloc peak while streaming the program once
and four times in a row (runs are dropped as they come, as a consumer does): flat means equal.
``--deviation`` also measures the worst blend deviation (position and orientation) over the cam3/cam45
corpus against the tolerances, with the independent reference of ``tests/test_path_reference.py``.
Prints a Markdown table of medians.
"""

from __future__ import annotations

import argparse
import itertools
import re
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CORPUS = ROOT / ".." / "shared" / "gcode-corpus"

from modpkm_cnc.errors import ModpkmError  # noqa: E402
from modpkm_cnc.interpreter.moves import Move  # noqa: E402
from modpkm_cnc.path import PathOptions, Run, build_path, merge_naive_cam  # noqa: E402

AXES = ("X", "Y", "Z", "A", "B")
OPT = PathOptions(path_tolerance=0.01, orientation_tolerance=0.05, machine="biglide5")


def generated(n: int = 200_000, seed: int = 1) -> list[Move]:
    """A long 5-axis program: a wavy raster of short feeds with rotary motion, arcs and stops."""
    rng = np.random.default_rng(seed)
    moves, line = [], 0
    x = y = 0.0
    for i in range(n):
        line += 1
        if i % 5000 == 0:
            moves.append(Move(line, "dwell", value=0.1))
            line += 1
        if i % 97 == 0:
            c = (x, y + 1.0)
            moves.append(Move(line, "arc", (x, y + 2.0, 0.0, 0.0, 0.0, 0.0), center=c, plane="XY", turns=1,
                              feed=1200.0))
            y += 2.0
            continue
        x += 0.2 + 0.05 * rng.standard_normal()
        y += 0.02 * rng.standard_normal()
        a = 10 * np.sin(i / 300)
        b = 5 * np.cos(i / 450)
        moves.append(Move(line, "feed", (x, y, 0.1 * np.sin(i / 50), a, b, 0.0), feed=1200.0))
    return moves


def programs() -> list[tuple[str, list[Move]]]:
    out = []
    large = sorted((CORPUS / "large").glob("*")) if (CORPUS / "large").is_dir() else []
    try:
        from modpkm_cnc.interpreter import interpret
    except ImportError:
        large = []
    for p in large:
        try:
            out.append((p.name, list(interpret(p))))
        except ModpkmError as exc:
            print(f"skip {p.name}: {exc}", file=sys.stderr)
    if not out:
        out.append(("generated 5-axis (200k moves)", generated()))
    return out


def build_time(moves: list[Move]) -> tuple[float, list[Run]]:
    t = time.perf_counter()
    runs = [x for x in build_path(moves, axes=AXES, options=OPT) if isinstance(x, Run)]
    return time.perf_counter() - t, runs


def eval_time(runs: list[Run], n: int = 1_000_000) -> tuple[float, int]:
    """Seconds to evaluate pose, d/ds and d²/ds² at n parameter values spread over all runs."""
    total = sum(r.length for r in runs)
    t = time.perf_counter()
    count = 0
    for r in runs:
        k = max(2, int(n * r.length / total))
        s = np.linspace(0.0, r.length, k)
        for order in (0, 1, 2):
            r.evaluate(s, order)
        count += k
    return time.perf_counter() - t, count


def peak_memory(moves: list[Move], times: int) -> float:
    """tracemalloc peak (MB) while streaming the program ``times`` in a row, runs dropped at once."""
    tracemalloc.start()
    for _ in build_path(itertools.chain.from_iterable([moves] * times), axes=AXES, options=OPT):
        pass
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 1e6


def corpus_deviation() -> list[tuple[str, int, float, float, float]]:
    """(program, blends, worst tip mm, its tolerance, worst orientation deg) over cam3 and cam45."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_path_reference import Reference, blend_deviations, programmed

    from modpkm_cnc.interpreter import interpret

    rows = []
    for p in sorted(itertools.chain((CORPUS / "cam3").glob("*"), (CORPUS / "cam45").glob("*"))):
        axes, name = AXES, p.name
        try:
            if p.name.startswith(("boat-", "impeller-")):
                # LinuxCNC's TCP demos: drop the kinematics-switching user M-codes, use X Y Z A B C.
                axes, name = AXES + ("C",), f"{p.name} (M428 dropped, XYZABC)"
                moves = list(interpret(p, text=re.sub(r"(?i)\bM4(2[89]|30)\b", "", p.read_text())))
            else:
                moves = list(interpret(p))
            runs = [x for x in build_path(moves, axes=axes, options=OPT) if isinstance(x, Run)]
        except ModpkmError:
            continue
        segs = programmed(list(merge_naive_cam(moves, (0.0,) * 6)), axes=axes)
        ref = Reference(segs, axes, OPT.path_tolerance, OPT.orientation_tolerance)
        lines, tip, rot = blend_deviations(runs, ref, samples=64, limit=2000, with_lines=True)
        ptol = {m.line: (m.p_tol or OPT.path_tolerance) for m in moves if m.kind in ("feed", "arc", "rapid")}
        allowed = np.array([ptol[ln] for ln in lines])
        nb = sum(r.kinds.count("blend") for r in runs)
        k = int(np.argmax(tip / allowed)) if len(tip) else 0
        rows.append((name, nb, float(tip[k]) if len(tip) else 0.0,
                     float(allowed[k]) if len(tip) else OPT.path_tolerance,
                     float(rot.max()) if len(rot) else 0.0))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--deviation", action="store_true", help="also measure the corpus deviations")
    ap.add_argument("--quick", action="store_true", help="first 20 000 moves of each program only")
    args = ap.parse_args()
    print("| program | moves | runs | pieces | blends | build (moves/s) | evaluate (poses/s, orders 0-2) "
          "| peak MB 1x | peak MB 4x |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, moves in programs():
        if args.quick:
            moves = moves[:20_000]
        bt, et = [], []
        for _ in range(args.repeat):
            t, runs = build_time(moves)
            bt.append(t)
            te, n = eval_time(runs)
            et.append(te)
        pieces = sum(r.n_pieces for r in runs)
        blends = sum(r.kinds.count("blend") for r in runs)
        m1, m4 = peak_memory(moves, 1), peak_memory(moves, 4)
        print(f"| {name} | {len(moves)} | {len(runs)} | {pieces} | {blends} | "
              f"{len(moves) / statistics.median(bt):,.0f} | {n / statistics.median(et):,.0f} | "
              f"{m1:.1f} | {m4:.1f} |", flush=True)
    if args.deviation:
        print()
        print("| program | blends | worst tip deviation (mm) | tolerance P (mm) | ratio | "
              "worst orientation deviation (deg) | tolerance (deg) |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for name, nb, tip, tol, rot in corpus_deviation():
            print(f"| {name} | {nb} | {tip:.5f} | {tol:g} | {tip / tol:.3f} | {rot:.4f} | "
                  f"{OPT.orientation_tolerance:g} |", flush=True)


if __name__ == "__main__":
    main()
