"""Streaming RS-274/NGC interpreter (LinuxCNC dialect) producing canonical :class:`Move` objects.

Internally every length is in millimetres and every angle in degrees. ``cur`` is the position of the
tool tip in program coordinates (the current G5x system with G92/G52 applied, as LinuxCNC's
``current_x``); a move's ``end`` is ``rotate(cur + g92, R) + g5x`` (the G53 frame, tool length offset
not applied; R is the XY rotation of G10 L2 R). LinuxCNC's ``rs274`` trace prints ``cur`` in program
units, so ``end`` is the trace position put through the same formula, and the spindle-nose position
is ``end + tool_offset``. G43 itself does not move the machine: the tool tip's program position
changes by the offset difference until an axis is programmed again (rs274 undoes that shift after an
M6 on the same or a later line, see :meth:`Interpreter._execute`).

The program is read line by line from the file; loops and subroutine calls seek back in it, so memory
does not grow with the length of the program.

Plain CAM lines (G0-G3 with axis, centre and F words, no expressions) take fast paths: ``_plain``
runs them a read buffer at a time with the modal state in local variables, ``_canonical`` and
``_fast`` take them one by one where ``_plain`` does not (incremental mode, rotation, inverse time).
Each refuses whatever it is not sure of, for the full reader (``run(fast=False)``, the reference:
tests/test_interpreter_fast.py holds the fast paths to it).
"""

from __future__ import annotations

import io
import math
import os
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

from modpkm_cnc.errors import GCodeError
from modpkm_cnc.interpreter import cycles
from modpkm_cnc.interpreter.expressions import ParseError
from modpkm_cnc.interpreter.lexer import Block, blanks_out, column, normalize, oword_args, parse
from modpkm_cnc.interpreter.moves import Move
from modpkm_cnc.interpreter.parameters import Parameters

INCH = 25.4
# LinuxCNC 2.9's tolerances: R-format reach and zero radius 0.00005 inch in either unit system
# (measured with its rs274), centre-format radius mismatch per interp_tests/bad/README.arc-radius-tolerance
_TOL_R = 0.00005 * INCH  # mm
_TOL_ABS = {False: 2 * 0.01 * math.sqrt(2), True: 2 * 0.001 * math.sqrt(2)}
_TOL_REL = 0.001
_G83_RAPID_DELTA = 0.010 * INCH  # mm

# G code (times ten) -> modal group, as LinuxCNC's gees[] table
_G_GROUP: dict[int, int] = {
    40: 0, 100: 0, 280: 0, 281: 0, 300: 0, 301: 0, 520: 0, 530: 0, 920: 0, 921: 0, 922: 0, 923: 0,
    0: 1, 10: 1, 20: 1, 30: 1, 730: 1, 800: 1, 810: 1, 820: 1, 830: 1, 850: 1, 860: 1, 870: 1,
    880: 1, 890: 1,
    170: 2, 180: 2, 190: 2,
    900: 3, 910: 3,
    901: 4, 911: 4,
    930: 5, 940: 5,
    200: 6, 210: 6,
    400: 7,
    430: 8, 431: 8, 432: 8, 490: 8,
    980: 10, 990: 10,
    540: 12, 550: 12, 560: 12, 570: 12, 580: 12, 590: 12, 591: 12, 592: 12, 593: 12,
    610: 13, 611: 13, 640: 13,
    970: 14,
    80: 15,
}
_UNSUPPORTED_G: dict[int, str] = {
    50: "G5 cubic spline", 51: "G5.1 quadratic spline", 52: "G5.2 NURBS", 53: "G5.3 NURBS",
    70: "G7 lathe diameter mode", 171: "G17.1 UV plane", 181: "G18.1 WU plane", 191: "G19.1 VW plane",
    330: "G33 spindle synchronized motion", 331: "G33.1 rigid tapping",
    382: "G38.2 probing", 383: "G38.3 probing", 384: "G38.4 probing", 385: "G38.5 probing",
    410: "G41 cutter radius compensation", 411: "G41.1 cutter radius compensation",
    420: "G42 cutter radius compensation", 421: "G42.1 cutter radius compensation",
    700: "G70 lathe finishing cycle", 710: "G71 lathe roughing cycle", 720: "G72 lathe facing cycle",
    740: "G74 left-hand tapping cycle", 760: "G76 threading cycle", 840: "G84 tapping cycle",
    950: "G95 feed per revolution", 960: "G96 constant surface speed",
    682: "G68.2 tilted work plane", 683: "G68.3 tilted work plane", 684: "G68.4 tilted work plane",
    690: "G69 tilted work plane cancel",
}
_M_GROUP: dict[int, int] = {
    0: 4, 1: 4, 2: 4, 30: 4, 60: 4,
    6: 6, 61: 6,
    3: 7, 4: 7, 5: 7,
    7: 8, 8: 8, 9: 8,
    48: 9, 49: 9, 50: 9, 51: 9, 52: 9, 53: 9,
    98: 10, 99: 10,
}
_UNSUPPORTED_M = {19: "M19 spindle orientation", 62: "M62 digital output", 63: "M63 digital output",
                  64: "M64 digital output", 65: "M65 digital output", 66: "M66 wait on input",
                  67: "M67 analog output", 68: "M68 analog output", 70: "M70 save modal state",
                  71: "M71 invalidate modal state", 72: "M72 restore modal state",
                  73: "M73 save and autorestore modal state"}
_CYCLES = frozenset((730, 810, 820, 830, 850, 860, 870, 880, 890))  # LinuxCNC's is_a_cycle
_AXIS_INDEX = {"x": 0, "y": 1, "z": 2, "a": 3, "b": 4, "c": 5}
# LinuxCNC's read-only names this interpreter has no value for (as rs274: also every #<_abs_...>)
_READ_ONLY = frozenset({"u", "v", "w", "flood", "mist"})
_PLANES = {170: ("XY", 0, 1, 2, "i", "j", "k"), 180: ("XZ", 2, 0, 1, "k", "i", "j"),
           190: ("YZ", 1, 2, 0, "j", "k", "i")}
_COORD_INDEX = {540: 1, 550: 2, 560: 3, 570: 4, 580: 5, 590: 6, 591: 7, 592: 8, 593: 9}
_SUB_LINE = re.compile(r"/?(?:n[\d.]*)?o(<[^>]*>|\d+)sub")
_PROGRAM_LINE = re.compile(r"/?(?:n[\d.]*)?o(\d+)\0*$")  # Fanuc-style "O1000" (M98 target)


@dataclass(frozen=True)
class InterpreterOptions:
    """Options of :func:`interpret`.

    ``tool_table``: tool number -> tool length offsets (X, Y, Z) in mm for G43 H / G43.2; ``None``
    means every tool has zero offsets (a given table makes unknown tools an error, as LinuxCNC).
    ``subroutine_path``: extra folders searched for ``o<name> call`` files after the program's own.
    ``block_delete``: skip lines starting with ``/`` (LinuxCNC's switch, off by default).
    ``require_program_end``: a program must end with M2/M30 or ``%`` (LinuxCNC's rule).
    ``parameters``: initial numbered parameters (like a LinuxCNC .var file); offsets and home
    positions (#5161.., #5181.., #5211.., #5221..) are machine units: mm and degrees.
    """

    tool_table: Mapping[int, tuple[float, float, float]] | None = None
    subroutine_path: tuple[Path, ...] = ()
    max_loop_iterations: int = 10_000_000
    max_call_depth: int = 100
    block_delete: bool = False
    require_program_end: bool = True
    parameters: Mapping[int, float] | None = None


def read_tool_table(path: str | os.PathLike) -> dict[int, tuple[float, float, float]]:
    """Parse a LinuxCNC ``.tbl`` file (``T1 P1 X.. Y.. Z.. D.. ;comment``) -> {tool: (x, y, z)}.

    Values are taken as millimetres (the units of a metric machine's tool table).
    """
    from modpkm_cnc.errors import MachineFileError

    table: dict[int, tuple[float, float, float]] = {}
    name = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise MachineFileError(name, "", f"cannot read tool table: {exc.strerror}") from None
    for lineno, raw in enumerate(text.splitlines(), 1):
        body = raw.split(";", 1)[0].strip()
        if not body:
            continue
        fields: dict[str, float] = {}
        for item in body.split():
            letter, value = item[0].upper(), item[1:]
            try:
                fields[letter] = float(value)
            except ValueError:
                raise MachineFileError(name, f"line {lineno}", f"bad field {item!r} (expected e.g. Z12.5)"
                                       ) from None
        if "T" not in fields:
            raise MachineFileError(name, f"line {lineno}", "missing T word (tool number)")
        table[int(fields["T"])] = (fields.get("X", 0.0), fields.get("Y", 0.0), fields.get("Z", 0.0))
    return table


def _bytes_of(text: str) -> bytes:
    """The bytes a text is read as (see :class:`_Source`): Latin-1 when it holds only Latin-1
    characters, so that columns count its characters and messages show them (a Latin-1 file sent as
    text, e.g. to the service, reads as the file would); UTF-8 otherwise."""
    try:
        return text.encode("latin-1")
    except UnicodeEncodeError:
        return text.encode("utf-8")


class _Source:
    """A program or subroutine file read line by line, with seekable positions.

    The file is read in chunks and decoded as Latin-1, so that character offsets are byte offsets
    (positions to seek back to for loops and calls); G-code itself is ASCII.
    """

    __slots__ = ("name", "path", "_f", "offset", "lineno", "subs", "start", "_lines", "_i", "_tail")
    CHUNK = 1 << 16

    def __init__(self, name: str, path: Path | None, data: bytes | None = None) -> None:
        self.name, self.path = name, path
        if data is None:
            try:
                self._f = open(path, "rb")  # noqa: SIM115 - closed by Interpreter.close
            except OSError as exc:
                raise GCodeError(name, 0, 0, f"cannot open program: {exc.strerror}") from None
        else:
            self._f = io.BytesIO(data)
        self.offset = 0          # after the last line read
        self.start = 0           # where the last line read starts
        self.lineno = 0
        self.subs: dict[str, tuple[int, int]] | None = None  # sub name -> position after "sub" line
        self._lines: list[str] = []
        self._i = 0
        self._tail = ""

    def readline(self) -> str | None:
        """The next line without its newline, or None at the end of the file."""
        if self._i >= len(self._lines) and not self._fill():
            return None
        line = self._lines[self._i]
        self._i += 1
        self.start = self.offset
        self.offset += len(line) + 1
        self.lineno += 1
        return line

    def _fill(self) -> bool:
        at_start = self._f.tell() == 0
        data = self._f.read(self.CHUNK)
        if at_start and data.startswith(b"\xef\xbb\xbf"):  # a UTF-8 byte order mark: blanks, offsets kept
            data = b"   " + data[3:]
        if not data:
            if not self._tail:
                return False
            self._lines, self._i, self._tail = [self._tail], 0, ""
            return True
        lines = (self._tail + data.decode("latin-1")).split("\n")
        self._tail = lines.pop()
        if not lines:
            return self._fill()
        self._lines, self._i = lines, 0
        return True

    def last_line_length(self) -> int | None:
        """Characters of the file's last line when it has no newline (None when the file ends with
        one); for a position at the end of the file."""
        here = self._f.tell()
        end = self._f.seek(0, io.SEEK_END)
        self._f.seek(max(0, end - self.CHUNK))
        data = self._f.read()
        self._f.seek(here)
        if data.endswith(b"\n") or (not data and end == 0):
            return None
        return len(data) - (data.rfind(b"\n") + 1)

    def tell(self) -> tuple[int, int]:
        return self.offset, self.lineno

    def seek(self, pos: tuple[int, int]) -> None:
        self._f.seek(pos[0])
        self.offset, self.lineno = pos
        self._lines, self._i, self._tail = [], 0, ""

    def index_subs(self) -> dict[str, tuple[int, int]]:
        """Positions of every ``oNAME sub`` line of the file (scanned once)."""
        if self.subs is None:
            here = self.tell()
            self.seek((0, 0))
            subs: dict[str, tuple[int, int]] = {}
            while (raw := self.readline()) is not None:
                if "o" in raw or "O" in raw:
                    try:
                        norm, _ = normalize(raw)
                    except ParseError:
                        continue
                    m = _SUB_LINE.match(norm)
                    if m:
                        subs.setdefault(m.group(1).strip("<>"), self.tell())
                    m = _PROGRAM_LINE.match(norm)
                    if m:
                        subs.setdefault(f"#{int(m.group(1))}", self.tell())
            self.subs = subs
            self.seek(here)
        return self.subs

    def close(self) -> None:
        self._f.close()


class _Frame:
    """One subroutine call: where to return, and its open control blocks."""

    __slots__ = ("source", "ret", "name", "blocks", "line", "repeats", "body")

    def __init__(self, source: _Source, ret: tuple[int, int] | None, name: str, line: int) -> None:
        self.source, self.ret, self.name, self.line = source, ret, name, line
        self.blocks: list[list] = []  # [kind, name, position, extra]
        self.repeats = 0    # M98 calls: runs still to make after this one (0 for O-word calls)
        self.body: tuple[int, int] | None = None  # M98 calls: start of the subprogram


class _Stop(Exception):
    """M2/M30 or a closing % reached: the program ends."""


class Interpreter:
    """State machine of one program run; use :func:`interpret`."""

    def __init__(self, source: str | os.PathLike, text: str | bytes | None,
                 options: InterpreterOptions) -> None:
        self.opt = options
        name = os.fspath(source)
        path = Path(name)
        if text is None:
            self.main = _Source(name, path)
            self.folders: tuple[Path, ...] = (path.resolve().parent,)
        else:  # a text has no folder of its own: its subroutine files come from subroutine_path
            self.main = _Source(name, None, text if isinstance(text, bytes) else _bytes_of(text))
            self.folders = ()
        self.sources: dict[Path, _Source] = {}
        self.called_files: dict[str, bytes] = {}  # subroutine files read, by the name they were called as
        self.src = self.main
        self.frames: list[_Frame] = [_Frame(self.main, None, "", 0)]
        self.params = Parameters()
        self.params.readonly_hook = self._named_system
        self.params.system_hook = self._system_params
        if options.parameters:
            for k, v in options.parameters.items():
                self.params.numbered[int(k)] = float(v)
        self.tools: Mapping[int, tuple[float, float, float]] | None = options.tool_table
        self.out: list[Move] = []
        self.line = 0
        self.raw = ""
        self.iterations = 0
        self.labels: dict[tuple[str, str, str], int] = {}  # (file, sub, label) -> line opening it
        # modal state
        self.cur = [0.0] * 6
        self.coord = {i: [0.0] * 6 for i in range(1, 10)}
        for i in range(1, 10):
            base = 5201 + 20 * i
            self.coord[i] = [self.params.numbered.get(base + k, 0.0) for k in range(6)]
        self.coord_rot = {i: self.params.numbered.get(5210 + 20 * i, 0.0) for i in range(1, 10)}
        self.coord_index = 1
        self.g92 = [self.params.numbered.get(5211 + k, 0.0) if self.params.numbered.get(5210) else 0.0
                    for k in range(6)]
        self.off = (0.0,) * 6
        self.rot = 0.0           # XY rotation of the current coordinate system, degrees
        self.rot_cs = (1.0, 0.0)
        self.tlo_shift = [0.0, 0.0, 0.0]  # G43/G49 shifts of cur since the last move (see _m_codes)
        self._update_offsets()
        self.cur = self.to_program((0.0,) * 6)  # the machine starts at G53 zero, as rs274
        self.tlo = (0.0, 0.0, 0.0)
        self.inch = False
        self.scale = 1.0
        self.absolute = True
        self.ijk_absolute = False
        self.plane = 170
        self.motion: int | None = None  # None: no motion mode yet (LinuxCNC starts in G80)
        self.feed = 0.0          # as programmed: units/min, or 1/min in inverse time
        self.feed_unit = 1.0     # mm per unit when F was read (LinuxCNC converts F once, then)
        self.inverse = False
        self.path_mode = "blend"
        self.p_tol = 0.0
        self.q_tol = 0.0
        self.speed = 0.0
        self.spin = 0            # +1 M3, -1 M4, 0 stopped
        self.tool = 0
        self.selected = 0
        self.retract_r = True    # G99 (R plane, LinuxCNC's default) vs G98 (initial level)
        self.axes: frozenset[str] = frozenset()
        self._seen = frozenset("fijkrp")  # word letters that need no note_axes() call
        self.value = 0.0
        self.value_returned = False
        self.resync = False
        self.started = False
        cycles.reset(self)

    # -- errors -----------------------------------------------------------------------------------
    def error(self, message: str, pos: int | None = None, col: int | None = None) -> GCodeError:
        if col is None:
            # without a position: the start of the line's text
            col = column(self.raw, pos) if pos is not None else len(self.raw) - len(self.raw.lstrip()) + 1
        return GCodeError(self.src.name, self.line, col, message)

    def word_error(self, block: Block, letter: str, message: str) -> GCodeError:
        """Error located at a word of ``block`` (re-reads the line for positions on the fast path)."""
        return self.error(message, self._word_pos(block, letter))

    def _word_pos(self, block: Block, letter: str) -> int | None:
        if block.pos is None:
            block = self._reparse(block)
        if letter in ("g", "m"):
            return None
        return block.pos.get(letter) if block.pos else None

    def _reparse(self, block: Block) -> Block:
        from modpkm_cnc.interpreter.lexer import _parse_slow

        try:
            return _parse_slow(block.norm, block.comments, self.params)
        except ParseError:
            return block

    def code_error(self, block: Block, letter: str, code: int, message: str) -> GCodeError:
        """Error located at the G or M word with ``code``."""
        slow = block if block.gpos is not None else self._reparse(block)
        codes, posl = (slow.g, slow.gpos) if letter == "g" else (slow.m, slow.mpos)
        pos = posl[codes.index(code)] if posl and code in codes else None
        return self.error(message, pos)

    # -- offsets ----------------------------------------------------------------------------------
    def _update_offsets(self) -> None:
        org = self.coord[self.coord_index]
        self.off = tuple(o + g for o, g in zip(org, self.g92, strict=True))
        self.rot = self.coord_rot[self.coord_index]
        t = math.radians(self.rot)
        self.rot_cs = (math.cos(t), math.sin(t)) if self.rot else (1.0, 0.0)

    def to_machine(self, p: list[float]) -> tuple[float, float, float, float, float, float]:
        """Program position -> G53 position: rotate(p + G92, R) + G5x, as LinuxCNC."""
        if not self.rot:
            o = self.off
            return (p[0] + o[0], p[1] + o[1], p[2] + o[2], p[3] + o[3], p[4] + o[4], p[5] + o[5])
        g, org = self.g92, self.coord[self.coord_index]
        c, s = self.rot_cs
        x, y = p[0] + g[0], p[1] + g[1]
        return (c * x - s * y + org[0], s * x + c * y + org[1], p[2] + g[2] + org[2],
                p[3] + g[3] + org[3], p[4] + g[4] + org[4], p[5] + g[5] + org[5])

    def to_program(self, e: tuple[float, ...] | list[float]) -> list[float]:
        """Inverse of :meth:`to_machine`."""
        g, org = self.g92, self.coord[self.coord_index]
        q = [e[k] - org[k] for k in range(6)]
        if self.rot:
            c, s = self.rot_cs
            q[0], q[1] = c * q[0] + s * q[1], -s * q[0] + c * q[1]
        return [q[k] - g[k] for k in range(6)]

    def _rebase(self, end: tuple[float, ...]) -> None:
        """Offsets changed: the machine stays at ``end``, the program position follows."""
        self._update_offsets()
        self.cur = self.to_program(end)

    def _set_origin(self, index: int) -> None:
        end = self._end()
        self.coord_index = index
        self._update_offsets()
        self.cur = self.to_program(end)
        self.params.numbered[5220] = float(index)

    def _set_g92(self, g92: list[float]) -> None:
        end = self._end()
        self.g92 = g92
        self._update_offsets()
        self.cur = self.to_program(end)

    def _to_prog(self, k: int, mm: float) -> float:
        return mm / self.scale if k < 3 else mm

    def _from_prog(self, k: int, value: float) -> float:
        return value * self.scale if k < 3 else value

    # -- parameters -------------------------------------------------------------------------------
    def _named_system(self, name: str) -> float | None:
        n = name[1:]
        if len(n) == 1 and n in _AXIS_INDEX:
            k = _AXIS_INDEX[n]
            return self._to_prog(k, self.cur[k])
        table = {
            "line": float(self.line), "metric": float(not self.inch), "imperial": float(self.inch),
            "absolute": float(self.absolute), "incremental": float(not self.absolute),
            "inverse_time": float(self.inverse), "units_per_minute": float(not self.inverse),
            "units_per_rev": 0.0, "coord_system": float(
                {v: k for k, v in _COORD_INDEX.items()}[self.coord_index]),
            "plane": float(self.plane), "motion_mode": float(self.motion if self.motion is not None
                                                             else 800),
            "feed": self.feed, "rpm": self.speed, "current_tool": float(self.tool),
            "selected_tool": float(self.selected), "current_pocket": float(self.tool),
            "selected_pocket": float(self.selected), "tool_offset": float(any(self.tlo)),
            "retract_r_plane": float(self.retract_r), "retract_old_z": float(not self.retract_r),
            "ijk_absolute_mode": float(self.ijk_absolute), "spindle_on": float(self.spin != 0),
            "spindle_cw": float(self.spin > 0), "value": self.value,
            "value_returned": float(self.value_returned), "call_level": float(len(self.frames) - 1),
            "task": 0.0, "vmajor": 2.0, "vminor": 9.0, "ccomp": 400.0, "lathe_diameter_mode": 0.0,
            "lathe_radius_mode": 1.0, "spindle_rpm_mode": 1.0, "spindle_css_mode": 0.0,
            "speed_override": 1.0, "feed_override": 1.0, "adaptive_feed": 0.0, "feed_hold": 0.0,
            "remap_level": 0.0,
        }
        return table.get(n)

    def _system_params(self) -> None:
        """Refresh the numbered system parameters that programs read (#5400.., #5420..)."""
        p = self.params.numbered
        p[5400] = float(self.tool)
        for k in range(3):
            p[5401 + k] = self.tlo[k] / self.scale
        for k in range(6):
            p[5420 + k] = self._to_prog(k, self.cur[k])

    def _assign(self, block: Block) -> None:
        for key, value in block.assigns:
            if isinstance(key, str):
                # The interpreter's own state (#<_x>, #<_feed>, ...): a write would be a stale copy that
                # every later read returns, so LinuxCNC refuses it and so do we.
                name = key[1:]
                if key.startswith("_") and (name in _READ_ONLY or name.startswith("abs_")
                                            or self._named_system(key) is not None):
                    raise self.error(f"Cannot assign to read-only parameter #<{key}>")
                self.params.set_named(key, value)
            else:
                if 5400 <= key <= 5413 or 5420 <= key <= 5428:  # tool and current position
                    raise self.error(f"Cannot assign to read-only parameter #{key}")
                self.params.set(key, value)
                if 5161 <= key <= 5390:
                    self._param_written(key, value)

    def _param_written(self, key: int, value: float) -> None:
        """Writing an offset parameter changes the stored offset (as LinuxCNC's G10 would)."""
        before = self._end()
        if 5221 <= key <= 5389 and (key - 5221) % 20 < 6:
            index, k = (key - 5221) // 20 + 1, (key - 5221) % 20
            self.coord[index][k] = value  # offset parameters are machine units (mm)
            if index == self.coord_index:
                self._rebase(before)
        elif 5230 <= key <= 5390 and (key - 5230) % 20 == 0:
            index = (key - 5230) // 20 + 1
            self.coord_rot[index] = value
            if index == self.coord_index:
                self._rebase(before)

    # -- moves ------------------------------------------------------------------------------------
    def _end(self) -> tuple[float, float, float, float, float, float]:
        if self.rot:
            return self.to_machine(self.cur)
        c, o = self.cur, self.off
        return (c[0] + o[0], c[1] + o[1], c[2] + o[2], c[3] + o[3], c[4] + o[4], c[5] + o[5])

    def emit(self, kind: str, **kw) -> None:
        end = self._end()
        if not all(map(math.isfinite, end)) or not all(map(math.isfinite, kw.get("center") or ())):
            raise self.error("position out of range (a coordinate is not a finite number)")
        if kind in _MOTION_KINDS:
            self.tlo_shift[0] = self.tlo_shift[1] = self.tlo_shift[2] = 0.0
        self.out.append(Move(self.line, kind, end, self.axes, path_mode=self.path_mode,
                             p_tol=self.p_tol, q_tol=self.q_tol, tool_offset=self.tlo,
                             feed_mode="inverse_time" if self.inverse else "per_minute", **kw))

    def feed_of(self, start: list[float]) -> float:
        """Feed of a move from ``start`` to ``cur``: mm/min, or deg/min if only rotary axes move."""
        if self.inverse:
            return self.feed
        c = self.cur
        if c[0] == start[0] and c[1] == start[1] and c[2] == start[2] and (
                c[3] != start[3] or c[4] != start[4] or c[5] != start[5]):
            return self.feed
        return self.feed * self.feed_unit

    def note_axes(self, words: dict) -> None:
        new = [a.upper() for a in words if a in _AXIS_INDEX and a.upper() not in self.axes]
        if new:
            self.axes = self.axes | frozenset(new)
            self._seen = self._seen | {a.lower() for a in new}

    # -- main loop --------------------------------------------------------------------------------
    def run(self, fast: bool = True) -> Iterator[Move]:
        """All moves of the program; ``fast=False`` sends every line through the full reader."""
        return chain.from_iterable(self._batches(fast))

    def _batches(self, fast: bool) -> Iterator[list[Move]]:
        """The moves in lists of whole lines, the program's errors as :class:`GCodeError`.

        The moves of the fast paths are gathered (up to ``_FLUSH``) and handed out before the next
        line for the full reader, so that the moves of the lines before an error, or before a long
        loop, come out before it."""
        out = self.out    # the moves of the line being executed (emit appends to it)
        done: list[Move] = []  # the moves of the lines executed, not yet handed out
        try:
            while True:
                if len(done) >= _FLUSH:
                    yield done
                    done = []
                called = self.src is not self.main  # a subroutine file: no fast path, lines remapped
                # after a run of plain lines the next line is known not to be canonical
                plain = fast and not called and self._plain(done)
                raw = self.src.readline()
                if raw is None:
                    self._end_of_file()
                    break
                self.raw = raw
                self.line = self.src.lineno
                move = False
                if fast:
                    if not plain:
                        move = self._canonical(raw)
                    if move is False:
                        move = self._fast(raw)
                if move is False:
                    if done:  # the full reader may take long (loops) or fail: hand out what is done
                        yield done
                        done = []
                    self._line(raw)
                elif move is not True:
                    done.append(self._in_program([move])[0] if called else move)  # the hot path
                    continue
                if out:
                    done += self._in_program(out)
                    out.clear()
        except _Stop:
            done += self._in_program(out)
            out.clear()
        except Exception as exc:
            if done:
                yield done
            if not isinstance(exc, _PYTHON_ERRORS):
                raise
            if isinstance(exc, RecursionError):
                raise self.error("expression nested too deeply") from None
            raise self.error(f"cannot interpret this line ({type(exc).__name__}: {exc})") from None
        finally:
            self.close()
        if done:
            yield done

    def _plain(self, done: list[Move]) -> bool:
        """Run the plain CAM lines ahead in the read buffer, appending their moves to ``done``.

        A plain line is one that :meth:`_canonical` takes, in absolute mode without rotation,
        inverse time, canned cycle or tool length shift pending: this loop is that method with the
        modal state in local variables and the line bookkeeping done once per run. It stops before
        anything it does not take (leaving it to the caller, with the state as that line's
        predecessors left it). Returns True if it stopped at a line that :meth:`_canonical` would
        refuse (so that the caller need not try), False if it did not look at the next line.
        """
        src = self.src
        lines, i = src._lines, src._i
        stop = min(len(lines), i + _FLUSH)
        if i >= stop or not self.absolute or self.rot or self.inverse or self.cycle_il is not None:
            return False
        ts = self.tlo_shift
        if ts[0] or ts[1] or ts[2]:
            return False
        match, arc_match = _CANON_LINE.fullmatch, _ARC_LINE.fullmatch
        new = tuple.__new__
        append = done.append
        cx, cy, cz, ca, cb, cc = self.cur
        off = self.off
        o0, o1, o2, o3, o4, o5 = off
        # the machine position (the Move's end) kept with cur: on the fast track only what changes
        p0, p1, p2, p3, p4, p5 = cx + o0, cy + o1, cz + o2, ca + o3, cb + o4, cc + o5
        # the plane: its name, in-plane axes, and where its centre words are in (I, J, K)
        pname, i1, i2, _, q1, q2, q3 = _PLANES[self.plane]
        q1, q2, q3 = "ijk".index(q1), "ijk".index(q2), "ijk".index(q3)
        swap, ijk_absolute, inch = self.plane == 180, self.ijk_absolute, self.inch
        scale, motion, feed, feed_unit = self.scale, self.motion, self.feed, self.feed_unit
        straight = motion == 0 or motion == 10
        feed_mm = feed * feed_unit
        path_mode, p_tol, q_tol, tlo = self.path_mode, self.p_tol, self.q_tol, self.tlo
        axes = self.axes
        nx, ny, nz, na, nb, nc = ("X" not in axes, "Y" not in axes, "Z" not in axes,
                                  "A" not in axes, "B" not in axes, "C" not in axes)
        first = line = src.lineno
        refused = True  # unless the loop runs to its end
        for m in map(match, lines[i:stop]):
            if m is None:
                m = arc_match(lines[i + line - first])
                if m is None:
                    break
                # a centre-format arc (G2/G3 X Y Z I J K F): as _fast and _arc, without the Block
                g, x, y, z, ai, aj, ak, f = m.groups()
                mo = motion if g is None else (20 if g == "2" else 30)
                if mo not in (20, 30) or (g is None and x is None and y is None and z is None):
                    break
                ijk = (ai, aj, ak)
                u, w = ijk[q1], ijk[q2]
                if ijk[q3] is not None or (u is None and w is None):
                    break
                fv = None if f is None else float(f)
                if (feed if fv is None else fv) <= 0.0:
                    break
                start = (cx, cy, cz)
                stop_ = (cx if x is None else float(x) * scale, cy if y is None else float(y) * scale,
                         cz if z is None else float(z) * scale)
                sx, sy, ex, ey = start[i1], start[i2], stop_[i1], stop_[i2]
                du = (0.0 if u is None else float(u)) * scale
                dw = (0.0 if w is None else float(w)) * scale
                ccx, ccy = (du, dw) if ijk_absolute else (sx + du, sy + dw)
                if _radius_fault(ccx, ccy, sx, sy, ex, ey, scale, inch) is not None:
                    break
                # taken (numbers of at most 40 digits: every coordinate is finite, as emit checks)
                if fv is not None:
                    feed, feed_unit = fv, scale
                    feed_mm = fv * scale
                cx, cy, cz = stop_
                p0, p1, p2 = cx + o0, cy + o1, cz + o2
                if (x is not None and nx) or (y is not None and ny) or (z is not None and nz):
                    self.note_axes({k: 0 for k, t in (("x", x), ("y", y), ("z", z)) if t is not None})
                    axes = self.axes
                    nx, ny, nz = "X" not in axes, "Y" not in axes, "Z" not in axes
                motion, straight = mo, False
                line += 1
                center = (ccy + off[i2], ccx + off[i1]) if swap else (ccx + off[i1], ccy + off[i2])
                append(new(Move, (line, "arc", (p0, p1, p2, p3, p4, p5),
                                  axes, center, pname, -1 if mo == 20 else 1, feed_mm, "per_minute",
                                  path_mode, p_tol, q_tol, tlo, 0.0)))
                continue
            g, x, y, z, a, b, c, z2, f = m.groups()
            if z2 is not None:  # some posts write Z after the rotary axes
                if z is not None:
                    break
                z = z2
            if g is None:
                if not straight:  # the modal motion is not G0/G1 (or there is none yet)
                    break
                if x is None and y is None and z is None and a is None and b is None and c is None:
                    break
                mo = motion
            else:
                mo = 0 if g == "0" else 10
            if f is not None:
                fv = float(f)
                if fv < 0.0 or (mo and fv == 0.0):
                    break
                feed, feed_unit = fv, scale
                feed_mm = fv * scale
            elif mo and not feed:
                break
            # no refusal past this point: the line is taken
            if a is None and b is None and c is None:  # the common case, on a fast track
                if x is not None:
                    cx = float(x) * scale
                    p0 = cx + o0
                    if nx:
                        self.note_axes({"x": 0})
                        axes, nx = self.axes, False
                if y is not None:
                    cy = float(y) * scale
                    p1 = cy + o1
                    if ny:
                        self.note_axes({"y": 0})
                        axes, ny = self.axes, False
                if z is not None:
                    cz = float(z) * scale
                    p2 = cz + o2
                    if nz:
                        self.note_axes({"z": 0})
                        axes, nz = self.axes, False
                fd = feed_mm
            else:
                lin = rot = False
                if x is not None:
                    v = float(x) * scale
                    if v != cx:
                        lin = True
                    cx = v
                    p0 = v + o0
                    if nx:
                        self.note_axes({"x": 0})
                        axes, nx = self.axes, False
                if y is not None:
                    v = float(y) * scale
                    if v != cy:
                        lin = True
                    cy = v
                    p1 = v + o1
                    if ny:
                        self.note_axes({"y": 0})
                        axes, ny = self.axes, False
                if z is not None:
                    v = float(z) * scale
                    if v != cz:
                        lin = True
                    cz = v
                    p2 = v + o2
                    if nz:
                        self.note_axes({"z": 0})
                        axes, nz = self.axes, False
                if a is not None:
                    v = float(a)
                    if v != ca:
                        rot = True
                    ca = v
                    p3 = v + o3
                    if na:
                        self.note_axes({"a": 0})
                        axes, na = self.axes, False
                if b is not None:
                    v = float(b)
                    if v != cb:
                        rot = True
                    cb = v
                    p4 = v + o4
                    if nb:
                        self.note_axes({"b": 0})
                        axes, nb = self.axes, False
                if c is not None:
                    v = float(c)
                    if v != cc:
                        rot = True
                    cc = v
                    p5 = v + o5
                    if nc:
                        self.note_axes({"c": 0})
                        axes, nc = self.axes, False
                fd = feed if rot and not lin else feed_mm  # rotary-only moves: deg/min
            motion, straight = mo, True
            line += 1
            end = (p0, p1, p2, p3, p4, p5)
            if mo:
                append(new(Move, (line, "feed", end, axes, None, None, 0, fd, "per_minute", path_mode,
                                  p_tol, q_tol, tlo, 0.0)))
            else:
                append(new(Move, (line, "rapid", end, axes, None, None, 0, 0.0, "per_minute", path_mode,
                                  p_tol, q_tol, tlo, 0.0)))
        else:
            refused = False  # the run ended at the end of the buffer or at _FLUSH lines
        j = i + line - first
        if j > i:
            cur = self.cur
            cur[0], cur[1], cur[2], cur[3], cur[4], cur[5] = cx, cy, cz, ca, cb, cc
            self.motion, self.feed, self.feed_unit = motion, feed, feed_unit
            self.started = True
            size = sum(map(len, lines[i:j])) + (j - i)  # each line and its newline
            src.start = src.offset + size - len(lines[j - 1]) - 1
            src.offset += size
            src._i, src.lineno = j, line
            self.raw, self.line = lines[j - 1], line
        return refused

    def close(self) -> None:
        self.main.close()
        for s in self.sources.values():
            s.close()

    def _end_of_file(self) -> None:
        if len(self.frames) > 1:
            f = self.frames[-1]
            raise GCodeError(self.src.name, self.src.lineno, 1,
                             f"file ended inside subroutine O<{f.name}> (expected 'O<{f.name}> endsub')")
        if self.frames[-1].blocks:
            kind, name = self.frames[-1].blocks[-1][:2]
            raise GCodeError(self.src.name, self.src.lineno, 1,
                             f"file ended inside O{name} {kind} (expected its end)")
        if self.opt.require_program_end:
            src = self.src
            tail = src.last_line_length()  # the end is after the last line, or on it without a newline
            line, column = (src.lineno + 1, 1) if tail is None else (src.lineno, tail + 1)
            raise GCodeError(src.name, line, column,
                             "File ended with no percent sign or program end (expected M2, M30 or %)")

    def _canonical(self, raw: str) -> Move | bool:
        """The commonest CAM line, words in the order G X Y Z A B C F: one regular expression.

        Same contract as :meth:`_fast`, which handles other word orders and arcs.
        """
        m = _CANON_LINE.fullmatch(raw)
        if m is None:
            return False
        g, x, y, z, a, b, c, z2, f = m.groups()
        if z2 is not None:  # some posts write Z after the rotary axes
            if z is not None:
                return False
            z = z2
        motion = self.motion if g is None else _FAST_G[g]
        if motion is None or motion > 10:
            return False
        if g is None and x is None and y is None and z is None and a is None and b is None and c is None:
            return False
        if f is not None:
            fv = float(f)
            if fv < 0.0 or (motion and fv == 0.0):  # G1 F0: the full reader's error
                return False
        elif motion and (self.inverse or self.feed == 0.0):
            return False
        self.started = True
        if f is not None:
            self.feed, self.feed_unit = fv, self.scale
        cur = self.cur
        scale = self.scale
        lin = rot = False
        if self.absolute:
            if x is not None:
                v = float(x) * scale
                if v != cur[0]:
                    lin = True
                cur[0] = v
            if y is not None:
                v = float(y) * scale
                if v != cur[1]:
                    lin = True
                cur[1] = v
            if z is not None:
                v = float(z) * scale
                if v != cur[2]:
                    lin = True
                cur[2] = v
            if a is not None:
                v = float(a)
                if v != cur[3]:
                    rot = True
                cur[3] = v
            if b is not None:
                v = float(b)
                if v != cur[4]:
                    rot = True
                cur[4] = v
            if c is not None:
                v = float(c)
                if v != cur[5]:
                    rot = True
                cur[5] = v
        else:
            for k, t in ((0, x), (1, y), (2, z)):
                if t is not None:
                    v = cur[k] + float(t) * scale
                    if v != cur[k]:
                        lin = True
                    cur[k] = v
            for k, t in ((3, a), (4, b), (5, c)):
                if t is not None:
                    v = cur[k] + float(t)
                    if v != cur[k]:
                        rot = True
                    cur[k] = v
        axes = self.axes
        if ((x and "X" not in axes) or (y and "Y" not in axes) or (z and "Z" not in axes)
                or (a and "A" not in axes) or (b and "B" not in axes) or (c and "C" not in axes)):
            self.note_axes({k: 0 for k, t in zip("xyzabc", (x, y, z, a, b, c), strict=True) if t})
        return self._straight(motion, lin, rot)

    def _fast(self, raw: str) -> Move | bool:
        """Plain motion lines (G0-G3, axis words, F; no expressions): handled here, else False.

        Returns the Move of a straight line (for the caller to yield) or True when the moves were
        queued in ``out``. Anything unusual, including every line that would be an error, returns
        False so that the full reader and executor deal with it (and report the error's column).
        """
        g = None
        w: dict[str, str] = {}
        for letter, text, other in _FAST_TOKENS.findall(raw):
            if other or letter in w:
                return False
            if not letter:
                continue
            if letter == "n" or letter == "N":
                if w or g is not None:
                    return False
                continue
            if letter == "g" or letter == "G":
                if g is not None:
                    return False
                g = _FAST_G.get(text)
                if g is None:
                    return False
            else:
                w[letter] = text
        motion = self.motion if g is None else g
        if motion is None or motion > 30 or not w:
            return False
        keys = w.keys()
        if not keys <= _FAST_LETTERS:
            n = len(w)
            w = {k.lower(): v for k, v in w.items()}
            keys = w.keys()
            if len(w) != n or not keys <= _FAST_LETTERS:  # "X1 x2": the full reader's error
                return False
        if g is None and not (keys & _AXIS_LETTERS):
            return False
        if motion < 20 and "f" not in w and not keys <= _AXIS_LETTERS:
            return False
        try:
            f = float(w["f"]) if "f" in w else None
            if f is not None and f < 0.0:
                return False
            if motion != 0:
                if self.inverse:
                    if f is None:
                        return False
                elif (self.feed if f is None else f) == 0.0:  # the full reader's error
                    return False
            if motion >= 20:
                block = Block()
                block.words = {k: float(v) for k, v in w.items()}
                block.norm = blanks_out(raw).lower()
                if f is not None:
                    self.feed, self.feed_unit = f, self.scale
                self.started = True
                if not keys <= self._seen:
                    self.note_axes(block.words)
                self._arc(block, motion)
                if self.cycle_il is not None:  # an arc ends a canned cycle's initial level
                    cycles.reset(self)
                self.motion = motion
                return True
            if f is not None:
                if not keys <= _LINE_LETTERS:
                    return False
                del w["f"]
            values = [(_AXIS_INDEX[k], float(v)) for k, v in w.items()]
        except (ValueError, KeyError):
            return False
        self.started = True
        if f is not None:
            self.feed, self.feed_unit = f, self.scale
            w["f"] = ""
        if not keys <= self._seen:
            self.note_axes(w)
        cur = self.cur
        scale = self.scale
        absolute = self.absolute
        lin = rot = False
        for k, v in values:
            if k < 3:
                v *= scale
                if not absolute:
                    v += cur[k]
                if v != cur[k]:
                    lin = True
                cur[k] = v  # even when equal: -0.0 and 0.0, as the full reader
            else:
                if not absolute:
                    v += cur[k]
                if v != cur[k]:
                    rot = True
                cur[k] = v
        return self._straight(motion, lin, rot)

    def _straight(self, motion: int, lin: bool, rot: bool) -> Move:
        """The Move of a G0/G1 to the current point ``cur`` (already updated) for the fast paths;
        ``lin``/``rot``: whether the linear/rotary axes moved (rotary-only feeds are in deg/min)."""
        if self.cycle_il is not None:
            cycles.reset(self)
        self.motion = motion
        ts = self.tlo_shift
        if ts[0] or ts[1] or ts[2]:
            ts[0] = ts[1] = ts[2] = 0.0
        cur = self.cur
        if self.rot:
            end = self.to_machine(cur)
        else:
            o = self.off
            end = (cur[0] + o[0], cur[1] + o[1], cur[2] + o[2], cur[3] + o[3], cur[4] + o[4], cur[5] + o[5])
        if motion == 0:
            return Move(self.line, "rapid", end, self.axes, None, None, 0, 0.0,
                        "inverse_time" if self.inverse else "per_minute", self.path_mode,
                        self.p_tol, self.q_tol, self.tlo, 0.0)
        if self.inverse:
            return Move(self.line, "feed", end, self.axes, None, None, 0, self.feed, "inverse_time",
                        self.path_mode, self.p_tol, self.q_tol, self.tlo, 0.0)
        return Move(self.line, "feed", end, self.axes, None, None, 0,
                    self.feed if rot and not lin else self.feed * self.feed_unit, "per_minute",
                    self.path_mode, self.p_tol, self.q_tol, self.tlo, 0.0)

    def _line(self, raw: str) -> None:
        if "%" in raw:
            try:
                norm, _ = normalize(raw)
            except ParseError:
                norm = ""
            if norm.rstrip("\0") == "%":
                if not self.started:
                    self.started = True
                    return
                raise _Stop
        try:
            block = parse(raw, self.params)
        except ParseError as exc:
            if not raw.strip():
                return
            raise self.error(exc.message, exc.pos) from None
        if not block.norm or block.norm.strip("\0") == "":
            return
        if block.norm.rstrip("\0") == "%":
            if not self.started:
                self.started = True
                return
            raise _Stop
        self.started = True
        if block.delete and self.opt.block_delete:
            return
        if block.oword is not None:
            self._control(block)
            return
        if block.assigns:
            self._assign(block)
        if block.words or block.g or block.m:
            self._execute(block)

    # -- control flow (O words) -------------------------------------------------------------------
    def _eval_args(self, block: Block) -> list[float]:
        ow = block.oword
        try:
            return oword_args(block.norm, ow.rest, self.params)
        except ParseError as exc:
            raise self.error(exc.message, exc.pos) from None

    def _cond(self, block: Block) -> bool:
        args = self._eval_args(block)
        if len(args) != 1:
            ow = block.oword
            raise self.error(f"O{ow.name} {ow.keyword} needs one [condition] expression", ow.kpos)
        return args[0] != 0.0

    def _skip_to(self, name: str, keywords: tuple[str, ...], what: str) -> tuple[str, Block]:
        """Read lines without executing them until ``oNAME <keyword>``; returns keyword and block."""
        start_line = self.line
        while True:
            raw = self.src.readline()
            if raw is None:
                raise GCodeError(self.src.name, start_line, 1,
                                 f"O{name} {what} has no matching {' / '.join(keywords)}")
            if "o" not in raw and "O" not in raw:
                continue
            try:
                norm, _ = normalize(raw)
            except ParseError:
                continue
            m = re.match(r"/?(?:n[\d.]*)?o(<[^>]*>|\d+)", norm)
            if not m:
                continue
            if what == "sub" and norm.startswith("sub", m.end()):
                self.raw, self.line = raw, self.src.lineno
                raise self.error("Nested subroutine definition", 0)
            if m.group(1).strip("<>").lstrip("0") != name.lstrip("0"):
                continue
            self.raw, self.line = raw, self.src.lineno
            try:
                block = parse(raw, self.params)
            except ParseError as exc:
                # arguments of skipped lines may refer to undefined parameters: read the keyword only
                kw = norm[m.end():]
                for k in keywords:
                    if kw.startswith(k):
                        b = Block()
                        b.norm = norm
                        from modpkm_cnc.interpreter.lexer import OWord
                        b.oword = OWord(name, k, m.end() + len(k), 0, m.end())
                        return k, b
                if any(kw.startswith(k) for k in ("sub", "endsub")):
                    continue
                raise self.error(exc.message, exc.pos) from None
            if block.oword and block.oword.keyword in keywords:
                return block.oword.keyword, block

    def _loop_back(self, pos: tuple[int, int], name: str) -> None:
        self.iterations += 1
        if self.iterations > self.opt.max_loop_iterations:
            raise self.error(f"loop O{name} exceeded max_loop_iterations={self.opt.max_loop_iterations}"
                             " (runaway loop?)")
        self.src.seek(pos)

    def _control(self, block: Block) -> None:
        ow = block.oword
        name, kw = ow.name, ow.keyword
        frame = self.frames[-1]
        blocks = frame.blocks
        if kw == "":
            return  # "O1000": a Fanuc-style program number; reached in flow, LinuxCNC runs on
        if kw == "sub":
            self.src.index_subs()
            if self.src.subs is not None and name not in self.src.subs:
                self.src.subs[name] = self.src.tell()
            self._skip_to(name, ("endsub",), "sub")
            return
        if kw in ("endsub", "return"):
            if len(self.frames) == 1:
                raise self.error(f"O{name} {kw} outside a subroutine", ow.pos)
            args = self._eval_args(block)
            self._return(args[0] if args else None)
            return
        if kw == "call":
            self._call(name, self._eval_args(block), ow)
            return
        if kw == "if":
            self._label(name, kw)
            blocks.append(["if", name, None, None])
            if self._cond(block):
                return
            while True:
                k, b = self._skip_to(name, ("elseif", "else", "endif"), "if")
                if k == "endif":
                    blocks.pop()
                    return
                if k == "else" or self._cond(b):
                    return
        if kw in ("elseif", "else"):
            if not blocks or blocks[-1][:2] != ["if", name]:
                raise self.error(f"O{name} {kw} without matching O{name} if", ow.pos)
            self._skip_to(name, ("endif",), kw)
            blocks.pop()
            return
        if kw == "endif":
            if not blocks or blocks[-1][:2] != ["if", name]:
                raise self.error(f"O{name} endif without matching O{name} if", ow.pos)
            blocks.pop()
            return
        if kw == "do":
            blocks.append(["do", name, self.src.tell(), None])
            return
        if kw == "while":
            if blocks and blocks[-1][:2] == ["do", name]:
                if self._cond(block):
                    self._loop_back(blocks[-1][2], name)
                else:
                    blocks.pop()
                return
            here = (self.src.start, self.src.lineno - 1)
            self._label(name, kw)
            if not (blocks and blocks[-1][:2] == ["while", name]):
                blocks.append(["while", name, here, None])
            if not self._cond(block):
                blocks.pop()
                self._skip_to(name, ("endwhile",), "while")
            return
        if kw == "endwhile":
            if not blocks or blocks[-1][:2] != ["while", name]:
                raise self.error(f"O{name} endwhile without matching O{name} while", ow.pos)
            self._loop_back(blocks[-1][2], name)
            return
        if kw == "repeat":
            self._label(name, kw)
            args = self._eval_args(block)
            if len(args) != 1:
                raise self.error(f"O{name} repeat needs one [count] expression", ow.kpos)
            count = int(math.floor(args[0] + 0.5))
            if count <= 0:
                self._skip_to(name, ("endrepeat",), "repeat")
                return
            blocks.append(["repeat", name, self.src.tell(), count])
            return
        if kw == "endrepeat":
            if not blocks or blocks[-1][:2] != ["repeat", name]:
                raise self.error(f"O{name} endrepeat without matching O{name} repeat", ow.pos)
            blocks[-1][3] -= 1
            if blocks[-1][3] > 0:
                self._loop_back(blocks[-1][2], name)
            else:
                blocks.pop()
            return
        if kw in ("break", "continue"):
            for idx in range(len(blocks) - 1, -1, -1):
                if blocks[idx][1] == name and blocks[idx][0] in ("while", "do", "repeat"):
                    break
            else:
                raise self.error(f"O{name} {kw} outside a loop named O{name}", ow.pos)
            loop = blocks[idx]
            del blocks[idx + 1:]
            end = {"while": "endwhile", "do": "while", "repeat": "endrepeat"}[loop[0]]
            if kw == "break":
                blocks.pop()
                self._skip_to(name, (end,), loop[0])
            elif loop[0] == "while":
                self._loop_back(loop[2], name)
            elif loop[0] == "do":
                _, b = self._skip_to(name, ("while",), "do")
                if self._cond(b):
                    self._loop_back(loop[2], name)
                else:
                    blocks.pop()
            else:
                loop[3] -= 1
                if loop[3] > 0:
                    self._loop_back(loop[2], name)
                else:
                    blocks.pop()
                    self._skip_to(name, ("endrepeat",), "repeat")
            return
        raise self.error(f"unsupported O word keyword {kw}", ow.kpos)

    def _label(self, name: str, kw: str) -> None:
        """LinuxCNC lets a label open one if/while/repeat only, per subroutine (or main program)."""
        key = (self.src.name, self.frames[-1].name, name)
        first = self.labels.setdefault(key, self.line)
        if first != self.line:
            text = self.raw.strip()
            if kw == "if":
                raise self.error(f"{self.line}: duplicate O-word label - already defined in line {first}: "
                                 f"'{text}'")
            raise self.error(f"{self.line}: duplicate O-word label: '{text}' - defined in line {first}")

    def _fanuc_call(self, block: Block) -> None:
        """M98 P<program> L<repeats>: run subprogram O<program> (global parameters, as Fanuc)."""
        words = block.words
        p, reps = words.get("p"), words.get("l", 1.0)
        if p is None or p < 0 or p != math.floor(p):
            raise self.code_error(block, "m", 98, "M98 needs P with the program number of an O subprogram")
        if reps < 0 or reps != math.floor(reps):
            raise self.word_error(block, "l", f"L must be a repeat count, got L{reps:g}")
        if reps == 0:
            return
        if len(self.frames) > self.opt.max_call_depth:
            raise self.code_error(block, "m", 98, f"call of O{int(p)} exceeds max_call_depth="
                                                  f"{self.opt.max_call_depth} (runaway recursion?)")
        key = f"#{int(p)}"
        for src in (self.src, self.main):
            if key in src.index_subs():
                break
        else:
            raise self.code_error(block, "m", 98, f"Unable to find subprogram O{int(p)} for M98 "
                                                  f"(expected a line 'O{int(p)}' in this file)")
        frame = _Frame(self.src, self.src.tell(), key, self.line)
        frame.repeats, frame.body = int(reps) - 1, src.subs[key]
        self.frames.append(frame)
        self.src = src
        src.seek(frame.body)

    def _fanuc_return(self) -> None:
        """M99: end of an M98 subprogram (again while L lasts); in the main program, the program end
        (as LinuxCNC's rs274, which does not loop)."""
        frame = self.frames[-1]
        if frame.body is None:
            if len(self.frames) > 1:
                raise self.error("M99 inside an O-word subroutine (expected 'O... endsub')")
            self.emit("end", value=99.0)
            raise _Stop
        if frame.repeats > 0:
            frame.repeats -= 1
            self._loop_back(frame.body, f"{frame.name[1:]} (M98 L)")
            return
        self.frames.pop()
        self.src = frame.source
        self.src.seek(frame.ret)

    def _in_program(self, moves: list[Move]) -> list[Move]:
        """``moves`` made on the line being read, with the line of the call into it when that line is in
        a subroutine file: a move's line is always one of the program's (for messages and the stream's
        line texts)."""
        if self.src is self.main:
            return moves
        # A frame holds the caller's source and line; the source it runs is the next frame's.
        frames = self.frames
        line = self.line
        for k in range(1, len(frames)):
            if (frames[k + 1].source if k + 1 < len(frames) else self.src) is not self.main:
                line = frames[k].line
                break
        return [m._replace(line=line) for m in moves]

    def _find_sub(self, name: str) -> tuple[_Source, tuple[int, int]] | None:
        for src in (self.src, self.main):
            subs = src.index_subs()
            if name in subs:
                return src, subs[name]
        if not re.fullmatch(r"[a-z0-9_.\-]+", name) or name.startswith("."):
            return None
        for folder in (*self.folders, *self.opt.subroutine_path):
            path = Path(folder) / f"{name}.ngc"
            if path.is_file():
                real = path.resolve()
                src = self.sources.get(real)
                if src is None:
                    # Read whole (subroutine files are small): what ran is what post attaches, under
                    # the name it was called by (a symlink's, not its target's).
                    data = path.read_bytes()
                    src = self.sources[real] = _Source(str(real), path, data)
                    self.called_files[path.name] = data
                subs = src.index_subs()
                if name in subs:
                    return src, subs[name]
        return None

    def _call(self, name: str, args: list[float], ow) -> None:
        if len(self.frames) > self.opt.max_call_depth:
            raise self.error(f"call of O<{name}> exceeds max_call_depth={self.opt.max_call_depth} "
                             "(runaway recursion?)", ow.pos)
        found = self._find_sub(name)
        if found is None:
            raise self.error(f"Unable to find subroutine O<{name}> (expected 'O<{name}> sub' in this "
                             f"file or {name}.ngc in the program folder or subroutine_path)", ow.pos)
        src, pos = found
        frame = _Frame(src, self.src.tell(), name, self.line)
        frame.source = self.src
        self.frames.append(frame)
        self.params.push_frame(args)
        self.src = src
        self.src.seek(pos)
        self.value_returned = False

    def _return(self, value: float | None) -> None:
        frame = self.frames.pop()
        self.params.pop_frame()
        self.src = frame.source
        self.src.seek(frame.ret)
        if value is not None:
            self.value = value
            self.params.globals["_value"] = value
        self.value_returned = value is not None
        self.params.globals["_value_returned"] = float(self.value_returned)

    # -- one block ----------------------------------------------------------------------------------
    def _execute(self, block: Block) -> None:
        words = block.words
        groups: dict[int, int] = {}
        for code in block.g:
            grp = _G_GROUP.get(code)
            if grp is None:
                label = f"G{code // 10}" + (f".{code % 10}" if code % 10 else "")
                if code in _UNSUPPORTED_G:
                    raise self.code_error(block, "g", code, f"unsupported: {_UNSUPPORTED_G[code]}")
                raise self.code_error(block, "g", code, f"Unknown G code used: {label}")
            if grp in groups:
                if grp == 1 and 800 in (code, groups[1]) and code != groups[1]:
                    # LinuxCNC lets another motion code cancel a G80 on the same line
                    groups[1] = code if code != 800 else groups[1]
                    continue
                raise self.code_error(block, "g", code, "Two G codes used from same modal group")
            groups[grp] = code
        mgroups: dict[int, int] = {}
        if block.m:
            if len(block.m) > 5:
                raise self.code_error(block, "m", block.m[5], "Too many M codes on line (at most 5)")
            for code in block.m:
                grp = _M_GROUP.get(code)
                if grp is None:
                    if code in _UNSUPPORTED_M:
                        raise self.code_error(block, "m", code, f"unsupported: {_UNSUPPORTED_M[code]}")
                    raise self.code_error(block, "m", code, f"Unknown M code used: M{code}")
                if grp in mgroups:
                    raise self.code_error(block, "m", code, "Two M codes used from same modal group")
                mgroups[grp] = code
        for letter in words:
            if letter not in _KNOWN_WORDS:
                self._bad_word(block, letter)
        mode0 = groups.get(0)
        motion = self._motion_to_be(block, groups, mode0)
        self._check_words(block, groups, mode0, motion)
        if words:
            self.note_axes(words)

        if 5 in groups:
            inverse = groups[5] == 930
            self.feed = 0.0  # LinuxCNC zeroes the feed on every G93/G94
            if inverse != self.inverse:
                self.inverse = inverse
                self.emit("feed_mode")
        if "f" in words:
            f = words["f"]
            if f < 0:
                raise self.word_error(block, "f", f"Negative F word used: F{f:g}")
            self.feed = f
            self.feed_unit = self.scale  # the units in force when F is read (before G20/G21 of the line)
        if "s" in words:
            s = words["s"]
            if s < 0:
                raise self.word_error(block, "s", f"Negative spindle speed used: S{s:g}")
            self.speed = s
            if self.spin and 7 not in mgroups:
                self.emit("spindle", value=self.spin * self.speed)
        if "t" in words:
            t = words["t"]
            if t < 0 or t != math.floor(t):
                raise self.word_error(block, "t", f"Bad tool number T{t:g} (expected a non-negative integer)")
            self.selected = int(t)
        if mgroups:
            self._m_codes(block, mgroups)
        if 0 in groups and groups[0] == 40:
            if "p" not in words:
                raise self.code_error(block, "g", 40, "Dwell time missing with G4 (expected P seconds)")
            if words["p"] < 0:
                raise self.word_error(block, "p", "Negative P word used with G4")
            self.emit("dwell", value=words["p"])
        if 2 in groups:
            self.plane = groups[2]
        if 6 in groups:
            inch = groups[6] == 200
            self.inch, self.scale = inch, (INCH if inch else 1.0)
        if 8 in groups:
            self._tool_length(block, groups[8])
        if 12 in groups:
            self._set_origin(_COORD_INDEX[groups[12]])
        if 13 in groups:
            self._path_control(block, groups[13])
        if 3 in groups:
            self.absolute = groups[3] == 900
        if 4 in groups:
            self.ijk_absolute = groups[4] == 901
        if 10 in groups:
            self.retract_r = groups[10] == 990
        if mode0 is not None and mode0 not in (40, 530):
            self._modal0(block, mode0)
        if motion is not None:
            self._motion(block, motion, mode0 == 530)
        if self.resync:
            # rs274 re-reads its position after M6 from the canonical layer, which has not seen
            # the tool length offset changes made since the last move: undo them.
            self.resync = False
            for k in range(3):
                self.cur[k] += self.tlo_shift[k]
                self.tlo_shift[k] = 0.0
            end = self._end()
            self.out[:] = [m._replace(end=end) if m.kind == "tool_offset" else m for m in self.out]
        if 10 in mgroups:
            self._fanuc_call(block) if mgroups[10] == 98 else self._fanuc_return()
        if 4 in mgroups:
            self._stop(mgroups[4])

    def _bad_word(self, block: Block, letter: str) -> None:
        if letter in "uvw":
            raise self.word_error(block, letter, f"unsupported: {letter.upper()} axis (only X Y Z A B C)")
        if letter in "@^":
            return
        if letter == "d":
            raise self.word_error(block, "d", "unsupported: D word (cutter radius compensation)")
        raise self.word_error(block, letter, f"unsupported: {letter.upper()} word")

    def _motion_to_be(self, block: Block, groups: dict[int, int], mode0: int | None) -> int | None:
        words = block.words
        axis = any(a in words for a in "xyzabc")
        polar = "@" in words or "^" in words
        covets = mode0 in (100, 280, 300, 520, 920)
        m1 = groups.get(1)
        if m1 is not None:
            if m1 == 800:
                if (axis or polar) and not covets:
                    raise self.code_error(block, "g", 800, "Cannot use axis values with G80")
                if not axis and mode0 in (520, 920):
                    raise self.code_error(block, "g", mode0, "All axes missing with G52 or G92")
            else:
                if covets:
                    raise self.code_error(block, "g", mode0,
                                          "Cannot use two G codes that both use axis values")
                if not axis and not polar and m1 not in (0, 10, 20, 30):
                    raise self.code_error(block, "g", m1, "All axes missing with motion code")
            return m1
        if covets:
            if not axis and mode0 in (520, 920):
                raise self.code_error(block, "g", mode0, "All axes missing with G52 or G92")
            return None
        if axis or polar:
            if (self.motion is None or self.motion == 800) and groups.get(8) != 431:
                letter = next(a for a in "xyzabc@^" if a in words)
                raise self.word_error(block, letter,
                                      "Cannot use axis values without a g code that uses them")
            return None if groups.get(8) == 431 else self.motion
        if any(k in words for k in "ijk") and self.motion in (20, 30):
            return self.motion
        return None

    def _check_words(self, block: Block, groups: dict[int, int], mode0: int | None,
                     motion: int | None) -> None:
        """LinuxCNC's check_g_codes and check_other_codes, in their order and with their texts."""
        words = block.words
        if mode0 == 40:
            if "p" not in words:
                raise self.code_error(block, "g", 40, "Dwell time missing with G4")
            if groups.get(1) in (20, 30):
                raise self.code_error(block, "g", 40, "G4 not allowed with G2 or G3 because they both use P")
        elif mode0 == 100:
            ell, p = words.get("l", -1.0), words.get("p", -1.0)
            if ell not in (1.0, 2.0, 10.0, 11.0, 20.0):
                raise self.code_error(block, "g", 100, "Line with G10 does not have L1, L10, L11, L2, or L20")
            p_int = int(p + 0.5) if p >= 0 else int(p - 0.5)
            if p + 0.0001 - p_int > 0.0002:
                raise self.word_error(block, "p", "P value not an integer with G10")
            if ell in (2.0, 20.0) and not 0 <= p_int <= 9:
                raise self.word_error(block, "p", f"P value out of range (0-9) with G10 L{ell:g}")
            if ell in (1.0, 10.0, 11.0) and p_int < 1:
                raise self.word_error(block, "p", f"P value out of range with G10 L{ell:g}")
        elif mode0 == 530:
            if motion not in (0, 10):
                raise self.code_error(block, "g", 530, "Must use G0 or G1 with G53")
            if groups.get(3) == 910 or (groups.get(3) != 900 and not self.absolute):
                raise self.code_error(block, "g", 530, "Cannot use G53 incremental")
        if not words:
            return
        cycle = motion in _CYCLES
        for letter, text in (("a", "an a"), ("b", "a b"), ("c", "a c")):
            if letter in words and cycle:
                raise self.word_error(block, letter, f"Cannot put {text} in canned cycle")
        if "h" in words and groups.get(8) not in (430, 432):
            raise self.word_error(block, "h", "H word with no G43 or G76 to use it")
        arcish = motion in (20, 30, 870)
        if "i" in words and not (arcish or mode0 == 100):
            raise self.word_error(block, "i", "I word with no G2, G3, G5, G5.1, G10, G76, or G87 to use it")
        if "j" in words and not (arcish or mode0 == 100):
            raise self.word_error(block, "j", "J word with no G2, G3, G5, G5.1, G10, G76 or G87 to use it")
        if "k" in words and not arcish:
            raise self.word_error(block, "k", "K word with no G2, G3, G33, G33.1, G76, or G87 to use it")
        if "l" in words and not (cycle or mode0 == 100 or 98 in block.m):
            raise self.word_error(block, "l", "L word with no G10, cutter compensation, canned cycle, "
                                              "digital/analog input, or NURBS code")
        if "p" in words:
            if not (mode0 in (40, 100) or groups.get(13) == 640 or motion in (20, 30, 820, 860, 880, 890)
                    or any(_M_GROUP.get(m) == 9 or m == 98 for m in block.m)):
                raise self.word_error(block, "p", _P_UNUSED)
            p = words["p"]
            if motion in (20, 30):
                if abs(round(p) - p) > 0.001:
                    raise self.word_error(block, "p", "P value not an integer with M19 G2 or G3")
                if round(p) < 1:
                    raise self.word_error(block, "p", "P value should be 1 or greater with G2 or G3")
        if "q" in words and not (motion in (730, 830) or mode0 == 100 or 61 in block.m
                                 or groups.get(13) == 640):
            raise self.word_error(block, "q", "Q word with no G5, G10, G64, G73, G76, G83, M19, M66, M67, "
                                              "M68 or user M code that uses it")
        if "r" in words and not (motion in (20, 30) or cycle or mode0 == 100):
            raise self.word_error(block, "r", "R word with no G code that uses it")

    # -- M codes ------------------------------------------------------------------------------------
    def _m_codes(self, block: Block, mgroups: dict[int, int]) -> None:
        if 6 in mgroups:
            if mgroups[6] == 6:
                if self.spin:
                    self.spin = 0
                    self.emit("spindle", value=0.0)
                self.tool = self.selected
                self.emit("tool_change", value=float(self.tool))
                self.resync = True
            else:  # M61 Q: set the current tool without a change
                q = block.words.get("q")
                if q is None or q < 0 or q != math.floor(q):
                    raise self.code_error(block, "m", 61, "M61 needs Q with a non-negative tool number")
                self.tool = self.selected = int(q)
        if 7 in mgroups:
            self.spin = {3: 1, 4: -1, 5: 0}[mgroups[7]]
            self.emit("spindle", value=self.spin * self.speed)
        if 8 in mgroups:
            self.emit("coolant", value=float(mgroups[8]))

    def _stop(self, code: int) -> None:
        if code in (2, 30):
            self.emit("end", value=float(code))
            raise _Stop
        self.emit("pause", value=float(code))

    # -- G codes other than motion ------------------------------------------------------------------
    def _tool_entry(self, block: Block, h: int, letter: str) -> tuple[float, float, float]:
        if h == 0:
            return (0.0, 0.0, 0.0)
        if self.tools is None:
            return (0.0, 0.0, 0.0)
        entry = self.tools.get(h)
        if entry is None:
            raise self.word_error(block, letter, f"Requested tool {h} not found in the tool table")
        return entry

    def _tool_length(self, block: Block, code: int) -> None:
        words = block.words
        if code == 490:
            new = (0.0, 0.0, 0.0)
        elif code == 431:
            vals = [words.get(a, 0.0) * self.scale for a in "xyz"]
            new = (vals[0], vals[1], vals[2])
        else:
            h = words.get("h")
            if h is None:
                h = float(self.tool)
            if h < 0 or h != math.floor(h):
                raise self.word_error(block, "h", f"Bad H word H{h:g} (expected a tool number)")
            entry = self._tool_entry(block, int(h), "h")
            if code == 432:
                new = tuple(a + b for a, b in zip(self.tlo, entry, strict=True))
            else:
                new = tuple(entry)
        old = self.tlo
        self.tlo = (float(new[0]), float(new[1]), float(new[2]))
        for k in range(3):
            d = self.tlo[k] - old[k]
            self.cur[k] -= d
            self.tlo_shift[k] += d
        self.emit("tool_offset")

    def _path_control(self, block: Block, code: int) -> None:
        words = block.words
        if code == 610:
            self.path_mode = "exact_stop"
        elif code == 611:
            self.path_mode = "exact_path"
        else:
            self.path_mode = "blend"
            # LinuxCNC takes a negative P or Q as "not given", and Q not given as P
            p, q = max(words.get("p", 0.0), 0.0), words.get("q", -1.0)
            q = q if q >= 0.0 else p
            self.p_tol, self.q_tol = p * self.scale, q * self.scale
            return
        self.p_tol = self.q_tol = 0.0

    def _modal0(self, block: Block, code: int) -> None:
        words = block.words
        if code == 100:
            self._g10(block)
        elif code in (280, 300):
            self._home(block, code)
        elif code in (281, 301):
            base = 5161 if code == 281 else 5181
            end = self._end()
            for k in range(6):
                self.params.numbered[base + k] = end[k] + (self.tlo[k] if k < 3 else 0.0)
        elif code in (920, 520):
            g92 = list(self.g92)
            for a, k in _AXIS_INDEX.items():
                if a in words:
                    v = self._from_prog(k, words[a])
                    g92[k] = (self.cur[k] + self.g92[k] - v) if code == 920 else v
            self._set_g92(g92)
            if code == 920:
                self.cur = [self._from_prog(k, words[a]) if a in words else self.cur[k]
                            for a, k in _AXIS_INDEX.items()]
            self._store_g92(True)
        elif code == 921:
            self._set_g92([0.0] * 6)
            self._store_g92(True)
        elif code == 922:
            self._set_g92([0.0] * 6)
            self.params.numbered[5210] = 0.0
        elif code == 923:
            p = self.params.numbered
            self._set_g92([p.get(5211 + k, 0.0) for k in range(6)])
            p[5210] = 1.0

    def _store_g92(self, enabled: bool) -> None:
        p = self.params.numbered
        p[5210] = 1.0 if enabled else 0.0
        for k in range(6):
            p[5211 + k] = self.g92[k]

    def _g10(self, block: Block) -> None:
        words = block.words
        if "l" not in words:
            raise self.code_error(block, "g", 100, "Line with G10 does not have L1, L2, L10 or L20")
        ell = words["l"]
        if "p" not in words:
            raise self.code_error(block, "g", 100, f"G10 L{ell:g} needs a P word")
        p = words["p"]
        if p != math.floor(p):
            raise self.word_error(block, "p", f"P value not an integer with G10 L{ell:g}")
        p = int(p)
        if ell in (2, 20):
            if not 0 <= p <= 9:
                raise self.word_error(block, "p", f"P value out of range with G10 L{ell:g} (expected 0..9)")
            for letter in "ij":
                if letter in words:
                    raise self.word_error(block, letter, "I J words not allowed with G10 L2")
            if ell == 20 and "r" in words:
                raise self.word_error(block, "r", "R not allowed in G10 L20")
            index = p or self.coord_index
            org = self.coord[index]
            before = self._end()
            if "r" in words:
                self.coord_rot[index] = words["r"]
                self.params.numbered[5210 + 20 * index] = words["r"]
            if ell == 20:
                # the offset that puts the current machine point at the given program coordinates:
                # machine = rotate(program + G92, R of system P) + offset
                target = [self._from_prog(k, words[a]) if a in words else self.cur[k]
                          for a, k in _AXIS_INDEX.items()]
                q = [t + g for t, g in zip(target, self.g92, strict=True)]
                t = math.radians(self.coord_rot[index])
                if t:
                    c, s_ = math.cos(t), math.sin(t)
                    q[0], q[1] = c * q[0] - s_ * q[1], s_ * q[0] + c * q[1]
            for a, k in _AXIS_INDEX.items():
                if a in words:
                    org[k] = self._from_prog(k, words[a]) if ell == 2 else before[k] - q[k]
                    self.params.numbered[5201 + 20 * index + k] = org[k]
            if index == self.coord_index:
                self._rebase(before)
        elif ell in (1, 10, 11):
            if ell == 11:
                raise self.code_error(block, "g", 100, "unsupported: G10 L11")
            table = dict(self.tools or {})
            entry = list(table.get(p, (0.0, 0.0, 0.0)))
            for a, k in (("x", 0), ("y", 1), ("z", 2)):
                if a in words:
                    v = words[a] * self.scale
                    entry[k] = v if ell == 1 else self.cur[k] + self.tlo[k] - v
            table[p] = (entry[0], entry[1], entry[2])
            self.tools = table
        else:
            raise self.word_error(block, "l", f"unsupported: G10 L{ell:g}")

    def _home(self, block: Block, code: int) -> None:
        """G28/G30: rapid to the (optional) intermediate point, then to the stored home (#5161../#5181..)."""
        words = block.words
        self._axis_targets(block, False)
        self.emit("rapid")
        base = 5161 if code == 280 else 5181
        given = [a for a in _AXIS_INDEX if a in words] or list(_AXIS_INDEX)
        end = list(self._end())
        for a in given:
            k = _AXIS_INDEX[a]
            home = self.params.numbered.get(base + k, 0.0)
            end[k] = home - (self.tlo[k] if k < 3 else 0.0)
        self.cur = self.to_program(end)
        self.emit("rapid")

    # -- motion -------------------------------------------------------------------------------------
    def _axis_targets(self, block: Block, g53: bool) -> None:
        words = block.words
        cur = self.cur
        scale = self.scale
        if g53:
            if not self.absolute:
                raise self.code_error(block, "g", 530, "Cannot use G53 incremental")
            end = list(self._end())
            for a, k in _AXIS_INDEX.items():
                if a in words:
                    v = words[a] * scale if k < 3 else words[a]
                    end[k] = v - (self.tlo[k] if k < 3 else 0.0)
            self.cur[:] = self.to_program(end)
            return
        if "@" in words or "^" in words:
            self._polar(block)
        if self.absolute:
            for a, k in _AXIS_INDEX.items():
                if a in words:
                    cur[k] = words[a] * scale if k < 3 else words[a]
        else:
            for a, k in _AXIS_INDEX.items():
                if a in words:
                    cur[k] += words[a] * scale if k < 3 else words[a]

    def _polar(self, block: Block) -> None:
        words = block.words
        if self.plane != 170:
            raise self.word_error(block, "@" if "@" in words else "^",
                                  "Cannot use polar coordinate except in G17 plane")
        if "x" in words or "y" in words:
            raise self.word_error(block, "x" if "x" in words else "y",
                                  "Cannot specify both polar coordinate and X or Y word")
        x, y = self.cur[0] / self.scale, self.cur[1] / self.scale
        if self.absolute:
            r = words.get("@", math.hypot(x, y))
            t = math.radians(words["^"]) if "^" in words else math.atan2(y, x)
        else:
            if x == 0.0 and y == 0.0:
                raise self.word_error(block, "@" if "@" in words else "^", "Incremental motion with "
                                      "polar coordinates is indeterminate when at the origin")
            r = math.hypot(x, y) + words.get("@", 0.0)
            t = math.atan2(y, x) + math.radians(words.get("^", 0.0))
        self.cur[0], self.cur[1] = r * math.cos(t) * self.scale, r * math.sin(t) * self.scale

    def _motion(self, block: Block, motion: int, g53: bool) -> None:
        words = block.words
        if g53 and motion not in (0, 10):
            raise self.code_error(block, "g", 530, "Must use G0 or G1 with G53")
        if motion == 0:
            self._axis_targets(block, g53)
            self.emit("rapid")
        elif motion == 10:
            if self.inverse:
                if "f" not in words:
                    raise self.error("F word missing with inverse time G1 move")
            elif self.feed == 0.0:
                raise self.error("Cannot do G1 with zero feed rate")
            start = list(self.cur)
            self._axis_targets(block, g53)
            self.emit("feed", feed=self.feed_of(start))
        elif motion in (20, 30):
            self._arc(block, motion)
        elif motion == 800:
            cycles.reset(self)
        else:
            cycles.run(self, block, motion)
            return
        if motion != 800:
            cycles.reset(self)
        self.motion = motion

    def _arc(self, block: Block, motion: int) -> None:
        words = block.words
        name, i1, i2, i3, o1, o2, o3 = _PLANES[self.plane]
        letters = "xyz"
        a1, a2 = letters[i1], letters[i2]
        if self.inverse:
            if "f" not in words:
                raise self.error("F word missing with inverse time arc move")
        elif self.feed == 0.0:
            raise self.error("Cannot make arc with zero feed rate")
        if self.rot % 360.0 and self.plane != 170:
            # rotating the XY plane tilts an XZ/YZ arc out of every machine plane: a Move cannot hold it
            raise self.error(f"unsupported: G{self.plane // 10} arc in a coordinate system rotated by "
                             f"G10 L2 R{self.rot:g} (only XY arcs can be rotated)")
        has_r = "r" in words
        has_ijk = o1 in words or o2 in words
        if o3 in words:
            raise self.word_error(block, o3, f"{o3.upper()} word given for arc in {name} plane")
        if has_r and has_ijk:
            raise self.word_error(block, "r", "Mixed radius-ijk format for arc")
        if not has_r and not has_ijk:
            raise self.error("R i j k words all missing for arc")
        if has_r and a1 not in words and a2 not in words:
            raise self.error(f"{a1.upper()} and {a2.upper()} words missing for arc in {name} plane")
        turns = 1
        if "p" in words:
            p = words["p"]
            if p != math.floor(p) or p < 1:
                raise self.word_error(block, "p", f"P value must be a positive integer for arcs, got P{p:g}")
            turns = int(p)
        start = list(self.cur)
        self._axis_targets(block, False)
        sx, sy = start[i1], start[i2]
        ex, ey = self.cur[i1], self.cur[i2]
        scale = self.scale
        if has_r:
            cx, cy = self._arc_r(words["r"] * scale, motion, sx, sy, ex, ey, block)
        else:
            i, j = words.get(o1, 0.0) * scale, words.get(o2, 0.0) * scale
            if self.ijk_absolute:
                cx, cy = i, j
            else:
                cx, cy = sx + i, sy + j
            self._check_radius(cx, cy, sx, sy, ex, ey, a1, a2)
        pc = list(self.cur)
        pc[i1], pc[i2] = cx, cy
        mc = self.to_machine(pc)
        # Move.center is in the order of the plane's name (XY, XZ, YZ)
        center = (mc[i2], mc[i1]) if self.plane == 180 else (mc[i1], mc[i2])
        sign = -1 if motion == 20 else 1
        self.emit("arc", center=center, plane=name, turns=sign * turns, feed=self.feed_of(start))

    def _arc_r(self, radius: float, motion: int, sx: float, sy: float, ex: float, ey: float,
               block: Block) -> tuple[float, float]:
        if ex == sx and ey == sy:
            raise self.error("Current point same as end point of arc")
        tol = _TOL_R
        abs_r = abs(radius)
        mx, my = (ex + sx) / 2.0, (ey + sy) / 2.0
        half = math.hypot(mx - ex, my - ey)
        if half - abs_r > tol:
            raise self.word_error(block, "r", "Arc radius too small to reach end point")
        if abs_r == 0.0 or half / abs_r > 1 - 1e-12:
            half = abs_r
        if (motion == 20 and radius > 0) or (motion == 30 and radius < 0):
            theta = math.atan2(ey - sy, ex - sx) - math.pi / 2
        else:
            theta = math.atan2(ey - sy, ex - sx) + math.pi / 2
        turn2 = math.asin(half / abs_r) if abs_r else 0.0
        offset = abs_r * math.cos(turn2)
        return mx + offset * math.cos(theta), my + offset * math.sin(theta)

    def _check_radius(self, cx: float, cy: float, sx: float, sy: float, ex: float, ey: float,
                      a1: str, a2: str) -> None:
        fault = _radius_fault(cx, cy, sx, sy, ex, ey, self.scale, self.inch)
        if fault is None:
            return
        s = self.scale
        r1 = math.hypot(cx - sx, cy - sy) / s
        r2 = math.hypot(cx - ex, cy - ey) / s
        A, B = a1.upper(), a2.upper()
        where = (f"start=({A}{sx / s:.4f},{B}{sy / s:.4f}) center=({A}{cx / s:.4f},{B}{cy / s:.4f}) "
                 f"end=({A}{ex / s:.4f},{B}{ey / s:.4f}) r1={r1:.4f} r2={r2:.4f}")
        if fault == "zero":
            raise self.error(f"Zero-radius arc: {where}")
        abs_err = abs(r1 - r2)
        rel_err = abs_err / max(r1, r2)
        raise self.error(f"Radius to end of arc differs from radius to start: {where} "
                         f"abs_err={abs_err:.4g} rel_err={rel_err * 100:.4f}%")


def _radius_fault(cx: float, cy: float, sx: float, sy: float, ex: float, ey: float, scale: float,
                  inch: bool) -> str | None:
    """Why LinuxCNC refuses a centre-format arc with centre (cx, cy) from (sx, sy) to (ex, ey) (mm;
    ``scale`` mm per program unit, the tolerances being in program units): "zero" radius, radii that
    "differ" at the start and the end, or None."""
    r1 = math.hypot(cx - sx, cy - sy) / scale
    r2 = math.hypot(cx - ex, cy - ey) / scale
    if r1 * scale < _TOL_R or r2 * scale < _TOL_R:
        return "zero"
    abs_err = abs(r1 - r2)
    t_abs = _TOL_ABS[inch]
    if abs_err > 100 * t_abs or (abs_err > t_abs and abs_err / max(r1, r2) > _TOL_REL):
        return "differs"
    return None


_KNOWN_WORDS = frozenset("abcfhijklpqrstxyz@^")
_P_UNUSED = ("P word with no G2 G3 G4 G10 G64 G5 G5.2 G76 G82 G86 G88 G89 or M50 M51 M52 M53 M62 M63 M64 "
             "M65 M66 M98 or user M code to use it")
# one pass over a raw line: (letter, number, "") per word, or ("", "", char) for anything else
_FAST_TOKENS = re.compile(r"([gxyzabcfijkrpnGXYZABCFIJKRPN])[ \t]*([-+]?(?:\d{1,20}\.?\d{0,20}|\.\d{1,20}))"
                          r"[ \t\r\n]*"
                          r"|[ \t\r\n]+|(.)")
_FAST_LETTERS = frozenset("xyzabcfijkrp")
# Long numbers go to the full reader. The possessive parts only spare the regex engine backtracking
# that cannot succeed (the text after a number or a blank cannot start with a digit, a point or a
# blank; no word letter starts another word): the same lines (without their newline) match, with the
# same groups, as the plain pattern with greedy "?" and "*" (tests/test_interpreter_fast.py checks).
# re.ASCII makes \d a faster [0-9]: the same, lines being Latin-1, which has no other decimal digit.
_NUM = r"[ \t]*+([-+]?+(?:\d{1,20}+\.?+\d{0,20}+|\.\d{1,20}+))[ \t]*+"
_CANON_LINE = re.compile(r"[ \t]*+(?:[Nn]\d++[ \t]*+)?+(?:[Gg]0*([01])(?![\d.])[ \t]*+)?+"
                         + "".join(f"(?:[{c}{c.lower()}]{_NUM}|)" for c in "XYZABCZF") + r"\r?", re.ASCII)
_ARC_LINE = re.compile(r"[ \t]*+(?:[Nn]\d++[ \t]*+)?+(?:[Gg]0*([23])(?![\d.])[ \t]*+)?+"
                       + "".join(f"(?:[{c}{c.lower()}]{_NUM}|)" for c in "XYZIJKF") + r"\r?", re.ASCII)
_FAST_G = {"0": 0, "00": 0, "1": 10, "01": 10, "2": 20, "02": 20, "3": 30, "03": 30}
_AXIS_LETTERS = frozenset("xyzabc")
_LINE_LETTERS = frozenset("xyzabcf")
_MOTION_KINDS = frozenset(("rapid", "feed", "arc"))
_FLUSH = 1024  # moves handed out at once, and plain lines run at once (bounds the memory)
# Python's own errors on a line, reported as a GCodeError at that line
_PYTHON_ERRORS = (RecursionError, ValueError, OverflowError, ZeroDivisionError, TypeError, IndexError,
                  KeyError)


def interpret(source: str | os.PathLike, *, text: str | None = None,
              options: InterpreterOptions | None = None) -> Iterator[Move]:
    """Interpret an RS-274/NGC program and yield its canonical moves in order.

    ``source`` is the program file (read lazily; its folder is searched for subroutine files first) or,
    when ``text`` is given, only the name used in error messages (subroutine files then come from
    ``options.subroutine_path`` alone: a server never opens files next to a display name). Raises
    :class:`GCodeError` (``file:line:col: message``) for every rejected program; moves before the error
    are yielded.
    """
    return Interpreter(source, text, options or InterpreterOptions()).run()
