"""CLI of the tool path stage: ``modpkm-cnc path FILE -o path.png [--machine NAME] [--zoom X,Y,R]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from modpkm_cnc.errors import ModpkmError

DEFAULT_MACHINE = "biglide5"


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("path", help="picture of the blended tool path of a G-code program (PNG)",
                       description="Interpret FILE, build the tool path (exact arcs, G2 corner blends within "
                       "the machine's tolerances, stop points) and draw programmed and blended paths.")
    p.add_argument("file", type=Path, help="G-code program")
    p.add_argument("-o", "--output", required=True, type=Path, help="PNG file to write")
    p.add_argument("--machine", default=DEFAULT_MACHINE,
                   help=f"catalog name or machine file (default {DEFAULT_MACHINE}): axes and tolerances")
    p.add_argument("--zoom", type=_zoom, metavar="X,Y,R",
                   help="zoom window centre X,Y and half-width R (mm); default: the sharpest blended corner")
    p.add_argument("--tolerance", type=float, metavar="MM", help="path tolerance (default: the machine's)")
    p.set_defaults(func=_path)


def _zoom(text: str) -> tuple[float, float, float]:
    try:
        x, y, r = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,R (three numbers), not {text!r}") from None
    if not r > 0:
        raise argparse.ArgumentTypeError(f"zoom half-width R must be > 0, not {r:g}")
    return x, y, r


def _path(args: argparse.Namespace) -> int:
    from modpkm_cnc.interpreter import interpret
    from modpkm_cnc.kinematics import load_machine
    from modpkm_cnc.path.build import PathOptions
    from modpkm_cnc.path.plot import plot_path

    if not args.file.is_file():
        raise ModpkmError(f"{args.file}: no such file")
    m = load_machine(args.machine)
    if "X" not in m.axes or "Y" not in m.axes:
        raise ModpkmError(f"machine {m.name} has no X and Y axes to draw (axes {' '.join(m.axes)})")
    tol = m.path_tolerance if args.tolerance is None else args.tolerance
    options = PathOptions(path_tolerance=tol, orientation_tolerance=m.orientation_tolerance, machine=m.name)
    moves = list(interpret(args.file))
    summary = plot_path(moves, args.output, axes=tuple(m.axes), options=options, source=str(args.file),
                        zoom=args.zoom, title=f"{args.file.name} on {m.name}")
    stops = ", ".join(f"{k} {v}" for k, v in sorted(summary["stops"].items()))
    print(f"{args.file}: {len(moves)} moves -> {summary['runs']} runs, {summary['pieces']} pieces, "
          f"{summary['blends']} blends; stops: {stops}")
    if summary["zoom"]:
        x, y, r = summary["zoom"]
        print(f"zoom X{x:.6g} Y{y:.6g} R{r:.4g} -> {args.output}")
    else:
        print(f"-> {args.output}")
    return 0
