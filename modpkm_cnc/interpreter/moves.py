"""Canonical moves: what the interpreter emits and the tool path stage consumes.

Positions are in millimetres (X Y Z) and degrees (A B C), in the machine coordinate frame of the
program (the G53 frame: G5x, G92 and G52 offsets applied, tool length offset *not* applied; the
active tool length offset is carried separately in ``tool_offset`` because on our machines it enters
the kinematics). Line numbers are 1-based physical lines of the source file.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

AXES: tuple[str, ...] = ("X", "Y", "Z", "A", "B", "C")

MoveKind = Literal[
    "rapid",        # G0 (and the rapid parts of G28/G30/canned cycles)
    "feed",         # G1 straight feed
    "arc",          # G2/G3 arc or helix
    "dwell",        # G4; seconds in ``value``
    "tool_change",  # M6; tool number in ``value``
    "tool_offset",  # G43/G43.1/G49; new offset in ``tool_offset``
    "spindle",      # M3/M4/M5 or S change while turning; ``value`` = signed rpm (+ M3, - M4, 0 stop)
    "coolant",      # M7/M8/M9; ``value`` = 7, 8 or 9
    "feed_mode",    # G93/G94 change; new mode in ``feed_mode``
    "pause",        # M0/M1/M60
    "end",          # M2/M30
]


class Move(NamedTuple):
    """One canonical move or event (immutable).

    A NamedTuple rather than a frozen dataclass: the interpreter makes one per G-code block, and a
    tuple is about 4x cheaper to build, which is a third of the interpreter's time on CAM programs.

    ``end`` always holds all six axes X Y Z A B C (mm/deg, G53 frame); ``axes`` says which letters the
    program has used so far, so that a 3-axis program is not mistaken for a 6-axis one.
    For arcs, ``center`` has the two in-plane coordinates of the centre (same frame, order of ``plane``:
    XY -> (x, y), XZ -> (x, z), YZ -> (y, z)) and ``turns`` is signed (+ counter-clockwise seen from
    the positive normal axis, - clockwise; magnitude 1 + extra full turns).
    Every motion carries the modal state it was programmed under: ``path_mode`` (G61.1 exact path,
    G61 exact stop, G64 blend), ``p_tol``/``q_tol`` (G64 P/Q) and ``tool_offset``.
    For ``feed`` and ``arc``, ``feed`` is mm/min (deg/min for rotary-only moves, as LinuxCNC) when
    ``feed_mode == "per_minute"``, or 1/min (inverse time: the move takes 1/feed minutes) when
    ``feed_mode == "inverse_time"``.
    """

    line: int
    kind: MoveKind
    end: tuple[float, float, float, float, float, float] | None = None
    axes: frozenset[str] = frozenset()
    center: tuple[float, float] | None = None
    plane: Literal["XY", "XZ", "YZ"] | None = None
    turns: int = 0
    feed: float = 0.0
    feed_mode: Literal["per_minute", "inverse_time"] = "per_minute"
    path_mode: Literal["exact_path", "exact_stop", "blend"] = "blend"
    p_tol: float = 0.0  # G64 P, mm (0 = machine default)
    q_tol: float = 0.0  # G64 Q, mm (0 = no merging)
    tool_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # active tool length offset, mm
    value: float = 0.0
