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
        self.polys = []
        for sg in segs:
            if sg.kind == "arc":
                # Chord sagitta R dtheta²/8 below 1e-4 P.
                n = 2 + int(np.clip(sg.tip_length() / np.sqrt(8e-4 * P * 1.0), 64, 200000))
                pts = sg.sample(n)[:, :3]
            else:
                pts = np.stack([sg.S, sg.E])[:, :3]
            self.polys.append(pts)
        ends = np.array([p[-1] for p in self.polys] + [p[0] for p in self.polys])
        self.tree = cKDTree(ends) if len(ends) else None

    def tip_distance(self, X: np.ndarray, near: np.ndarray, radius: float) -> np.ndarray:
        """Distance (mm) of tip points X (k, 3) to the programmed moves with an end within ``radius``
        (mm) of ``near``."""
        idx = self.tree.query_ball_point(near, radius)
        best = np.full(X.shape[0], np.inf)
        for i in sorted({i % len(self.polys) for i in idx}):
            pts = self.polys[i]
            best = np.minimum(best, _point_segment(X, pts[:-1], pts[1:]).min(1))
        return best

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


def blend_deviations(runs, ref: Reference, samples: int = 200) -> tuple[float, float]:
    """Largest tip deviation (mm) from the programmed tip path and largest orientation deviation (deg,
    rotary norm) from the programmed orientation at the same path parameter, over all blends."""
    worst_tip = worst_rot = 0.0
    rot = ~ref.tipmask
    poses = ref.run_pose(runs)
    for run, pose in zip(runs, poses, strict=True):
        for k in np.flatnonzero(np.array(run.kinds) == "blend"):
            a, b = run.breaks[k], run.breaks[k + 1]
            s = np.linspace(a, b, samples)
            X = run.evaluate(s)
            tipx = X[:, ref.tipmask]
            # The corner lies within the blend's own length (plus the tolerance) of its start point.
            arclen = np.linalg.norm(np.diff(tipx, axis=0), axis=1).sum()
            dtip = ref.tip_distance(tipx, tipx[0], 1.01 * arclen + 2 * ref.P + 1e-6)
            worst_tip = max(worst_tip, dtip.max())
            if rot.any():
                worst_rot = max(worst_rot, np.linalg.norm(X[:, rot] - pose(s)[:, rot], axis=1).max())
    return worst_tip, worst_rot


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
