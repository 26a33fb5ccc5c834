"""``modpkm-cnc post``: plan a G-code program and write its joint stream to MCAP."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import TextIO

from modpkm_cnc.planning.post import PostOptions, PostSummary, post


def _origin(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in mm (e.g. 0,0,-50), not {text!r}")
    return values  # type: ignore[return-value]


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "post", help="plan a program and write the joint stream (MCAP)",
        description="Plan FILE on the machine under its actuator limits and write the servo-rate joint "
                    "stream to OUT.mcap (with the machine file, the program and the options embedded). "
                    "Nothing is written unless the whole program plans.",
    )
    p.add_argument("file", metavar="FILE", help="G-code program (LinuxCNC dialect)")
    p.add_argument("--machine", "-m", required=True, metavar="NAME", help="catalog name or machine file")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mcap", help="MCAP file to write")
    p.add_argument("--servo-rate", type=float, default=1000.0, metavar="HZ", help="samples per s (1000)")
    p.add_argument("--tolerance", type=float, metavar="MM", help="path tolerance of blends (machine's)")
    p.add_argument("--orientation-tolerance", type=float, metavar="DEG",
                   help="orientation tolerance of blends (machine's)")
    p.add_argument("--feed-override", type=float, default=1.0, metavar="F", help="feed multiplier (1.0)")
    p.add_argument("--origin", type=_origin, metavar="X,Y,Z",
                   help="program zero in the machine frame, mm (default: centre of the workspace); "
                        "write --origin=-10,0,0 for a leading minus")
    p.add_argument("--margin", type=float, default=0.02, help="actuator limit reserve fraction (0.02)")
    p.add_argument("--solver", choices=("closed-form", "toppra"), default="closed-form",
                   help="TOPP-RA solver: our closed form (default) or the toppra library's LPs (a "
                        "reference, ~3x slower; plans agree to 1e-9)")
    p.add_argument("--jobs", "-j", type=_jobs, default=os.cpu_count() or 1, metavar="N",
                   help="processes planning the runs between stops concurrently (default: the CPUs; "
                        "the output does not depend on it)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def _jobs(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= 256:
        raise argparse.ArgumentTypeError(f"expected a number of processes in 1..256, not {text!r}")
    return value


def run(args: argparse.Namespace) -> int:
    options = PostOptions(
        servo_rate=args.servo_rate, path_tolerance=args.tolerance,
        orientation_tolerance=args.orientation_tolerance, feed_override=args.feed_override,
        origin=args.origin, margin=args.margin, solver=args.solver,
    )
    bar = _ProgressBar(sys.stderr) if sys.stderr.isatty() else None
    try:
        summary = post(args.file, args.machine, args.output, options=options, progress=bar,
                       planners=args.jobs)
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print(json.dumps(summary.to_dict(), indent=2))
    else:
        print(format_summary(summary))
    return 0


class _ProgressBar:
    """One self-overwriting line on a terminal: ``plan [#########-----------]  45 %``."""

    def __init__(self, stream: TextIO, width: int = 30) -> None:
        self.stream, self.width, self.last = stream, width, ""

    def __call__(self, stage: str, fraction: float) -> None:
        done = int(round(max(0.0, min(1.0, fraction)) * self.width))
        line = f"\r{stage:<9} [{'#' * done}{'-' * (self.width - done)}] {fraction * 100:5.1f} %"
        if line != self.last:
            self.stream.write(line)
            self.stream.flush()
            self.last = line

    def close(self) -> None:
        if self.last:
            self.stream.write("\r" + " " * (len(self.last) - 1) + "\r")
            self.stream.flush()


def format_summary(s: PostSummary) -> str:
    """The human-readable summary table."""

    def where(e) -> str:
        return "-" if e.value is None else f"{e.value:.3f} (line {e.line})"

    speed = s.cycle_time_s / s.compute_time_s if s.compute_time_s > 0 else float("inf")
    rate = s.lines / s.compute_time_s if s.compute_time_s > 0 else float("inf")
    head = [
        ("program", s.program),
        ("machine", s.machine),
        ("output", s.output),
        ("cycle time", f"{s.cycle_time_s:.3f} s ({s.samples} samples at {s.servo_rate_hz:g} Hz)"),
        ("size", f"{s.lines} lines, {s.runs} runs, {s.stops} stops, {s.path_length_mm:.1f} mm of path"),
        ("compute", f"{s.compute_time_s:.2f} s ({rate:.0f} lines/s, {speed:.1f} machining s per s)"),
        ("psi max", where(s.psi_max)),
        ("psi min", where(s.psi_min)),
        ("kappa max", where(s.kappa_max)),
        ("max jerk", f"{s.max_jerk:.4g} mm/s^3"),
    ]
    out = [f"{k:<11} {v}" for k, v in head]
    out.append("")
    out.append(f"{'actuator':<10} {'peak |v| mm/s':>14} {'of limit':>9} {'peak |a| mm/s^2':>16} "
               f"{'of limit':>9} {'peak jerk mm/s^3':>17}")
    for a in s.actuators:
        out.append(f"{a.name:<10} {a.velocity:14.2f} {a.velocity_fraction:8.1%} {a.acceleration:16.1f} "
                   f"{a.acceleration_fraction:8.1%} {a.jerk:17.4g}")
    return "\n".join(out)
