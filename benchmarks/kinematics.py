"""Throughput of the vectorised kinematics against a straightforward per-pose Python implementation,
and the per-call cost of small batches.

    python benchmarks/kinematics.py [--n 1000000] [--n-plain 20000] [--repeats 3]
    python benchmarks/kinematics.py --small [--against main] [--rounds 3]

For every catalog machine: inverse (``Machine.inverse``, strokes checked) and forward (``Machine.forward``,
home branch, Newton from home for the two-rotation module) on ``--n`` random poses of the declared
workspace, median of ``--repeats`` runs; the per-pose reference below (plain ``math``, one pose at a time,
same formulas) runs on ``--n-plain`` poses and is scaled. Times are CPU time of this process
(``time.process_time``: the 2-core machine is shared, wall time would mostly measure the neighbours).
Prints a markdown table; the two implementations are also checked against each other.

``--small`` measures calls/s of every ``Machine`` kinematics call on batches of 1, 10 and 100 poses (the
planner's many short runs pay the fixed cost of a call). With ``--against REV`` the same measurement
also runs on the package as of git revision REV (extracted to a temporary folder), each in its own
process, the two alternated for ``--rounds`` rounds; the table gives the medians and their ratio.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SMALL_SIZES = (1, 10, 100)
SMALL_CALLS = ("inverse", "inverse_derivatives", "forward", "jacobian", "conditioning", "check")

# ---------------------------------------------------------------------------------------------------
# Per-pose reference: the same model in plain Python, one pose at a time.


def _rot(beta, gamma, v):
    """R_y(beta)·R_x(gamma)·v."""
    x, y, z = v
    cg, sg, cb, sb = math.cos(gamma), math.sin(gamma), math.cos(beta), math.sin(beta)
    y, z = y * cg - z * sg, y * sg + z * cg
    return (x * cb + z * sb, y, -x * sb + z * cb)


class Plain:
    def __init__(self, m):
        g = m.geometry
        self.m, self.g = m, g
        self.axes = m.axes
        self.legs = [(int(j), bool(p), tuple(o), tuple(e), float(L), tuple(c), float(s))
                     for j, p, o, e, L, c, s in zip(g.leg_joint, g.leg_puu, g.origin, g.direction, g.length,
                                                    g.attachment, g.sigma, strict=True)]
        self.nj = len(m.joint_names)
        self.home_sign = 1.0
        self.home_sign = math.copysign(1.0, self._branch_det(self.inverse(m.home.tolist()), self.base))

    def inverse(self, pose):
        v = dict(zip(self.axes, pose, strict=True))
        beta, gamma = math.radians(v.get("B", 0.0)), math.radians(v.get("A", 0.0))
        u = _rot(beta, gamma, (0.0, 0.0, 1.0))
        ell = self.g.tool_length
        p = [v["X"] + ell * u[0], v["Y"] + ell * u[1], v.get("Z", 0.0) + ell * u[2]]
        if "Z" not in v:
            p[2] = self.g.plane_z
        q = [0.0] * self.nj
        if self.g.serial_joint >= 0:
            s = self.g.serial_direction
            rho = (p[2] - self.g.plane_z) / s[2]
            q[self.g.serial_joint] = rho
            p = [p[i] - rho * s[i] for i in range(3)]
        self.base = p
        for j, puu, o, e, length, c, sigma in self.legs:
            r = _rot(beta, gamma, c) if puu else c
            w = [p[i] + r[i] - o[i] for i in range(3)]
            ew = e[0] * w[0] + e[1] * w[1] + e[2] * w[2]
            disc = length * length - (w[0] ** 2 + w[1] ** 2 + w[2] ** 2) + ew * ew
            if disc < 0:
                raise ValueError("out of reach")
            q[j] = ew + sigma * math.sqrt(disc)
        for j in range(self.nj):
            lo, hi = self.m.stroke[j]
            if not lo <= q[j] <= hi:
                raise ValueError("stroke")
        return q

    def _mode_ok(self, leg, b, a):
        _, _, _, e, length, _, sigma = leg
        return sigma * sum(e[i] * (a[i] - b[i]) for i in range(3)) >= -1e-9 * length

    def forward(self, q):
        g = self.g
        trans = [leg for leg in self.legs if not leg[1]]
        puu = [leg for leg in self.legs if leg[1]]
        slider = {leg[0]: [leg[2][i] + q[leg[0]] * leg[3][i] for i in range(3)] for leg in self.legs}
        centers = [[slider[leg[0]][i] - leg[5][i] for i in range(3)] for leg in trans]
        if g.translation == "biglide":
            (x1, y1, z1), (x2, y2, z2) = centers
            r1 = trans[0][4] ** 2 - (g.plane_z - z1) ** 2
            r2 = trans[1][4] ** 2 - (g.plane_z - z2) ** 2
            dx, dy = x2 - x1, y2 - y1
            d2 = dx * dx + dy * dy
            a = (r1 - r2 + d2) / (2 * d2)
            h = math.sqrt(r1 - a * a * d2)
            d = math.sqrt(d2)
            roots = [(x1 + a * dx - sgn * h * dy / d, y1 + a * dy + sgn * h * dx / d, g.plane_z)
                     for sgn in (1, -1)]
        else:
            roots = self._trilaterate(centers, [leg[4] for leg in trans])
        base = None
        for root in roots:  # home branch: the root whose legs keep the working mode and det sign
            ok = all(self._mode_ok(leg, [root[i] + leg[5][i] for i in range(3)], slider[leg[0]])
                     for leg in trans)
            if ok and self._branch_det(q, root) * self.home_sign > 0:
                base = root
                break
        if base is None:
            raise ValueError("no branch")
        beta = gamma = 0.0
        if g.rotation == "revolute":
            leg = puu[0]
            c, a = leg[5], slider[leg[0]]
            v = [base[i] - a[i] for i in range(3)]
            pp = v[0] * c[0] + v[2] * c[2]
            qq = v[0] * c[2] - v[2] * c[0]
            ss = 0.5 * (leg[4] ** 2 - sum(x * x for x in v) - sum(x * x for x in c)) - v[1] * c[1]
            phase, spread = math.atan2(qq, pp), math.acos(ss / math.hypot(pp, qq))
            cands = [phase + spread, phase - spread]
            beta = min(cands, key=lambda b: abs(math.remainder(b, 2 * math.pi)))
            beta = math.remainder(beta, 2 * math.pi)
        elif g.rotation == "universal":
            beta, gamma = self._newton(base, puu, slider)
        p = list(base)
        if g.serial_joint >= 0:
            p = [p[i] + q[g.serial_joint] * g.serial_direction[i] for i in range(3)]
        u = _rot(beta, gamma, (0.0, 0.0, 1.0))
        tip = [p[i] - g.tool_length * u[i] for i in range(3)]
        cols = {"X": tip[0], "Y": tip[1], "Z": tip[2], "A": math.degrees(gamma), "B": math.degrees(beta)}
        return [cols[a] for a in self.axes]

    def _branch_det(self, q, base):
        """det of the translation legs' b - a (xy only for the biglide): its sign is the assembly mode."""
        trans = [leg for leg in self.legs if not leg[1]]
        rows = [[base[i] + leg[5][i] - leg[2][i] - q[leg[0]] * leg[3][i] for i in range(3)] for leg in trans]
        if len(rows) == 2:
            return rows[0][0] * rows[1][1] - rows[0][1] * rows[1][0]
        return float(np.dot(rows[0], np.cross(rows[1], rows[2])))

    @staticmethod
    def _trilaterate(centers, lengths):
        c1, c2, c3 = (np.array(c) for c in centers)
        ex = (c2 - c1) / np.linalg.norm(c2 - c1)
        i = ex @ (c3 - c1)
        ey = c3 - c1 - i * ex
        j = np.linalg.norm(ey)
        ey /= j
        ez = np.cross(ex, ey)
        d = np.linalg.norm(c2 - c1)
        r1, r2, r3 = (x * x for x in lengths)
        x = (r1 - r2 + d * d) / (2 * d)
        y = (r1 - r3 + i * i + j * j) / (2 * j) - i * x / j
        z = math.sqrt(r1 - x * x - y * y)
        return [tuple(c1 + x * ex + y * ey + s * z * ez) for s in (1, -1)]

    @staticmethod
    def _newton(base, legs, slider):
        beta = gamma = 0.0
        for _ in range(40):
            f, jac = [], []
            for leg in legs:
                c, length, a = leg[5], leg[4], slider[leg[0]]
                r = _rot(beta, gamma, c)
                eps = 1e-7
                rb = [(x - y) / eps for x, y in zip(_rot(beta + eps, gamma, c), r, strict=True)]
                rg = [(x - y) / eps for x, y in zip(_rot(beta, gamma + eps, c), r, strict=True)]
                bv = [base[i] + r[i] - a[i] for i in range(3)]
                f.append((sum(x * x for x in bv) - length**2) / length**2)
                jac.append([2 * sum(bv[i] * rb[i] for i in range(3)) / length**2,
                            2 * sum(bv[i] * rg[i] for i in range(3)) / length**2])
            det = jac[0][0] * jac[1][1] - jac[0][1] * jac[1][0]
            db = (jac[1][1] * f[0] - jac[0][1] * f[1]) / det
            dg = (jac[0][0] * f[1] - jac[1][0] * f[0]) / det
            beta, gamma = beta - db, gamma - dg
            if max(abs(db), abs(dg)) < 1e-12:
                break
        return beta, gamma


# ---------------------------------------------------------------------------------------------------


def _median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return statistics.median(times)


def _small_calls(m, n: int) -> dict:
    """The timed calls on n poses of the central half of the workspace (where ``check`` passes)."""
    rng = np.random.default_rng(n)
    mid, half = (m.workspace_lo + m.workspace_hi) / 2, (m.workspace_hi - m.workspace_lo) / 4
    poses = mid + half * rng.uniform(-1.0, 1.0, size=(n, len(m.axes)))
    d1, d2 = rng.normal(size=poses.shape), rng.normal(size=poses.shape)
    q = m.inverse(poses)
    return {"inverse": lambda: m.inverse(poses),
            "inverse_derivatives": lambda: m.inverse_derivatives(poses, d1, d2, check=False),
            "forward": lambda: m.forward(q), "jacobian": lambda: m.jacobian(poses),
            "conditioning": lambda: m.conditioning(poses), "check": lambda: m.check(poses)}


def _calls_per_second(fn, seconds: float) -> float:
    """Median rate of 5 CPU-timed batches of about seconds / 5 each."""
    fn()
    batch, t0 = 1, time.process_time()
    while time.process_time() - t0 < seconds / 20:
        fn()
        batch += 1
    rates = []
    for _ in range(5):
        t0 = time.process_time()
        for _ in range(batch):
            fn()
        rates.append(batch / max(time.process_time() - t0, 1e-9))
    return statistics.median(rates)


def small_rates(machines, seconds: float) -> dict:
    """{"machine/call/n": calls per second} for the package found first on sys.path."""
    from modpkm_cnc.kinematics import list_machines, load_machine

    out = {}
    for name in machines or list_machines():
        m = load_machine(name)
        for n in SMALL_SIZES:
            for call, fn in _small_calls(m, n).items():
                out[f"{name}/{call}/{n}"] = _calls_per_second(fn, seconds)
    return out


def _tree_of(rev: str, folder: str) -> str:
    """The package and catalog as of git revision ``rev``, extracted under ``folder``."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, "modpkm_cnc", "machines"],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(folder, filter="data")
    return folder


def _rates_in(tree: Path, args) -> dict:
    env = dict(os.environ, MODPKM_MACHINES=str(Path(tree) / "machines"))
    cmd = [sys.executable, __file__, "--small-json", "--tree", str(tree), "--seconds", str(args.seconds),
           "--machines", *(args.machines or [])]
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout)


def small_table(args) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"after": ROOT}
        if args.against:
            trees = {"before": Path(_tree_of(args.against, tmp)), "after": ROOT}
        runs = {label: [] for label in trees}
        for _ in range(args.rounds):  # alternated, so that a busy neighbour hits both alike
            for label, tree in trees.items():
                runs[label].append(_rates_in(tree, args))
                print(f"{label}: round {len(runs[label])} done", file=sys.stderr, flush=True)
    med = {label: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for label, rs in runs.items()}
    keys = list(med["after"])
    what = f"before = {args.against}, after = working tree" if args.against else "working tree"
    print(f"Small batches: calls/s ({what}; median of {args.rounds} alternated runs, CPU time)\n")
    head = " | ".join(f"n={n} before | n={n} after | x" if args.against else f"n={n}" for n in SMALL_SIZES)
    cells = 3 if args.against else 1
    print(f"| machine | call | {head} |")
    print("|---|---|" + "---|" * cells * len(SMALL_SIZES))
    for key in dict.fromkeys(k.rsplit("/", 1)[0] for k in keys):
        row = []
        for n in SMALL_SIZES:
            after = med["after"][f"{key}/{n}"]
            if args.against:
                before = med["before"][f"{key}/{n}"]
                row += [f"{before:,.0f}", f"{after:,.0f}", f"{after / before:.1f}x"]
            else:
                row.append(f"{after:,.0f}")
        print(f"| {' | '.join(key.split('/'))} | {' | '.join(row)} |")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--n-plain", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--machines", nargs="*", default=None)
    ap.add_argument("--small", action="store_true", help="calls/s on batches of 1, 10, 100 poses")
    ap.add_argument("--against", default=None, help="with --small: also time the package at this git rev")
    ap.add_argument("--rounds", type=int, default=3, help="with --small: alternated runs per tree")
    ap.add_argument("--seconds", type=float, default=0.1, help="with --small: CPU seconds per measurement")
    ap.add_argument("--small-json", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--tree", default=str(ROOT), help=argparse.SUPPRESS)
    args = ap.parse_args()
    sys.path.insert(0, args.tree)
    if args.small_json:
        print(json.dumps(small_rates(args.machines, args.seconds)))
        return 0
    if args.small:
        return small_table(args)
    from modpkm_cnc.kinematics import list_machines, load_machine

    rows = []
    for name in args.machines or list_machines():
        m = load_machine(name)
        rng = np.random.default_rng(0)
        poses = m.workspace_lo + (m.workspace_hi - m.workspace_lo) * rng.uniform(size=(args.n, len(m.axes)))
        q = m.inverse(poses)
        t_ik = _median_time(lambda m=m, poses=poses: m.inverse(poses), args.repeats)
        t_fk = _median_time(lambda m=m, q=q: m.forward(q), args.repeats)
        plain = Plain(m)
        few_x, few_q = poses[: args.n_plain].tolist(), q[: args.n_plain].tolist()
        t_ik_p = _median_time(lambda p=plain, xs=few_x: [p.inverse(x) for x in xs], args.repeats)
        t_fk_p = _median_time(lambda p=plain, qs=few_q: [p.forward(x) for x in qs], args.repeats)
        k = min(2000, args.n_plain)
        agree_q = np.abs(np.array([plain.inverse(x) for x in few_x[:k]]) - q[:k]).max()
        agree_x = np.abs(np.array([plain.forward(x) for x in few_q[:k]]) - poses[:k]).max()
        if max(agree_q, agree_x) > 1e-6:
            raise SystemExit(f"{name}: per-pose reference disagrees ({agree_q:.3g}, {agree_x:.3g})")
        ik, fk = args.n / t_ik, args.n / t_fk
        ik_p, fk_p = args.n_plain / t_ik_p, args.n_plain / t_fk_p
        rows.append(f"| {name} | {len(m.axes)} | {ik:,.0f} | {ik_p:,.0f} | {ik / ik_p:,.0f}x | {fk:,.0f} | "
                    f"{fk_p:,.0f} | {fk / fk_p:,.0f}x |")
        print(rows[-1], file=sys.stderr, flush=True)
    print(f"IK and FK throughput, poses/s (vectorised on {args.n:,} poses, per-pose Python on "
          f"{args.n_plain:,}; median of {args.repeats}; CPU time)\n")
    print("| machine | axes | IK vectorised | IK per-pose | ratio | FK vectorised | FK per-pose | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
