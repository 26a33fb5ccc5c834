"""The two things the tool path stage yields: :class:`Run` (a continuous motion from rest to rest) and
:class:`Stop` (the machine at rest between two runs)."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from modpkm_cnc.path.kernels import run_jet, speed_caps
from modpkm_cnc.path.pieces import CircLin

KIND_NAMES = ("line", "arc", "helix", "rotary", "blend")
LINE, ARC, HELIX, ROTARY, BLEND = range(5)

# When several stops fall on the same point they are merged; the most significant reason is kept.
STOP_PRIORITY = ("end", "pause", "tool_change", "start", "tool_offset", "spindle", "feed_mode", "dwell",
                 "exact_stop", "reversal", "corner", "rapid_feed")


@dataclass(frozen=True)
class Stop:
    """The machine at rest: ``line`` (1-based source line, 0 before the program), ``reason`` (one of
    ``STOP_PRIORITY``), ``dwell_s`` seconds to wait there; ``reasons`` all merged reasons."""

    line: int
    reason: str
    dwell_s: float = 0.0
    reasons: tuple[str, ...] = ()

    def merged(self, other: Stop) -> Stop:
        """One stop standing for both (dwells add up, the more significant reason wins)."""
        first = min((self, other), key=lambda s: STOP_PRIORITY.index(s.reason))
        reasons = tuple(dict.fromkeys((self.reasons or (self.reason,)) + (other.reasons or (other.reason,))))
        return Stop(max(self.line, other.line), first.reason, self.dwell_s + other.dwell_s, reasons)


@dataclass(frozen=True, eq=False)
class Run:
    """One continuous motion that starts and ends at rest.

    The path parameter s runs over [0, ``length``]: tool-tip arc length in mm, except on blends (mm,
    but |d tip/ds| is not 1) and on rotary-only pieces (tip standing still: the rotary angle norm in
    degrees). Poses are rows over
    ``axes`` (the machine axes): mm for X Y Z, degrees for A B C, in the G53 frame of the program
    (``tool_offset`` is constant over the run and not applied). Per piece: ``breaks`` (k + 1,) boundaries
    in s (first 0, last ``length``), ``lines`` source line, ``rapid``, ``kinds`` (line, arc, helix, rotary,
    blend). ``cap``/``per_tip`` describe the feed cap, see :meth:`speed_limit`.
    """

    axes: tuple[str, ...]
    tool_offset: tuple[float, float, float]
    feed_mode: str
    breaks: np.ndarray
    lines: np.ndarray
    rapid: np.ndarray
    codes: np.ndarray
    sub: np.ndarray
    circlin: CircLin
    blend_coef: np.ndarray
    blend_T: np.ndarray
    cap: np.ndarray
    per_tip: np.ndarray
    tip_cols: tuple[int, ...]

    @property
    def length(self) -> float:
        return float(self.breaks[-1])

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(KIND_NAMES[c] for c in self.codes)

    @property
    def n_pieces(self) -> int:
        return int(self.codes.size)

    def piece_index(self, s: np.ndarray) -> np.ndarray:
        """Index of the piece holding each s (n,); s outside [0, length] maps to the end pieces."""
        s = np.asarray(s, dtype=float)
        return np.clip(np.searchsorted(self.breaks, s, side="right") - 1, 0, self.codes.size - 1)

    def line_at(self, s: np.ndarray) -> np.ndarray:
        """Source line (n,) of the piece at each s."""
        return self.lines[self.piece_index(s)]

    def window(self, s_lo: float, s_hi: float) -> Run:
        """The pieces holding [``s_lo``, ``s_hi``] as a run of their own on the same s (its ``length`` is
        the end of its last piece): for s in that range it evaluates, caps and names lines exactly as
        this run does, and it is what travels to another process that samples only there."""
        lo, hi = (int(i) for i in self.piece_index(np.array([s_lo, s_hi])))
        pieces = slice(lo, hi + 1)
        blend = self.codes[pieces] == BLEND
        sub = self.sub[pieces]
        local = np.empty(sub.size, dtype=np.int64)
        local[~blend] = np.arange(int((~blend).sum()))
        local[blend] = np.arange(int(blend.sum()))
        return dataclasses.replace(
            self, breaks=self.breaks[lo:hi + 2], lines=self.lines[pieces], rapid=self.rapid[pieces],
            codes=self.codes[pieces], sub=local, circlin=self.circlin.take(sub[~blend]),
            blend_coef=self.blend_coef[sub[blend]], blend_T=self.blend_T[sub[blend]], cap=self.cap[pieces],
            per_tip=self.per_tip[pieces])

    def evaluate(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        """Pose (n, naxes) at s (n,) for order 0 (mm, deg), d/ds for 1, d²/ds² for 2.

        s is clipped to [0, length].
        """
        if order not in (0, 1, 2):
            raise ValueError(f"order must be 0, 1 or 2, not {order}")
        return self.evaluate_jet(s)[order]

    def evaluate_jet(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``evaluate(s, k)`` for k = 0, 1, 2 at once, each (n, naxes) (compiled, :mod:`.kernels`)."""
        return run_jet(np.atleast_1d(np.asarray(s, dtype=float)), self.kernel_arrays)

    @functools.cached_property
    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """The pieces as the compiled evaluation takes them (contiguous, writable, one dtype per field:
        one compiled signature)."""
        c = self.circlin
        f8, i8 = np.float64, np.int64
        return tuple(np.require(a, d, ("C", "W")) for a, d in (
            (self.breaks, f8), (self.codes, i8), (self.sub, i8), (c.P0, f8), (c.D, f8), (c.R, f8),
            (c.th0, f8), (c.om, f8), (c.a1, i8), (c.a2, i8), (self.blend_coef, f8), (self.blend_T, f8)))

    def speed_limit(self, s: np.ndarray, tangent: np.ndarray | None = None) -> np.ndarray:
        """Largest path speed ds/dt (parameter units per second, n,) the programmed feed allows at s.

        ``inf`` on rapids. Pieces with ``per_tip`` carry a tip feed (mm/s) divided by |d tip/ds|; the
        others (inverse-time moves, rotary-only moves) a cap directly on ds/dt. ``tangent``: the pose
        derivative ``evaluate(s, 1)`` when the caller has it already (n, naxes); without it the cap
        comes from a compiled pass that takes |d tip/ds| = 1 on lines (s is their tip arc length) and
        evaluates it elsewhere: the planner asks for caps at several points of every stage, and most
        stages are on lines. (Arcs and helices are not quite unit speed: CAM arcs whose end radius
        differs from the start radius get a linear drift, 0.997-1.002 on fusion_3018.)
        """
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, self.length)
        if tangent is None:
            return speed_caps(s, self.kernel_arrays, *self._cap_arrays)
        i = self.piece_index(s)
        cap = self.cap[i].astype(float)
        pt = self.per_tip[i]
        if pt.any():
            tip = np.asarray(tangent)[pt][:, list(self.tip_cols)]
            cap[pt] = cap[pt] / np.maximum(np.linalg.norm(tip, axis=1), 1e-12)
        return cap

    @functools.cached_property
    def _cap_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cap (k,), tip-feed pieces other than lines (k,) bool, tip columns) for the compiled caps."""
        varying = self.per_tip & (self.codes != LINE)
        return (np.require(self.cap, np.float64, ("C", "W")), np.require(varying, np.bool_, ("C", "W")),
                np.require(self.tip_cols, np.int64, ("C", "W")))
