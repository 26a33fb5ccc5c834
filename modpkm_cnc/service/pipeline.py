"""The service's only door to the other stages (machines, interpreter, planning, output).

Everything the API and the workers need from the postprocessor goes through a :class:`Pipeline`, so the
service can be run and tested with a stand-in (:mod:`modpkm_cnc.service.standin`) and so that a change
of a stage's signature is mended in one place. :class:`RealPipeline` is the default; the stage modules
are imported lazily so that the API process starts fast and fails clearly when a stage is missing.

Units: poses are in mm and degrees in the machine's axis order (``MachineInfo.axes``); joints in mm
(prismatic) or degrees (revolute) in ``MachineInfo.joint_names`` order; times in s.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from modpkm_cnc.errors import GCodeError, ModpkmError

Progress = Callable[[str, float], None]
IsCancelled = Callable[[], bool]


@dataclass(frozen=True)
class MachineInfo:
    """What a client needs to know of a catalog machine."""

    name: str
    axes: tuple[str, ...]
    joint_names: tuple[str, ...]
    description: str = ""


class Pipeline(Protocol):
    """The postprocessor as the service sees it."""

    def machines(self) -> tuple[str, ...]: ...

    def machine(self, name: str) -> MachineInfo: ...

    def check_program(self, program_name: str, text: str, machine: str) -> None:
        """Raise :class:`GCodeError` (with line and column) if the program cannot run on ``machine``."""

    def post(
        self, program_name: str, machine: str, output: os.PathLike, *, text: str,
        options: Mapping[str, Any], progress: Progress, cancelled: IsCancelled,
    ) -> dict[str, Any]:
        """Plan the program and write the MCAP joint stream atomically to ``output``; the summary."""

    def inverse(self, machine: str, poses: np.ndarray) -> np.ndarray: ...

    def forward(self, machine: str, joints: np.ndarray) -> np.ndarray: ...


def check_axes(program_name: str, moves, axes: tuple[str, ...]) -> None:
    """Raise :class:`GCodeError` at the first move that uses an axis ``axes`` does not have."""
    allowed = frozenset(axes)
    for move in moves:
        extra = move.axes - allowed
        if extra:
            raise GCodeError(
                program_name, move.line, 1,
                f"axis {', '.join(sorted(extra))} is not on this machine (it has {' '.join(axes)})",
            )


class RealPipeline:
    """The postprocessor itself: :mod:`modpkm_cnc.kinematics`, ``interpreter`` and ``planning``.

    ``planners``: what plans the runs of one job (see :func:`modpkm_cnc.planning.post`): a number of
    local processes, or an executor (the distributed backend's Celery sub-tasks).
    """

    def __init__(self, planners: Any = 1) -> None:
        self._loaded: dict[str, Any] = {}  # parsed machine files by catalog name
        self.planners = planners

    def machines(self) -> tuple[str, ...]:
        from modpkm_cnc.kinematics import list_machines

        return tuple(list_machines())

    def _load(self, name: str):
        from modpkm_cnc.kinematics import load_machine

        # Only catalog names reach load_machine: a request never names a file.
        if name not in self.machines():
            raise ModpkmError(f"unknown machine {name!r}")
        if name not in self._loaded:
            self._loaded[name] = load_machine(name)
        return self._loaded[name]

    def machine(self, name: str) -> MachineInfo:
        m = self._load(name)
        return MachineInfo(name, tuple(m.axes), tuple(m.joint_names), str(getattr(m, "description", "")))

    def check_program(self, program_name: str, text: str, machine: str) -> None:
        from modpkm_cnc.interpreter import interpret

        check_axes(program_name, interpret(program_name, text=text), self.machine(machine).axes)

    def post(self, program_name, machine, output, *, text, options, progress, cancelled):
        from modpkm_cnc.planning import PostOptions, post

        opts = {k: (tuple(v) if isinstance(v, list) else v) for k, v in options.items() if v is not None}
        summary = post(program_name, machine, output, text=text, options=PostOptions(**opts),
                       progress=progress, cancelled=cancelled, planners=self.planners).to_dict()
        summary.pop("output", None)  # a path on the server is none of the client's business
        return summary

    def inverse(self, machine: str, poses: np.ndarray) -> np.ndarray:
        return np.asarray(self._load(machine).inverse(poses), dtype=float)

    def forward(self, machine: str, joints: np.ndarray) -> np.ndarray:
        return np.asarray(self._load(machine).forward(joints), dtype=float)


def load_pipeline(spec: str | None, planners: Any = 1) -> Pipeline:
    """``None`` -> :class:`RealPipeline` (with ``planners``); ``"module:attribute"`` -> that object
    (operator setting only)."""
    if not spec:
        return RealPipeline(planners)
    module, _, attr = spec.partition(":")
    obj = getattr(importlib.import_module(module), attr)
    return obj() if isinstance(obj, type) else obj


Block = tuple[int, np.ndarray, np.ndarray]


def iter_samples(path: os.PathLike, start: int, servo_rate: float) -> Iterator[Block]:
    """Blocks ``(first_index, t, q)`` of the joint stream at ``path`` from sample ``start`` on, in order.

    Seeks through the MCAP chunk index by time (samples are ``1/servo_rate`` apart), then trims the
    first batch; falls back to reading from the beginning if the seek landed past ``start``.
    """
    from modpkm_cnc.output import iter_joint_batches

    def from_time(seek: float | None) -> Iterator[Block]:
        for batch in iter_joint_batches(path, start=seek):
            n = len(batch.t)
            if batch.first_index + n <= start:
                continue
            skip = max(0, start - batch.first_index)
            yield batch.first_index + skip, batch.t[skip:], batch.q[skip:]

    # iter_joint_batches looks back for the batch that holds ``start`` itself
    seek = start / servo_rate if start > 0 and servo_rate > 0 else None
    blocks = from_time(seek)
    first = next(blocks, None)
    if seek is not None and (first is None or first[0] > start):
        if first is None and _samples(path) <= start:
            return  # past the end: nothing to read (reading the whole file would say the same, slowly)
        yield from from_time(None)  # the seek overshot: the samples are not on the assumed clock
        return
    if first is not None:
        yield first
        yield from blocks


def _samples(path: os.PathLike) -> int:
    """The number of samples of the joint stream at ``path``: the end of its last batch."""
    from modpkm_cnc.output import iter_joint_batches

    last = next(iter(iter_joint_batches(path, reverse=True)), None)
    return 0 if last is None else last.first_index + len(last.t)
