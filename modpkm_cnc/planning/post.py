"""The end-to-end postprocessor: G-code program -> time-optimal actuator motion -> MCAP joint stream.

Pipeline: ``interpret`` (moves) -> ``build_path`` (runs and stops, program frame) -> ``plan_run`` per
run (TOPP-RA under the actuator limits, windowed, densely checked) -> ``sample_run`` at the servo rate
(post-checked) -> :class:`~modpkm_cnc.output.JointStreamWriter` (atomic). Everything streams run by run,
so memory does not grow with the program.

Frames and units: the program's G53 coordinates (mm, deg) plus ``origin`` (mm, XYZ) are the machine
frame M; joints are in mm; times in s. The joint stream is on one clock, sample k at k / servo_rate:
between runs and during dwells the actuators hold the exact end pose of the last run, and the stream
ends on the first tick at or after the end of the program.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import platform
import time
from collections.abc import Callable
from concurrent.futures import BrokenExecutor, Executor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from modpkm_cnc.errors import Cancelled, GCodeError, KinematicsError, ModpkmError, PlanningError
from modpkm_cnc.output import JointStreamWriter, mcap_writer
from modpkm_cnc.output.viewing import ViewingChannels
from modpkm_cnc.planning.parallel import InOrder, LocalPool, RunTask, can_fork_planners, plan_in_order
from modpkm_cnc.planning.stream import Peaks, StreamSpec, Timeline, render
from modpkm_cnc.planning.topp import SOLVERS, PlanOptions, RunPlan
from modpkm_cnc.planning.transition import check_joint_move, joint_move

if TYPE_CHECKING:
    from modpkm_cnc.kinematics import Machine
    from modpkm_cnc.path import Run

Progress = Callable[[str, float], None]

_LINEAR = ("X", "Y", "Z")


@dataclass(frozen=True)
class PostOptions:
    """Options of one post job.

    ``servo_rate`` Hz; ``path_tolerance`` mm and ``orientation_tolerance`` deg for blending (None: the
    machine's defaults); ``feed_override`` multiplies programmed feeds (not rapids); ``origin`` is where
    the program zero (X Y Z, mm) sits in the machine frame M (None: the centre of the machine's declared
    workspace box, so a program written around its own zero runs in the middle of the workspace);
    ``margin`` the fraction of the actuator velocity and acceleration limits kept in reserve;
    ``solver`` the TOPP-RA solver: ``closed-form`` (ours) or ``toppra`` (the library, as a reference).
    """

    servo_rate: float = 1000.0
    path_tolerance: float | None = None
    orientation_tolerance: float | None = None
    feed_override: float = 1.0
    origin: tuple[float, float, float] | None = None
    margin: float = 0.02
    solver: str = "closed-form"

    def __post_init__(self) -> None:
        checks = (
            ("servo_rate", self.servo_rate, lambda v: 1 <= v <= 100_000, "in [1, 100000] Hz"),
            ("path_tolerance", self.path_tolerance, lambda v: v is None or v >= 0, ">= 0 mm"),
            ("orientation_tolerance", self.orientation_tolerance, lambda v: v is None or v >= 0, ">= 0 deg"),
            ("feed_override", self.feed_override, lambda v: 0.001 <= v <= 10, "in [0.001, 10]"),
            ("margin", self.margin, lambda v: 0 <= v < 0.5, "in [0, 0.5)"),
            ("solver", self.solver, lambda v: v in SOLVERS, " or ".join(SOLVERS)),
        )
        for name, value, ok, what in checks:
            try:
                good = bool(ok(value)) and (value is None or isinstance(value, str) or np.isfinite(value))
            except TypeError:
                good = False
            if not good:
                raise PlanningError(f"option {name} must be {what}, not {value!r}")
        if self.origin is not None:
            try:
                origin = tuple(float(v) for v in self.origin)
            except (TypeError, ValueError):
                origin = ()
            if len(origin) != 3 or not np.all(np.isfinite(origin)):
                raise PlanningError(f"option origin must be three finite numbers X,Y,Z (mm), "
                                    f"not {self.origin!r}")
            object.__setattr__(self, "origin", origin)


@dataclass(frozen=True)
class ActuatorPeaks:
    """Peak |velocity| (mm/s) and |acceleration| (mm/s²) of one actuator, and as fractions of its limit;
    ``jerk`` the largest |Δacceleration|/Δt between consecutive samples (mm/s³)."""

    name: str
    velocity: float
    velocity_limit: float
    velocity_fraction: float
    acceleration: float
    acceleration_limit: float
    acceleration_fraction: float
    jerk: float


@dataclass(frozen=True)
class Extreme:
    """A conditioning extreme along the planned path and the G-code line where it occurs (None, 0: no
    motion was planned)."""

    value: float | None
    line: int


@dataclass(frozen=True)
class PostSummary:
    """What one post job produced. Times in s, rates in Hz; ψ dimensionless (velocity amplification
    factors at the platform point P, rotations normalised by the lever arm), κ = ψ_max/ψ_min."""

    program: str
    machine: str
    output: str
    cycle_time_s: float
    samples: int
    servo_rate_hz: float
    actuators: tuple[ActuatorPeaks, ...]
    psi_max: Extreme
    psi_min: Extreme
    kappa_max: Extreme
    max_jerk: float         # mm/s³, over every actuator
    lines: int              # source lines of the program
    runs: int               # motions from rest to rest
    stops: int
    path_length_mm: float   # sum of the runs' path parameter lengths
    origin: tuple[float, ...]  # program zero in M, per machine axis (mm, deg)
    compute_time_s: float
    # (start s, end s, G-code line) of each synchronised joint move to a new tool length's start pose
    tool_moves: tuple[tuple[float, float, int], ...] = ()

    def to_dict(self) -> dict:
        """JSON-able form (nested dicts and lists)."""
        return dataclasses.asdict(self)


class _Conditioning:
    """Worst psi/kappa over the job and the G-code line of each, from the extremes every plan brings
    along (found by the planner's dense pose check, every <= 0.5 mm of path)."""

    def __init__(self) -> None:
        self.psi_max, self.psi_min = Extreme(-np.inf, 0), Extreme(np.inf, 0)
        self.kappa_max = Extreme(-np.inf, 0)

    def add(self, plan: RunPlan) -> None:
        worst = plan.conditioning
        if worst is None:
            return
        for name, better in (("psi_max", np.greater), ("psi_min", np.less), ("kappa_max", np.greater)):
            value, s = getattr(worst, name)
            if better(value, getattr(self, name).value):
                setattr(self, name, Extreme(float(value), int(plan.space.run.line_at(s))))


def default_origin(machine: Machine) -> np.ndarray:
    """Program zero in M per machine axis: the centre of the declared workspace box on X Y Z, 0 deg on
    the rotary axes (programs give absolute angles)."""
    centre = 0.5 * (np.asarray(machine.workspace_lo, float) + np.asarray(machine.workspace_hi, float))
    return np.array([centre[i] if a in _LINEAR else 0.0 for i, a in enumerate(machine.axes)])


def machine_origin(machine: Machine, origin: tuple[float, float, float] | None) -> np.ndarray:
    """``origin`` (X Y Z mm) as a vector over the machine's axes; None -> :func:`default_origin`."""
    if origin is None:
        return default_origin(machine)
    xyz = dict(zip(_LINEAR, origin, strict=True))
    return np.array([xyz.get(a, 0.0) for a in machine.axes], dtype=float)


def fit_origin(program: str | os.PathLike, machine: str | Machine, *, text: str | None = None
               ) -> tuple[float, float, float]:
    """An origin (X Y Z mm in M) that puts the centre of the program's extent at the centre of the
    workspace box, for programs written around some other zero (CAM output often has it at a stock
    corner). The extent is that of the programmed end points (arcs may bulge a little beyond it)."""
    from modpkm_cnc.interpreter import interpret
    from modpkm_cnc.kinematics import load_machine

    mach = load_machine(machine) if isinstance(machine, str | os.PathLike) else machine
    ends = np.array([m.end[:3] for m in interpret(program, text=text)
                     if m.kind in ("rapid", "feed", "arc") and m.end is not None]).reshape(-1, 3)
    centre = 0.5 * (ends.min(axis=0) + ends.max(axis=0)) if ends.size else np.zeros(3)
    box = dict(zip(mach.axes, 0.5 * (np.asarray(mach.workspace_lo) + np.asarray(mach.workspace_hi)),
                   strict=True))
    return tuple(float(box.get(a, 0.0) - c) for a, c in zip(_LINEAR, centre, strict=True))


def post(
    program: str | os.PathLike, machine: str | Machine, output: str | os.PathLike, *,
    text: str | None = None, options: PostOptions = PostOptions(),  # noqa: B008 (frozen, immutable)
    progress: Progress | None = None, cancelled: Callable[[], bool] | None = None,
    planners: int | Executor = 1,
) -> PostSummary:
    """Plan ``program`` on ``machine`` and write the joint stream to ``output`` (MCAP), atomically.

    ``text`` given: it is the program and ``program`` only its display name. ``progress(stage,
    fraction)`` is called with stages ``interpret``, ``plan`` (fraction of source lines done) and
    ``write``; ``cancelled()`` is polled between runs and sample blocks (raises :class:`Cancelled`).
    ``planners``: how many processes plan runs concurrently (1: all in this process; the output is the
    same either way), or an executor to plan them on (see :mod:`~modpkm_cnc.planning.parallel`).
    Raises only :class:`ModpkmError` subclasses; on any failure ``output`` is left as it was.
    """
    # The other stages are imported here, not at module level, so that importing the planning core
    # (which imports this package) never needs the whole pipeline.
    from modpkm_cnc.interpreter import InterpreterOptions
    from modpkm_cnc.interpreter.interpreter import Interpreter
    from modpkm_cnc.kinematics import load_machine
    from modpkm_cnc.path import PathOptions, Stop, build_path

    started = time.perf_counter()
    report = progress or (lambda stage, fraction: None)
    name = str(program)
    inputs = (program,) if text is None else ()  # never written over
    if text is None:
        try:
            # the bytes are what is interpreted (columns are byte offsets, as `parse` gives them) and
            # attached; the text only shows the lines
            source: str | bytes = Path(program).read_bytes()
        except OSError as exc:
            raise GCodeError(name, 0, 0, f"cannot read the program: {exc.strerror or exc}") from exc
        text = source.decode("utf-8", errors="replace")
    else:
        source = text
    mach = load_machine(machine) if isinstance(machine, str | os.PathLike) else machine
    origin = machine_origin(mach, options.origin)
    lines = text.count("\n") + (0 if text.endswith("\n") else 1)

    def check_cancel() -> None:
        if cancelled is not None and cancelled():
            raise Cancelled(f"{name}: cancelled")

    report("interpret", 0.0)
    # A program read from its file calls the subroutine files beside it; a text given by the caller
    # (the service's) calls none.
    folders = (Path(program).resolve().parent,) if inputs else ()
    interpreter = Interpreter(name, source, InterpreterOptions(subroutine_path=folders))
    moves = interpreter.run()
    path_options = PathOptions(
        path_tolerance=mach.path_tolerance if options.path_tolerance is None else options.path_tolerance,
        orientation_tolerance=(mach.orientation_tolerance if options.orientation_tolerance is None
                               else options.orientation_tolerance),
        machine=mach.name,
    )
    plan_options = PlanOptions(margin=options.margin, feed_override=options.feed_override,
                               solver=options.solver)
    job = {
        "program": name, "machine": mach.name, "machine_source": Path(mach.source).name,  # as attached
        "options": dataclasses.asdict(options), "origin": origin.tolist(),
        "modpkm_cnc": _version(), "python": platform.python_version(),
    }
    cond = _Conditioning()
    runs = stops = 0
    length = 0.0
    t_end = 0.0  # end of the last run or dwell on the global clock, s
    tooled: dict[float, Machine] = {}
    tool_moves: list[tuple[float, float, int]] = []
    rate = options.servo_rate
    pool = _pool(planners)
    finished = False
    with JointStreamWriter(output, mach.joint_names, rate, job=job, inputs=inputs) as writer:
        writer.attach(Path(mach.source).name or f"{mach.name}.toml", mach.text, "application/toml")
        writer.attach(Path(name).name or "program.ngc", source, "text/x-gcode")  # verbatim
        view = ViewingChannels(writer.mcap, mach.joint_names, rate, machine=mach, program=Path(name).name)
        view.log(0.0, "job start")
        spec = StreamSpec(tuple(mach.joint_names), writer.channel, view.channels, rate, tuple(mach.axes),
                          Path(name).name, writer.mcap.chunk_size, mcap_writer.ZSTD_LEVEL)
        # the stream renders on the same local processes as the runs (not on a caller's executor, which
        # may be remote: its results would be the whole file)
        renders = InOrder(render, pool if isinstance(pool, LocalPool) else None, _depth(planners),
                          start=START_SEGMENTS)
        timeline = Timeline(rate, text.splitlines())
        peaks = Peaks(rate, len(mach.joint_names))

        failed: list[BaseException] = []  # a failure of the stream itself (reported as it is)

        def write_stream(final: bool = False) -> None:
            try:
                for segment in timeline.take(final=final):
                    renders.submit(spec, segment)
                for rendered in renders.drain() if final else renders.ready():
                    check_cancel()
                    writer.add_chunks(rendered.chunks)
                    peaks.add(rendered)
            except BaseException as exc:
                failed.append(exc)
                raise

        def hold(t: float) -> None:
            # The whole segments of a long dwell are laid out and written a few at a time: they would
            # otherwise pile up (a G4 of a day holds 4 000 of them), and a cancel would wait for all.
            # Cut at segment boundaries, they are the segments one hold_until would make.
            size = timeline.size
            last = int(np.ceil(t * rate - 1e-9)) // size * size
            while timeline.q is not None and timeline.next_k < last:
                timeline.hold_until(min(last, (timeline.next_k // size + HOLD_SEGMENTS) * size))
                write_stream()
                check_cancel()

        derate = 1.0 - options.margin
        items = build_path(moves, axes=mach.axes, options=path_options, source=name)
        planned = plan_in_order(
            items, lambda run: RunTask(run, _with_tool(mach, run, tooled), origin, plan_options, name),
            is_run=lambda item: not isinstance(item, Stop), executor=pool, depth=_depth(planners),
            pieces=READ_AHEAD_PIECES, start=START_PIECES,
            group=GROUP_PIECES if isinstance(pool, LocalPool) else 0)  # a caller's executor: plan_task
        try:
            with contextlib.closing(planned):
                for item, plan in planned:
                    check_cancel()
                    if isinstance(item, Stop):
                        stops += 1
                        timeline.log(t_end, f"stop: {item.reason}", item.line)
                        t_end += item.dwell_s
                        _bound(t_end, rate, name, item.line)
                        continue
                    runs += 1
                    tool = plan.space.machine
                    cond.add(plan)
                    length += item.length
                    view.add_path(plan.space.poses(plan.s[:: max(1, plan.s.size // 2000)]))  # to look at
                    start_pose, q_start = (a[0] for a in plan.space.jet(plan.s[:1])[:2])
                    if timeline.q is None:  # a dwell before the first motion waits at its start
                        timeline.rest_at(q_start, start_pose)
                    _bound(t_end + plan.duration, rate, name, int(np.max(item.lines)))
                    hold(t_end)
                    if np.any(np.abs(q_start - timeline.q) > 1e-9):
                        # a new tool length with the tool tilted: the actuators move to the run's start
                        # before it (a jump in the stream would be an infinite speed)
                        move = joint_move(timeline.q, q_start, tool.vmax * derate, tool.amax * derate)
                        check_joint_move(tool, move, start_pose, file=name, line=int(item.lines[0]))
                        timeline.move(move, t_end, tool, start_pose)
                        tool_moves.append((t_end, t_end + move.duration, int(item.lines[0])))
                        t_end += move.duration
                        timeline.rest_at(q_start, start_pose)
                    timeline.run(plan, t_end)
                    t_end += plan.duration
                    timeline.rest_at(*(a[0] for a in plan.space.jet(plan.s[-1:])[1::-1]))
                    write_stream()
                    report("plan", min(1.0, float(np.max(item.lines)) / max(lines, 1)))
            report("plan", 1.0)
            if timeline.q is None:  # nothing moved: the machine waits at the program zero
                timeline.rest_at(_rest_pose(mach, origin, name), origin)
            # The stream ends on the first tick at or after the end, at rest on the final pose.
            hold(t_end)
            timeline.hold_until(int(np.ceil(t_end * rate - 1e-9)) + 1)
            write_stream(final=True)
            for called, data in interpreter.called_files.items():  # for verify to interpret it again
                writer.attach(f"subroutines/{called}", data, mcap_writer.SUBROUTINE_MEDIA)
            finished = True
        except Cancelled:
            renders.cancel()
            raise
        except BrokenExecutor as exc:  # a planner process died (killed, out of memory): no traceback
            raise PlanningError(f"the planner processes stopped ({exc}); post again, or on one process "
                                "(--jobs 1)", file=name) from exc
        except ModpkmError:
            # What was laid out before a failure of planning is checked first: a violation found there
            # is earlier in the program, and is the error a sequential post would have reported.
            if not failed:
                write_stream(final=True)
            raise
        finally:
            if isinstance(pool, LocalPool):
                pool.close(finished)
        summary = _summary(name, mach, str(output), t_end, options, peaks, timeline.next_k, cond, lines,
                           runs, stops, length, origin, time.perf_counter() - started)
        summary = dataclasses.replace(summary, tool_moves=tuple(tool_moves))
        view.finish(t_end)
        # the file's own copy leaves out where it was written: wrong once copied, and a server's path
        writer.finish({k: v for k, v in summary.to_dict().items() if k != "output"})
    report("write", 1.0)
    return summary


def _pool(planners: int | Executor) -> LocalPool | Executor | None:
    """What plans the runs: the caller's executor, local processes started when needed, or this process."""
    if isinstance(planners, Executor):
        return planners
    if int(planners) < 1:
        raise PlanningError(f"planners must be at least 1, not {planners!r}")
    if planners == 1 or not can_fork_planners():
        return None
    return LocalPool(int(planners))


# Path pieces of the runs planned ahead beyond _depth: a plan holds about 0.5 kB per piece, so this
# bounds the plans waiting at a few tens of MB while the other planners go past a long run.
READ_AHEAD_PIECES = 50_000
# The longest stream a job may write: 10⁹ samples, 11.6 days at 1 kHz, about 120 GB for five actuators.
# A dwell or a feed override that makes more is taken for a mistake, not left to fill the disk.
MAX_SAMPLES = 10**9
HOLD_SEGMENTS = 8  # segments of a long hold laid out and written at a time
# The planner processes start (~10 ms, and the children's first touches of their copied memory) only
# for work that pays for them: runs waiting besides the longest with this many pieces (50-170 µs of
# planning each), or this many stream segments (20 000 ticks, ~20 ms each) waiting to be written.
START_PIECES = 200
START_SEGMENTS = 3
# Short runs travel to the planners together, up to this many pieces a task: a task costs ~1 ms of
# pickling and messaging on both sides, more than planning a run of a few lines.
GROUP_PIECES = 200


def _depth(planners: int | Executor) -> int:
    """Runs planned ahead: enough to keep every planner busy while this process samples."""
    workers = getattr(planners, "_max_workers", None) or (planners if isinstance(planners, int) else 4)
    return 2 * int(workers)


def _bound(t_end: float, rate: float, file: str, line: int) -> None:
    """Refuse a job whose stream would pass :data:`MAX_SAMPLES` by ``t_end`` (s) at ``line``."""
    if t_end * rate > MAX_SAMPLES:
        raise PlanningError(f"the job would last {t_end / 3600:.4g} h, over {MAX_SAMPLES:.0e} samples at "
                            f"{rate:g} Hz (check the dwells and the feed override)", file=file, line=line)


def _rest_pose(machine: Machine, origin: np.ndarray, name: str) -> np.ndarray:
    """Actuator position of the program zero (for a program that never moves)."""
    try:
        return machine.inverse(origin[None])[0]
    except KinematicsError as exc:
        raise PlanningError(f"the program zero {origin.tolist()} is not a pose of the machine: {exc}",
                            file=name) from exc


def _with_tool(machine: Machine, run: Run, cache: dict[float, Machine]) -> Machine:
    """The machine with the run's tool length offset (G43, along the tool axis) added to ℓ."""
    offset = float(run.tool_offset[2])
    if offset == 0.0:
        return machine
    if offset not in cache:
        cache[offset] = machine.with_tool_length(machine.tool_length + offset)
    return cache[offset]


def _summary(
    name: str, machine: Machine, output: str, cycle: float, options: PostOptions, peaks: Peaks, samples: int,
    cond: _Conditioning, lines: int, runs: int, stops: int, length: float, origin: np.ndarray,
    compute: float,
) -> PostSummary:
    vmax, amax = np.asarray(machine.vmax, float), np.asarray(machine.amax, float)
    actuators = tuple(
        ActuatorPeaks(j, float(v), float(vl), float(v / vl), float(a), float(al), float(a / al), float(jk))
        for j, v, vl, a, al, jk in zip(machine.joint_names, peaks.vel, vmax, peaks.acc, amax, peaks.jerk,
                                       strict=True)
    )

    def finite(e: Extreme) -> Extreme:
        return e if np.isfinite(e.value) else Extreme(None, 0)

    return PostSummary(
        program=name, machine=machine.name, output=output, cycle_time_s=float(cycle), samples=samples,
        servo_rate_hz=float(options.servo_rate), actuators=actuators, psi_max=finite(cond.psi_max),
        psi_min=finite(cond.psi_min), kappa_max=finite(cond.kappa_max),
        max_jerk=float(np.max(peaks.jerk, initial=0.0)), lines=lines, runs=runs, stops=stops,
        path_length_mm=float(length), origin=tuple(float(v) for v in origin), compute_time_s=float(compute),
    )


def _version() -> str:
    from modpkm_cnc import __version__

    return __version__

