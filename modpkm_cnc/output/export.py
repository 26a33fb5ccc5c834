"""Exports of a posted file: the joint stream as CSV, and joint-space G-code for a conventional controller.

Joint-space G-code treats every actuator as an independent linear axis (letters X Y Z A B C for joints
1..6, values in mm) and moves them in straight lines between selected samples of the stream, each
line timed by an inverse-time feed (G93: F = 1 / minutes of the move), rests as G4 dwells. The points
are chosen adaptively: a segment is split at its middle sample while the forward kinematics of the
straight joint-space line at 1/4, 1/2 and 3/4 leaves the commanded path, or a sample of the stream
inside the segment lies off the straight line's tip curve, by more than the tolerance.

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
from scipy.spatial import cKDTree

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.output.mcap_writer import output_target, temporary_beside
from modpkm_cnc.output.verify import PathMap, Recording, load, rebuild_runs, tool_poses

JOINT_LETTERS = ("X", "Y", "Z", "A", "B", "C")
_CHECK_AT = (0.25, 0.5, 0.75)  # fractions of a joint-space segment checked by forward kinematics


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
    """Selected sample indices ``keep`` (m,) of the stream, the G-code ``text``, the worst tip deviation
    of the straight joint-space segments from the commanded path at their check points (mm) and the
    ``tolerance`` (mm) it was built for."""

    keep: np.ndarray
    text: str
    deviation: float
    tolerance: float


def segment_deviation(rec: Recording, poses: np.ndarray, pmap: PathMap, i: np.ndarray, j: np.ndarray
                      ) -> np.ndarray:
    """Worst tip distance (mm) from the commanded path of FK(q_i + u (q_j - q_i)), u in 1/4, 1/2, 3/4,
    per segment (i, j) of sample indices (arrays (m,))."""
    mach = rec.machine
    lin = [c for c, a in enumerate(mach.axes) if a in "XYZ"]
    out = np.zeros(i.size)
    if not i.size:
        return out
    for u in _CHECK_AT:
        q = rec.q[i] + u * (rec.q[j] - rec.q[i])
        seed = poses[np.round(i + u * (j - i)).astype(int)]
        loc = pmap.locate(mach.forward(q, seed=seed, check=False))
        out = np.maximum(out, np.linalg.norm(loc.error[:, lin], axis=1))
    return out


def sample_deviation(rec: Recording, poses: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Per segment of consecutive indices ``idx``, the worst tip distance (mm) of the stream's own samples
    inside it from the straight joint-space segment (each sample against the FK of its projection onto
    the segment): catches a segment that cuts off a reversal the check points cannot see."""
    mach = rec.machine
    lin = [c for c, a in enumerate(mach.axes) if a in "XYZ"]
    seg = np.clip(np.searchsorted(idx, np.arange(rec.t.size), side="right") - 1, 0, idx.size - 2)
    qa, qb = rec.q[idx[seg]], rec.q[idx[seg + 1]]
    d = qb - qa
    norm = np.einsum("ij,ij->i", d, d)
    u = np.clip(np.einsum("ij,ij->i", rec.q - qa, d) / np.where(norm > 0, norm, 1.0), 0.0, 1.0)
    chord = mach.forward(qa + u[:, None] * d, seed=poses, check=False)
    dist = np.linalg.norm((chord - poses)[:, lin], axis=1)
    out = np.zeros(idx.size - 1)
    np.maximum.at(out, seg, dist)
    return out


def select_points(rec: Recording, poses: np.ndarray, pmap: PathMap, tolerance: float,
                  stride: float = 0.1) -> tuple[np.ndarray, float]:
    """Sample indices whose joint-space chords keep the tip within ``tolerance`` mm of the path.

    Starts from the first and last samples, where every rest begins and ends and every ``stride``
    seconds, then splits every failing segment at its middle sample (all segments of a pass at once)
    until none fails or it spans one servo period.
    """
    n = rec.t.size
    step = np.any(np.diff(rec.q, axis=0) != 0, axis=1)
    keep = np.zeros(n, dtype=bool)
    keep[[0, -1]] = True
    keep[np.flatnonzero(np.diff(step.astype(np.int8)) != 0) + 1] = True  # where a rest begins or ends
    keep[:: max(1, round(stride * rec.servo_rate))] = True
    steps = np.concatenate([[0], np.cumsum(step)])  # moving steps before each sample
    while True:
        idx = np.flatnonzero(keep)
        i, j = idx[:-1], idx[1:]
        moving = steps[j] > steps[i]
        dev = np.zeros(i.size)
        dev[moving] = segment_deviation(rec, poses, pmap, i[moving], j[moving])
        if i.size:
            dev = np.maximum(dev, sample_deviation(rec, poses, idx))
        bad = (dev > tolerance) & (j - i > 1)
        if not bad.any():
            return idx, float(dev.max(initial=0.0))
        keep[(i[bad] + j[bad]) // 2] = True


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
    poses, _, pmap = tool_poses(rec, runs)
    keep, deviation = select_points(rec, poses, pmap, tol)
    return JointProgram(keep, _gcode_text(rec, keep, tol, deviation), deviation, tol)


def _gcode_text(rec: Recording, keep: np.ndarray, tol: float, deviation: float) -> str:
    letters = JOINT_LETTERS[: len(rec.joint_names)]
    # Where two servo samples are already too far apart for the tolerance, say what it is.
    within = (f"the tool tip stays within {tol:g} mm of the path" if deviation <= tol else
              f"the tool tip leaves the path by up to {deviation:.4g} mm, over the {tol:g} mm asked: "
              f"the servo samples are that far apart")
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
    rec = load(path)
    if csv is not None:
        write_csv(rec, csv)
    return write_gcode(rec, gcode, tolerance) if gcode is not None else None


@dataclass(frozen=True)
class Replay:
    """Joint-space G-code read back by our interpreter: worst tip deviation (mm) from the commanded
    path of its points and of the FK of its straight segments at 1/4, 1/2, 3/4, and its duration (s)."""

    points: int
    deviation: float
    duration_s: float


def replay_gcode(rec: Recording, text: str, name: str = "<joint program>") -> Replay:
    """Interpret joint-space ``text`` (from :func:`joint_gcode`) and measure it against the commanded
    path rebuilt from ``rec``: an independent check of the export."""
    from modpkm_cnc.interpreter import interpret

    mach = rec.machine
    nj = len(rec.joint_names)
    q, duration = [], 0.0
    for mv in interpret(name, text=text):
        if mv.kind in ("rapid", "feed") and mv.end is not None:
            q.append(mv.end[:nj])
            if mv.kind == "feed":
                duration += 60.0 / mv.feed if mv.feed_mode == "inverse_time" else np.nan
        elif mv.kind == "dwell":
            duration += mv.value
    q = np.array(q, dtype=float).reshape(-1, nj)
    runs = rebuild_runs(rec)
    poses, _, pmap = tool_poses(rec, runs)
    # Seed each point's FK with the pose of the nearest stream sample in joint space.
    _, near = cKDTree(rec.q).query(q)
    lin = [c for c, a in enumerate(mach.axes) if a in "XYZ"]
    dev = 0.0
    for u in (0.0, *_CHECK_AT):
        qu = q[:-1] + u * (q[1:] - q[:-1]) if u else q
        seed = poses[near[:-1]] if u else poses[near]
        loc = pmap.locate(mach.forward(qu, seed=seed, check=False))
        dev = max(dev, float(np.linalg.norm(loc.error[:, lin], axis=1).max(initial=0.0)))
    return Replay(len(q), dev, duration)
