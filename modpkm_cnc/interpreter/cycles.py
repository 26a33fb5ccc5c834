"""Canned cycles G73, G81, G82, G83, G85, G86, G87, G88, G89 expanded into moves as LinuxCNC does.

In the selected plane ``aa``/``bb`` are the two in-plane axes and ``cc`` the axis along which the
cycle drills (XY: x, y, z; XZ: z, x, y; YZ: y, z, x), all in program coordinates, mm.
The moves of a cycle are made in exact-path mode, as LinuxCNC switches to G61.1 for them.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from modpkm_cnc.interpreter.interpreter import Interpreter
    from modpkm_cnc.interpreter.lexer import Block

# plane code -> (aa, bb, cc) axis indices, letters of aa bb cc
_CYCLE_AXES = {170: (0, 1, 2, "x", "y", "z", "XY"), 180: (2, 0, 1, "z", "x", "y", "XZ"),
               190: (1, 2, 0, "y", "z", "x", "YZ")}
G83_RAPID_DELTA = 0.010 * 25.4  # mm, LinuxCNC's G83/G73 back-off


def reset(it: Interpreter) -> None:
    """Forget the initial level (LinuxCNC's cycle_il) when a non-cycle motion mode is taken."""
    it.cycle_il = None
    if not hasattr(it, "cycle_r"):
        it.cycle_r = it.cycle_cc = it.cycle_p = it.cycle_q = 0.0
        it.cycle_i = it.cycle_j = it.cycle_k = 0.0


def _move(it: Interpreter, ia: int, ib: int, ic: int, a: float, b: float, c: float, kind: str) -> None:
    cur = it.cur
    start = list(cur)
    cur[ia], cur[ib], cur[ic] = a, b, c
    if kind == "rapid":
        it.emit("rapid")
    else:
        it.emit("feed", feed=it.feed_of(start))


def run(it: Interpreter, block: Block, motion: int) -> None:
    words = block.words
    ia, ib, ic, la, lb, lc, plane = _CYCLE_AXES[it.plane]
    if it.feed == 0.0:
        raise it.error("Cannot feed with zero feed rate")
    if it.inverse:
        raise it.error("Cannot use inverse time feed with canned cycles")
    s = it.scale
    same = it.motion == motion
    # R and the depth are kept as the program wrote them and read in the units of the block that
    # repeats the cycle, as LinuxCNC does (R0.1 given in G20 is 0.1 mm after a G21).
    if "r" not in words:
        if not same:
            raise it.error("R clearance plane unspecified in canned cycle")
    r_given = words.get("r", it.cycle_r)
    r_word = r_given * s
    reps = words.get("l", 1.0)
    if reps == 0:
        raise it.word_error(block, "l", "Cannot do zero repeats of canned cycle")
    if reps < 0 or reps != math.floor(reps):
        raise it.word_error(block, "l", f"L word must be a positive integer, got L{reps:g}")
    reps = int(reps)
    if not same and lc not in words:
        raise it.error(f"{lc.upper()} value unspecified in {plane} plane canned cycle")
    cc_given = words.get(lc, it.cycle_cc)
    cc_word = cc_given * s
    cur = it.cur
    current_cc = cur[ic]
    if it.cycle_il is None:
        it.cycle_il = current_cc
    old_cc = it.cycle_il
    if it.absolute:
        da = db = dr = dt = 0.0
        r, cc = r_word, cc_word
        aa = words[la] * s if la in words else cur[ia]
        bb = words[lb] * s if lb in words else cur[ib]
        if "@" in words or "^" in words:
            x, y = cur[0] / s, cur[1] / s
            rad = words.get("@", math.hypot(x, y))
            th = math.radians(words["^"]) if "^" in words else math.atan2(y, x)
            aa, bb = rad * math.cos(th) * s, rad * math.sin(th) * s
    else:
        da = words[la] * s if la in words else 0.0
        db = words[lb] * s if lb in words else 0.0
        dr = words.get("@", 0.0) * s
        dt = math.radians(words.get("^", 0.0))
        r = r_word + old_cc
        cc = r + cc_word
        aa, bb = cur[ia], cur[ib]
    if r < cc:
        raise it.error(f"R less than {lc.upper()} in cycle in {plane} plane")
    if old_cc < r:
        _move(it, ia, ib, ic, cur[ia], cur[ib], r, "rapid")
        old_cc = r
        current_cc = old_cc
    clear = r if it.retract_r else old_cc

    # parameters checked before any move of the cycle proper
    p = q = 0.0
    if motion in (820, 860, 880, 890):
        if not same and "p" not in words:
            raise it.error(f"Dwell time P word missing with G{motion // 10}")
        p = words.get("p", it.cycle_p)
        it.cycle_p = p
    if motion in (730, 830):
        if not same and "q" not in words:
            raise it.error(f"Q word missing with G{motion // 10}")
        q_given = words.get("q", it.cycle_q)  # kept in program units, as R and the depth
        q = q_given * s
        if q <= 0.0:
            raise it.word_error(block, "q", "Negative or zero Q value used")
        it.cycle_q = q_given
    if motion == 870:
        if not same:
            for letter in "ijk":
                if letter not in words:
                    raise it.error(f"{letter.upper()} word missing with G87")
        it.cycle_i = words["i"] * s if "i" in words else it.cycle_i
        it.cycle_j = words["j"] * s if "j" in words else it.cycle_j
        it.cycle_k = words["k"] * s if "k" in words else it.cycle_k
    if motion in (860, 870, 880) and it.spin == 0:
        raise it.error(f"Spindle not turning in G{motion // 10}")

    saved = it.path_mode, it.p_tol, it.q_tol
    it.path_mode, it.p_tol, it.q_tol = "exact_path", 0.0, 0.0
    try:
        for rep in range(reps, 0, -1):
            aa += da
            bb += db
            if dr or dt:
                if aa == 0.0 and bb == 0.0:
                    raise it.error("Incremental motion with polar coordinates is indeterminate when at "
                                   "the origin")
                th = math.atan2(bb, aa) + dt
                rad = math.hypot(bb, aa) + dr
                aa, bb = rad * math.cos(th), rad * math.sin(th)
            if rep == reps and current_cc > r:
                _move(it, ia, ib, ic, aa, bb, current_cc, "rapid")
                _move(it, ia, ib, ic, aa, bb, r, "rapid")
            else:
                _move(it, ia, ib, ic, aa, bb, clear, "rapid")
                if clear > r:
                    _move(it, ia, ib, ic, aa, bb, r, "rapid")
            _body(it, motion, ia, ib, ic, aa, bb, r, clear, cc, p, q)
    finally:
        it.path_mode, it.p_tol, it.q_tol = saved
    cur[ia], cur[ib], cur[ic] = aa, bb, clear
    it.cycle_cc, it.cycle_r = cc_given, r_given  # program units
    it.motion = motion


def _body(it: Interpreter, motion: int, ia: int, ib: int, ic: int, aa: float, bb: float, r: float,
          clear: float, bottom: float, p: float, q: float) -> None:
    def feed(c: float) -> None:
        _move(it, ia, ib, ic, aa, bb, c, "feed")

    def rapid(c: float) -> None:
        _move(it, ia, ib, ic, aa, bb, c, "rapid")

    if motion == 810:
        feed(bottom)
        rapid(clear)
    elif motion == 820:
        feed(bottom)
        it.emit("dwell", value=p)
        rapid(clear)
    elif motion in (730, 830):
        depth = r - q
        while depth > bottom:
            feed(depth)
            if motion == 830:
                rapid(r)  # LinuxCNC 2.9 backs out to the R plane between pecks
            rapid(depth + G83_RAPID_DELTA)
            depth -= q
        feed(bottom)
        rapid(clear)
    elif motion == 850:
        # LinuxCNC 2.9 (as its rs274 shows): feed out to R, then rapid to the clearance level
        feed(bottom)
        feed(r)
        rapid(clear)
    elif motion == 860:
        feed(bottom)
        it.emit("dwell", value=p)
        spin = it.spin
        it.spin = 0
        it.emit("spindle", value=0.0)
        rapid(clear)
        it.spin = spin
        it.emit("spindle", value=spin * it.speed)
    elif motion == 880:
        feed(bottom)
        it.emit("dwell", value=p)
        spin = it.spin
        it.emit("spindle", value=0.0)
        it.emit("pause", value=0.0)
        it.emit("spindle", value=spin * it.speed)
    elif motion == 890:
        feed(bottom)
        it.emit("dwell", value=p)
        feed(clear)
    elif motion == 870:
        _g87(it, ia, ib, ic, aa, bb, r, clear, bottom)


def _g87(it: Interpreter, ia: int, ib: int, ic: int, aa: float, bb: float, r: float, clear: float,
         bottom: float) -> None:
    # I and J are always increments; K (top of the back bore) is absolute in G90, from bottom in G91
    oa, ob = aa + it.cycle_i, bb + it.cycle_j
    middle = it.cycle_k if it.absolute else bottom + it.cycle_k
    spin = it.spin

    def go(a: float, b: float, c: float, kind: str = "rapid") -> None:
        _move(it, ia, ib, ic, a, b, c, kind)

    go(oa, ob, r)
    it.emit("spindle", value=0.0)
    go(oa, ob, bottom)
    go(aa, bb, bottom)
    it.emit("spindle", value=spin * it.speed)
    go(aa, bb, middle, "feed")
    go(aa, bb, bottom, "feed")
    it.emit("spindle", value=0.0)
    go(oa, ob, bottom)
    go(oa, ob, clear)
    go(aa, bb, clear)
    it.emit("spindle", value=spin * it.speed)
