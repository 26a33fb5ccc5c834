"""CLI of the output stage: ``verify``, ``export``, ``plot`` and ``view`` of a posted MCAP file.

Exit status: 0 when done (``verify``: every check passed), 1 when ``verify`` found a violation (or
``export --gcode`` could not keep the tolerance: the stream jumps between two samples), 2 (through the
dispatcher) for unreadable input or any other :class:`ModpkmError`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from modpkm_cnc.errors import ModpkmError


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="replay a posted MCAP file independently and check it",
                       description="Rebuild every sample's tool pose by forward kinematics and the commanded "
                       "path from the attached program, and check path, limits, strokes, conditioning, "
                       "feed and time against the attached machine file. Exit 0: all within bounds; "
                       "1: a check failed (table on stdout); 2: unreadable input.")
    p.add_argument("file", help="MCAP file written by modpkm-cnc post")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_verify)

    p = sub.add_parser("export", help="export a posted MCAP file as CSV or joint-space G-code")
    p.add_argument("file", help="MCAP file written by modpkm-cnc post")
    p.add_argument("--csv", metavar="OUT.csv", help="joint stream: t, q, qd, qdd of every actuator")
    p.add_argument("--gcode", metavar="OUT.ngc",
                   help="joint-space G-code (actuators as linear axes X Y Z A B C, G93 inverse-time feeds)")
    p.add_argument("--tolerance", type=float, metavar="MM",
                   help="tool-tip tolerance of the joint-space segments (default: the machine's)")
    p.set_defaults(func=_export)

    p = sub.add_parser("plot", help="pre-flight report of a posted MCAP file as a PNG")
    p.add_argument("file", help="MCAP file written by modpkm-cnc post")
    p.add_argument("-o", "--output", required=True, metavar="REPORT.png")
    p.set_defaults(func=_plot)

    p = sub.add_parser("view", help="copy a posted MCAP file with Foxglove viewing channels added")
    p.add_argument("file", help="MCAP file written by modpkm-cnc post")
    p.add_argument("-o", "--output", required=True, metavar="VIEW.mcap")
    p.add_argument("--rate", type=float, default=50.0, metavar="HZ", help="viewing rate (default 50)")
    p.set_defaults(func=_view)


def _verify(args: argparse.Namespace) -> int:
    from modpkm_cnc.output.verify import verify

    result = verify(args.file)
    print(json.dumps(result.to_dict(), indent=2) if args.json else result.table())
    return 0 if result.ok else 1


def _export(args: argparse.Namespace) -> int:
    from modpkm_cnc.output.export import export

    if args.csv is None and args.gcode is None:
        raise ModpkmError("export: give --csv OUT.csv and/or --gcode OUT.ngc")
    if args.tolerance is not None and not args.tolerance > 0:
        raise ModpkmError(f"export: --tolerance must be a positive number of mm, not {args.tolerance}")
    prog = export(args.file, csv=args.csv, gcode=args.gcode, tolerance=args.tolerance)
    if args.csv:
        print(f"wrote {args.csv}")
    if prog is not None:
        print(f"wrote {args.gcode}: {prog.keep.size} points, tip deviation at most {prog.deviation:.4g} mm "
              f"(tolerance {prog.tolerance:g} mm)")
        if prog.deviation > prog.tolerance:  # only where two servo samples are already that far apart
            print(f"modpkm-cnc: warning: {args.gcode} may leave the path by up to {prog.deviation:.4g} mm: "
                  f"consecutive servo samples are that far apart (a higher servo rate in post brings "
                  f"them closer); modpkm-cnc verify {args.file} checks the stream itself", file=sys.stderr)
            return 1
    return 0


def _plot(args: argparse.Namespace) -> int:
    from modpkm_cnc.output.plot import plot

    if Path(args.output).suffix.lower() != ".png":  # the report is a PNG whatever the name says
        raise ModpkmError(f"{args.output}: expected a .png output file")
    verdict = plot(args.file, args.output)
    print(f"wrote {args.output} (verify: {'PASSED' if verdict.ok else 'FAILED'})")
    return 0


def _view(args: argparse.Namespace) -> int:
    from modpkm_cnc.output.viewing import add_viewing

    if not args.rate > 0:
        raise ModpkmError(f"view: --rate must be positive, not {args.rate}")
    add_viewing(args.file, args.output, rate=args.rate)
    print(f"wrote {args.output}", file=sys.stdout)
    return 0
