"""Streaming construction of the tool path: canonical moves in, runs and stops out.

Moves are collected until something forces the machine to rest (a dwell, a tool change, a mode change,
...). That candidate run is then turned into pieces in one batch: exact lines, arcs and helices, corner
classification and blend sizing (``blend.py``), trimming and assembly. Corners that cannot be blended
split it into several runs separated by ``corner``/``reversal`` stops. Memory therefore grows with the
longest run, not with the program.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from modpkm_cnc.errors import GCodeError, ModpkmError
from modpkm_cnc.interpreter.moves import AXES, Move
from modpkm_cnc.path import blend
from modpkm_cnc.path.pieces import EPS_ROT, EPS_TIP, CircLin, arc_geometry
from modpkm_cnc.path.run import ARC, BLEND, HELIX, LINE, ROTARY, Run, Stop

_MOTION = frozenset({"rapid", "feed", "arc"})
_TIP_LETTERS = ("X", "Y", "Z")
_NAIVE_CAM_MAX = 100  # LinuxCNC links at most this many points into one straight move


@dataclass(frozen=True)
class PathOptions:
    """``path_tolerance`` mm (G64 without P; a G64 P overrides it per move; 0 keeps the path exactly),
    ``orientation_tolerance`` deg, ``max_blend_fraction`` of a neighbouring piece a blend may consume,
    ``stop_rapid_feed`` stop at every rapid <-> feed transition (default: yes, the tool then enters or
    leaves the material from rest), ``machine`` name used in messages."""

    path_tolerance: float = 0.01
    orientation_tolerance: float = 0.05
    max_blend_fraction: float = 0.5
    stop_rapid_feed: bool = True
    machine: str = ""

    def __post_init__(self) -> None:
        if not (self.path_tolerance >= 0 and self.orientation_tolerance >= 0):
            raise ModpkmError(f"path options: tolerances must be >= 0, not {self.path_tolerance} mm / "
                              f"{self.orientation_tolerance} deg")
        if not 0 < self.max_blend_fraction <= 0.5:
            raise ModpkmError(f"path options: max_blend_fraction must be in (0, 0.5], "
                              f"not {self.max_blend_fraction}")


def build_path(moves: Iterable[Move], *, axes: tuple[str, ...], options: PathOptions,
               source: str = "<program>", start: Sequence[float] | None = None) -> Iterator[Run | Stop]:
    """Runs and stops of the program, alternating, starting with a ``start`` stop and ending with an
    ``end`` stop. ``start`` is the machine position before the first move (6 values X Y Z A B C, mm and
    deg, G53 frame; default all zero)."""
    builder = _Builder(tuple(axes), options, source, start)
    yield from builder.process(merge_naive_cam(moves, builder.pos))


def merge_naive_cam(moves: Iterable[Move], start: Sequence[float]) -> Iterator[Move]:
    """LinuxCNC's naive-CAM detector (G64 Q): straight feeds in blend mode with Q > 0 are linked while
    every linked end point lies within Q of the straight line from the chain's start to the newest end
    (XYZ distance); no rotary motion, at most 100 points, same feed and modal state. A linked chain is
    replaced by one move to its last point (the last move itself, keeping its line)."""
    pos = tuple(start)
    chain: list[Move] = []
    chain_start = pos
    for mv in moves:
        if mv.kind == "feed" and mv.path_mode == "blend" and mv.q_tol > 0 and mv.end is not None:
            if chain and _linkable(chain, chain_start, mv):
                chain.append(mv)
                continue
            if chain:
                yield chain[-1]
                pos = chain[-1].end
            chain_start, chain = pos, [mv]
            if mv.end[3:] != pos[3:]:  # rotary motion: never linked (LinuxCNC flushes it at once)
                yield mv
                pos, chain = mv.end, []
            continue
        if chain:
            yield chain[-1]
            pos = chain[-1].end
            chain = []
        yield mv
        if mv.kind in _MOTION and mv.end is not None:
            pos = mv.end
    if chain:
        yield chain[-1]


def _linkable(chain: list[Move], start: tuple[float, ...], mv: Move) -> bool:
    last = chain[-1]
    # inverse time (G93) gives each move its own duration: merged, the chain would take only the last
    # move's time over the whole length
    if (len(chain) >= _NAIVE_CAM_MAX or mv.end[3:] != last.end[3:] or mv.feed != last.feed
            or mv.feed_mode != last.feed_mode or mv.feed_mode == "inverse_time"
            or mv.tool_offset != last.tool_offset
            or mv.q_tol != last.q_tol or mv.p_tol != last.p_tol):
        return False
    # Plain floats: CAM chains are a few points long, where numpy's per-call cost is most of the work.
    bx, by, bz = start[:3]
    mx, my, mz = mv.end[0] - bx, mv.end[1] - by, mv.end[2] - bz
    mm = mx * mx + my * my + mz * mz
    tol2 = mv.q_tol * mv.q_tol
    for c in chain:
        px, py, pz = c.end[0] - bx, c.end[1] - by, c.end[2] - bz
        t = min(max((px * mx + py * my + pz * mz) / mm, 0.0), 1.0) if mm > 0 else 0.0
        dx, dy, dz = px - t * mx, py - t * my, pz - t * mz
        if dx * dx + dy * dy + dz * dz > tol2:
            return False
    return True


class _Builder:
    """State of one pass over the program (position, modal state, the candidate run being collected)."""

    def __init__(self, axes: tuple[str, ...], options: PathOptions, source: str,
                 start: Sequence[float] | None) -> None:
        bad = [a for a in axes if a not in AXES]
        if bad or len(set(axes)) != len(axes):
            raise ModpkmError(f"path: machine axes must be distinct letters of {' '.join(AXES)}, "
                              f"not {' '.join(axes)}")
        self.axes, self.opt, self.source = axes, options, source
        self.cols = [AXES.index(a) for a in axes]
        self.tip = np.array([i for i, a in enumerate(axes) if a in _TIP_LETTERS], dtype=int)
        self.rot = np.array([i for i, a in enumerate(axes) if a not in _TIP_LETTERS], dtype=int)
        self.tip6 = [AXES.index(a) for a in axes if a in _TIP_LETTERS]
        self.rot6 = [AXES.index(a) for a in axes if a not in _TIP_LETTERS]
        self.missing = [(i, a) for i, a in enumerate(AXES) if a not in axes]
        self.pos = tuple(float(v) for v in (start if start is not None else (0.0,) * 6))
        if len(self.pos) != 6:
            raise ModpkmError(f"path: start position needs 6 values (X Y Z A B C), not {len(self.pos)}")
        self.tool_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.feed_mode = "per_minute"
        self.spindle = 0.0
        self.pending: Stop | None = Stop(0, "start", 0.0, ("start",))
        self.out: list[Run | Stop] = []
        self._reset_run()

    # -- emission: strict alternation, stops at one point merged -------------------------------------
    def _emit_stop(self, stop: Stop) -> None:
        self.pending = stop if self.pending is None else self.pending.merged(stop)

    def _emit_run(self, run: Run) -> None:
        if self.pending is None:  # cannot happen: every flush is followed by a stop
            self.pending = Stop(int(run.lines[0]), "corner")
        self.out.append(self.pending)
        self.pending = None
        self.out.append(run)

    def process(self, moves: Iterable[Move]) -> Iterator[Run | Stop]:
        last_line = 0
        for mv in moves:
            last_line = mv.line
            self._move(mv)
            if self.out:
                yield from self.out
                self.out.clear()
        self._flush()
        self._emit_stop(Stop(last_line, "end", 0.0, ("end",)))
        yield from self.out
        self.out.clear()
        yield self.pending
        self.pending = None

    def _stop(self, line: int, reason: str, dwell: float = 0.0) -> None:
        self._flush()
        self._emit_stop(Stop(line, reason, dwell, (reason,)))

    # -- one canonical move --------------------------------------------------------------------------
    def _move(self, mv: Move) -> None:
        k = mv.kind
        if k in _MOTION:
            self._motion(mv)
        elif k == "dwell":
            self._stop(mv.line, "dwell", max(float(mv.value), 0.0))
        elif k in ("tool_change", "pause", "end"):
            self._stop(mv.line, k)
        elif k == "tool_offset":
            if tuple(mv.tool_offset) != self.tool_offset:
                self._stop(mv.line, "tool_offset")
                self.tool_offset = tuple(mv.tool_offset)
                if mv.end is not None:
                    # G43/G49 moves nothing: the tip the interpreter now reports (the old one shifted by
                    # the change of offset) is where the next move starts, as in LinuxCNC.
                    self.pos = tuple(float(v) for v in mv.end)
        elif k == "spindle":
            sign = math.copysign(1.0, mv.value) if mv.value != 0 else 0.0
            if sign != self.spindle:
                self._stop(mv.line, "spindle")
            self.spindle = sign
        elif k == "feed_mode":
            if mv.feed_mode != self.feed_mode:
                self._stop(mv.line, "feed_mode")
                self.feed_mode = mv.feed_mode
        # coolant and unknown events do not affect motion

    def _motion(self, mv: Move) -> None:
        end = mv.end
        if end is None:
            raise GCodeError(self.source, mv.line, 1, f"{mv.kind} move without an end position")
        for i, a in self.missing:
            if end[i] != 0.0:
                self._axis_error(mv.line, a)
        rapid = mv.kind == "rapid"
        if self.lines:
            if tuple(mv.tool_offset) != self.run_offset:
                self._stop(mv.line, "tool_offset")
            elif not rapid and self.run_feed_mode not in (None, mv.feed_mode):
                self._stop(mv.line, "feed_mode")
            elif self.opt.stop_rapid_feed and rapid != self.rapid[-1]:
                self._stop(self.lines[-1], "rapid_feed")
        geo = self._geometry(mv)
        if geo is None:
            return  # zero-length: no piece, and the position stays where the tool is
        code, L, p0, dd, R, th0, om, a1, a2 = geo
        if self.codes and (code == ROTARY) != (self.codes[-1] == ROTARY):
            # Tip-moving <-> rotary-only is always a stop: end the candidate run here already, so that
            # memory follows the runs, not the stretch between two events.
            self._stop(self.lines[-1], "corner")
        if not self.lines:
            self.run_offset = tuple(mv.tool_offset)
        if not rapid:
            self.run_feed_mode = mv.feed_mode
            if not mv.feed > 0:
                raise GCodeError(self.source, mv.line, 1, f"feed move with feed rate {mv.feed:g}")
        self.lines.append(mv.line)
        self.rapid.append(rapid)
        self.codes.append(code)
        self.L.append(L)
        self.P0.extend(p0)
        self.D.extend(dd)
        self.arc.extend((R, th0, om, a1, a2))
        self.exact_path.append(mv.path_mode == "exact_path")
        self.ptol.append(mv.p_tol if mv.p_tol > 0 else self.opt.path_tolerance)
        if rapid:
            cap, per_tip = math.inf, False
        elif mv.feed_mode == "inverse_time":
            cap, per_tip = L * mv.feed / 60.0, False
        else:
            cap, per_tip = mv.feed / 60.0, code != ROTARY
        self.cap.append(cap)
        self.per_tip.append(per_tip)
        self._maybe_flush_part()
        self.pos = tuple(end)
        if mv.path_mode == "exact_stop":
            self._stop(mv.line, "exact_stop")

    def _axis_error(self, line: int, axis: str) -> None:
        name = f"machine {self.opt.machine}" if self.opt.machine else "the machine"
        raise GCodeError(self.source, line, 1, f"axis {axis} is not on {name} (axes {' '.join(self.axes)})")

    def _geometry(self, mv: Move) -> tuple | None:
        """(code, L, P0, D, R, th0, om, a1, a2) of the piece from the current position, or None."""
        s6, e6 = self.pos, mv.end
        p0 = [s6[c] for c in self.cols]
        delta = [e6[c] - s6[c] for c in self.cols]
        if mv.kind == "arc" and mv.center is not None and mv.plane is not None:
            st = dict(zip(AXES[:3], s6[:3], strict=True))
            en = dict(zip(AXES[:3], e6[:3], strict=True))
            g = arc_geometry(st, en, mv.center, mv.plane, mv.turns)
            if g is not None:
                R, th0, sweep, axial, L, e1, e2, nrm = g
                if L < EPS_TIP:
                    return None
                for a in (e1, e2):
                    if a not in self.axes:  # an arc sweeping through an axis the machine lacks
                        self._axis_error(mv.line, a)
                a1, a2 = self.axes.index(e1), self.axes.index(e2)
                dd = [x / L for x in delta]
                # In-plane motion comes from the circle; D keeps the rest and the end-radius correction.
                th1 = th0 + sweep
                cc1, cc2 = s6[AXES.index(e1)] - R * math.cos(th0), s6[AXES.index(e2)] - R * math.sin(th0)
                dd[a1] = (e6[AXES.index(e1)] - (cc1 + R * math.cos(th1))) / L
                dd[a2] = (e6[AXES.index(e2)] - (cc2 + R * math.sin(th1))) / L
                code = HELIX if abs(axial) >= EPS_TIP else ARC
                return code, L, p0, dd, R, th0, sweep / L, a1, a2
        lt = math.hypot(*[e6[c] - s6[c] for c in self.tip6])
        lr = math.hypot(*[e6[c] - s6[c] for c in self.rot6])
        if lt >= EPS_TIP:
            code, L = LINE, lt
        elif lr >= EPS_ROT:
            code, L = ROTARY, lr
        else:
            return None
        return code, L, p0, [x / L for x in delta], 0.0, 0.0, 0.0, 0, 0

    # -- the candidate run ---------------------------------------------------------------------------
    def _reset_run(self) -> None:
        # Compact typed buffers (8 bytes a number): a run of 10^5 moves costs ~15 MB, not ~100 MB of lists.
        self.lines = array("q")
        self.rapid = array("b")
        self.codes = array("b")
        self.L = array("d")
        self.P0 = array("d")      # naxes per move
        self.D = array("d")       # naxes per move
        self.arc = array("d")     # R, th0, om, a1, a2 per move
        self.exact_path = array("b")
        self.ptol = array("d")
        self.cap = array("d")
        self.per_tip = array("b")
        self.run_offset = self.tool_offset
        self.run_feed_mode: str | None = None
        self.next_check = _PARTIAL_EVERY

    _BUFFERS = ("lines", "rapid", "codes", "L", "P0", "D", "arc", "exact_path", "ptol", "cap", "per_tip")

    def _flush(self, partial: bool = False) -> None:
        """Emit the candidate run (``partial``: only up to its last stop, keeping the rest)."""
        if not self.lines:
            return
        items, used = assemble(self, self.opt, partial)
        for item in items:
            if isinstance(item, Run):
                self._emit_run(item)
            else:
                self._emit_stop(item)
        if used == len(self.lines):
            self._reset_run()
        elif used:
            n = len(self.axes)
            width = {"P0": n, "D": n, "arc": 5}
            for name in self._BUFFERS:
                setattr(self, name, getattr(self, name)[used * width.get(name, 1):])

    def _maybe_flush_part(self) -> None:
        # A long stretch without events: emit what lies before its last corner stop, so that memory
        # follows the runs rather than the distance between two events.
        if len(self.lines) >= self.next_check:
            self._flush(partial=True)
            self.next_check = len(self.lines) + _PARTIAL_EVERY


_PARTIAL_EVERY = 8192  # moves between two looks for stops inside a long candidate run


def assemble(c: _Builder, opt: PathOptions, partial: bool = False) -> tuple[list[Run | Stop], int]:
    """Pieces of a candidate run: classify its junctions, size and build the blends, trim, split.

    Returns the runs and stops, and how many of the candidate's moves they cover (all of them, or with
    ``partial`` those up to and including the last stop junction; 0 if there is none).
    """
    items = list(_assemble(c, opt, partial))
    used = items.pop() if items and isinstance(items[-1], int) else len(c.lines)
    return items, used


def _assemble(c: _Builder, opt: PathOptions, partial: bool) -> Iterator:
    n = len(c.axes)
    L = np.frombuffer(c.L, dtype=float)
    arc = np.frombuffer(c.arc, dtype=float).reshape(-1, 5)
    base = CircLin(np.frombuffer(c.P0, dtype=float).reshape(-1, n),
                   np.frombuffer(c.D, dtype=float).reshape(-1, n), arc[:, 0], arc[:, 1], arc[:, 2],
                   arc[:, 3].astype(np.intp), arc[:, 4].astype(np.intp))
    codes = np.frombuffer(c.codes, dtype=np.int8)
    lines = np.frombuffer(c.lines, dtype=np.int64)
    rapid = np.frombuffer(c.rapid, dtype=np.int8).astype(bool)
    cap = np.frombuffer(c.cap, dtype=float)
    per_tip = np.frombuffer(c.per_tip, dtype=np.int8).astype(bool)
    jn = blend.classify(base, L, codes == ROTARY, np.frombuffer(c.exact_path, dtype=np.int8).astype(bool),
                        np.frombuffer(c.ptol, dtype=float), opt.orientation_tolerance, c.tip, c.rot,
                        opt.max_blend_fraction)
    m = L.size
    cut = None
    if partial:
        st = np.flatnonzero(jn.kind == blend.STOP)
        if st.size == 0:
            yield 0
            return
        js = int(st[-1])
        cut = (int(lines[js]), blend.REASONS[jn.reason[js]])
        m = js + 1
        L, codes, lines, rapid, cap, per_tip = L[:m], codes[:m], lines[:m], rapid[:m], cap[:m], per_tip[:m]
        base = base.slice(0, m)
        jn = blend.Junctions(jn.kind[:js], jn.reason[:js], jn.d[:js])
    isbl = jn.kind == blend.BLEND
    bj = np.flatnonzero(isbl)
    ts, te = np.zeros(m), np.zeros(m)
    te[bj], ts[bj + 1] = jn.d[bj], jn.d[bj]
    Lt = L - ts - te
    kb = np.flatnonzero(Lt > 1e-12 * (1.0 + L))
    coef = np.empty((bj.size, 6, n))
    for lo in range(0, bj.size, 8192):  # in chunks: the temporaries stay a few MB
        coef[lo:lo + 8192] = blend.blend_coefficients(base, L, bj[lo:lo + 8192], jn.d[bj[lo:lo + 8192]])
    # Blends take the smaller neighbour's cap (and its kind of cap).
    lower = cap[bj + 1] < cap[bj]
    bcap = np.where(lower, cap[bj + 1], cap[bj])
    bper = np.where(lower, per_tip[bj + 1], per_tip[bj])

    stops = jn.kind == blend.STOP
    gid = np.concatenate([[0], np.cumsum(stops)])  # run index of each base piece
    ngroups = int(gid[-1]) + 1
    cl_all = base.take(kb).trimmed(ts[kb])
    blend_T = 2 * jn.d[bj]
    keys = np.concatenate([2 * kb, 2 * bj + 1])
    order = np.argsort(keys, kind="stable")
    is_b = np.concatenate([np.zeros(kb.size, bool), np.ones(bj.size, bool)])[order]
    grp = np.concatenate([gid[kb], gid[bj]])[order]
    plen = np.concatenate([Lt[kb], blend_T])[order]
    pline = np.concatenate([lines[kb], lines[bj]])[order]
    prap = np.concatenate([rapid[kb], rapid[bj] & rapid[bj + 1]])[order]
    pcode = np.concatenate([codes[kb], np.full(bj.size, BLEND, np.int8)])[order]
    pcap = np.concatenate([cap[kb], bcap])[order]
    pper = np.concatenate([per_tip[kb], bper])[order]
    g_range = np.arange(ngroups + 1)
    bounds = np.searchsorted(grp, g_range)
    # Base pieces and blends of one run are contiguous in their family arrays: runs get views.
    cl_bounds = np.searchsorted(gid[kb], g_range)
    bl_bounds = np.searchsorted(gid[bj], g_range)
    stop_j = np.flatnonzero(stops)
    feed_mode = c.run_feed_mode or "per_minute"
    for g in range(ngroups):
        sl = slice(bounds[g], bounds[g + 1])
        gb = is_b[sl]
        sub = np.empty(gb.size, dtype=np.int64)
        sub[~gb] = np.arange(int((~gb).sum()))
        sub[gb] = np.arange(int(gb.sum()))
        c0, c1 = cl_bounds[g], cl_bounds[g + 1]
        b0, b1 = bl_bounds[g], bl_bounds[g + 1]
        yield Run(
            axes=c.axes, tool_offset=c.run_offset, feed_mode=feed_mode,
            breaks=np.concatenate([[0.0], np.cumsum(plen[sl])]), lines=pline[sl], rapid=prap[sl],
            codes=pcode[sl], sub=sub, circlin=cl_all.slice(c0, c1), blend_coef=coef[b0:b1],
            blend_T=blend_T[b0:b1], cap=pcap[sl], per_tip=pper[sl],
            tip_cols=tuple(int(i) for i in c.tip))
        if g < stop_j.size:
            j = stop_j[g]
            yield Stop(int(lines[j]), blend.REASONS[jn.reason[j]], 0.0, (blend.REASONS[jn.reason[j]],))
    if cut is not None:
        yield Stop(cut[0], cut[1], 0.0, (cut[1],))
        yield m


__all__ = ["PathOptions", "Run", "Stop", "build_path", "merge_naive_cam"]
