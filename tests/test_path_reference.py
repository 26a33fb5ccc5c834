"""An independent reference of the programmed path (from the moves alone) and its self-tests.

The other ``test_path*`` modules import the helpers from here; nothing below uses ``modpkm_cnc.path``.
Programmed tool path: straight moves and exact arcs/helices between move ends, rotary axes linear in the
tip's progress. Distances are measured in the scaled pose space (tip / P, rotary / orientation
tolerance), the metric the tool path stage promises to stay within 1 of.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from modpkm_cnc.interpreter.moves import AXES, Move

RIGHT_HANDED = {"XY": (0, 1, 2), "XZ": (2, 0, 1), "YZ": (1, 2, 0)}   # e1, e2, normal as X=0 Y=1 Z=2
CENTER = {"XY": (0, 1), "XZ": (0, 2), "YZ": (1, 2)}


@dataclass
class Seg:
    """One programmed motion: ``S``, ``E`` 6-vectors; for arcs the plane and the signed sweep."""

    line: int
    kind: str
    S: np.ndarray
    E: np.ndarray
    center: tuple[float, float] | None = None
    plane: str | None = None
    turns: int = 0
    param: float = 0.0

    def sample(self, n: int) -> np.ndarray:
        """n points (n, 6) along the move, ends included."""
        t = np.linspace(0.0, 1.0, n)
        P = self.S + t[:, None] * (self.E - self.S)
        if self.kind != "arc" or self.center is None:
            return P
        i1, i2, _ = RIGHT_HANDED[self.plane]
        cc = np.zeros(3)
        cc[list(CENTER[self.plane])] = self.center
        z0 = complex(self.S[i1] - cc[i1], self.S[i2] - cc[i2])
        z1 = complex(self.E[i1] - cc[i1], self.E[i2] - cc[i2])
        sweep = self._sweep()
        r = abs(z0) + t * (abs(z1) - abs(z0))
        z = r * np.exp(1j * (np.angle(z0) + t * sweep))
        P[:, i1] = cc[i1] + z.real
        P[:, i2] = cc[i2] + z.imag
        return P

    def tip_length(self) -> float:
        if self.kind != "arc" or self.center is None:
            return float(np.linalg.norm((self.E - self.S)[:3]))
        # Exact for a circle or helix: |angle(end) - angle(start)| R and the axial travel.
        i1, i2, nrm = RIGHT_HANDED[self.plane]
        cc = np.zeros(3)
        cc[list(CENTER[self.plane])] = self.center
        R = np.hypot(self.S[i1] - cc[i1], self.S[i2] - cc[i2])
        sweep = self._sweep()
        return float(np.hypot(R * sweep, self.E[nrm] - self.S[nrm]))

    def _sweep(self) -> float:
        i1, i2, _ = RIGHT_HANDED[self.plane]
        cc = np.zeros(3)
        cc[list(CENTER[self.plane])] = self.center
        z0 = complex(self.S[i1] - cc[i1], self.S[i2] - cc[i2])
        z1 = complex(self.E[i1] - cc[i1], self.E[i2] - cc[i2])
        rot = np.angle(z1 / z0)  # in (-pi, pi]
        if self.turns > 0:
            sweep = rot % (2 * np.pi) or 2 * np.pi
        else:
            sweep = -((-rot) % (2 * np.pi) or 2 * np.pi)
        return sweep + np.sign(self.turns) * 2 * np.pi * (abs(self.turns) - 1)


def programmed(moves: list[Move], start=(0.0,) * 6, axes=("X", "Y", "Z", "A", "B")) -> list[Seg]:
    """The motion moves as segments; zero-length ones (under 1e-6 mm of tip and 1e-6 deg of rotary
    travel on the machine axes) are skipped and the position then stays where it was."""
    rot = [AXES.index(a) for a in axes if a not in "XYZ"]
    pos = np.asarray(start, dtype=float)
    segs = []
    for m in moves:
        if m.kind not in ("rapid", "feed", "arc"):
            continue
        E = np.asarray(m.end, dtype=float)
        seg = Seg(m.line, m.kind, pos, E, m.center, m.plane, m.turns)
        tip = seg.tip_length()
        seg.param = tip if tip >= 1e-6 else float(np.linalg.norm((E - pos)[rot]))
        if seg.param < 1e-6:
            continue
        segs.append(seg)
        pos = E
    return segs


def _point_segment(x: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distance of points x (k, n) to each segment A[i]-B[i] (s, n): (k, s)."""
    g = B - A
    gg = np.maximum((g * g).sum(1), 1e-300)
    rel = x[:, None, :] - A[None]
    t = np.clip((rel * g[None]).sum(2) / gg, 0, 1)
    return np.linalg.norm(rel - t[..., None] * g[None], axis=2)


class Reference:
    """Programmed path of a program: tip polylines (arcs finely sampled) for distance queries and the
    pose as a function of the path parameter of each run."""

    def __init__(self, segs: list[Seg], axes: tuple[str, ...], P: float, OT: float) -> None:
        self.cols = [AXES.index(a) for a in axes]
        self.segs, self.P, self.OT = segs, P, OT
        self.tipmask = np.array([a in "XYZ" for a in axes])
        polys = []
        for sg in segs:
            if sg.kind == "arc" and sg.center is not None:
                # Chords whose sagitta R dtheta²/8 stays below 1e-4 P.
                i1, i2, _ = RIGHT_HANDED[sg.plane]
                R = max(float(np.linalg.norm(sg.S[[i1, i2]] - self._centre(sg))), 1e-9)
                n = 2 + int(min(abs(sg._sweep()) / np.sqrt(8e-4 * P / R), 400000))
                polys.append(sg.sample(n)[:, :3])
            else:
                polys.append(np.stack([sg.S, sg.E])[:, :3])
        self.vert = np.concatenate(polys) if polys else np.empty((0, 3))
        # Vertex i joins vertex i + 1 unless a polyline ends there.
        self.joins = np.ones(len(self.vert), dtype=bool)
        self.joins[np.cumsum([len(p) for p in polys], dtype=int) - 1] = False
        self.tree = cKDTree(self.vert)

    @staticmethod
    def _centre(sg: Seg) -> np.ndarray:
        i1, i2, _ = RIGHT_HANDED[sg.plane]
        cc = np.zeros(3)
        cc[list(CENTER[sg.plane])] = sg.center
        return cc[[i1, i2]]

    def tip_distance(self, X: np.ndarray, near: np.ndarray, radius: float) -> np.ndarray:
        """Distance (mm) of tip points X (k, 3) to the programmed path pieces having a vertex within
        ``radius`` (mm) of ``near`` (every corner vertex and, on arcs, dense chord vertices)."""
        idx = np.asarray(self.tree.query_ball_point(near, radius), dtype=int)
        seg = np.unique(np.concatenate([idx, idx - 1]))
        seg = seg[(seg >= 0) & (seg < len(self.vert) - 1)]
        seg = seg[self.joins[seg]]
        if seg.size == 0:
            return np.full(X.shape[0], np.inf)
        return _point_segment(X, self.vert[seg], self.vert[seg + 1]).min(1)

    def run_pose(self, runs) -> list:
        """For each run, a function s -> programmed pose (n, naxes) at the same path parameter; checks
        on the way that each run is exactly as long as the moves it covers."""
        out, k = [], 0
        for run in runs:
            first, cum = k, [0.0]
            while cum[-1] < run.length * (1 - 1e-12) - 1e-9:
                cum.append(cum[-1] + self.segs[k].param)
                k += 1
            assert abs(cum[-1] - run.length) <= 1e-6 * (1 + run.length), (cum[-1], run.length)
            segs, c = self.segs[first:k], np.array(cum)

            def pose(s, segs=segs, c=c):
                i = np.clip(np.searchsorted(c, s, side="right") - 1, 0, len(segs) - 1)
                res = np.empty((s.size, len(self.cols)))
                for j in np.unique(i):
                    m = i == j
                    f = np.clip((s[m] - c[j]) / segs[j].param, 0, 1)
                    res[m] = _sample_at(segs[j], f)[:, self.cols]
                return res
            out.append(pose)
        return out


def _sample_at(seg: Seg, f: np.ndarray) -> np.ndarray:
    """Poses of seg at fractions f of its progress (uniform in angle for arcs: constant tip speed)."""
    n = 4097
    pts = seg.sample(n)
    return np.array([np.interp(f, np.linspace(0, 1, n), pts[:, c]) for c in range(6)]).T


def blend_deviations(runs, ref: Reference, samples: int = 200, limit: int | None = None,
                     with_lines: bool = False):
    """Largest tip deviation (mm) from the programmed tip path and largest orientation deviation (deg,
    rotary norm) from the programmed orientation at the same path parameter, over all blends (or
    ``limit`` of them, evenly spread). With ``with_lines``: arrays (line, tip, rot) per blend checked."""
    rot = ~ref.tipmask
    poses = ref.run_pose(runs)
    todo = [(r, k) for r in range(len(runs)) for k in np.flatnonzero(np.array(runs[r].kinds) == "blend")]
    if limit is not None and len(todo) > limit:
        todo = [todo[i] for i in np.linspace(0, len(todo) - 1, limit).astype(int)]
    res = np.zeros((len(todo), 3))
    for n, (r, k) in enumerate(todo):
        run = runs[r]
        s = np.linspace(run.breaks[k], run.breaks[k + 1], samples)
        X = run.evaluate(s)
        tipx = X[:, ref.tipmask]
        # The corner lies within the blend's own length (plus the tolerance) of its start point.
        arclen = np.linalg.norm(np.diff(tipx, axis=0), axis=1).sum()
        res[n, 0] = run.lines[k]
        res[n, 1] = ref.tip_distance(tipx, tipx[0], 1.01 * arclen + 2 * ref.P + 1e-6).max()
        if rot.any():
            res[n, 2] = np.linalg.norm(X[:, rot] - poses[r](s)[:, rot], axis=1).max()
    if with_lines:
        return res[:, 0].astype(int), res[:, 1], res[:, 2]
    return (float(res[:, 1].max()) if len(res) else 0.0, float(res[:, 2].max()) if len(res) else 0.0)


# -- self-tests of the reference ---------------------------------------------------------------------

def _arc(line, end, center, plane, turns):
    return Move(line, "arc", end, center=center, plane=plane, turns=turns, feed=100.0)


def test_reference_arc_quarter_circles_in_every_plane():
    for plane, (i1, i2, _) in RIGHT_HANDED.items():
        S = np.zeros(6)
        S[i1] = 1.0
        E = np.zeros(6)
        E[i2] = 1.0  # a quarter turn counter-clockwise about the normal
        cen = (0.0, 0.0)
        seg = Seg(1, "arc", S, E, cen, plane, 1)
        pts = seg.sample(101)
        assert np.allclose(np.linalg.norm(pts[:, :3], axis=1), 1.0)
        assert abs(seg.tip_length() - np.pi / 2) < 1e-5
        assert abs(Seg(1, "arc", S, E, cen, plane, -1).tip_length() - 3 * np.pi / 2) < 1e-5


def test_reference_distance_of_a_point_off_a_line_and_pose_by_parameter():
    moves = [Move(1, "feed", (10.0, 0, 0, 20.0, 0, 0), feed=1.0)]
    ref = Reference(programmed(moves), ("X", "Y", "Z", "A", "B"), 0.01, 0.1)
    d = ref.tip_distance(np.array([[5.0, 0.005, 0.0]]), np.array([10.0, 0, 0]), 20.0)
    assert abs(d[0] - 0.005) < 1e-12

    class _Run:
        length = 10.0

    (pose,) = ref.run_pose([_Run()])
    assert np.allclose(pose(np.array([2.5])), [[2.5, 0, 0, 5.0, 0]])
