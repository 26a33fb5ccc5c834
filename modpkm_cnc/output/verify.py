"""Independent replay verification of a posted MCAP file (``modpkm-cnc verify``).

Only the file is read: the machine file and the program are its attachments, the options its
``modpkm.job`` metadata. The program is re-interpreted and its tool path rebuilt with those options
(interpreter and path stage only, never the planner); every sample's tool pose is rebuilt by forward
kinematics of its actuator positions; velocities and accelerations are finite differences of the
positions alone. Everything is compared with the attached machine file, which is the authority: any
disagreement of the metadata with it fails.

Units: mm, deg, s (mm/s, mm/s²); poses in the machine frame M in the order of the machine's axes.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from scipy.spatial import cKDTree

from modpkm_cnc.errors import KinematicsError, ModpkmError
from modpkm_cnc.output.mcap_reader import check_mcap, iter_joint_batches, read_attachments, read_metadata
from modpkm_cnc.output.mcap_writer import JOB_METADATA, JOINT_TOPIC, SUBROUTINE_MEDIA, SUMMARY_METADATA

if TYPE_CHECKING:
    from modpkm_cnc.kinematics import Machine

TIP_BOUND = 1e-3      # mm: the samples must lie on the rebuilt (already blended) path up to numerics
ANGLE_BOUND = 1e-3    # deg
TIME_BOUND = 1e-9     # s: sample k must be at k / servo_rate
LIMIT_SLACK = 1e-9    # relative slack on the machine limits (round-off of the differences)
FEED_SLACK = 1e-3     # relative: the planner keeps 2e-4 below the programmed feed
RATE_BOUND = 1e-6     # of the limits: recorded q̇, q̈ against those of the motion along the path
_GRID = 0.2           # mm (or deg) between the dense path points that seed the nearest-point search
_SEARCH = 1.0         # mm: beyond this a pose is off the path anyway and its nearest pass is not searched
_ROTARY = ("A", "B", "C")


# -- reading ----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Recording:
    """Everything a posted file holds: the joint stream (``t`` (n,) s, ``q``/``qd``/``qdd`` (n, nj)),
    the per-message ``first_index``/``count``, the channel's ``joint_names`` and ``servo_rate`` (Hz),
    the ``job`` and ``summary`` metadata, the attached machine (parsed) and program (text)."""

    path: str
    joint_names: tuple[str, ...]
    servo_rate: float
    first_index: np.ndarray
    count: np.ndarray
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    job: dict
    summary: dict
    machine: Machine
    machine_file: str
    program_name: str
    program: str
    subroutines: dict[str, bytes] = field(default_factory=dict)  # called files by name, as post read them

    @property
    def origin(self) -> np.ndarray:
        """Program zero in M per machine axis (mm, deg), as the job recorded it."""
        return np.asarray(self.job.get("origin", np.zeros(len(self.machine.axes))), dtype=float)


def load(path: str | os.PathLike) -> Recording:
    """Read a posted file; raises :class:`ModpkmError` when it is not a complete modpkm-cnc job."""
    from modpkm_cnc.kinematics.machine import parse_machine

    name = str(path)
    check_mcap(path)
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except (OSError, McapError, ValueError) as exc:
        raise ModpkmError(f"{name}: not a readable MCAP file: {exc}") from exc
    if summary is None:
        raise ModpkmError(f"{name}: no MCAP summary section (rewritten by a tool that drops it?): expected "
                          "a file as modpkm-cnc post writes it")
    channels = [c for c in summary.channels.values() if c.topic == JOINT_TOPIC]
    if not channels:
        raise ModpkmError(f"{name}: no {JOINT_TOPIC} channel (not a modpkm-cnc joint stream)")
    try:
        names = tuple(json.loads(channels[0].metadata["joint_names"]))
        rate = float(channels[0].metadata["servo_rate_hz"])
    except (KeyError, ValueError, TypeError) as exc:
        raise ModpkmError(f"{name}: {JOINT_TOPIC} channel metadata unreadable: {exc}") from exc
    batches = list(iter_joint_batches(path))
    if not batches:
        raise ModpkmError(f"{name}: the joint stream is empty")
    if any(b.joint_names != names for b in batches):
        raise ModpkmError(f"{name}: a batch names other joints than the channel {list(names)}")
    meta = read_metadata(path)
    if JOB_METADATA not in meta:
        raise ModpkmError(f"{name}: no {JOB_METADATA} metadata")
    attachments = read_attachments(path)
    tomls = [(k, v) for k, (media, v) in attachments.items() if media == "application/toml"]
    programs = [(k, v) for k, (media, v) in attachments.items() if media == "text/x-gcode"]
    if len(tomls) != 1 or len(programs) != 1:
        raise ModpkmError(f"{name}: expected one machine file and one program attached, found "
                          f"{len(tomls)} and {len(programs)}")
    job = meta[JOB_METADATA]
    machine = parse_machine(tomls[0][1].decode("utf-8", errors="replace"), f"{name}:{tomls[0][0]}",
                            Path(tomls[0][0]).stem)

    def cat(key: str) -> np.ndarray:
        return np.concatenate([getattr(b, key) for b in batches])

    return Recording(
        path=name, joint_names=names, servo_rate=rate,
        first_index=np.array([b.first_index for b in batches]), count=np.array([len(b.t) for b in batches]),
        t=cat("t"), q=cat("q"), qd=cat("qd"), qdd=cat("qdd"), job=job, summary=meta.get(SUMMARY_METADATA, {}),
        machine=machine, machine_file=tomls[0][0], program_name=programs[0][0],
        program=programs[0][1].decode("utf-8", errors="replace"),  # to show; its moves are the bytes' (ASCII)
        subroutines={Path(k).name: v for k, (media, v) in attachments.items() if media == SUBROUTINE_MEDIA},
    )


# -- the commanded path -----------------------------------------------------------------------------


def rebuild_runs(rec: Recording) -> list:
    """The program's runs, re-interpreted and rebuilt with the recorded options (program frame)."""
    from modpkm_cnc.interpreter import InterpreterOptions, interpret
    from modpkm_cnc.path import PathOptions, Run, build_path

    opts = rec.job.get("options", {})
    mach = rec.machine
    tol = opts.get("path_tolerance")
    otol = opts.get("orientation_tolerance")
    options = PathOptions(path_tolerance=mach.path_tolerance if tol is None else float(tol),
                          orientation_tolerance=mach.orientation_tolerance if otol is None else float(otol),
                          machine=mach.name)
    source = str(rec.job.get("program", rec.program_name))
    with tempfile.TemporaryDirectory() as folder:  # the called files as post read them, nothing else
        for name, data in rec.subroutines.items():
            (Path(folder) / name).write_bytes(data)
        # A file posted before the called files were attached: they are looked for beside the program.
        path = (folder,) if rec.subroutines else (Path(source).parent,)
        moves = interpret(source, text=rec.program, options=InterpreterOptions(subroutine_path=path))
        items = build_path(moves, axes=mach.axes, options=options, source=source)
        return [r for r in items if isinstance(r, Run)]


@dataclass(frozen=True)
class Located:
    """Nearest commanded point of each pose: ``run`` (n,) index (-1: no run), ``s`` (n,) its path
    parameter, ``error`` (n, naxes) commanded minus actual (mm, deg)."""

    run: np.ndarray
    s: np.ndarray
    error: np.ndarray


class PathMap:
    """Nearest points of the commanded path: run i at s is ``run.evaluate(s) + origin`` with the tip
    of the machine file's tool, i.e. moved by the run's tool length offset ``off`` (G43, along the tool
    axis u from the tip towards P) to ``+ off·u``: the forward kinematics of the machine file's tool
    then compares with every run.

    Poses are compared in a weighted space where 1 deg counts as ``weight`` mm, so that rotary-only
    pieces (tip at rest) are told apart. A k-d tree of dense path points seeds a Newton solve of the
    nearest parameter on the run; poses left off the path after one seed try the ``k`` nearest seeds.
    """

    def __init__(self, runs: list, origin: np.ndarray, axes: tuple[str, ...], weight: float) -> None:
        self.runs, self.origin, self.axes = runs, np.asarray(origin, dtype=float), tuple(axes)
        self.w = np.array([weight if a in _ROTARY else 1.0 for a in axes])
        self.offsets = np.array([float(r.tool_offset[2]) for r in runs])
        grids = [np.union1d(np.linspace(0.0, r.length, int(np.ceil(r.length / _GRID)) + 2), r.breaks)
                 for r in runs]
        self._run = np.concatenate([np.full(g.size, i) for i, g in enumerate(grids)] or [np.zeros(0, int)])
        self._s = np.concatenate(grids or [np.zeros(0)])
        points = [self.pose(i, g) * self.w for i, g in enumerate(grids)]
        self._tree = cKDTree(np.concatenate(points)) if points else None
        # widest step between neighbouring seeds (weighted mm): every path point has a seed this near
        self._gap = max((float(np.linalg.norm(np.diff(p, axis=0), axis=1).max(initial=0.0)) for p in points),
                        default=0.0)

    def pose(self, i: int, s: np.ndarray, order: int = 0) -> np.ndarray:
        """Commanded pose of run ``i`` at ``s`` for the machine file's tool (order 1: d/ds, exact;
        order 2: d²/ds² without the offset's own curvature, enough for the Newton steps)."""
        run, off = self.runs[i], self.offsets[i]
        out = run.evaluate(s, order) + (self.origin if order == 0 else 0.0)
        if off == 0.0 or order == 2:
            return out
        x = run.evaluate(s) if order else out
        shift = _tool_axis(x, self.axes, derivative=run.evaluate(s, 1) if order else None)
        cols = linear_columns(self.axes)
        out[:, cols] += off * shift[:, ["XYZ".index(self.axes[c]) for c in cols]]
        return out

    def locate(self, poses: np.ndarray, k: int = 8, near: Located | None = None) -> Located:
        """Nearest commanded points of ``poses`` (n, naxes); ``near``: a previous answer for nearby
        poses to start from. Poses left off the path by that first Newton solve try the ``k`` nearest
        seeds, then (another pass over the same places, a local minimum among tiny pieces) every seed
        near enough to hold a nearer point, up to :data:`_SEARCH` mm away."""
        n = len(poses)
        if self._tree is None:
            return Located(np.full(n, -1), np.zeros(n), np.full(poses.shape, np.inf))
        if near is None:
            _, j = self._tree.query(poses * self.w)
            run, s, err = self._refine(self._run[j], self._s[j], poses)
        else:
            run, s, err = self._refine(near.run, near.s, poses)
        k = min(k, len(self._s))
        for search in ("nearest", "ball"):
            dist = np.linalg.norm(err * self.w, axis=1)
            far = np.flatnonzero(dist > 1e-7)
            if not far.size:
                break
            if search == "nearest":
                _, jk = self._tree.query(poses[far] * self.w, k=k)
                jk = np.asarray(jk).reshape(far.size, k).ravel()
                owner = np.repeat(np.arange(far.size), k)
                cand = Located(*self._refine(self._run[jk], self._s[jk], poses[far][owner]))
            else:
                owner, cand = self.candidates(poses[far], np.minimum(dist[far], _SEARCH))
            d2 = np.linalg.norm(cand.error * self.w, axis=1)
            best = np.full(far.size, np.inf)
            np.minimum.at(best, owner, d2)
            pick = np.flatnonzero(d2 == best[owner])
            pick = pick[np.unique(owner[pick], return_index=True)[1]]  # first best per pose
            better = d2[pick] < dist[far[owner[pick]]]
            src, dst = pick[better], far[owner[pick[better]]]
            run[dst], s[dst], err[dst] = cand.run[src], cand.s[src], cand.error[src]
        return Located(run, s, err)

    def candidates(self, poses: np.ndarray, radius: float | np.ndarray) -> tuple[np.ndarray, Located]:
        """The refined nearest points from every seed that can lead to a path point within ``radius``
        (weighted mm, scalar or (n,)) of each pose: ``owner`` (m,) the pose each belongs to, and the
        points (m,). Where the path passes a place more than once (a plunge and its retract, a null
        move, a revisiting pass), all passes show up."""
        r = np.broadcast_to(np.asarray(radius, dtype=float), (len(poses),)) + self._gap + 1e-9
        hits = self._tree.query_ball_point(poses * self.w, r)
        sizes = np.array([len(h) for h in hits], dtype=int)
        owner = np.repeat(np.arange(len(poses)), sizes)
        j = np.concatenate([np.asarray(h, dtype=int) for h in hits]) if owner.size else np.zeros(0, int)
        run, s, err = self._refine(self._run[j], self._s[j], poses[owner])
        return owner, Located(run, s, err)

    def _refine(self, run: np.ndarray, s: np.ndarray, poses: np.ndarray, steps: int = 8):
        """Newton on |W (c(s) - x)|² per run, s clipped to the run (a grouped loop over runs)."""
        run, s, err = run.copy(), s.astype(float).copy(), np.empty_like(poses)
        order = np.argsort(run, kind="stable")
        edges = np.searchsorted(run[order], np.arange(len(self.runs) + 1))
        w = self.w
        for i, r in enumerate(self.runs):
            sel = order[edges[i]:edges[i + 1]]
            if not sel.size:
                continue
            si, xi = s[sel], poses[sel]
            active = np.arange(sel.size)  # points still moving (Newton converges in a few steps)
            for _ in range(steps):
                sa, xa = si[active], xi[active]
                e = (self.pose(i, sa) - xa) * w
                d1, d2 = self.pose(i, sa, 1) * w, self.pose(i, sa, 2) * w
                grad = np.einsum("ij,ij->i", e, d1)
                hess = np.einsum("ij,ij->i", d1, d1) + np.einsum("ij,ij->i", e, d2)
                step = np.where(hess > 1e-12, grad / np.where(hess > 1e-12, hess, 1.0), 0.0)
                new = np.clip(sa - np.clip(step, -_GRID, _GRID), 0.0, r.length)
                si[active] = new
                active = active[np.abs(new - sa) > 1e-12 * max(r.length, 1.0)]
                if not active.size:
                    break
            s[sel] = si
            err[sel] = self.pose(i, si) - xi
        return run, s, err

    def tip_feed(self, loc: Located, override: float) -> np.ndarray:
        """Largest tool-tip speed (mm/s) the program allows at each located point (inf on rapids)."""
        out = np.full(loc.run.size, np.inf)
        order = np.argsort(loc.run, kind="stable")
        edges = np.searchsorted(loc.run[order], np.arange(len(self.runs) + 1))
        for i, r in enumerate(self.runs):
            sel = order[edges[i]:edges[i + 1]]
            if sel.size:
                tip = np.linalg.norm(r.evaluate(loc.s[sel], 1)[:, list(r.tip_cols)], axis=1)
                out[sel] = r.speed_limit(loc.s[sel]) * tip * override
        return out


def _tool_axis(poses: np.ndarray, axes: tuple[str, ...], derivative: np.ndarray | None = None) -> np.ndarray:
    """Tool axis u = R_y(B)·R_x(A)·e_z (n, 3) of poses (deg; missing angles are 0), or its derivative
    along the path given the pose ``derivative`` (deg per unit of s)."""
    def col(x: np.ndarray, letter: str) -> np.ndarray:
        return np.radians(x[:, axes.index(letter)]) if letter in axes else np.zeros(len(x))

    a, b = col(poses, "A"), col(poses, "B")
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    if derivative is None:
        return np.stack([sb * ca, -sa, cb * ca], axis=-1)
    da, db = col(derivative, "A"), col(derivative, "B")
    return (np.stack([-sa * sb, -ca, -sa * cb], axis=-1) * da[:, None]
            + np.stack([cb * ca, np.zeros_like(a), -sb * ca], axis=-1) * db[:, None])


def tool_poses(rec: Recording, runs: list) -> tuple[np.ndarray, Located, PathMap]:
    """Tool poses (n, naxes) of every sample by forward kinematics of the machine file's tool, seeded
    by the nearest commanded pose, and where they are on the commanded path."""
    mach = rec.machine
    pmap = PathMap(runs, rec.origin, mach.axes, mach.path_tolerance / mach.orientation_tolerance)
    try:
        poses = mach.forward(rec.q, check=False)
        first = pmap.locate(poses)
        seeded = mach.forward(rec.q, seed=_commanded(first, poses), check=False)
    except KinematicsError as exc:
        raise ModpkmError(f"{rec.path}: sample {exc.index}: forward kinematics failed: {exc}") from exc
    return seeded, pmap.locate(seeded, near=first), pmap


def _commanded(loc: Located, poses: np.ndarray) -> np.ndarray:
    good = np.isfinite(loc.error).all(axis=1)
    return np.where(good[:, None], poses + np.where(good[:, None], loc.error, 0.0), poses)


# -- checks -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Check:
    """One verified quantity: ``value`` against ``bound`` (``unit``); ``where`` the worst sample."""

    name: str
    value: float
    bound: float
    unit: str
    ok: bool
    where: str = ""
    detail: str = ""


@dataclass(frozen=True)
class Verification:
    """All checks of one file; ``ok`` when every one passed."""

    file: str
    samples: int
    duration_s: float
    checks: tuple[Check, ...] = field(default_factory=tuple)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def failed(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.ok)

    def to_dict(self) -> dict:
        return {"file": self.file, "ok": self.ok, "samples": self.samples, "duration_s": self.duration_s,
                "checks": [{k: _json_number(v) for k, v in asdict(c).items()} for c in self.checks]}

    def table(self) -> str:
        """Plain-text table, failed checks first."""
        rows = [("", "check", "value", "bound", "unit", "where / detail")]
        for c in sorted(self.checks, key=lambda c: c.ok):
            rows.append(("FAIL" if not c.ok else "ok", c.name, _fmt(c.value), _fmt(c.bound), c.unit,
                         "; ".join(x for x in (c.where, c.detail) if x)))
        widths = [max(len(r[i]) for r in rows) for i in range(5)]
        lines = ["  ".join(v.ljust(w) for v, w in zip(r[:5], widths, strict=True)) + "  " + r[5]
                 for r in rows]
        verdict = "PASSED" if self.ok else f"FAILED ({len(self.failed)} of {len(self.checks)} checks)"
        head = f"{self.file}: {self.samples} samples, {self.duration_s:.3f} s: verification {verdict}"
        return "\n".join([head, *lines])


def _fmt(v: float) -> str:
    if v is None or not np.isfinite(v):
        return str(v)
    return f"{v:.6g}"


def _json_number(v: object) -> object:
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def _at(rec: Recording, k: int) -> str:
    return f"sample {k} (t = {rec.t[k]:.4f} s)" if 0 <= k < rec.t.size else ""


def _metadata_checks(rec: Recording) -> list[Check]:
    """The metadata must agree with the attached machine file and with the stream itself."""
    mach, job, summ = rec.machine, rec.job, rec.summary
    opts = job.get("options", {})
    problems: list[str] = []

    def same(what: str, got: object, want: object) -> None:
        ok = (np.allclose(np.asarray(got, float), np.asarray(want, float), rtol=1e-12, atol=1e-9)
              if isinstance(want, np.ndarray) else got == want)
        if not ok:
            problems.append(f"{what}: {got!r} != {want!r}")

    same("job machine", job.get("machine"), mach.name)
    same("channel joint names", list(rec.joint_names), list(mach.joint_names))
    same("job servo rate", float(opts.get("servo_rate", np.nan)), rec.servo_rate)
    same("program attachment", rec.program_name, Path(str(job.get("program", ""))).name)
    origin = opts.get("origin")
    want = (0.5 * (mach.workspace_lo + mach.workspace_hi) * [a in "XYZ" for a in mach.axes] if origin is None
            else np.array([dict(zip("XYZ", origin, strict=True)).get(a, 0.0) for a in mach.axes]))
    try:
        same("job origin", rec.origin, np.asarray(want, float))
    except ValueError:
        problems.append(f"job origin: {job.get('origin')!r} has the wrong length")
    if not summ:
        problems.append("no modpkm.summary metadata")
    else:
        same("summary machine", summ.get("machine"), mach.name)
        same("summary samples", summ.get("samples"), int(rec.t.size))
        same("summary servo rate", summ.get("servo_rate_hz"), rec.servo_rate)
        acts = summ.get("actuators", [])
        same("summary actuators", [a.get("name") for a in acts], list(mach.joint_names))
        if len(acts) == len(mach.joint_names):
            vl = np.array([a.get("velocity_limit", np.nan) for a in acts], float)
            al = np.array([a.get("acceleration_limit", np.nan) for a in acts], float)
            same("summary velocity limits", vl, np.asarray(mach.vmax, float))
            same("summary acceleration limits", al, np.asarray(mach.amax, float))
            peak_v = np.array([a.get("velocity", np.nan) for a in acts], float)
            peak_a = np.array([a.get("acceleration", np.nan) for a in acts], float)
            same("summary peak velocities", peak_v, np.abs(rec.qd).max(axis=0))
            same("summary peak accelerations", peak_a, np.abs(rec.qdd).max(axis=0))
        cycle = float(summ.get("cycle_time_s", np.nan))
        end_k = int(np.ceil(cycle * rec.servo_rate - 1e-9)) + 1 if np.isfinite(cycle) else -1
        same("summary cycle time (samples to its first tick)", end_k, int(rec.t.size))
    return [Check("metadata agrees with the machine file and the stream", float(len(problems)), 0.0,
                  "disagreements", not problems, "", "; ".join(problems))]


def _time_checks(rec: Recording) -> list[Check]:
    starts = np.concatenate([[0], np.cumsum(rec.count)[:-1]])
    bad_batch = np.flatnonzero(rec.first_index != starts)
    first_bad = f"message {int(bad_batch[0])}: first_index {int(rec.first_index[bad_batch[0]])}, expected " \
        f"{int(starts[bad_batch[0]])}" if bad_batch.size else ""
    k = np.concatenate([np.arange(f, f + c) for f, c in zip(rec.first_index, rec.count, strict=True)])
    expected = np.arange(rec.t.size) / rec.servo_rate
    dt_err = np.abs(rec.t - expected)
    worst = int(np.argmax(dt_err))
    steps = np.diff(rec.t)
    non_monotone = int(np.count_nonzero(np.diff(k) != 1) + np.count_nonzero(steps <= 0))
    return [
        Check("sample indices contiguous from 0", float(bad_batch.size), 0.0, "messages", not bad_batch.size,
              "", first_bad),
        Check("sample times at k / servo rate", float(dt_err[worst]), TIME_BOUND, "s",
              bool(dt_err[worst] <= TIME_BOUND), _at(rec, worst)),
        Check("time monotone (no gaps, no repeats)", float(non_monotone), 0.0, "steps", non_monotone == 0,
              "", f"steps between {steps.min():.6g} and {steps.max():.6g} s" if steps.size else ""),
    ]


def _limit_checks(rec: Recording) -> list[Check]:
    mach = rec.machine
    out = []
    dt = 1.0 / rec.servo_rate
    vel = np.diff(rec.q, axis=0) / dt
    acc = (rec.q[2:] - 2.0 * rec.q[1:-1] + rec.q[:-2]) / dt**2
    for j, name in enumerate(rec.joint_names):
        for what, arr, lim, unit in (("velocity", vel, mach.vmax, "mm/s"),
                                     ("acceleration", acc, mach.amax, "mm/s²")):
            if arr.shape[0] == 0:
                continue
            i = int(np.argmax(np.abs(arr[:, j])))
            v, bound = float(abs(arr[i, j])), float(lim[j])
            out.append(Check(f"{name} {what} (finite differences)", v, bound, unit,
                             v <= bound * (1 + LIMIT_SLACK) + 1e-9, _at(rec, i + (what == "acceleration"))))
        lo, hi = mach.stroke[j]
        inside = np.minimum(rec.q[:, j] - lo, hi - rec.q[:, j])  # distance to the nearer end, mm
        i = int(np.argmin(inside))
        out.append(Check(f"{name} stroke margin", float(inside[i]), 0.0, "mm", bool(inside[i] >= -1e-9),
                         _at(rec, i),
                         f"range [{rec.q[:, j].min():.4f}, {rec.q[:, j].max():.4f}] in [{lo:g}, {hi:g}]"))
    return out


def _conditioning_checks(rec: Recording, poses: np.ndarray, chunk: int = 100_000) -> list[Check]:
    mach = rec.machine
    moving = np.concatenate([[True], np.any(np.diff(rec.q, axis=0) != 0, axis=1)])
    idx = np.flatnonzero(moving)  # holds repeat the pose before them
    parts = [mach.conditioning(poses[idx[i:i + chunk]]) for i in range(0, idx.size, chunk)]
    psi_hi = np.concatenate([p.psi[:, 0] for p in parts])
    psi_lo = np.concatenate([p.psi[:, -1] for p in parts])
    kappa = np.concatenate([p.kappa for p in parts])
    serial = np.concatenate([p.serial_margin for p in parts])
    parallel = np.concatenate([p.parallel_margin for p in parts])
    lo, hi = mach.psi_bounds

    def worst(name: str, values: np.ndarray, bound: float, high: bool) -> Check:
        i = int(np.nanargmax(values) if high else np.nanargmin(values))
        v = float(values[i])
        ok = bool(np.isfinite(v) and (v <= bound if high else v >= bound))
        return Check(name, v, bound, "", ok, _at(rec, int(idx[i])))

    return [worst("psi max", psi_hi, hi, True), worst("psi min", psi_lo, lo, False),
            worst("kappa", kappa, mach.kappa_max, True),
            worst("serial singularity margin", serial, mach.serial_margin_min, False),
            worst("parallel singularity margin", parallel, mach.parallel_margin_min, False)]


def _path_checks(rec: Recording, poses: np.ndarray, loc: Located, pmap: PathMap) -> list[Check]:
    mach = rec.machine
    lin = linear_columns(mach.axes)
    rot = [i for i, a in enumerate(mach.axes) if a in _ROTARY]
    tool_move = _tool_move_mask(rec)  # not on the path by design: checked as joint lines instead
    # a program that never moves has no path: the stream holds the program zero throughout
    error = loc.error if pmap.runs else poses - rec.origin
    tip = np.where(tool_move, 0.0, np.linalg.norm(error[:, lin], axis=1))
    i = int(np.argmax(tip))
    out = [Check("tool tip on the commanded path", float(tip[i]), TIP_BOUND, "mm", bool(tip[i] <= TIP_BOUND),
                 _at(rec, i), f"{len(pmap.runs)} runs rebuilt from the attached program")]
    if rot:
        ang = np.where(tool_move, 0.0, np.abs(error[:, rot]).max(axis=1))
        i = int(np.argmax(ang))
        out.append(Check("tool orientation on the commanded path", float(ang[i]), ANGLE_BOUND, "deg",
                         bool(ang[i] <= ANGLE_BOUND), _at(rec, i)))
    if len(poses) > 1:
        speed = np.linalg.norm(tip_steps(poses, loc, pmap), axis=1) * rec.servo_rate
        override = float(rec.job.get("options", {}).get("feed_override", 1.0))
        cap = pmap.tip_feed(loc, override)
        allowed = np.maximum(cap[1:], cap[:-1])  # a feed may change at a piece boundary inside a step
        if pmap.runs:  # a long step (low servo rates) may go over pieces of other feeds, or a stop
            allowed = np.maximum(allowed, _between_feed(pmap, loc, override))
        fast = np.flatnonzero(speed > allowed * (1.0 + FEED_SLACK))
        if fast.size:  # the nearest pass may be another one over the same points (a rapid over a feed)
            passes = np.maximum(_any_pass_feed(pmap, poses[fast], override),
                                _any_pass_feed(pmap, poses[fast + 1], override))
            allowed[fast] = np.maximum(allowed[fast], passes)
        ratio = np.where(speed > 1e-6, speed / np.where(allowed > 0, allowed, 1e-300), 0.0)
        ratio[tool_move[1:] | tool_move[:-1]] = 0.0
        i = int(np.argmax(ratio))
        out.append(Check("tool-tip speed / programmed feed", float(ratio[i]), 1.0 + FEED_SLACK, "",
                         bool(ratio[i] <= 1.0 + FEED_SLACK), _at(rec, i),
                         f"{speed[i]:.4g} mm/s at a feed of {allowed[i] * 60:.6g} mm/min"))
    reached, order = _run_order(rec, poses, pmap)
    out.append(order)
    out.append(_tool_move_check(rec, pmap, reached) if order.ok else
               Check("tool-length moves are joint lines between rests", np.inf, 1e-6, "mm", False, "",
                     "not checked: the runs are not carried out in order"))
    return out


def _rate_residuals(mach: Machine, pmap: PathMap, run: np.ndarray, s: np.ndarray, qd: np.ndarray,
                    qdd: np.ndarray, tooled: dict[float, Machine]) -> tuple[np.ndarray, np.ndarray]:
    """For samples with rates ``qd``, ``qdd`` (n, nj) at path points (``run``, ``s``) (n,): how far
    (relative to the limits, the worse joint) q̇ is from q'(s)·ṡ with ṡ ≥ 0, and q̈ from
    q''(s)·ṡ² + q'(s)·s̈, for the ṡ, s̈ that fit best, q' and q'' being the derivatives of the run's
    joint path (its tool length offset included) there."""
    vel, acc = np.zeros(run.size), np.zeros(run.size)
    for i, sel in _by_run(run, len(pmap.runs)):
        r = pmap.runs[i]
        off = float(pmap.offsets[i])
        if off not in tooled:
            tooled[off] = mach.with_tool_length(mach.tool_length + off)
        x = s[sel]
        _, d1, d2 = tooled[off].inverse_derivatives(r.evaluate(x) + pmap.origin, r.evaluate(x, 1),
                                                    r.evaluate(x, 2), check=False)
        norm2 = np.einsum("ij,ij->i", d1, d1)
        inv = np.where(norm2 > 1e-300, 1.0 / np.where(norm2 > 1e-300, norm2, 1.0), 0.0)
        sd = np.einsum("ij,ij->i", d1, qd[sel]) * inv
        rest = qdd[sel] - d2 * (sd * sd)[:, None]
        sdd = np.einsum("ij,ij->i", d1, rest) * inv
        vel[sel] = (np.abs(qd[sel] - d1 * np.maximum(sd, 0.0)[:, None]) / mach.vmax).max(axis=1)
        acc[sel] = (np.abs(rest - d1 * sdd[:, None]) / mach.amax).max(axis=1)  # ṡ < 0 fits as 0 above
    return vel, acc


def _rate_checks(rec: Recording, loc: Located, pmap: PathMap, poses: np.ndarray) -> list[Check]:
    """The recorded q̇ and q̈ are those of the motion along the commanded path (a controller takes them
    as feed-forward): q̇ = q'(s)·ṡ and q̈ = q''(s)·ṡ² + q'(s)·s̈, within RATE_BOUND of the limits. Where
    the path passes a place more than once, a sample may be on any of the passes there."""
    mach, tooled = rec.machine, {}
    idx = np.flatnonzero(~_tool_move_mask(rec) & (loc.run >= 0))  # tool moves: joint lines, checked apart
    vel, acc = np.zeros(rec.t.size), np.zeros(rec.t.size)
    vel[idx], acc[idx] = _rate_residuals(mach, pmap, loc.run[idx], loc.s[idx], rec.qd[idx], rec.qdd[idx],
                                         tooled)
    bad = np.flatnonzero((vel > RATE_BOUND) | (acc > RATE_BOUND))
    if bad.size:  # another pass over the same points may fit
        owner, cand = pmap.candidates(poses[bad], TIP_BOUND)
        near = np.linalg.norm(cand.error * pmap.w, axis=1) <= TIP_BOUND
        owner = owner[near]
        cv, ca = _rate_residuals(mach, pmap, cand.run[near], cand.s[near], rec.qd[bad][owner],
                                 rec.qdd[bad][owner], tooled)
        best = np.full(bad.size, np.inf)
        np.minimum.at(best, owner, np.maximum(cv, ca))
        fits = bad[best <= RATE_BOUND]
        vel[fits] = acc[fits] = 0.0
    out = []
    for name, res in (("velocities along the commanded path", vel),
                      ("accelerations along the commanded path", acc)):
        i = int(np.argmax(res)) if res.size else 0
        v = float(res[i]) if res.size else 0.0
        out.append(Check(name, v, RATE_BOUND, "of the limit", v <= RATE_BOUND, _at(rec, i),
                         "recorded rates against the joint path's derivatives at the sample"))
    return out + _rate_size_checks(rec)


def _rate_size_checks(rec: Recording) -> list[Check]:
    """The directions above fit any ṡ, s̈: the sizes are checked here. Recorded |q̇|, |q̈| within the
    machine's limits; and q[k+1] - q[k] = (q̇[k] + q̇[k+1])·dt/2 within amax·dt²/4 per joint, the
    trapezoid rule's worst error for an acceleration bounded by amax (a q̇ scaled or sign-flipped at
    more than amax·dt/8, 1.9 mm/s at 1 kHz on biglide3, fails)."""
    mach = rec.machine
    vmax, amax = np.asarray(mach.vmax, float), np.asarray(mach.amax, float)
    size = np.maximum(np.abs(rec.qd) / vmax, np.abs(rec.qdd) / amax).max(axis=1, initial=0.0)
    i = int(np.argmax(size))
    out = [Check("recorded velocities and accelerations within the limits", float(size[i]),
                 1.0 + LIMIT_SLACK, "of the limit", bool(size[i] <= 1.0 + LIMIT_SLACK), _at(rec, i))]
    if rec.t.size > 1:
        dt = 1.0 / rec.servo_rate
        err = np.abs(np.diff(rec.q, axis=0) - (rec.qd[1:] + rec.qd[:-1]) * (dt / 2.0))
        ratio = (err / (amax * dt * dt / 4.0 + 1e-9)).max(axis=1)
        i = int(np.argmax(ratio))
        out.append(Check("recorded velocities agree with the positions", float(ratio[i]), 1.0,
                         "of the bound", bool(ratio[i] <= 1.0), _at(rec, i),
                         "q[k+1] - q[k] against the trapezoid of q̇, bound amax·dt²/4"))
    return out


def tip_steps(poses: np.ndarray, loc: Located, pmap: PathMap) -> np.ndarray:
    """(n - 1, 3) steps of the tip of the tool in use between consecutive samples, mm. That tip is off·u
    below the machine file's (G43 along the tool axis u): between two samples of one run its step is
    that of the forward kinematics less off·Δu; other steps (tool moves) are the forward kinematics'."""
    axes = pmap.axes
    lin = linear_columns(axes)
    step = np.diff(poses[:, lin], axis=0)
    if pmap.runs:
        run = loc.run
        same = (run[1:] == run[:-1]) & (run[:-1] >= 0)
        off = np.where(same, pmap.offsets[np.maximum(run[:-1], 0)], 0.0)
        if np.any(off != 0.0):
            u = _tool_axis(poses, axes)[:, ["XYZ".index(axes[c]) for c in lin]]
            step -= off[:, None] * np.diff(u, axis=0)
    return step


def linear_columns(axes: tuple[str, ...]) -> list[int]:
    """Indices of the X, Y, Z columns of poses over ``axes``."""
    return [c for c, a in enumerate(axes) if a in "XYZ"]


def tool_move_samples(rec: Recording) -> Iterator[tuple[np.ndarray, float, float, int]]:
    """(sample indices strictly inside, t0, t1, line) of each tool-length move in the summary's
    ``tool_moves`` (post's synchronised joint line between two runs)."""
    for t0, t1, line in rec.summary.get("tool_moves", ()):
        yield np.flatnonzero((rec.t > float(t0)) & (rec.t < float(t1))), float(t0), float(t1), int(line)


def joint_line_fit(q: np.ndarray, q0: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, float]:
    """Where the rows of ``q`` project on the joint line q0 + u·d (u, (n,)) and their largest distance
    from it (mm)."""
    u = (q - q0) @ d / max(float(d @ d), 1e-300)
    return u, float(np.max(np.linalg.norm(q - q0 - u[:, None] * d, axis=1), initial=0.0))


def _tool_move_mask(rec: Recording) -> np.ndarray:
    """Samples inside a recorded tool-length move."""
    mask = np.zeros(rec.t.size, dtype=bool)
    for inside, *_ in tool_move_samples(rec):
        mask[inside] = True
    return mask


def _first_near(poses: np.ndarray, reach: np.ndarray, target: np.ndarray, w: np.ndarray,
                k: int) -> tuple[int | None, float]:
    """First sample from ``k`` on whose pose is within TIP_BOUND + its ``reach`` of ``target`` (weighted
    mm), and the nearest approach when there is none. Looks in doubling blocks: the stream usually
    gets there soon, and a scan of every sample per run would be quadratic."""
    size, best = 64, np.inf
    while k < len(poses):
        stop = min(len(poses), k + size)
        d = np.linalg.norm((poses[k:stop] - target) * w, axis=1)
        hit = np.flatnonzero(d <= TIP_BOUND + reach[k:stop])
        if hit.size:
            return k + int(hit[0]), 0.0
        best = min(best, float(d.min()))
        k, size = stop, size * 2
    return None, best


def _run_order(rec: Recording, poses: np.ndarray, pmap: PathMap) -> tuple[list[tuple[int, int]], Check]:
    """Where the stream carries out each run: the samples (k_start, k_end) where it passes, in order, the
    run's start and then its end (and its middle first, for a run that ends where it starts), and the
    check that it does so for every run and ends at rest at the last one's end. A sample passes a pose
    within TIP_BOUND plus the larger of its steps to its neighbours: between two samples the tool may
    go through it (at low servo rates the steps are long)."""
    name = "the stream carries out every run in order, to its end, at rest"
    w = pmap.w
    step = np.linalg.norm(np.diff(poses, axis=0) * w, axis=1)
    reach = 2.0 * np.maximum(np.concatenate([[0.0], step]), np.concatenate([step, [0.0]]))
    reached: list[tuple[int, int]] = []
    k = 0
    for i, run in enumerate(pmap.runs):
        ends = pmap.pose(i, np.array([0.0, 0.5 * run.length, run.length]))
        marks = [("start", ends[0])]
        if np.linalg.norm((ends[2] - ends[0]) * w) <= 2 * TIP_BOUND:  # a closed run: it must go round
            marks.append(("middle", ends[1]))
        marks.append(("end", ends[2]))
        start = k
        for what, target in marks:
            hit, nearest = _first_near(poses, reach, target, w, k)
            if hit is None:
                line = int(run.lines[0] if what == "start" else run.lines[-1])
                return reached, Check(name, nearest, TIP_BOUND, "mm", False, f"line {line}",
                                      f"run {i + 1} of {len(pmap.runs)}: the stream never passes its {what} "
                                      f"after {_at(rec, k) or 'its start'} (nearest {nearest:.4g} mm)")
            k = hit
            if what == "start":
                start = k
        reached.append((start, k))
    final = pmap.pose(len(pmap.runs) - 1, np.array([pmap.runs[-1].length]))[0] if pmap.runs else rec.origin
    off = float(np.linalg.norm((poses[-1] - final) * w)) if len(poses) else 0.0
    ends = [rec.qd[:1], rec.qd[-1:], rec.qdd[-1:]]  # starts at rest (accelerating away), ends at rest
    moving = float(np.max(np.abs(np.concatenate(ends)), initial=0.0))
    ok = off <= TIP_BOUND and moving == 0.0
    rest = "" if moving == 0.0 else f"; not at rest at both ends (|q̇|, |q̈| up to {moving:.4g})"
    return reached, Check(name, off, TIP_BOUND, "mm", ok, _at(rec, len(poses) - 1),
                          f"{len(pmap.runs)} runs; the last sample is {off:.4g} mm from the end{rest}")


def _tool_move_check(rec: Recording, pmap: PathMap, reached: list[tuple[int, int]]) -> Check:
    """Each tool-length move must be what post says it is, so that listing an interval there cannot hide
    a detour from the path check: between the end of a run and the start of the next one, whose tool
    length offsets differ, a straight line in joint space from the rest at one to the rest at the other,
    gone along once."""
    name = "tool-length moves are joint lines between rests"
    worst, where, moves = 0.0, "", rec.summary.get("tool_moves", ())
    for inside, t0, t1, line in tool_move_samples(rec):
        if not inside.size:
            continue
        a, b = int(inside[0]), int(inside[-1])
        # after run i reached its end, before run i + 1 reached its own (its start is found a step early,
        # inside the move, where the samples come within reach of it)
        gap = [i for i in range(len(reached) - 1) if reached[i][1] <= a and b <= reached[i + 1][1]]
        if not gap or pmap.offsets[gap[0]] == pmap.offsets[gap[0] + 1]:
            return Check(name, np.inf, 1e-6, "mm", False, f"line {line}, t = {t0:.4f} .. {t1:.4f} s",
                         "not between two runs whose tool length offsets differ")
        i = gap[0]
        q0, q1 = (rec.machine.with_tool_length(rec.machine.tool_length + pmap.offsets[j]).inverse(
            pmap.runs[j].evaluate(np.array([s_at])) + pmap.origin, check=False)[0]
            for j, s_at in ((i, pmap.runs[i].length), (i + 1, 0.0)))  # the rests at both ends
        d = q1 - q0
        u, off = joint_line_fit(rec.q[inside], q0, d)
        length = float(np.linalg.norm(d))  # gone along once, from one rest to the other
        off = max(off, float(np.max(-np.diff(u), initial=0.0)) * length,
                  float(max(-u.min(), u.max() - 1.0, 0.0)) * length)
        unit = d / max(length, 1e-300)  # the recorded rates go along the line too
        for rates, limit in ((rec.qd[inside], rec.machine.vmax), (rec.qdd[inside], rec.machine.amax)):
            across = float(np.max(np.abs(rates - np.outer(rates @ unit, unit)) / limit))
            if across > RATE_BOUND:
                return Check(name, np.inf, 1e-6, "mm", False, f"line {line}, t = {t0:.4f} .. {t1:.4f} s",
                             f"its recorded rates leave the line ({across:.3g} of the limits)")
        if off > worst:
            worst, where = off, f"line {line}, t = {t0:.4f} .. {t1:.4f} s"
    return Check(name, worst, 1e-6, "mm", worst <= 1e-6, where, f"{len(moves)} move(s)")


def _by_run(run: np.ndarray, runs: int) -> Iterator[tuple[int, np.ndarray]]:
    """(i, indices of ``run`` equal to i) for every run i that has some, in one sort (a pass per run
    would cost runs × samples)."""
    order = np.argsort(run, kind="stable")
    edges = np.searchsorted(run[order], np.arange(runs + 1))
    for i in range(runs):
        if edges[i + 1] > edges[i]:
            yield i, order[edges[i]:edges[i + 1]]


def _between_feed(pmap: PathMap, loc: Located, override: float) -> np.ndarray:
    """Per step between consecutive samples, the largest tip feed of the pieces strictly between theirs
    (0 when both are on one piece; inf across runs: a stop lies between, where no one feed holds)."""
    run, s = loc.run, loc.s
    out = np.where((run[1:] != run[:-1]) | (run[1:] < 0), np.inf, 0.0)
    within = np.where(run[1:] == run[:-1], run[:-1], -1)  # the run of a step inside one run
    for i, steps in _by_run(within, len(pmap.runs)):
        r = pmap.runs[i]
        if r.n_pieces == 1:
            continue
        piece = r.piece_index(s)
        a, b = np.minimum(piece[steps], piece[steps + 1]), np.maximum(piece[steps], piece[steps + 1])
        long = b - a > 1
        if not long.any():
            continue
        mid = 0.5 * (r.breaks[:-1] + r.breaks[1:])
        feed = r.speed_limit(mid) * np.linalg.norm(r.evaluate(mid, 1)[:, list(r.tip_cols)], axis=1) * override
        lo, hi = a[long], b[long]
        top = np.zeros(lo.size)
        for d in range(1, int((hi - lo).max())):  # one pass per piece in between: a few at 1 kHz
            top = np.where(lo + d < hi, np.maximum(top, feed[np.minimum(lo + d, feed.size - 1)]), top)
        out[steps[long]] = top
    return out


def _any_pass_feed(pmap: PathMap, poses: np.ndarray, override: float) -> np.ndarray:
    """Largest feed over every pass of the path through each pose (within :data:`TIP_BOUND`)."""
    owner, cand = pmap.candidates(poses, TIP_BOUND)
    feed = pmap.tip_feed(cand, override)
    near = np.linalg.norm(cand.error * pmap.w, axis=1) <= TIP_BOUND
    out = np.zeros(len(poses))
    np.maximum.at(out, owner[near], feed[near])
    return out


@dataclass(frozen=True, eq=False)
class Replayed:
    """A recording with its rebuilt ``runs``, the FK ``poses`` (n, naxes) of every sample, where they
    are on the commanded path (``located``) and the :class:`PathMap` that found them."""

    rec: Recording
    runs: list
    poses: np.ndarray
    located: Located
    pmap: PathMap

    def tip_steps(self) -> np.ndarray:
        """(n - 1, 3) steps of the tip of the tool in use between consecutive samples (:func:`tip_steps`)."""
        return tip_steps(self.poses, self.located, self.pmap)

    def tips(self) -> np.ndarray:
        """Poses (n, naxes) of the tool in use: the machine file's tool tip moved back along the tool
        axis u by the tool length offset (G43) of the run each sample is on, i.e. the programmed tip."""
        run = self.located.run
        off = np.where(run >= 0, self.pmap.offsets[np.maximum(run, 0)] if self.runs else 0.0, 0.0)
        out = self.poses.copy()
        if np.any(off != 0.0):
            axes = self.rec.machine.axes
            lin = linear_columns(axes)
            u = _tool_axis(self.poses, axes)[:, ["XYZ".index(axes[c]) for c in lin]]
            out[:, lin] -= off[:, None] * u
        return out


def replay(path: str | os.PathLike) -> Replayed:
    """Load a posted file, rebuild its path and the tool pose of every sample."""
    rec = load(path)
    runs = rebuild_runs(rec)
    poses, loc, pmap = tool_poses(rec, runs)
    return Replayed(rec, runs, poses, loc, pmap)


def check(rp: Replayed) -> Verification:
    """Every check of a replayed recording."""
    rec = rp.rec
    checks = (_metadata_checks(rec) + _time_checks(rec) + _limit_checks(rec)
              + _path_checks(rec, rp.poses, rp.located, rp.pmap)
              + (_rate_checks(rec, rp.located, rp.pmap, rp.poses) if rp.runs else [])
              + _conditioning_checks(rec, rp.poses))
    duration = float(rec.t[-1] - rec.t[0]) if rec.t.size else 0.0
    return Verification(rec.path, int(rec.t.size), duration, tuple(checks))


def verify(path: str | os.PathLike) -> Verification:
    """Verify a posted file (see the module docstring); raises :class:`ModpkmError` when unreadable."""
    try:
        return check(replay(path))
    except (TypeError, KeyError, AttributeError, ValueError) as exc:  # metadata of the wrong shape
        raise ModpkmError(f"{path}: malformed modpkm-cnc metadata: {type(exc).__name__}: {exc}") from exc
