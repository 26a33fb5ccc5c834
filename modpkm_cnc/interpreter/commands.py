"""``modpkm-cnc parse FILE [--json] [--tool-table T]``: the canonical moves of a G-code program.

With ``--json`` one JSON object per move (JSON Lines, format in ``docs/parse-format.md``); without,
a readable listing. Errors are :class:`~modpkm_cnc.errors.GCodeError` and reach the dispatcher in
``cli.py``, which prints them and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from modpkm_cnc.interpreter.interpreter import InterpreterOptions, interpret, read_tool_table
from modpkm_cnc.interpreter.moves import AXES, Move

_MOTION = ("rapid", "feed", "arc")
_BASE_AXES = frozenset("XYZ")


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "parse", help="interpret a G-code program (LinuxCNC dialect) and list its canonical moves",
        description="Interpret an RS-274/NGC program and print its canonical moves "
                    "(mm and degrees, G53 machine frame; tool length offset given separately).")
    p.add_argument("file", type=Path, help="G-code program (.ngc, .nc, .gcode, ...)")
    p.add_argument("--json", action="store_true", help="one JSON object per move (JSON Lines)")
    p.add_argument("--tool-table", type=Path, metavar="T",
                   help="LinuxCNC tool table (.tbl, lengths in mm) for G43 H and M6 T")
    p.add_argument("--subroutine-path", type=Path, action="append", default=[], metavar="DIR",
                   help="extra folder searched for o<name> call files (repeatable)")
    p.add_argument("--block-delete", action="store_true", help="skip lines starting with '/'")
    p.add_argument("--no-end-required", action="store_true",
                   help="accept a program without M2/M30/%% at its end")
    p.set_defaults(func=run_parse)


def run_parse(args: argparse.Namespace) -> int:
    tools = read_tool_table(args.tool_table) if args.tool_table else None
    options = InterpreterOptions(tool_table=tools, subroutine_path=tuple(args.subroutine_path),
                                 block_delete=args.block_delete,
                                 require_program_end=not args.no_end_required)
    out = sys.stdout
    write = out.write
    if args.json:
        for move in interpret(args.file, options=options):
            write(json.dumps(move_to_json(move), separators=(",", ":")) + "\n")
    else:
        for move in interpret(args.file, options=options):
            write(format_move(move) + "\n")
    out.flush()
    return 0


def _letters(move: Move) -> list[tuple[int, str]]:
    used = move.axes | _BASE_AXES
    return [(k, a) for k, a in enumerate(AXES) if a in used]


def move_to_json(move: Move) -> dict[str, Any]:
    """The JSON object of one move (see docs/parse-format.md)."""
    obj: dict[str, Any] = {"line": move.line, "kind": move.kind}
    if move.end is not None:
        obj["end"] = {a: move.end[k] for k, a in _letters(move)}
    if move.kind in _MOTION:
        if move.kind != "rapid":
            obj["feed"] = move.feed
        obj["feed_mode"] = move.feed_mode
        if move.kind == "arc":
            plane = move.plane or "XY"
            obj["center"] = dict(zip(plane, move.center or (0.0, 0.0), strict=True))
            obj["plane"] = plane
            obj["turns"] = move.turns
        obj["path_mode"] = move.path_mode
        if move.path_mode == "blend":
            obj["p_tol"] = move.p_tol
            obj["q_tol"] = move.q_tol
        obj["tool_offset"] = list(move.tool_offset)
    elif move.kind == "tool_offset":
        obj["tool_offset"] = list(move.tool_offset)
    elif move.kind == "feed_mode":
        obj["feed_mode"] = move.feed_mode
    else:
        obj["value"] = move.value
    return obj


def format_move(move: Move) -> str:
    """One readable line: source line, kind, end point and the move's parameters."""
    head = f"{move.line:6d}  {move.kind:<11}"
    if move.kind in _MOTION:
        pos = " ".join(f"{a}{move.end[k]:.4f}" for k, a in _letters(move)) if move.end else ""
        text = f"{head} {pos}"
        if move.kind == "arc":
            plane = move.plane or "XY"
            c = move.center or (0.0, 0.0)
            text += f"  center {plane[0]}{c[0]:.4f} {plane[1]}{c[1]:.4f} plane {plane} turns {move.turns:+d}"
        if move.kind != "rapid":
            unit = "1/min" if move.feed_mode == "inverse_time" else "mm/min"
            text += f"  F{move.feed:g} {unit}"
        if any(move.tool_offset):
            text += "  tlo " + " ".join(f"{v:g}" for v in move.tool_offset)
        return text
    if move.kind == "tool_offset":
        return f"{head} X{move.tool_offset[0]:g} Y{move.tool_offset[1]:g} Z{move.tool_offset[2]:g}"
    if move.kind == "feed_mode":
        return f"{head} {move.feed_mode}"
    if move.kind == "dwell":
        return f"{head} {move.value:g} s"
    if move.kind == "spindle":
        return f"{head} {move.value:g} rpm"
    return f"{head} {move.value:g}"
