"""A job's output stream cut into segments of servo ticks that render independently, in any process.

Sampling, post-checking, formatting and compressing the 1 kHz stream is most of a post on programs with
long lines, and it is sequential only through the clock: which tick a run starts on depends on every
earlier run. So the posting process lays out the timeline as the plans come in (:class:`Timeline`: which
ticks belong to which run, hold or joint move, where the job events are logged) and cuts it into
:class:`Segment` s of ``SEGMENT_TICKS`` ticks, each self-contained (the stages and pieces of its runs
only, the texts of its G-code lines) and picklable; :func:`render` turns one into finished MCAP chunks
and the peaks of what it wrote. Appended in order, the chunks are the same file whoever rendered them.

Times are on the job's clock (s; tick k at k / rate); positions in mm (deg), as in :mod:`.post`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from modpkm_cnc.output.mcap_file import BuiltChunk, ChunkBuilder
from modpkm_cnc.output.mcap_writer import joint_batches
from modpkm_cnc.output.viewing import ViewingChannels
from modpkm_cnc.planning.sampling import new_report, plan_window, sample_indices, sample_run, state_at
from modpkm_cnc.planning.topp import RunPlan
from modpkm_cnc.planning.transition import JointMove, sample_joint_move

SEGMENT_TICKS = 20_000  # about 3 MB of messages on a 3-axis machine: a few chunks, a few ms to ship
_BLOCK = 100_000  # samples per array block of a long hold


@dataclass(frozen=True)
class StreamSpec:
    """What every segment of one job shares: the joint stream's ``joint_names`` and ``channel``, the
    viewing channels' ids by topic, the servo ``rate`` (Hz), the machine's pose ``axes``, the program's
    display name and the chunks' size and zstd level."""

    joint_names: tuple[str, ...]
    channel: int
    view_channels: Mapping[str, int]
    rate: float
    axes: tuple[str, ...]
    program: str
    chunk_size: int
    level: int


@dataclass(frozen=True)
class Hold:
    """Ticks [k_a, k_b) at rest at ``q`` (nj,), the tool at ``pose`` (naxes,) in M."""

    k_a: int
    k_b: int
    q: np.ndarray
    pose: np.ndarray


@dataclass(frozen=True)
class RunPart:
    """Ticks [k_a, k_b) of a run planned by ``plan`` (a window of it) and started at ``t0`` (s)."""

    k_a: int
    k_b: int
    plan: RunPlan
    t0: float


@dataclass(frozen=True)
class MovePart:
    """Ticks [k_a, k_b) of a synchronised joint move started at ``t0`` (s) on ``machine``: the tool poses
    along it are its forward kinematics, on the assembly branch of the pose ``seed`` (naxes,)."""

    k_a: int
    k_b: int
    move: JointMove
    t0: float
    machine: Any
    seed: np.ndarray


@dataclass(frozen=True)
class Log:
    """A job event on ``/log`` at ``t`` (s)."""

    t: float
    message: str
    line: int = 0


Event = Hold | RunPart | MovePart | Log


@dataclass(frozen=True)
class Segment:
    """Ticks [k_a, k_b) and the events in them, in stream order. ``last_line`` is the G-code line of the
    last run sample before k_a (-1: none), ``line_texts`` the texts of the lines its runs cover."""

    k_a: int
    k_b: int
    last_line: int
    events: tuple[Event, ...]
    line_texts: Mapping[int, str]


@dataclass(frozen=True)
class Rendered:
    """A rendered segment: its ``chunks``; per actuator the largest |q̇|, |q̈| and jerk |Δq̈|·rate between
    its own consecutive samples; its first and last q̈ (for the jerk across segments; None: no sample)."""

    chunks: list[BuiltChunk]
    max_vel: np.ndarray
    max_acc: np.ndarray
    max_jerk: np.ndarray
    first_acc: np.ndarray | None
    last_acc: np.ndarray | None


def render(spec: StreamSpec, segment: Segment) -> Rendered:
    """Sample, post-check (raises :class:`~modpkm_cnc.errors.PlanningError` naming the line), format and
    compress one segment."""
    builder = ChunkBuilder(spec.chunk_size, spec.level)
    view = ViewingChannels(builder, spec.joint_names, spec.rate, axes=spec.axes, program=spec.program,
                           source_lines=segment.line_texts, channels=spec.view_channels,
                           start=segment.k_a, last_line=segment.last_line)
    names = len(spec.joint_names)
    peaks = _Peaks(names, spec.rate)

    def emit(k0: int, t: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
             poses: np.ndarray | None = None) -> None:
        builder.add_messages(spec.channel, *joint_batches(k0, q, qd, qdd, spec.rate))
        view.write(t, q, qd, qdd, poses=poses)
        peaks.add(qd, qdd)

    for event in segment.events:
        if isinstance(event, Log):
            view.log(event.t, event.message, line=event.line)
        elif isinstance(event, Hold):
            for k in range(event.k_a, event.k_b, _BLOCK):
                k_b = min(k + _BLOCK, event.k_b)
                q = np.broadcast_to(event.q, (k_b - k, names))
                zero = np.zeros_like(q)
                emit(k, np.arange(k, k_b) / spec.rate, q, zero, zero,
                     np.broadcast_to(event.pose, (k_b - k, event.pose.size)))
        elif isinstance(event, MovePart):
            k0, t, q, qd, qdd = sample_joint_move(event.move, spec.rate, event.t0)
            part = slice(event.k_a - k0, event.k_b - k0)
            emit(event.k_a, t[part], q[part], qd[part], qdd[part],
                 event.machine.forward(q[part], seed=event.seed, check=False))
        else:
            plan = event.plan
            run = plan.space.run
            report = new_report(plan.space.machine)
            for block in sample_run(plan, spec.rate, event.t0, report=report, ticks=(event.k_a, event.k_b)):
                emit(block.k0, block.t, block.q, block.dq, block.ddq, block.poses)
                view.gcode_lines(block.t, run.line_at(block.s))
    builder.close()
    return Rendered(builder.take(), peaks.vel, peaks.acc, peaks.jerk, peaks.first, peaks.last)


class _Peaks:
    """Largest |q̇|, |q̈| per actuator and the jerk between consecutive samples of what was added."""

    def __init__(self, joints: int, rate: float) -> None:
        self.rate = rate
        self.vel, self.acc, self.jerk = np.zeros(joints), np.zeros(joints), np.zeros(joints)
        self.first: np.ndarray | None = None
        self.last: np.ndarray | None = None

    def add(self, qd: np.ndarray, qdd: np.ndarray) -> None:
        if len(qd) == 0:
            return
        # per joint along the rows of transposed copies: twice as fast as down the (n, joints) columns
        vel, acc = qd.T.copy(), qdd.T.copy()
        self.vel = np.maximum(self.vel, np.abs(vel).max(axis=1))
        self.acc = np.maximum(self.acc, np.abs(acc).max(axis=1))
        before = acc[:, :1] if self.last is None else self.last[:, None]
        jerk = np.abs(np.diff(acc, axis=1, prepend=before)).max(axis=1) * self.rate
        self.jerk = np.maximum(self.jerk, jerk)
        if self.first is None:
            self.first = np.array(qdd[0])
        self.last = np.array(qdd[-1])


@dataclass
class Peaks:
    """The peaks of a whole stream, from its segments' in order: |q̇|, |q̈| and the jerk (mm/s³) per
    actuator, the jerk from rest at the start and across every segment boundary included."""

    rate: float
    joints: int
    vel: np.ndarray = field(init=False)
    acc: np.ndarray = field(init=False)
    jerk: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.vel, self.acc, self.jerk = (np.zeros(self.joints) for _ in range(3))
        self._last = np.zeros(self.joints)  # the stream starts at rest

    def add(self, r: Rendered) -> None:
        if r.first_acc is None:
            return
        self.vel, self.acc = np.maximum(self.vel, r.max_vel), np.maximum(self.acc, r.max_acc)
        across = np.abs(r.first_acc - self._last) * self.rate
        self.jerk = np.maximum(self.jerk, np.maximum(r.max_jerk, across))
        self._last = r.last_acc


class Timeline:
    """Lays the job out on the servo clock as plans come in and cuts it into segments of
    ``segment_ticks`` ticks (aligned to multiples of it). Mirrors what a sequential writer would do:
    every tick exactly once, holds at the last rest pose between runs, a run's first tick dropped when
    the one before wrote it already. ``source_lines`` give the texts of the G-code line messages."""

    def __init__(self, rate: float, source_lines: Sequence[str], segment_ticks: int | None = None) -> None:
        self.rate, self.source_lines = rate, source_lines
        self.size = int(SEGMENT_TICKS if segment_ticks is None else segment_ticks)
        self.next_k = 0  # next tick to lay out
        self.q: np.ndarray | None = None  # position held between runs, and the tool pose there
        self.pose: np.ndarray | None = None
        self._events: list[Event] = []
        self._texts: dict[int, str] = {}
        self._k_a = 0
        self._last_line = -1
        self._last_tick: tuple[RunPlan, float, int] | None = None  # (plan, t0, tick) of the last run sample
        self._closed: list[Segment] = []

    def log(self, t: float, message: str, line: int = 0) -> None:
        self._events.append(Log(t, message, line))

    def rest_at(self, q: np.ndarray, pose: np.ndarray) -> None:
        """The actuator position (nj,) held from now on, and the tool pose (naxes,) in M it gives."""
        self.q, self.pose = np.asarray(q, dtype=float), np.asarray(pose, dtype=float)

    def hold_until(self, k_end: int) -> None:
        """Ticks next_k .. k_end - 1 at rest at ``q``."""
        if self.q is None:
            return
        q, pose = self.q, self.pose
        self._lay(k_end, lambda k_a, k_b: Hold(k_a, k_b, q, pose))

    def move(self, move: JointMove, t0: float, machine, seed: np.ndarray) -> None:
        """A joint move started at ``t0`` (s) on ``machine`` (see :class:`MovePart`)."""
        k0 = int(np.ceil(t0 * self.rate - 1e-9))
        k1 = int(np.floor((t0 + move.duration) * self.rate + 1e-9)) + 1
        self.hold_until(k0)
        self._lay(k1, lambda k_a, k_b: MovePart(k_a, k_b, move, t0, machine, seed))

    def run(self, plan: RunPlan, t0: float) -> None:
        """A planned run started at ``t0`` (s); each part carries only its window of the plan."""
        if plan.sdd.size == 0:
            return
        k0, k1 = sample_indices(t0, plan.duration, self.rate)
        self.hold_until(k0)

        def part(k_a: int, k_b: int) -> RunPart:
            window = plan_window(plan, k_a / self.rate - t0, (k_b - 1) / self.rate - t0)
            for line in dict.fromkeys(window.space.run.lines.tolist()):  # a few lines: no np.unique
                if line not in self._texts:
                    self._texts[line] = self._line_text(line)
            self._last_tick = (window, t0, k_b - 1)
            return RunPart(k_a, k_b, window, t0)

        self._lay(k1, part)

    def _line_text(self, line: int) -> str:
        text = self.source_lines[line - 1].strip() if 0 < line <= len(self.source_lines) else ""
        return text or f"line {line}"

    def _lay(self, k_end: int, part) -> None:
        """Events ``part(k_a, k_b)`` over ticks next_k .. k_end - 1, cut at segment boundaries."""
        while self.next_k < k_end:
            boundary = (self.next_k // self.size + 1) * self.size
            k_b = min(k_end, boundary)
            self._events.append(part(self.next_k, k_b))
            self.next_k = k_b
            if k_b == boundary:
                self._close()

    def _close(self) -> None:
        if self._events:
            self._closed.append(Segment(self._k_a, self.next_k, self._last_line, tuple(self._events),
                                        self._texts))
        self._events, self._texts, self._k_a = [], {}, self.next_k
        if self._last_tick is not None:
            plan, t0, k = self._last_tick
            s = state_at(plan, np.array([k / self.rate]) - t0)[0]
            self._last_line = int(plan.space.run.line_at(s)[0])
            self._last_tick = None

    def take(self, *, final: bool = False) -> list[Segment]:
        """The segments closed since the last call; with ``final``, the open one too."""
        if final:
            self._close()
        closed, self._closed = self._closed, []
        return closed
