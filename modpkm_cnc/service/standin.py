"""A stand-in :class:`~modpkm_cnc.service.pipeline.Pipeline` for testing and demonstrating the service.

It needs none of the planning stages: two Cartesian demo machines (``demo-xy``, ``demo-xyz``) whose
joints are the axes shifted by 100 mm, a line-oriented G-code check, and a "post" that samples straight
moves between the programmed points at the servo rate (10 ms per 1 mm, at least 50 ms per move) and
writes them with the real MCAP writer. Control comments make test jobs behave on purpose:
``(standin seconds=S)`` spends S s of wall time (checking cancellation), ``(standin fail)`` fails with
a :class:`PlanningError` at that line, ``(standin crash)`` kills the worker process, and
``(standin stubborn=S)`` sleeps S s without looking at cancellation; ``(standin checkslow=S)`` makes
the check before queueing take S s.

Start a server on it with ``modpkm-cnc serve --pipeline modpkm_cnc.service.standin:StandInPipeline``.
"""

from __future__ import annotations

import os
import re
import time

import numpy as np

from modpkm_cnc.errors import Cancelled, GCodeError, PlanningError, ReachError
from modpkm_cnc.interpreter.moves import AXES, Move
from modpkm_cnc.service.pipeline import MachineInfo, check_axes

_MACHINES = {
    "demo-xy": MachineInfo("demo-xy", ("X", "Y"), ("q1", "q2"), "stand-in 2-axis Cartesian machine"),
    "demo-xyz": MachineInfo("demo-xyz", ("X", "Y", "Z"), ("q1", "q2", "q3"), "stand-in 3-axis machine"),
}
_OFFSET = 100.0  # mm: joint = axis + offset
_REACH = 1000.0  # mm: |axis| beyond this is out of reach
_WORD = re.compile(r"\s*([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")
_COMMENT = re.compile(r"\([^)]*\)|;.*$")
_CONTROL = re.compile(r"\(\s*standin\s+(\w+)(?:\s*=\s*([\d.]+))?\s*\)", re.IGNORECASE)


def _parse(program_name: str, text: str) -> list[tuple[int, dict[str, float], list[tuple[str, float]]]]:
    """Per non-empty line: (line, words, control comments); GCodeError at the first bad character."""
    out = []
    for number, raw in enumerate(text.splitlines(), start=1):
        controls = [(m.group(1).lower(), float(m.group(2) or 0)) for m in _CONTROL.finditer(raw)]
        line = _COMMENT.sub(lambda m: " " * len(m.group(0)), raw)
        words, pos = {}, 0
        while pos < len(line):
            if line[pos:].strip() == "":
                break
            m = _WORD.match(line, pos)
            if m is None:
                col = pos + len(line[pos:]) - len(line[pos:].lstrip()) + 1
                raise GCodeError(program_name, number, col,
                                 f"expected a word (letter and number) at {line[col - 1]!r}")
            words[m.group(1).upper()] = float(m.group(2))
            pos = m.end()
        if words or controls:
            out.append((number, words, controls))
    return out


class StandInPipeline:
    """See the module docstring."""

    def machines(self) -> tuple[str, ...]:
        return tuple(_MACHINES)

    def machine(self, name: str) -> MachineInfo:
        return _MACHINES[name]

    def _moves(self, program_name: str, text: str) -> list[Move]:
        used: set[str] = set()
        moves = []
        for number, words, _ in _parse(program_name, text):
            used |= set(words) & set(AXES)
            if set(words) & set(AXES):
                moves.append(Move(line=number, kind="feed", axes=frozenset(used),
                                  end=tuple(words.get(a, np.nan) for a in AXES)))
        return moves

    def check_program(self, program_name: str, text: str, machine: str) -> None:
        for _, _, controls in _parse(program_name, text):
            time.sleep(sum(value for name, value in controls if name == "checkslow"))
        check_axes(program_name, self._moves(program_name, text), self.machine(machine).axes)

    def post(self, program_name, machine, output, *, text, options, progress, cancelled):
        from modpkm_cnc.output import JointStreamWriter

        info = self.machine(machine)
        lines = _parse(program_name, text)
        for number, _, controls in lines:
            for name, value in controls:
                if name == "fail":
                    raise PlanningError("stand-in failure requested", file=program_name, line=number)
                if name == "crash":
                    os._exit(70)
                if name == "seconds":
                    _busy(value, lambda f: progress("plan", f), cancelled)
                if name == "stubborn":
                    time.sleep(value)
        progress("plan", 1.0)
        points = _points(self._moves(program_name, text), len(info.axes))
        rate = float(options.get("servo_rate", 1000.0))
        t, q = _sample(points, rate)
        q = q + _OFFSET
        qd, qdd = np.gradient(q, 1 / rate, axis=0), np.zeros_like(q)
        with JointStreamWriter(output, info.joint_names, rate, job={"program": program_name}) as w:
            w.write(q, qd, qdd)
            summary = {"program": program_name, "machine": machine, "samples": len(t),
                       "cycle_time_s": float(t[-1]), "servo_rate_hz": rate}
            w.finish(summary)
        progress("write", 1.0)
        return summary

    def inverse(self, machine: str, poses: np.ndarray) -> np.ndarray:
        bad = np.flatnonzero(np.any(np.abs(poses) > _REACH, axis=1))
        if bad.size:
            raise ReachError(f"pose {bad[0]} is out of reach", index=int(bad[0]), what="leg q1",
                             value=float(np.max(np.abs(poses[bad[0]]))), bound=_REACH, unit="mm")
        return poses + _OFFSET

    def forward(self, machine: str, joints: np.ndarray) -> np.ndarray:
        return joints - _OFFSET


def _busy(seconds: float, progress, cancelled) -> None:
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        if cancelled():
            raise Cancelled("cancelled")
        progress(1 - left / seconds)
        time.sleep(min(0.02, left))


def _points(moves: list[Move], n: int) -> np.ndarray:
    """Programmed points (k, n), starting at the origin; unprogrammed axes keep their value."""
    ends = np.array([m.end[:n] for m in moves], dtype=float).reshape(-1, n)
    pts = np.vstack([np.zeros((1, n)), ends])
    # Forward-fill the NaNs of words a line did not program.
    idx = np.where(np.isnan(pts), 0, np.arange(len(pts))[:, None])
    np.maximum.accumulate(idx, axis=0, out=idx)
    return pts[idx, np.arange(n)]


def _sample(points: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Straight moves between ``points``, 10 ms per mm and >= 50 ms each, sampled at ``rate`` Hz."""
    lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
    knots = np.concatenate([[0.0], np.cumsum(np.maximum(lengths * 0.01, 0.05))])
    t = np.arange(int(np.ceil(knots[-1] * rate)) + 1) / rate  # the last sample holds the end point
    q = np.column_stack([np.interp(t, knots, points[:, j]) for j in range(points.shape[1])])
    return t, q
