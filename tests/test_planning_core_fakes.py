"""Small stand-ins for the kinematics and tool-path APIs, used by the planning-core tests.

FakeBiglide: the biglide of notes/kinematics.md (rails x̂ and ŷ, isotropic at the origin),
q1 = x + sqrt(L² - y²), q2 = y + sqrt(L² - x²), optionally a direct rotary joint q3 = B (deg).
FakeRun: a chain of lines and XY arcs parametrised by arc length (mm), one source line per piece.
The tests in this file pin the fakes themselves down (finite differences), so the rest can trust them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from modpkm_cnc.errors import ReachError, StrokeError


@dataclass
class FakeBiglide:
    L: float = 450.0
    rotary: bool = False
    vmax: np.ndarray = field(default_factory=lambda: np.array([300.0, 300.0]))
    amax: np.ndarray = field(default_factory=lambda: np.array([3000.0, 3000.0]))
    stroke: np.ndarray = field(default_factory=lambda: np.array([[200.0, 700.0], [-250.0, 700.0]]))

    def __post_init__(self) -> None:
        if self.rotary and len(self.vmax) == 2:
            self.vmax = np.append(self.vmax, 90.0)
            self.amax = np.append(self.amax, 900.0)
            self.stroke = np.vstack([self.stroke, [-120.0, 120.0]])

    @property
    def axes(self) -> tuple[str, ...]:
        return ("X", "Y", "B") if self.rotary else ("X", "Y")

    @property
    def joint_names(self) -> tuple[str, ...]:
        return ("q1", "q2", "q3") if self.rotary else ("q1", "q2")

    def inverse_derivatives(self, poses, d1, d2, check=True):
        poses, d1, d2 = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (poses, d1, d2))
        x, y = poses[:, 0], poses[:, 1]
        fx, fy = np.sqrt(self.L**2 - x**2), np.sqrt(self.L**2 - y**2)
        q = np.column_stack([x + fy, y + fx])
        # d/ds sqrt(L² - y²) = -y y'/f ; d²/ds² = -L² y'²/f³ - y y''/f
        dq = np.column_stack([d1[:, 0] - y * d1[:, 1] / fy, d1[:, 1] - x * d1[:, 0] / fx])
        ddq = np.column_stack([
            d2[:, 0] - self.L**2 * d1[:, 1] ** 2 / fy**3 - y * d2[:, 1] / fy,
            d2[:, 1] - self.L**2 * d1[:, 0] ** 2 / fx**3 - x * d2[:, 0] / fx,
        ])
        if self.rotary:
            q, dq, ddq = (np.column_stack([a, b[:, 2]]) for a, b in ((q, poses), (dq, d1), (ddq, d2)))
        return q, dq, ddq

    def inverse(self, poses):
        poses = np.atleast_2d(poses)
        return self.inverse_derivatives(poses, np.zeros_like(poses), np.zeros_like(poses))[0]

    def check(self, poses):
        poses = np.atleast_2d(np.asarray(poses, dtype=float))
        far = np.abs(poses[:, :2]).max(axis=1) >= self.L
        if far.any():
            k = int(np.argmax(far))
            v = float(np.abs(poses[k, :2]).max())
            raise ReachError(f"pose {k} out of reach", index=k, what="leg q1", value=v, bound=self.L,
                             unit="mm")
        q = self.inverse(poses)
        lo, hi = self.stroke[:, 0], self.stroke[:, 1]
        over = np.maximum(lo - q, q - hi)
        k, j = np.unravel_index(np.argmax(over), over.shape)
        if over[k, j] > 0:
            bound = hi[j] if q[k, j] > hi[j] else lo[j]
            raise StrokeError(f"actuator {self.joint_names[j]} off its stroke", index=int(k),
                              what=self.joint_names[j], value=float(q[k, j]), bound=float(bound), unit="mm")


class FakeRun:
    """Pieces: ("line", p0, p1, feed_mm_s, line) or ("arc", centre_xy, radius, a0_rad, da_rad, feed, line).

    ``feed`` is the cap on ds/dt in mm/s (inf for a rapid). Rotary columns follow lines only.
    """

    def __init__(self, pieces, naxes: int = 2) -> None:
        self.naxes = naxes
        self.pieces = pieces
        lengths = []
        for p in pieces:
            lengths.append(np.linalg.norm(np.subtract(p[2], p[1])) if p[0] == "line" else abs(p[2] * p[4]))
        self.breaks = np.concatenate([[0.0], np.cumsum(lengths)])
        self.length = float(self.breaks[-1])
        self.lines = [p[-1] for p in pieces]
        self.feeds = np.array([p[-2] for p in pieces], dtype=float)
        self.tool_offset = (0.0, 0.0, 0.0)

    def _index(self, s):
        return np.clip(np.searchsorted(self.breaks, s, side="right") - 1, 0, len(self.pieces) - 1)

    def evaluate(self, s, order=0):
        s = np.atleast_1d(np.asarray(s, dtype=float))
        idx = self._index(s)
        out = np.zeros((s.size, self.naxes))
        for k, p in enumerate(self.pieces):
            m = idx == k
            if not m.any():
                continue
            u = (s[m] - self.breaks[k])[:, None]
            if p[0] == "line":
                p0, p1 = np.asarray(p[1], float), np.asarray(p[2], float)
                d = (p1 - p0) / max(np.linalg.norm(p1 - p0), 1e-300)
                out[m] = (p0 + u * d, np.broadcast_to(d, (m.sum(), self.naxes)), 0.0)[order]
            else:
                c, r, a0, da = np.asarray(p[1], float), p[2], p[3], p[4]
                sign = np.sign(da)
                th = a0 + sign * u[:, 0] / r
                cs, sn = np.cos(th), np.sin(th)
                xy = (np.column_stack([c[0] + r * cs, c[1] + r * sn]),
                      sign * np.column_stack([-sn, cs]),
                      -np.column_stack([cs, sn]) / r)[order]
                out[m, :2] = xy
        return out

    def line_at(self, s):
        return self.lines[int(self._index(float(s)))]

    def speed_limit(self, s):
        return self.feeds[self._index(np.asarray(s, dtype=float))]


def straight(p0, p1, feed=np.inf, line=1, naxes=2) -> FakeRun:
    return FakeRun([("line", p0, p1, feed, line)], naxes=naxes)


def test_fake_biglide_derivatives_match_finite_differences():
    m = FakeBiglide(rotary=True)
    run = FakeRun([("line", (0, 0, 0), (30, 40, 0), 50.0, 1), ("arc", (30 - 40, 40 + 30), 50.0,
                   np.arctan2(-30, 40), 1.2, 50.0, 2)], naxes=3)
    s = np.linspace(1, run.length - 1, 57)
    h = 1e-4

    def q(x):
        return m.inverse_derivatives(run.evaluate(x), run.evaluate(x, 1), run.evaluate(x, 2))

    q0, dq, ddq = q(s)
    np.testing.assert_allclose(dq, (q(s + h)[0] - q(s - h)[0]) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(ddq, (q(s + h)[1] - q(s - h)[1]) / (2 * h), atol=1e-5)


def test_fake_run_arc_is_tangent_continuous_and_unit_speed():
    run = FakeRun([("line", (0, 0), (30, 40), 50.0, 1), ("arc", (30 - 40, 40 + 30), 50.0,
                   np.arctan2(-30, 40), 1.2, 50.0, 2)])
    s = np.linspace(0, run.length, 301)
    np.testing.assert_allclose(np.linalg.norm(run.evaluate(s, 1), axis=1), 1.0)
    b = run.breaks[1]
    np.testing.assert_allclose(run.evaluate(b - 1e-9), run.evaluate(b + 1e-9), atol=1e-6)
    np.testing.assert_allclose(run.evaluate(b - 1e-9, 1), run.evaluate(b + 1e-9, 1), atol=1e-6)
