"""LinuxCNC's ``rs274`` as an independent reference for our interpreter.

``run_rs274`` runs the standalone interpreter of LinuxCNC 2.9 on a program in a temporary directory,
with a tool table and a parameter file we control, and ``parse_trace`` turns its canonical-command
trace into :class:`Rec` records in the same frame as our :class:`~modpkm_cnc.interpreter.moves.Move`:
millimetres and degrees, G53 frame (``machine = rotate(program + G92, xy_rotation) + G5x``, as in
LinuxCNC's emccanon), tool length offset carried separately. ``from_ours`` maps our moves to the same
records and ``first_difference`` compares the two lists.

Normalisations applied to *both* sides (each one a documented LinuxCNC/ours difference in
bookkeeping, not in motion):

* a straight move that stays within tolerance of the previous point is passed over, on either side,
  when it is what keeps the lists apart (rs274 repeats the retract point in canned cycles, and prints
  micrometre moves of CAM output as null moves);
* spindle and coolant are compared as state changes (signed rpm; mist/flood): rs274's
  ``SET_SPINDLE_SPEED`` while stopped, or ``MIST_OFF`` + ``FLOOD_OFF`` for one M9, count once, and of
  spindle changes with no other record between them (``S`` then ``M3`` of one block) the last counts;
* spindle/coolant stops right before the program end are folded into the end (M2 implies them);
* under G93 rs274 prints the per-block feed in units/min; ours (1/min) is converted with LinuxCNC's
  move length rule (XYZ length, else ABC length; helix length for arcs) before comparing.

The rs274 trace prints 4 decimals in program units, so positions are compared to 1e-3 mm plus that
print resolution (of the position and of the two offsets that were added to it).

Script mode: ``python tests/rs274ref.py --report`` runs the whole corpus and writes
``docs/rs274-differential.md``; ``python tests/rs274ref.py PROGRAM`` prints the first difference.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from modpkm_cnc.interpreter.moves import Move

REPO = Path(__file__).resolve().parents[1]
CORPUS_DIR = REPO / ".." / "shared" / "gcode-corpus"
REPORT_PATH = REPO / "docs" / "rs274-differential.md"
RS274 = shutil.which("rs274")

INCH = 25.4
POS_TOL = 1e-3  # mm / deg, on top of the trace's print resolution
PRINT_HALF_ULP = 0.5e-4  # rs274 prints %.4f in program units
FEED_REL_TOL = 1e-4
PROGRAM_SUFFIXES = (".ngc", ".nc", ".gcode", ".mpf", ".tap")
SLOW_LINES = 40_000  # programs longer than this (and large/) are marked slow


# --------------------------------------------------------------------------------------------------
# Out of scope: features our dialect does not cover. Detected by rules on the comment-free source
# and on the trace, or listed by name.
# --------------------------------------------------------------------------------------------------

SOURCE_RULES: tuple[tuple[str, str], ...] = (
    (r"G4[12](?:\.1)?(?![\d.])", "cutter radius compensation (G41/G42)"),
    (r"G33(?:\.1)?(?![\d.])", "spindle-synchronised motion (G33/G33.1)"),
    (r"G76(?![\d.])", "threading cycle (G76)"),
    (r"G0*5(?:\.[123])?(?![\d.])", "splines / NURBS (G5.x)"),
    (r"G0*[78](?![\d.])", "lathe diameter/radius mode (G7/G8)"),
    (r"G6[89](?:\.\d)?(?![\d.])", "tilted work plane / coordinate rotation (G68.x/G69)"),
    (r"M9[89](?![\d.])", "Fanuc-style subroutines (M98/M99)"),
    (r"G38\.\d", "probing (G38.x)"),
    (r"G(?:74|84)(?![\d.])", "spindle-synchronised tapping (G74/G84)"),
    (r"G9[56](?![\d.])", "feed per revolution / constant surface speed (G95/G96)"),
    (r"M19(?![\d.])", "spindle orientation (M19)"),
    (r"M(?:1\d\d|[2-9]\d\d)(?![\d.])", "user-defined M-codes (M100-M199, M4xx kinematics switches)"),
    (r"M6[2-8](?![\d.])", "digital/analog I/O and wait (M62-M68)"),
)
_SOURCE_RULES = tuple((re.compile(p), why) for p, why in SOURCE_RULES)

# Canonical commands of features we do not model (a second, independent rule on rs274's output).
TRACE_RULES: dict[str, str] = {
    "NURBS_FEED": "splines / NURBS (G5.x)",
    "SPLINE_FEED": "splines / NURBS (G5.x)",
    "RIGID_TAP": "spindle-synchronised tapping (G33.1)",
    "STRAIGHT_PROBE": "probing (G38.x)",
    "START_SPEED_FEED_SYNCH": "spindle-synchronised motion",
    "START_CUTTER_RADIUS_COMPENSATION": "cutter radius compensation (G41/G42)",
    "ORIENT_SPINDLE": "spindle orientation (M19)",
}

# Programs out of scope for a reason no rule can see.
OUT_OF_SCOPE_BY_NAME: dict[str, str] = {
    # Its expected trace holds only (DEBUG) messages: nothing to compare in motion.
    "interp_tests/rotation/abs-pts/test.ngc": "checks (DEBUG) messages only",
}

_COMMENT = re.compile(r"\([^)]*\)|;.*")
_NAMED = re.compile(r"#<[^>]*>")


def source_out_of_scope(text: str) -> str | None:
    """Reason why a program's source is out of our dialect, or None."""
    stripped = _NAMED.sub("#1", _COMMENT.sub("", text.upper()))
    squeezed = re.sub(r"\s+", "", stripped)  # "G 4 1" is G41 in RS-274
    for pattern, why in _SOURCE_RULES:
        if pattern.search(squeezed):
            return why
    return None


# --------------------------------------------------------------------------------------------------
# Tool tables. rs274 standalone works in inches: tool table lengths and parameter file offsets are
# read as inches whatever the program's units. We keep tools in mm and write the table in inches.
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Tool:
    """One tool table entry: tool length ``z`` and ``diameter`` in mm."""

    number: int
    pocket: int
    z: float = 0.0
    diameter: float = 0.0


def default_tools(count: int = 200) -> dict[int, Tool]:
    """Tools 1..count with distinct, non-zero lengths, so that G43 is actually exercised."""
    return {n: Tool(n, n, z=round(0.1 * n * INCH, 6), diameter=round(0.01 * n * INCH, 6))
            for n in range(1, count + 1)}


def read_tbl(path: Path, unit_mm: float = INCH) -> dict[int, Tool]:
    """Read a LinuxCNC tool table (``T P Z D`` words; rs274 standalone reads them as inches)."""
    tools: dict[int, Tool] = {}
    for raw in path.read_text().splitlines():
        words = dict(re.findall(r"([TPZD])\s*([-+]?[\d.]+)", raw.split(";")[0].upper()))
        if "T" not in words:
            continue
        number = int(float(words["T"]))
        tools[number] = Tool(number, int(float(words.get("P", number))),
                             z=float(words.get("Z", 0.0)) * unit_mm,
                             diameter=float(words.get("D", 0.0)) * unit_mm)
    return tools


def write_tbl(tools: dict[int, Tool], path: Path, unit_mm: float = INCH) -> None:
    """Write a LinuxCNC tool table with lengths in ``unit_mm`` (inches for rs274)."""
    lines = [f"T{t.number} P{t.pocket} Z{t.z / unit_mm:.6f} D{t.diameter / unit_mm:.6f} ;"
             for t in sorted(tools.values(), key=lambda t: t.number)]
    path.write_text("\n".join(lines) + "\n")


def _is_length_parameter(index: int) -> bool:
    """Whether a numbered parameter holds a length (G28/G30 homes, G92, G54..G59.3 offsets)."""
    if 5161 <= index <= 5169 or 5181 <= index <= 5189 or 5211 <= index <= 5219:
        k = (index - 1) % 10
    elif 5221 <= index <= 5389:
        k = (index - 5221) % 20
        if k > 8:
            return False  # rotation R and unused slots
    else:
        return False
    return k < 3 or k > 5  # X Y Z and U V W are lengths; A B C degrees


def var_text(parameters: dict[int, float]) -> str:
    """rs274 .var text for parameters given in mm/deg (rs274 standalone reads lengths as inches)."""
    scaled = ((i, v / INCH if _is_length_parameter(i) else v) for i, v in sorted(parameters.items()))
    return "".join(f"{i}\t{v:.6f}\n" for i, v in scaled)


# --------------------------------------------------------------------------------------------------
# Running rs274
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RefRun:
    """One rs274 run: ``ok`` when it accepted the program, ``error`` its first error line."""

    ok: bool
    trace: str
    error: str = ""
    end_appended: bool = False  # "M2" was appended because rs274 demands a program end
    seconds: float = 0.0


_NO_END = "File ended with no percent sign or program end"


def run_rs274(program: Path, tools: dict[int, Tool] | None = None, parameters: str = "",
              timeout: float = 300.0, append_end: bool = True) -> RefRun:
    """Run ``rs274 -g`` on ``program`` in a fresh temporary directory.

    The tool table (``tools``, mm) and the parameter file text (``parameters``, rs274 .var format,
    inches) are written there, so every run starts from the same state. When rs274 rejects the file
    only because it lacks M2/% and ``append_end`` is set, it is re-run on a copy with ``M2`` appended
    (our interpreter accepts a program without an end).
    """
    if RS274 is None:
        raise RuntimeError("rs274 is not installed")
    with tempfile.TemporaryDirectory(prefix="rs274ref-") as tmp:
        work = Path(tmp)
        write_tbl(tools if tools is not None else default_tools(), work / "tool.tbl")
        (work / "params.var").write_text(parameters)
        run = _run_once(program.resolve(), work, timeout)
        if not run.ok and run.error == _NO_END and append_end:
            text = program.read_bytes().decode("utf-8", "replace")
            # Subroutine files may be looked up beside the program, so keep the copy's folder.
            copy = work / program.name
            copy.write_text(text + "\nM2\n")
            (work / "params.var").write_text(parameters)
            run = replace(_run_once(copy, work, timeout, cwd_program=program.resolve()), end_appended=True)
        return run


def _private_home(work: Path) -> dict[str, str]:
    # rs274 2.9 keeps its tool table in a shared mmap file, $HOME/.tool.mmap: concurrent runs under
    # one HOME corrupt each other (SIGBUS, "tool not found"), so each run gets its own HOME.
    return {**os.environ, "HOME": str(work)}


def _run_once(program: Path, work: Path, timeout: float, cwd_program: Path | None = None) -> RefRun:
    out = work / "trace.txt"
    out.unlink(missing_ok=True)
    start = time.perf_counter()
    proc = subprocess.run(
        [RS274, "-t", str(work / "tool.tbl"), "-v", str(work / "params.var"), "-g", str(program), str(out)],
        stdin=subprocess.DEVNULL, capture_output=True, text=True, errors="replace", timeout=timeout,
        cwd=(cwd_program or program).parent, env=_private_home(work),
    )
    seconds = time.perf_counter() - start
    trace = out.read_text(errors="replace") if out.exists() else ""
    if proc.returncode == 0:
        return RefRun(True, trace, seconds=seconds)
    if proc.returncode < 0:
        return RefRun(False, trace, error=f"rs274 crashed (signal {-proc.returncode})", seconds=seconds)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and ln.strip() != "executing"]
    return RefRun(False, trace, error=lines[0].strip() if lines else f"rs274 exit {proc.returncode}",
                  seconds=seconds)


# --------------------------------------------------------------------------------------------------
# Comparable records
# --------------------------------------------------------------------------------------------------

Vec6 = tuple[float, ...]  # X Y Z A B C
ORIGIN: Vec6 = (0.0,) * 6
MOTION = ("rapid", "feed", "arc")


@dataclass(frozen=True, slots=True)
class Rec:
    """A move or event in comparable form: mm/deg, G53 frame, feed in mm/min (deg/min rotary-only).

    ``where`` is our 1-based source line, or the 1-based line of the rs274 trace. ``tol`` and
    ``feed_tol`` carry the reference side's print resolution (0 on our side). ``feed_floor`` marks an
    rs274 inverse-time feed clamped to its 0.1 units/min minimum.
    """

    kind: str
    where: int
    end: Vec6 | None = None
    center: tuple[float, float] | None = None
    plane: str | None = None
    turns: int = 0
    feed: float = 0.0
    tool_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    value: float = 0.0
    tol: float = 0.0
    feed_tol: float = 0.0
    feed_floor: float = 0.0


_CMD = re.compile(r"^\s*(?:\d+\s+)?N\S*\s+([A-Z_0-9]+)\((.*)\)\s*$")
_UNITS = {"CANON_UNITS_MM": 1.0, "CANON_UNITS_INCHES": INCH, "CANON_UNITS_CM": 10.0}
_PLANES = {"CANON_PLANE_XY": "XY", "CANON_PLANE_XZ": "XZ", "CANON_PLANE_YZ": "YZ",
           "CANON_PLANE_UV": "UV", "CANON_PLANE_UW": "UW", "CANON_PLANE_VW": "VW"}


def trace_commands(trace: str) -> list[tuple[int, str, str]]:
    """(trace line, command, argument text) of every canonical command in a trace."""
    out = []
    for number, raw in enumerate(trace.splitlines(), 1):
        m = _CMD.match(raw)
        if m:
            out.append((number, m.group(1), m.group(2)))
    return out


def _nums(args: str) -> list[float]:
    return [float(tok) for tok in re.split(r"[,\s]+", args.strip()) if tok]


ROTATED_ARC = "G18/G19 arc in an XY-rotated work offset (the arc plane leaves the machine planes)"


def trace_out_of_scope(trace: str) -> str | None:
    """Reason why a trace uses a canonical command of a feature we do not model, or None."""
    rotated, plane = False, "CANON_PLANE_XY"
    for _, cmd, args in trace_commands(trace):
        if cmd in TRACE_RULES:
            return TRACE_RULES[cmd]
        if cmd == "SET_FEED_MODE" and _nums(args)[-1] != 0:
            return "feed per revolution (G95)"
        if cmd == "SET_XY_ROTATION":
            rotated = _nums(args)[0] != 0.0
        elif cmd == "SELECT_PLANE":
            plane = args.strip()
        elif cmd == "ARC_FEED" and rotated and plane != "CANON_PLANE_XY":
            return ROTATED_ARC  # a Move cannot hold it: ours must reject such a program
    return None


class _Canon:
    """The bits of emccanon state needed to put rs274's program coordinates into the G53 frame."""

    def __init__(self) -> None:
        self.unit = 1.0  # mm per program unit
        self.g5x = [0.0] * 6  # mm/deg
        self.g92 = [0.0] * 6
        self.rotation = 0.0  # deg
        self.g5x_res = self.g92_res = PRINT_HALF_ULP  # print resolution of the offsets, mm
        self.plane = "XY"
        self.feed_raw = 0.0  # program units/min as printed
        self.feed_unit = 1.0  # units in force when the feed was set
        self.tool = (0.0, 0.0, 0.0)
        self.selected = 0
        self.spindle_dir = 0
        self.spindle_speed = 0.0

    def offsets(self, values: Sequence[float]) -> list[float]:
        lin = [v * self.unit for v in values[:3]]
        return lin + list(values[3:6]) + [0.0] * (6 - len(values[3:6]))

    def to_machine(self, p: Sequence[float]) -> Vec6:
        """Program position (program units, deg) -> G53 position (mm, deg)."""
        q = [p[i] * self.unit + self.g92[i] if i < 3 else p[i] + self.g92[i] for i in range(6)]
        if self.rotation:
            t = math.radians(self.rotation)
            q[0], q[1] = q[0] * math.cos(t) - q[1] * math.sin(t), q[0] * math.sin(t) + q[1] * math.cos(t)
        return tuple(q[i] + self.g5x[i] for i in range(6))

    @property
    def tol(self) -> float:
        return POS_TOL + PRINT_HALF_ULP * self.unit + self.g5x_res + self.g92_res


# ARC_FEED(first_end, second_end, first_axis, second_axis, rotation, axis_end, a, b, c): the in-plane
# axes in rs274's order and the index of the normal axis.
_ARC_AXES = {"XY": (0, 1, 2), "XZ": (2, 0, 1), "YZ": (1, 2, 0)}


_SPINDLE_DIR = {"START_SPINDLE_CLOCKWISE": 1, "START_SPINDLE_COUNTERCLOCKWISE": -1}


def parse_trace(trace: str) -> list[Rec]:
    """rs274 canonical trace -> records in the G53 frame (mm, deg, mm/min)."""
    canon = _Canon()
    recs: list[Rec] = []
    pos: Vec6 = ORIGIN
    for line, cmd, args in trace_commands(trace):
        if cmd == "USE_LENGTH_UNITS":
            canon.unit = _UNITS[args.strip()]
        elif cmd == "SET_G5X_OFFSET":
            canon.g5x = canon.offsets(_nums(args)[1:])
            canon.g5x_res = PRINT_HALF_ULP * canon.unit
        elif cmd == "SET_G92_OFFSET":
            canon.g92 = canon.offsets(_nums(args))
            canon.g92_res = PRINT_HALF_ULP * canon.unit
        elif cmd == "SET_XY_ROTATION":
            canon.rotation = _nums(args)[0]
        elif cmd == "SELECT_PLANE":
            canon.plane = _PLANES[args.strip()]
        elif cmd == "SET_FEED_RATE":
            canon.feed_raw, canon.feed_unit = _nums(args)[0], canon.unit
        elif cmd == "USE_TOOL_LENGTH_OFFSET":
            v = _nums(args)
            canon.tool = (v[0] * canon.unit, v[1] * canon.unit, v[2] * canon.unit)
        elif cmd in ("STRAIGHT_TRAVERSE", "STRAIGHT_FEED"):
            end = canon.to_machine(_nums(args)[:6])
            kind = "rapid" if cmd == "STRAIGHT_TRAVERSE" else "feed"
            recs.append(Rec(kind, line, end=end, feed=_ref_feed(canon, pos, end) if kind == "feed" else 0.0,
                            tool_offset=canon.tool, tol=canon.tol, feed_tol=_feed_tol(canon),
                            feed_floor=_feed_floor(canon)))
            pos = end
        elif cmd == "ARC_FEED":
            recs.append(_arc(canon, line, _nums(args), pos))
            pos = recs[-1].end or pos
        elif cmd == "DWELL":
            recs.append(Rec("dwell", line, value=_nums(args)[0], tol=PRINT_HALF_ULP))
        elif cmd == "SELECT_TOOL":
            canon.selected = int(_nums(args)[0])
        elif cmd == "CHANGE_TOOL":  # its argument is a table slot; the tool is the one selected
            recs.append(Rec("tool_change", line, value=float(canon.selected)))
        elif cmd in ("PROGRAM_STOP", "OPTIONAL_PROGRAM_STOP"):
            recs.append(Rec("pause", line))
        elif cmd == "PROGRAM_END":
            recs.append(Rec("end", line))
        elif cmd in ("START_SPINDLE_CLOCKWISE", "START_SPINDLE_COUNTERCLOCKWISE", "STOP_SPINDLE_TURNING",
                     "SET_SPINDLE_SPEED"):
            if cmd == "SET_SPINDLE_SPEED":
                canon.spindle_speed = _nums(args)[1]
            else:
                canon.spindle_dir = _SPINDLE_DIR.get(cmd, 0)
            signed_rpm = canon.spindle_dir * canon.spindle_speed
            recs.append(Rec("spindle", line, value=signed_rpm, tol=PRINT_HALF_ULP))
        elif cmd in ("MIST_ON", "FLOOD_ON", "MIST_OFF", "FLOOD_OFF"):
            value = {"MIST_ON": 7, "FLOOD_ON": 8, "MIST_OFF": -7, "FLOOD_OFF": -8}[cmd]
            recs.append(Rec("coolant_raw", line, value=float(value)))
    return normalise(recs)


def _arc(canon: _Canon, line: int, v: list[float], start: Vec6) -> Rec:
    first, second, normal = _ARC_AXES[canon.plane]
    prog = [0.0] * 6
    prog[first], prog[second], prog[normal] = v[0], v[1], v[5]
    prog[3:6] = v[6:9]
    end = canon.to_machine(prog)
    c = list(prog)
    c[first], c[second] = v[2], v[3]
    centre = canon.to_machine(c)
    i, j = sorted((first, second))  # our centre is in XY / XZ / YZ order
    rec = Rec("arc", line, end=end, center=(centre[i], centre[j]), plane=canon.plane, turns=int(v[4]),
              tool_offset=canon.tool, tol=canon.tol, feed_tol=_feed_tol(canon), feed_floor=_feed_floor(canon))
    return replace(rec, feed=_ref_feed(canon, start, end, rec))


def _ref_feed(canon: _Canon, start: Vec6, end: Vec6, arc: Rec | None = None) -> float:
    # emccanon converts the feed with the units in force at SET_FEED_RATE, and uses it as deg/min
    # (no conversion) when only rotary axes move. "Moves" is judged at print resolution: after a
    # G20/G21 switch an axis the block does not name prints a rounded, slightly different value.
    def moved(axes: range) -> bool:
        return any(abs(end[i] - start[i]) > canon.tol for i in axes)

    linear = arc is not None or moved(range(3)) or not moved(range(3, 6))
    return canon.feed_raw * (canon.feed_unit if linear else 1.0)


def _feed_tol(canon: _Canon) -> float:
    return PRINT_HALF_ULP * canon.feed_unit


def _feed_floor(canon: _Canon) -> float:
    # rs274 clamps inverse-time feeds to 0.1 units/min; a printed 0.1 may be such a clamp.
    return 0.1 * canon.feed_unit if abs(canon.feed_raw - 0.1) < 1e-9 else 0.0


def normalise(recs: Iterable[Rec]) -> list[Rec]:
    """Apply the shared normalisations (see module docstring) to a record stream."""
    return _state_changes(_fold_stops_into_end(recs))


def _fold_stops_into_end(recs: Iterable[Rec]) -> list[Rec]:
    out: list[Rec] = []
    for r in recs:
        if r.kind == "end":  # M2 stops spindle and coolant anyway; rs274 says so, we need not
            while out and (out[-1].kind in ("spindle", "coolant") and out[-1].value in (0.0, 9.0)
                           or out[-1].kind == "coolant_raw" and out[-1].value < 0):
                out.pop()
        out.append(r)
    return out


def _state_changes(recs: Iterable[Rec]) -> list[Rec]:
    out: list[Rec] = []
    spindle = 0.0
    mist = flood = False
    for r in recs:
        if r.kind == "spindle":
            if out and out[-1].kind == "spindle":  # changes with nothing between (S then M3): last counts
                out.pop()
                spindle = _last_spindle(out)
            if abs(r.value - spindle) <= 1e-9:
                continue
            spindle = r.value
        elif r.kind in ("coolant_raw", "coolant"):
            before = (mist, flood)
            if r.value == 7:
                mist = True
            elif r.value == 8:
                flood = True
            elif r.value == 9:  # ours: M9, everything off
                mist = flood = False
            elif r.value == -7:  # rs274: MIST_OFF
                mist = False
            else:  # rs274: FLOOD_OFF
                flood = False
            if (mist, flood) == before or (r.value < 0 and (mist or flood)):
                continue  # no change, or one half of rs274's MIST_OFF + FLOOD_OFF for an M9
            r = Rec("coolant", r.where, value=r.value if r.value > 0 and (mist or flood) else 9.0)
        out.append(r)
    return out


def _last_spindle(recs: Sequence[Rec]) -> float:
    return next((r.value for r in reversed(recs) if r.kind == "spindle"), 0.0)


def from_ours(moves: Iterable[Move], add_end: bool = False) -> list[Rec]:
    """Our :class:`Move` stream -> records (inverse-time feeds converted to units/min).

    ``add_end`` adds a program end after the last move (where M2 was appended for rs274).
    """
    recs: list[Rec] = []
    pos: tuple[float, ...] = ORIGIN
    for m in moves:
        if m.kind in MOTION:
            assert m.end is not None
            rec = Rec(m.kind, m.line, end=tuple(map(float, m.end)), center=m.center, plane=m.plane,
                      turns=m.turns, tool_offset=tuple(m.tool_offset))
            if m.kind != "rapid":
                scale = move_length(pos, rec) if m.feed_mode == "inverse_time" else 1.0
                rec = replace(rec, feed=m.feed * scale)
            recs.append(rec)
        elif m.kind in ("dwell", "tool_change", "pause", "end", "spindle", "coolant"):
            recs.append(Rec(m.kind, m.line, value=float(m.value)))
        if m.end is not None:  # events carry the position too: G43 moves the tool tip
            pos = tuple(map(float, m.end))
    if add_end:
        recs.append(Rec("end", recs[-1].where if recs else 0))
    return normalise(recs)


def move_length(start: Sequence[float], rec: Rec) -> float:
    """LinuxCNC's length of a move for inverse time: XYZ (helix) length, else ABC length."""
    end = rec.end
    assert end is not None
    if rec.kind == "arc" and rec.center is not None and rec.plane in _ARC_AXES:
        first, second, normal = _ARC_AXES[rec.plane]
        i, j = sorted((first, second))
        ci, cj = rec.center
        centre = {i: ci, j: cj}
        a0 = math.atan2(start[second] - centre[second], start[first] - centre[first])
        a1 = math.atan2(end[second] - centre[second], end[first] - centre[first])
        sweep = (a1 - a0) % (2 * math.pi) if rec.turns > 0 else (a0 - a1) % (2 * math.pi)
        if sweep < 1e-12:
            sweep = 2 * math.pi
        sweep += (abs(rec.turns) - 1) * 2 * math.pi
        radius = math.hypot(start[first] - centre[first], start[second] - centre[second])
        return math.hypot(radius * sweep, end[normal] - start[normal])
    lin = math.dist(start[:3], end[:3])
    return lin if lin > 1e-10 else math.dist(start[3:6], end[3:6])


# --------------------------------------------------------------------------------------------------
# Comparison
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Difference:
    """First place where our records and rs274's disagree."""

    index: int  # 0-based position in the normalised record list
    ours_line: int  # source line of our record (0 if we ran out)
    trace_line: int  # line of rs274's trace (0 if it ran out)
    what: str
    ours: str
    theirs: str

    def __str__(self) -> str:
        return (f"#{self.index} {self.what}: ours (line {self.ours_line}) {self.ours} "
                f"vs rs274 (trace line {self.trace_line}) {self.theirs}")


def _fmt(v: object) -> str:
    if isinstance(v, tuple):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    if isinstance(v, float | int) and not isinstance(v, bool):
        return f"{v:.4f}"
    return str(v)


def _brief(r: Rec | None) -> str:
    if r is None:
        return "<none>"
    if r.kind in MOTION:
        extra = f" c={_fmt(r.center)} {r.plane} turns={r.turns}" if r.kind == "arc" else ""
        feed = f" F{r.feed:.4f}" if r.kind != "rapid" else ""
        return f"{r.kind} {_fmt(r.end)}{extra}{feed}"
    return f"{r.kind} {r.value:g}"


def _close(a: Sequence[float], b: Sequence[float], tol: float) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def compare_rec(ours: Rec, ref: Rec) -> str | None:
    """Name of the first field in which ``ours`` differs from the reference record, or None."""
    if ours.kind != ref.kind:
        return "kind"
    tol = max(ref.tol, POS_TOL)
    if ours.kind in MOTION:
        if not _close(ours.end, ref.end, tol):  # type: ignore[arg-type]
            return "end"
        if ours.kind == "arc":
            if ours.plane != ref.plane:
                return "plane"
            if ours.center is None or not _close(ours.center, ref.center, tol):  # type: ignore[arg-type]
                return "center"
            if ours.turns != ref.turns:
                return "turns"
        if ours.kind != "rapid" and not _feed_close(ours.feed, ref):
            return "feed"
        if not _close(ours.tool_offset, ref.tool_offset, tol):
            return "tool_offset"
    elif ours.kind in ("end", "pause"):
        return None  # M2 vs M30, M0 vs M1: the same canonical command
    elif not math.isclose(ours.value, ref.value, rel_tol=1e-6, abs_tol=max(ref.tol, 1e-9) + 1e-9):
        return "value"
    return None


def _feed_close(ours: float, ref: Rec) -> bool:
    if ref.feed_floor and ours <= ref.feed_floor * (1 + FEED_REL_TOL):
        return True
    return math.isclose(ours, ref.feed, rel_tol=FEED_REL_TOL, abs_tol=ref.feed_tol + 1e-9)


def first_difference(ours: Sequence[Rec], ref: Sequence[Rec]) -> Difference | None:
    """First place where the two record lists differ (kind, geometry, feed, count), or None.

    The lists are walked side by side; a straight move that does not leave the tolerance ball of the
    previous position (rs274 repeats the retract point in canned cycles; it prints moves of a few
    micrometres as null moves) is passed over on either side when it is what keeps them apart.
    """
    i = j = 0
    pos_ours = pos_ref = ORIGIN
    tol = POS_TOL
    while i < len(ours) or j < len(ref):
        a = ours[i] if i < len(ours) else None
        b = ref[j] if j < len(ref) else None
        if b is not None and b.kind in MOTION:
            tol = max(b.tol, POS_TOL)
        what = "count" if a is None or b is None else compare_rec(a, b)
        if not what:
            pos_ours, pos_ref = a.end or pos_ours, b.end or pos_ref  # type: ignore[union-attr]
            i, j = i + 1, j + 1
        elif a is not None and _is_null(a, pos_ours, tol):
            i += 1
        elif b is not None and _is_null(b, pos_ref, tol):
            j += 1
        else:
            if what == "count":
                what = f"count ({len(ours)} ours / {len(ref)} rs274 records)"
            return Difference(i, a.where if a else 0, b.where if b else 0, what, _brief(a), _brief(b))
    return None


def _is_null(r: Rec, start: Sequence[float], tol: float) -> bool:
    return r.kind in ("rapid", "feed") and _close(r.end, start, tol)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------
# Corpus cases
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Case:
    """One program of the shared corpus. ``tool_table`` is a LinuxCNC .tbl in rs274's inches."""

    id: str
    program: Path
    tool_table: Path | None = None
    expected: Path | None = None  # rs274 trace shipped with an interp_tests case
    bad: bool = False  # an interp_tests/bad case: must be rejected
    expected_error: str = ""
    large: bool = False  # large/ or over SLOW_LINES lines: marked slow
    parameters: tuple[tuple[int, float], ...] = ()  # initial numbered parameters, mm/deg

    def tools(self) -> dict[int, Tool]:
        return read_tbl(self.tool_table) if self.tool_table else default_tools()


def corpus_available() -> bool:
    return CORPUS_DIR.is_dir()


def corpus_cases(root: Path = CORPUS_DIR) -> list[Case]:
    """Every program of the corpus: plain folders, interp_tests cases (test.sh), good/ and bad/."""
    if not root.is_dir():
        return []
    cases: list[Case] = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and p.name != "interp_tests"):
        for prog in sorted(folder.iterdir()):
            if prog.suffix.lower() in PROGRAM_SUFFIXES:
                big = folder.name == "large" or _line_count(prog) > SLOW_LINES
                cases.append(Case(_rel(prog, root), prog, large=big))
    tests = root / "interp_tests"
    for script in sorted(tests.rglob("test.sh")):
        case = _interp_case(script, root)
        if case:
            cases.append(case)
    for prog in sorted((tests / "good").glob("*.ngc")):
        cases.append(Case(_rel(prog, root), prog, expected=prog.with_name(prog.name + ".expected")))
    for prog in sorted((tests / "bad").glob("*.ngc")):
        first = prog.read_text(errors="replace").splitlines()[0] if prog.stat().st_size else ""
        expected = first[1:] if first.startswith(";") else first[1:-1] if first.startswith("(") else ""
        cases.append(Case(_rel(prog, root), prog, bad=True, expected_error=expected.strip()))
    return cases


def _line_count(path: Path) -> int:
    with path.open("rb") as f:
        return sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b""))


def _rel(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


def _interp_case(script: Path, root: Path) -> Case | None:
    m = re.search(r"rs274\s+(.*?)\s*\|", script.read_text()) or re.search(r"rs274\s+(.*)", script.read_text())
    if not m:
        return None
    args = m.group(1).split()
    table = args[args.index("-t") + 1] if "-t" in args else None
    prog = args[args.index("-g") + 1]
    folder = script.parent
    return Case(_rel(folder / prog, root), folder / prog, tool_table=folder / table if table else None,
                expected=folder / "expected")


# --------------------------------------------------------------------------------------------------
# Our side
# --------------------------------------------------------------------------------------------------


def our_interpreter() -> tuple[type, Callable[..., Iterator[Move]]]:
    """(InterpreterOptions, interpret) of modpkm_cnc.interpreter."""
    try:
        from modpkm_cnc.interpreter import InterpreterOptions, interpret
    except ImportError:  # the package may not re-export them yet
        from modpkm_cnc.interpreter.interpreter import InterpreterOptions, interpret
    return InterpreterOptions, interpret


def run_ours(case: Case, require_end: bool = True) -> list[Move]:
    """Interpret a case with our interpreter, from the same tool table as rs274 (mm)."""
    InterpreterOptions, interpret = our_interpreter()

    tools = {t.number: (0.0, 0.0, t.z) for t in case.tools().values()}
    options = InterpreterOptions(tool_table=tools, require_program_end=require_end,
                                 parameters=dict(case.parameters) or None)
    return list(interpret(case.program, options=options))


# --------------------------------------------------------------------------------------------------
# Outcome of one case, and the report
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Outcome:
    """What happened with one case: ``status`` is one of STATUSES."""

    case: str
    status: str
    ours: int = 0  # records compared
    ref: int = 0
    detail: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)


STATUSES = ("match", "differ", "ours_error", "ours_crash", "rejected", "accepted_bad", "out_of_scope")


def evaluate(case: Case) -> Outcome:
    """Run both interpreters on a case and classify the result."""
    text = case.program.read_bytes().decode("utf-8", "replace")
    if case.bad:
        return _evaluate_bad(case)
    if case.id in OUT_OF_SCOPE_BY_NAME:
        return Outcome(case.id, "out_of_scope", detail=OUT_OF_SCOPE_BY_NAME[case.id])
    ref_run = run_rs274(case.program, case.tools(), var_text(dict(case.parameters)))
    reason = source_out_of_scope(text)
    if not ref_run.ok:
        # Not compared; but say whether ours rejects it too when it is within our dialect.
        ours = "" if reason or "crashed" in ref_run.error else f"; ours: {_our_verdict(case)}"
        return Outcome(case.id, "out_of_scope", detail=f"rs274 rejects it: {ref_run.error}{ours}")
    reason = reason or trace_out_of_scope(ref_run.trace)
    if reason == ROTATED_ARC:
        return Outcome(case.id, "out_of_scope", detail=f"{reason}; ours: {_our_verdict(case)}")
    if reason:
        return Outcome(case.id, "out_of_scope", detail=reason)
    notes = ("M2 appended for rs274",) if ref_run.end_appended else ()
    ref = parse_trace(ref_run.trace)
    if ref_run.end_appended and ref and ref[-1].kind == "end":
        ref = ref[:-1]
    from modpkm_cnc.errors import GCodeError

    try:
        ours = from_ours(run_ours(case, require_end=not ref_run.end_appended), add_end=ref_run.end_appended)
    except GCodeError as exc:
        return Outcome(case.id, "ours_error", ref=len(ref), detail=str(exc), notes=notes)
    except Exception as exc:  # noqa: BLE001 - anything else escaping the interpreter is a bug
        detail = f"{type(exc).__name__}: {exc}"
        return Outcome(case.id, "ours_crash", ref=len(ref), detail=detail, notes=notes)
    if ref_run.end_appended and ours and ours[-1].kind == "end":
        ours = ours[:-1]
    diff = first_difference(ours, ref)
    if diff:
        return Outcome(case.id, "differ", len(ours), len(ref), str(diff), notes)
    return Outcome(case.id, "match", len(ours), len(ref), notes=notes)


def _our_verdict(case: Case) -> str:
    from modpkm_cnc.errors import GCodeError

    try:
        run_ours(case)
    except GCodeError as exc:
        return f"rejects it too ({exc.message})"
    except Exception as exc:  # noqa: BLE001
        return f"crashes ({type(exc).__name__}: {exc})"
    return "accepts it"


def _evaluate_bad(case: Case) -> Outcome:
    from modpkm_cnc.errors import GCodeError

    try:
        moves = run_ours(case)
    except GCodeError as exc:
        same = case.expected_error.lower() in str(exc).lower()
        return Outcome(case.id, "rejected", detail=f"{'same' if same else 'other'} message: {exc.message}",
                       notes=(f"expected: {case.expected_error}",))
    except Exception as exc:  # noqa: BLE001
        return Outcome(case.id, "ours_crash", detail=f"{type(exc).__name__}: {exc}")
    return Outcome(case.id, "accepted_bad", ours=len(moves),
                   detail=f"accepted; rs274 says: {case.expected_error}")


def markdown_table(outcomes: Sequence[Outcome]) -> str:
    """The result tables: counts; compared programs; bad/ cases; out-of-scope programs with reasons."""
    count = {s: sum(o.status == s for o in outcomes) for s in STATUSES}
    compared = [o for o in outcomes if o.status in ("match", "differ", "ours_error", "ours_crash")]
    bad = [o for o in outcomes if o.status in ("rejected", "accepted_bad")
           or (o.status == "ours_crash" and "/bad/" in o.case)]
    skipped = [o for o in outcomes if o.status == "out_of_scope"]
    lines = [
        f"Programs compared with rs274: **{len(compared)}**; matched **{count['match']}**, "
        f"differing **{count['differ']}**, rejected by ours **{count['ours_error']}**, "
        f"crashed **{count['ours_crash']}**. `bad/` cases rejected by ours **{count['rejected']}** of "
        f"**{len(bad)}**. Out of scope **{len(skipped)}**.",
        "",
        "| program | result | records ours / rs274 "
        "| first difference (record #, our source line, ours vs rs274) |",
        "|---|---|---:|---|",
    ]
    lines += [f"| `{o.case}` | {o.status} | {o.ours} / {o.ref} | {_cell(o)} |" for o in compared]
    lines += ["", "| `bad/` case | result | our message vs rs274's |", "|---|---|---|"]
    lines += [f"| `{o.case}` | {o.status} | {_cell(o)} |" for o in bad]
    lines += ["", "| out of scope | reason |", "|---|---|"]
    lines += [f"| `{o.case}` | {_cell(o)} |" for o in skipped]
    return "\n".join(lines) + "\n"


def _cell(o: Outcome) -> str:
    detail = o.detail
    if o.notes:
        detail = f"{detail} ({'; '.join(o.notes)})" if detail else "; ".join(o.notes)
    return detail.replace("|", "\\|").replace("\n", " ")


def write_report(outcomes: Sequence[Outcome], path: Path = REPORT_PATH) -> None:
    """Write the result table into the report file between its markers (or create it)."""
    begin, end = "<!-- results: begin -->", "<!-- results: end -->"
    table = f"{begin}\n{markdown_table(outcomes)}{end}"
    text = path.read_text() if path.exists() else f"# rs274 differential results\n\n{begin}\n{end}\n"
    if begin in text and end in text:
        text = text[: text.index(begin)] + table + text[text.index(end) + len(end):]
    else:
        text += "\n" + table + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def main(argv: list[str]) -> int:
    if RS274 is None or not corpus_available():
        print("rs274 or the shared corpus is missing", file=sys.stderr)
        return 1
    cases = corpus_cases()
    if argv and argv[0] != "--report":
        cases = [c for c in cases if any(a in c.id for a in argv)]
    outcomes = []
    for case in cases:
        start = time.perf_counter()
        outcomes.append(evaluate(case))
        o = outcomes[-1]
        print(f"{o.status:13s} {time.perf_counter() - start:6.2f}s {case.id} {o.detail}", file=sys.stderr)
    print(markdown_table(outcomes))
    if argv[:1] == ["--report"]:
        write_report(outcomes)
        print(f"written {os.path.relpath(REPORT_PATH)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main(sys.argv[1:]))
