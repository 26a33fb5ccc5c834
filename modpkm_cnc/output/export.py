"""Exports of a posted file: the joint stream as CSV, and joint-space G-code for a conventional controller.

Joint-space G-code treats every actuator as an independent linear axis (letters X Y Z A B C for joints
1..6, values in mm) and moves them in straight lines between selected samples of the stream, each
line timed by an inverse-time feed (G93: F = 1 / minutes of the move), rests as G4 dwells. The points
are chosen adaptively: a segment is split at its middle sample while a bound on the tip's distance from
the commanded path along the whole straight joint-space line (the forward kinematics at 16 intervals of
the line, bounded in between: :func:`segment_deviation`), or a sample of the stream inside the segment
lying off the line's tip curve, exceeds the tolerance. The samples inside a tool-length move make one
segment: that move is a straight joint line in the stream itself.

Every file is written atomically (a temporary file beside the target, moved into place when complete).
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.output.mcap_writer import output_target, temporary_beside
from modpkm_cnc.output.verify import (
    PathMap,
    Recording,
    joint_line_fit,
    linear_columns,
    load,
    rebuild_runs,
    tool_move_samples,
    tool_poses,
)

JOINT_LETTERS = ("X", "Y", "Z", "A", "B", "C")
CHECKS = 16  # intervals of u a joint-space segment is checked at by forward kinematics
_SAFETY = 2.0  # on the second-difference estimate of the error's curvature between check points
FINE_CHECKS = 256  # ... for a segment of one servo period that fails with CHECKS
REPLAY_CHECKS = 64  # intervals of u per segment in replay_gcode (a denser, independent measure)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w",
                 inputs: Sequence[str | os.PathLike] = ()) -> Iterator[io.IOBase]:
    """A file object writing to a temporary file that replaces ``path`` only if the block succeeds
    (placed and refused as :func:`~modpkm_cnc.output.mcap_writer.temporary_beside` says)."""
    target, fd, tmp = temporary_beside(path, inputs)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": "\n"})) as f:
            yield f
        os.replace(tmp, target)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ModpkmError(f"{path}: cannot write: {exc.strerror or exc}") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_csv(rec: Recording, path: str | os.PathLike) -> Path:
    """``t`` (s), then q (mm), qd (mm/s), qdd (mm/s²) of every joint, one row per sample."""
    names = rec.joint_names
    header = ",".join(["t_s", *(f"{n}_mm" for n in names), *(f"{n}_mm_s" for n in names),
                       *(f"{n}_mm_s2" for n in names)])
    table = np.column_stack([rec.t, rec.q, rec.qd, rec.qdd])
    with atomic_write(path) as f:
        np.savetxt(f, table, fmt="%.15g", delimiter=",", header=header, comments="")
    return Path(path)


@dataclass(frozen=True)
class JointProgram:
    """Selected sample indices ``keep`` (m,) of the stream, the G-code ``text``, a bound on the worst tip
    deviation of its straight joint-space segments from the commanded path (mm; tool-length moves left
    out: :func:`segment_deviation`, :func:`sample_deviation`) and the ``tolerance`` (mm) it was built
    for."""

    keep: np.ndarray
    text: str
    deviation: float
    tolerance: float


def _chord_errors(rec: Recording, poses: np.ndarray, pmap: PathMap, i: np.ndarray, j: np.ndarray,
                  u: np.ndarray, chunk: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
    """Tip positions and their error vectors from the commanded path (each (m, len(u), 3 or fewer: the
    X Y Z columns)) of the FK of q_i + u (q_j - q_i) per segment (i, j), each seeded by the pose of the
    nearest sample in time."""
    mach = rec.machine
    lin = linear_columns(mach.axes)
    tip, err = np.zeros((2, i.size, u.size, len(lin)))
    per = max(1, chunk // max(u.size, 1))  # segments per FK and locate call: bounded memory
    for a in range(0, i.size, per):
        ii, jj = i[a:a + per], j[a:a + per]
        q = rec.q[ii][:, None] + u[None, :, None] * (rec.q[jj] - rec.q[ii])[:, None]
        seed = poses[np.round(ii[:, None] + u[None, :] * (jj - ii)[:, None]).astype(int)]
        x = mach.forward(q.reshape(-1, q.shape[-1]), seed=seed.reshape(-1, seed.shape[-1]), check=False)
        tip[a:a + per] = x[:, lin].reshape(ii.size, u.size, len(lin))
        err[a:a + per] = pmap.locate(x).error[:, lin].reshape(ii.size, u.size, len(lin))
    return tip, err


def segment_deviation(rec: Recording, poses: np.ndarray, pmap: PathMap, i: np.ndarray, j: np.ndarray,
                      ends: np.ndarray | None = None, checks: int = CHECKS) -> np.ndarray:
    """A bound (mm) on the tip distance from the commanded path of FK(q_i + u (q_j - q_i)) over all of
    0 <= u <= 1, per segment (i, j) of sample indices (arrays (m,)).

    The error vector e(u) (tip less its nearest path point) is measured at u = k / ``checks``. Between
    two neighbouring points |e| is bounded by the smaller of

    - the larger of the two plus h^2 max|e''| / 8 (the interpolation error of a function of bounded
      second derivative), with h^2 e'' estimated by the second differences of e on either side, times
      :data:`_SAFETY`: tight where e is smooth (a large second difference where the nearest path point
      jumps from one piece to another makes it large, not small);
    - (f_k + f_k+1 + |tip_k+1 - tip_k|) / 2, f = |e|: the distance to the path changes no faster than
      the tip moves (the tip curve between two close check points is as long as its chord), a bound
      that needs no smoothness, tight once the check points are close.

    ``ends`` (n, 3): the samples' own error vectors (default: measured here too).
    """
    out = np.zeros(i.size)
    if not i.size:
        return out
    lin = linear_columns(rec.machine.axes)
    tip, e = _chord_errors(rec, poses, pmap, i, j, np.arange(1, checks) / checks)
    if ends is None:
        ei, ej = (pmap.locate(poses[k]).error[:, lin] for k in (i, j))
    else:
        ei, ej = ends[i], ends[j]
    tip = np.concatenate([poses[i][:, None, lin], tip, poses[j][:, None, lin]], axis=1)  # (m, checks + 1, 3)
    e = np.concatenate([ei[:, None], e, ej[:, None]], axis=1)
    dist = np.linalg.norm(e, axis=2)
    d2 = np.linalg.norm(e[:, :-2] - 2.0 * e[:, 1:-1] + e[:, 2:], axis=2)  # at the inner points
    d2 = np.pad(d2, ((0, 0), (1, 1)), mode="edge")  # the end points take their neighbour's
    smooth = np.maximum(dist[:, :-1], dist[:, 1:]) + _SAFETY * np.maximum(d2[:, :-1], d2[:, 1:]) / 8.0
    lipschitz = (dist[:, :-1] + dist[:, 1:] + np.linalg.norm(np.diff(tip, axis=1), axis=2)) / 2.0
    return np.minimum(smooth, lipschitz).max(axis=1)


def sample_deviation(rec: Recording, poses: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Per segment (i, j) of sample indices, the worst tip distance (mm) of the stream's own samples
    strictly inside it from the straight joint-space segment (each sample against the FK of its
    projection onto the segment): catches a segment that cuts off a reversal the check points cannot
    see."""
    mach = rec.machine
    lin = linear_columns(mach.axes)
    out = np.zeros(i.size)
    inside = np.maximum(j - i - 1, 0)
    if not inside.sum():
        return out
    seg = np.repeat(np.arange(i.size), inside)
    k = i[seg] + 1 + (np.arange(seg.size) - np.repeat(np.cumsum(inside) - inside, inside))
    qa, qb = rec.q[i[seg]], rec.q[j[seg]]
    d = qb - qa
    norm = np.einsum("ij,ij->i", d, d)
    u = np.clip(np.einsum("ij,ij->i", rec.q[k] - qa, d) / np.where(norm > 0, norm, 1.0), 0.0, 1.0)
    chord = mach.forward(qa + u[:, None] * d, seed=poses[k], check=False)
    np.maximum.at(out, seg, np.linalg.norm((chord - poses[k])[:, lin], axis=1))
    return out


def tool_move_spans(rec: Recording) -> np.ndarray:
    """(first, last) sample indices (m, 2) of the samples inside each tool-length move of the summary's
    ``tool_moves`` (post's synchronised joint line between two rests, as verify's tool-move mask takes
    them) that hold at least two samples, all on one straight joint-space line (within 1e-6 mm): one G1
    between the first and the last reproduces them exactly."""
    spans = []
    for k, *_ in tool_move_samples(rec):
        if k.size < 2 or np.any(np.diff(k) != 1):
            continue
        q0, q1 = rec.q[k[0]], rec.q[k[-1]]
        if joint_line_fit(rec.q[k], q0, q1 - q0)[1] <= 1e-6:
            spans.append((int(k[0]), int(k[-1])))
    return np.array(spans, dtype=int).reshape(-1, 2)


def select_points(rec: Recording, poses: np.ndarray, pmap: PathMap, tolerance: float,
                  stride: float = 0.1, errors: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Sample indices whose joint-space chords keep the tip within ``tolerance`` mm of the path, and the
    worst bound of :func:`segment_deviation` and :func:`sample_deviation` over the segments (mm).

    Starts from the first and last samples, where every rest begins and ends and every ``stride``
    seconds, then splits every failing segment at its middle sample (all segments of a pass at once;
    a segment is measured once) until none fails or it spans one servo period. The samples inside a
    tool-length move (:func:`tool_move_spans`) make one segment, exact by construction. ``errors``
    (n, 3): the samples' own tip error vectors from the path, if known.
    """
    n = rec.t.size
    step = np.any(np.diff(rec.q, axis=0) != 0, axis=1)
    keep = np.zeros(n, dtype=bool)
    keep[[0, -1]] = True
    keep[np.flatnonzero(np.diff(step.astype(np.int8)) != 0) + 1] = True  # where a rest begins or ends
    keep[:: max(1, round(stride * rec.servo_rate))] = True
    exact = np.zeros(n, dtype=bool)  # segments starting here are joint lines of the stream
    for a, b in tool_move_spans(rec):
        keep[a + 1:b] = False
        keep[[a, b]] = True
        exact[a] = True
    steps = np.concatenate([[0], np.cumsum(step)])  # moving steps before each sample
    dev = np.full(n, np.nan)  # bound of the segment starting at each kept sample, once measured
    while True:
        idx = np.flatnonzero(keep)
        i, j = idx[:-1], idx[1:]
        new = np.isnan(dev[i])
        ni, nj = i[new], j[new]
        d = np.zeros(ni.size)
        plain = ~exact[ni]
        moving = (steps[nj] > steps[ni]) & plain
        d[moving] = segment_deviation(rec, poses, pmap, ni[moving], nj[moving], errors)
        d[plain] = np.maximum(d[plain], sample_deviation(rec, poses, ni[plain], nj[plain]))
        dev[ni] = d
        bad = (dev[i] > tolerance) & (j - i > 1)
        if not bad.any():
            # one servo period that still fails: measured more closely, for a tight figure
            last = np.flatnonzero((dev[i] > tolerance) & (steps[j] > steps[i]) & ~exact[i])
            if last.size:
                dev[i[last]] = np.maximum(
                    segment_deviation(rec, poses, pmap, i[last], j[last], errors, checks=FINE_CHECKS),
                    sample_deviation(rec, poses, i[last], j[last]))
            return idx, float(dev[i].max(initial=0.0))
        mid = (i[bad] + j[bad]) // 2
        keep[mid] = True
        dev[i[bad]] = np.nan
        dev[mid] = np.nan


def joint_gcode(rec: Recording, tolerance: float | None = None) -> JointProgram:
    """Joint-space G-code of the recording (see the module docstring); ``tolerance`` mm, default the
    machine's path tolerance."""
    mach = rec.machine
    nj = len(rec.joint_names)
    if nj > len(JOINT_LETTERS):
        raise ModpkmError(f"{rec.path}: {nj} joints, joint-space G-code has only "
                          f"{len(JOINT_LETTERS)} axis letters")
    tol = float(mach.path_tolerance if tolerance is None else tolerance)
    if not tol > 0:
        raise ModpkmError(f"tolerance must be a positive number of mm, not {tolerance!r}")
    runs = rebuild_runs(rec)
    poses, loc, pmap = tool_poses(rec, runs)
    lin = linear_columns(mach.axes)
    # The file holds the joint values to 1e-5 mm (%.5f): the tip moves by up to the tip Jacobian's norm
    # times that rounding, which the bound takes in (and the selection keeps room for).
    jac = mach.jacobian(poses[:: max(1, len(poses) // 20_000)], at="tip")[:, lin, :]
    rounding = 1.1 * float(np.linalg.norm(jac, ord=2, axis=(1, 2)).max(initial=0.0)) * 0.5e-5 * np.sqrt(nj)
    keep, deviation = select_points(rec, poses, pmap, max(tol - rounding, 0.5 * tol),
                                    errors=loc.error[:, lin])
    deviation += rounding
    moves = len(tool_move_spans(rec))
    return JointProgram(keep, _gcode_text(rec, keep, tol, deviation, moves), deviation, tol)


def _gcode_text(rec: Recording, keep: np.ndarray, tol: float, deviation: float, tool_moves: int = 0) -> str:
    letters = JOINT_LETTERS[: len(rec.joint_names)]
    # Where two servo samples are already too far apart for the tolerance, say what it is.
    within = (f"the tool tip stays within {tol:g} mm of the path, at most {deviation:.4g} mm"
              if deviation <= tol else
              f"the tool tip leaves the path by up to {deviation:.4g} mm, over the {tol:g} mm asked: "
              f"the servo samples are that far apart")
    if tool_moves:
        within += f", but for {tool_moves} tool-length moves, the stream's own joint lines"
    q, t = rec.q[keep], rec.t[keep]
    words = np.char.add(np.array(letters)[None, :], np.char.mod("%.5f", q))
    coords = np.array([" ".join(row) for row in words]) if len(q) else np.zeros(0, str)
    dt = np.diff(t)
    still = np.all(np.diff(q, axis=0) == 0, axis=1)
    moves = np.where(still, np.char.mod("G4 P%.6f", dt),
                     np.char.add(np.char.add("G1 ", coords[1:]), np.char.mod(" F%.8g", 60.0 / dt)))
    mapping = " ".join(f"{a}={n}" for a, n in zip(letters, rec.joint_names, strict=True))
    head = [
        f"( joint-space program of {rec.job.get('program', rec.program_name)} on {rec.machine.name}, "
        f"made by modpkm-cnc export )",
        f"( axes are the actuators, mm: {mapping}; each G1 is straight in joint space )",
        f"( inverse-time feeds, G93; {within}; {float(t[-1] - t[0]):.3f} s )",
        "G21 G90 G94 G61",
        f"G0 {coords[0]}" if len(coords) else "",
        "G93",
    ]
    return "\n".join([*head, *moves.tolist(), "G94", "M2", ""])


def write_gcode(rec: Recording, path: str | os.PathLike, tolerance: float | None = None) -> JointProgram:
    """Write :func:`joint_gcode` to ``path`` (atomically)."""
    prog = joint_gcode(rec, tolerance)
    with atomic_write(path) as f:
        f.write(prog.text)
    return prog


def export(path: str | os.PathLike, *, csv: str | os.PathLike | None = None,
           gcode: str | os.PathLike | None = None, tolerance: float | None = None) -> JointProgram | None:
    """Read a posted file and write the requested exports; returns the joint program if written."""
    for out in (csv, gcode):
        if out is not None:
            output_target(out, (path,))  # never over the posted file itself: refused before any work
    if csv is not None and gcode is not None and _same_output(csv, gcode):
        raise ModpkmError(f"{gcode}: is also the --csv output {csv}; give the two exports different paths")
    rec = load(path)
    if csv is not None:
        write_csv(rec, csv)
    return write_gcode(rec, gcode, tolerance) if gcode is not None else None


def _same_output(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two output paths name one file: the same place once symlinks are resolved, or an
    existing file reached twice (hard links)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


@dataclass(frozen=True)
class Replay:
    """Joint-space G-code read back by our interpreter: the number of its points, the worst tip
    deviation (mm) from the commanded path of the FK of its straight segments at
    :data:`REPLAY_CHECKS` + 1 points each (ends included), its duration (s), and the worst distance
    (joint-space mm) of the stream's samples inside its tool-length moves from the program's joint
    lines there (those segments leave the path by design and are measured this way instead)."""

    points: int
    deviation: float
    duration_s: float
    tool_move_deviation: float = 0.0


def replay_gcode(rec: Recording, text: str, name: str = "<joint program>", checks: int = REPLAY_CHECKS,
                 chunk: int = 200_000) -> Replay:
    """Interpret joint-space ``text`` (from :func:`joint_gcode`) and measure it against the commanded
    path rebuilt from ``rec``: an independent check of the export."""
    from modpkm_cnc.interpreter import interpret

    mach = rec.machine
    nj = len(rec.joint_names)
    q, at, duration = [], [], 0.0
    for mv in interpret(name, text=text):
        if mv.kind in ("rapid", "feed") and mv.end is not None:
            if mv.kind == "feed":
                duration += 60.0 / mv.feed if mv.feed_mode == "inverse_time" else np.nan
            q.append(mv.end[:nj])
            at.append(duration)
        elif mv.kind == "dwell":
            duration += mv.value
    q, at = np.array(q, dtype=float).reshape(-1, nj), np.array(at) + float(rec.t[0])
    runs = rebuild_runs(rec)
    poses, _, pmap = tool_poses(rec, runs)
    # Segments inside a recorded tool-length move (both ends in its interval, by time).
    tool = np.zeros(max(len(q) - 1, 0), dtype=bool)
    joint_dev = 0.0
    for k, t0, t1, _line in tool_move_samples(rec):
        inside = (at >= t0 - 1e-6) & (at <= t1 + 1e-6)
        tool |= inside[:-1] & inside[1:]
        p = np.clip(np.searchsorted(at, rec.t[k], side="right") - 1, 0, max(len(q) - 2, 0))
        if k.size and len(q) > 1:
            a, d = q[p], q[p + 1] - q[p]
            u = np.clip(np.einsum("ij,ij->i", rec.q[k] - a, d)
                        / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300), 0.0, 1.0)
            off = np.linalg.norm(rec.q[k] - a - u[:, None] * d, axis=1)
            joint_dev = max(joint_dev, float(off.max()))
    # Every other segment by FK at u = k / checks, each point seeded by the sample nearest in time.
    near = np.clip(np.searchsorted(rec.t, at), 0, rec.t.size - 1).astype(float)
    seg = np.flatnonzero(~tool)
    u = np.linspace(0.0, 1.0, checks + 1)
    lin = linear_columns(mach.axes)
    dev = 0.0
    per = max(1, chunk // u.size)
    for c in range(0, seg.size, per):
        s = seg[c:c + per]
        qu = q[s][:, None] + u[None, :, None] * (q[s + 1] - q[s])[:, None]
        k = np.round(near[s][:, None] + u[None, :] * (near[s + 1] - near[s])[:, None]).astype(int)
        tips = mach.forward(qu.reshape(-1, nj), seed=poses[k.ravel()], check=False)
        loc = pmap.locate(tips)
        dev = max(dev, float(np.linalg.norm(loc.error[:, lin], axis=1).max(initial=0.0)))
    if len(q) == 1:
        loc = pmap.locate(mach.forward(q, seed=poses[near.astype(int)], check=False))
        dev = float(np.linalg.norm(loc.error[:, lin], axis=1).max(initial=0.0))
    return Replay(len(q), dev, duration, joint_dev)
