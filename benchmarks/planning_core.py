"""Planning-core benchmark: µs per solved gridpoint, samples/s, G-code lines/s of plan + sample, with
our closed-form TOPP-RA solver and with the toppra library (the peer) on the same problem.

A CAM-like program (short G1 chords along a smooth curve, G64 blending) on a catalog machine, built
with the real tool path stage, planned with :func:`plan_run` and sampled at 1 kHz with the post-checks.

    python benchmarks/planning_core.py [--machine biglide5] [--lines 5000] [--chord 0.5] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

# Run from the repository root, not from benchmarks/ (whose other scripts would shadow packages).
sys.path[0] = str(Path(__file__).resolve().parents[1])

import modpkm_cnc.planning.reference  # noqa: E402,F401  (toppra imported here, not inside the timing)
from modpkm_cnc.interpreter.moves import Move  # noqa: E402
from modpkm_cnc.kinematics import load_machine  # noqa: E402
from modpkm_cnc.path import PathOptions, Run, build_path  # noqa: E402
from modpkm_cnc.planning.sampling import new_report, sample_run  # noqa: E402
from modpkm_cnc.planning.topp import SOLVERS, PlanOptions  # noqa: E402
from modpkm_cnc.planning.window import plan_run  # noqa: E402


def cam_moves(machine, lines: int, chord: float, feed: float) -> list[Move]:
    """A rounded-square spiral-ish curve in XY (amplitude well inside a ±100 mm workspace) cut in chords;
    on 4/5-axis machines the tool also tilts slowly (A, B within ±10°)."""
    axes = frozenset(machine.axes)
    t = np.arange(lines) * chord / 60.0
    r = 60 + 20 * np.sin(0.37 * t)
    x, y = r * np.cos(t), r * np.sin(t) * 0.8
    a = 10 * np.sin(0.11 * t) if "A" in machine.axes else 0 * t
    b = 10 * np.cos(0.13 * t) - 10 if "B" in machine.axes else 0 * t
    z = 5 * np.sin(0.05 * t) if "Z" in machine.axes else 0 * t
    moves = [Move(line=1, kind="rapid", end=(x[0], y[0], z[0], a[0], b[0], 0.0), axes=axes)]
    moves += [Move(line=k + 2, kind="feed", end=(x[k], y[k], z[k], a[k], b[k], 0.0), axes=axes, feed=feed,
                   path_mode="blend", p_tol=0.01) for k in range(1, lines)]
    moves.append(Move(line=lines + 2, kind="end"))
    return moves


def measure(runs, machine, origin, opts: PlanOptions) -> dict[str, float]:
    """Plan and sample every run: seconds planning, sampling, inside the solver; counts and peaks."""
    out = dict.fromkeys(("plan", "sample", "topp", "cycle", "samples", "gridpoints", "solved"), 0.0)
    report = new_report(machine)
    for run in runs:
        t0 = time.perf_counter()
        plan = plan_run(run, machine, origin, opts, file="bench.ngc")
        t1 = time.perf_counter()
        for block in sample_run(plan, 1000.0, t0=out["cycle"], report=report):
            out["samples"] += block.t.size
        out["sample"] += time.perf_counter() - t1
        out["plan"] += t1 - t0
        out["gridpoints"] += plan.gridpoints
        out["solved"] += plan.solved_gridpoints
        out["topp"] += plan.topp_seconds
        out["cycle"] += plan.duration
    return {**out, "v": report.vel_ratio, "a": report.acc_ratio}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machine", default="biglide5")
    ap.add_argument("--lines", type=int, default=5000)
    ap.add_argument("--chord", type=float, default=0.5, help="mm per G1 line")
    ap.add_argument("--feed", type=float, default=3000.0, help="mm/min")
    ap.add_argument("--window", type=int, default=PlanOptions.window_stages)
    ap.add_argument("--repeat", type=int, default=3, help="rounds, the solvers in turn (medians)")
    args = ap.parse_args()
    machine = load_machine(args.machine)
    t0 = time.perf_counter()
    items = list(build_path(cam_moves(machine, args.lines, args.chord, args.feed), axes=machine.axes,
                            options=PathOptions()))
    t_path = time.perf_counter() - t0
    runs = [r for r in items if isinstance(r, Run)]
    origin = np.zeros(len(machine.axes))
    print(f"machine {args.machine}: {args.lines} lines, {len(runs)} runs, path {t_path:.2f} s (not counted)")
    print("\n| TOPP-RA solver | cycle s | gridpoints | solved | plan µs/solved gp | solver alone µs/gp "
          "| samples/s | plan + sample lines/s | peak v, a of limit |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
    # Untimed warm-up of both solvers (the compiled kernels load from numba's cache on first use, once
    # per process), then the solvers in turn, medians of --repeat rounds.
    shortest = min(runs, key=lambda r: r.length)
    for solver in SOLVERS:
        list(sample_run(plan_run(shortest, machine, origin, PlanOptions(solver=solver)), 1000.0,
                        report=new_report(machine)))
    results: dict[str, list[dict]] = {solver: [] for solver in SOLVERS}
    for _ in range(args.repeat):
        for solver in SOLVERS:  # ours, then the toppra library on the same problem
            results[solver].append(measure(runs, machine, origin, PlanOptions(window_stages=args.window,
                                                                               solver=solver)))
    for solver, rounds in results.items():
        r = {k: statistics.median(x[k] for x in rounds) for k in rounds[0]}
        rate = args.lines / (r["plan"] + r["sample"])
        print(f"| {solver} | {r['cycle']:.6f} | {r['gridpoints']:.0f} | {r['solved']:.0f} "
              f"| {r['plan'] / r['solved'] * 1e6:.1f} | {r['topp'] / r['solved'] * 1e6:.1f} "
              f"| {r['samples'] / r['sample']:,.0f} | {rate:,.0f} | {r['v']:.4f}, {r['a']:.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
