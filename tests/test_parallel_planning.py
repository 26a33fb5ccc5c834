"""Runs planned concurrently (local processes, or any executor) give the very same output as inline."""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from processes import planners_left

from modpkm_cnc.errors import Cancelled, PlanningError
from modpkm_cnc.interpreter import interpret
from modpkm_cnc.kinematics import load_machine
from modpkm_cnc.output import read_joint_stream
from modpkm_cnc.path import PathOptions, Stop, build_path
from modpkm_cnc.planning import PostOptions, parallel, post
from modpkm_cnc.planning.parallel import LocalPool, RunTask, plan_in_order
from modpkm_cnc.planning.post import default_origin
from modpkm_cnc.planning.topp import PlanOptions
from modpkm_cnc.planning.window import plan_run

SAMPLES = Path(__file__).resolve().parents[1] / "gcode_samples"
POST = sys.modules["modpkm_cnc.planning.post"]  # the module (the package exports the function as post)
# Runs of different lengths between exact stops, so that planners finish out of order.
STAIRS = "G21 G90 G94 G61\n" + "".join(
    f"G1 X{(-1) ** k * (5 + 7 * (k % 5)):.1f} Y{k * 3 - 30:.1f} F{3000 + 500 * k}\n" for k in range(16)
) + "M2\n"


class Recording(Executor):
    """Threads, recording how many tasks are in flight at most; completes tasks in reverse order of
    submission within each burst so that the order of results is really put to the test."""

    def __init__(self) -> None:
        self.pool = ThreadPoolExecutor(3)
        self.in_flight = self.most = self.submitted = 0
        self.lock = threading.Lock()

    def submit(self, fn, *args, **kwargs) -> Future:
        with self.lock:
            self.submitted += 1
            self.in_flight += 1
            self.most = max(self.most, self.in_flight)
        future = self.pool.submit(fn, *args, **kwargs)

        def done(_: Future) -> None:
            with self.lock:
                self.in_flight -= 1

        future.add_done_callback(done)
        return future

    def shutdown(self, wait: bool = True, **kwargs) -> None:
        self.pool.shutdown(wait, **kwargs)


def _items(text: str, machine):
    options = PathOptions(path_tolerance=machine.path_tolerance,
                          orientation_tolerance=machine.orientation_tolerance, machine=machine.name)
    return build_path(interpret("stairs.ngc", text=text), axes=machine.axes, options=options, source="s")


def _inline(text: str, machine, origin, options) -> list:
    """The plans of the program's runs, one after another in this process."""
    return [plan_run(item, machine, origin, options, "s") for item in _items(text, machine)
            if not isinstance(item, Stop)]


def test_plans_come_back_in_program_order_equal_to_inline_with_bounded_look_ahead():
    machine = load_machine("biglide2")
    origin = default_origin(machine)
    options = PlanOptions()
    inline = _inline(STAIRS, machine, origin, options)
    executor = Recording()
    got = [(item, plan) for item, plan in plan_in_order(
        _items(STAIRS, machine), lambda run: RunTask(run, machine, origin, options, "s"),
        is_run=lambda item: not isinstance(item, Stop), executor=executor, depth=3)]
    plans = [plan for item, plan in got if plan is not None]
    assert len(plans) == len(inline) >= 10
    assert all((plan is None) == isinstance(item, Stop) for item, plan in got)
    for a, b in zip(plans, inline, strict=True):
        assert a.space.run is not None and a.space.machine is machine
        for key in ("s", "sd", "sdd", "t"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert executor.submitted == len(inline)
    assert 2 <= executor.most <= 3  # planned ahead, but never more than ``depth`` runs
    executor.shutdown()


@pytest.mark.parametrize(("depth", "pieces", "most"), [(2, 0, 2), (2, 5, 5), (2, 10**6, 16), (1, 10**6, 8)])
def test_runs_are_planned_ahead_beyond_depth_within_the_pieces_budget(depth, pieces, most):
    """Past ``depth``, runs are read ahead while their pieces fit the budget, up to 8 * depth runs (each
    run here is one piece: G61 stops at every line)."""
    machine = load_machine("biglide2")
    origin = default_origin(machine)
    moves = "".join(f"G1 X{(-1) ** k * 10} Y{k - 20} F3000\n" for k in range(40))
    text = "G21 G90 G94 G61\n" + moves + "M2\n"
    runs = [item for item in _items(text, machine) if not isinstance(item, Stop)]
    assert len(runs) >= 30
    executor, release = _Gated(), threading.Event()
    executor.gate = release
    planned = plan_in_order(_items(text, machine),
                            lambda run: RunTask(run, machine, origin, PlanOptions(), "s"),
                            is_run=lambda item: not isinstance(item, Stop), executor=executor, depth=depth,
                            pieces=pieces)
    first = threading.Thread(target=lambda: next(planned))
    first.start()
    deadline = threading.Event()
    deadline.wait(0.5)  # plan_in_order has submitted what it will before it waits for the first run
    assert executor.submitted == most
    release.set()
    first.join()
    assert sum(1 for _ in planned) + 1 == len(list(_items(text, machine)))
    executor.shutdown()


class _Gated(Executor):
    """Records submissions; tasks run only once ``gate`` is set."""

    def __init__(self) -> None:
        self.pool = ThreadPoolExecutor(2)
        self.submitted = 0
        self.gate = threading.Event()

    def submit(self, fn, *args, **kwargs) -> Future:
        self.submitted += 1

        def gated():
            self.gate.wait()
            return fn(*args, **kwargs)

        return self.pool.submit(gated)

    def shutdown(self, wait: bool = True, **kwargs) -> None:
        self.pool.shutdown(wait, **kwargs)


def test_a_small_program_is_posted_without_planner_processes(tmp_path, monkeypatch):
    """contour3's runs are short and its stream two segments: starting processes would only cost."""
    started = []
    monkeypatch.setattr(LocalPool, "__call__", lambda self: started.append(1) or pytest.fail("started"))
    post(SAMPLES / "contour3.ngc", "biglide3", tmp_path / "c.mcap", planners=2)
    assert not started


def test_short_runs_travel_in_groups_and_come_back_in_order():
    machine = load_machine("biglide2")
    origin = default_origin(machine)
    options = PlanOptions()
    inline = _inline(STAIRS, machine, origin, options)
    executor = Recording()
    got = [plan for _, plan in plan_in_order(
        _items(STAIRS, machine), lambda run: RunTask(run, machine, origin, options, "s"),
        is_run=lambda item: not isinstance(item, Stop), executor=executor, depth=16, group=4)
        if plan is not None]
    assert [p.duration for p in got] == [p.duration for p in inline]
    assert all(np.array_equal(a.sd, b.sd) for a, b in zip(got, inline, strict=True))
    assert executor.submitted <= len(inline) // 2  # one-piece runs, four a task (less the inline ones)
    executor.shutdown()


def test_a_failing_run_inside_a_group_fails_in_order():
    """The runs of the group before it are handed out first, as inline; then its error."""
    machine = load_machine("biglide2")
    origin = default_origin(machine)
    text = STAIRS.replace("M2\n", "G1 X900 Y0\nG1 X0 Y0\nM2\n")  # out of reach, then a good run
    executor = Recording()
    planned = plan_in_order(_items(text, machine),
                            lambda run: RunTask(run, machine, origin, PlanOptions(), "s"),
                            is_run=lambda item: not isinstance(item, Stop), executor=executor, depth=32,
                            group=100)
    got = []
    with pytest.raises(PlanningError, match=":18:"):
        for _, plan in planned:
            got.append(plan)
    assert sum(plan is not None for plan in got) == 16
    executor.shutdown()


def test_a_single_run_never_starts_planners(tmp_path):
    started = []

    def factory():
        started.append(1)
        raise AssertionError("no executor wanted for one run")

    machine = load_machine("biglide2")
    origin = default_origin(machine)
    text = "G21 G90 G94\nG1 X10 Y5 F3000\nG1 X20 Y0\nM2\n"
    out = list(plan_in_order(_items(text, machine),
                             lambda run: RunTask(run, machine, origin, PlanOptions(), "s"),
                             is_run=lambda item: not isinstance(item, Stop), executor=factory))
    assert sum(plan is not None for _, plan in out) == 1 and not started


@pytest.fixture
def eager_pool(monkeypatch):
    """Planner processes started for any work (small programs do not pay for them otherwise); counts
    the pools started."""
    started = []
    monkeypatch.setattr(POST, "START_PIECES", 1)
    monkeypatch.setattr(POST, "START_SEGMENTS", 2)
    real = LocalPool.__call__

    def call(self):
        if self.pool is None:
            started.append(self.processes)
        return real(self)

    monkeypatch.setattr(LocalPool, "__call__", call)
    return started


@pytest.mark.parametrize("sample, machine", [("contour3", "biglide3"), ("pocket3", "biglide3")])
def test_post_on_two_processes_writes_the_same_stream_as_on_one(tmp_path, sample, machine, eager_pool):
    program = SAMPLES / f"{sample}.ngc"
    one = post(program, machine, tmp_path / "one.mcap", planners=1)
    assert not eager_pool
    two = post(program, machine, tmp_path / "two.mcap", planners=2)
    assert eager_pool == [2]
    assert one.runs >= 5
    a, b = read_joint_stream(tmp_path / "one.mcap"), read_joint_stream(tmp_path / "two.mcap")
    for key in ("t", "q", "qd", "qdd"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    da, db = one.to_dict(), two.to_dict()
    for d in (da, db):
        d.pop("compute_time_s"), d.pop("output")
    assert da == db
    assert not planners_left()  # the planners are gone with the job


def test_a_failing_later_run_fails_as_inline_and_writes_nothing(tmp_path, eager_pool):
    program = SAMPLES / "bad_out_of_workspace.ngc"
    text = program.read_text().replace("\nG1 X300\n", "\nG4 P0.1\nG1 X100 Y20\nG4 P0.1\nG1 X300\n")
    errors = []
    for n in (1, 2):
        out = tmp_path / f"{n}.mcap"
        with pytest.raises(PlanningError) as info:
            post(program.name, "biglide3", out, text=text, planners=n)
        errors.append(str(info.value))
        assert not out.exists()
    assert errors[0] == errors[1] and ":16:" in errors[0] and "stroke" in errors[0]
    assert eager_pool == [2]
    assert not planners_left()


@pytest.mark.parametrize("gap", [0, 6])
def test_a_bad_line_after_a_failing_run_does_not_hide_it(tmp_path, eager_pool, gap):
    """Reading the program ahead (for the planners) meets the bad line first; the failing run before it
    is still the error, with 1 or 2 processes, as inline (``gap``: runs in between)."""
    program = SAMPLES / "bad_out_of_workspace.ngc"
    runs = "".join(f"G4 P0.1\nG1 X{k}\n" for k in range(gap))
    text = program.read_text().replace("G0 Z5\nM5", "G0 Z5\n" + runs + "G4 P0.1\nG1 A5\nM5")
    assert text != program.read_text()
    errors = []
    for n in (1, 2):
        with pytest.raises(PlanningError) as info:
            post(program.name, "biglide3", tmp_path / f"{n}.mcap", text=text, planners=n)
        errors.append(str(info.value))
        assert not (tmp_path / f"{n}.mcap").exists()
    assert errors[0] == errors[1] and ":13:" in errors[0] and "stroke" in errors[0]
    assert not planners_left()


def _die(task):
    os._exit(3)  # a planner process killed (out of memory, by a signal)


def test_a_planner_process_that_dies_is_a_clear_error(tmp_path, eager_pool, monkeypatch):
    monkeypatch.setattr(parallel, "plan_task", _die)
    with pytest.raises(PlanningError, match="planner processes stopped"):
        post("stairs.ngc", "biglide2", tmp_path / "d.mcap", text=STAIRS, planners=2)
    assert eager_pool == [2]
    assert not (tmp_path / "d.mcap").exists()


def test_cancel_stops_the_planners_at_once(tmp_path, eager_pool):
    calls = []

    def cancelled() -> bool:
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(Cancelled):
        post("stairs.ngc", "biglide2", tmp_path / "c.mcap", text=STAIRS, planners=2, cancelled=cancelled,
             options=PostOptions(servo_rate=200.0))
    assert eager_pool == [2]
    assert not (tmp_path / "c.mcap").exists()
    assert not planners_left()


def test_planners_must_be_positive(tmp_path):
    with pytest.raises(PlanningError, match="planners"):
        post("stairs.ngc", "biglide2", tmp_path / "x.mcap", text=STAIRS, planners=0)


def test_tasks_for_planner_processes_are_pickled_when_submitted():
    # A ProcessPoolExecutor pickles on a feeder thread while post samples the runs before: a lazily
    # cached attribute filled meanwhile on an object the tasks share (the machine's geometry) broke
    # that pickling. The task now travels as the bytes it had when it was submitted.
    import pickle

    from modpkm_cnc.planning.parallel import _Pickled

    m = load_machine("biglide3")
    run = next(item for item in _items(STAIRS, m) if not isinstance(item, Stop))
    task = RunTask(run, m, default_origin(m), PlanOptions(), "stairs.ngc")
    wrapped = _Pickled(task)
    m.geometry.__dict__["filled_later"] = 1.0  # what a cached property does after submission
    try:
        back = pickle.loads(pickle.dumps(wrapped))
    finally:
        del m.geometry.__dict__["filled_later"]
    assert isinstance(back, RunTask) and "filled_later" not in back.machine.geometry.__dict__
    assert np.array_equal(back.run.breaks, run.breaks) and back.file == "stairs.ngc"
    assert plan_run(back.run, back.machine, back.origin, back.options).duration == \
        plan_run(run, m, task.origin, task.options).duration


class _Recording(ProcessPoolExecutor):
    """Local planner processes that keep what each submit was given."""

    def __init__(self) -> None:
        super().__init__(2, mp_context=multiprocessing.get_context("fork"))
        self.given: list = []

    def submit(self, fn, *args, **kwargs):
        self.given.extend(args)
        return super().submit(fn, *args, **kwargs)


def test_plan_in_order_gives_planner_processes_the_pickled_task():
    from modpkm_cnc.planning.parallel import _Pickled

    m = load_machine("biglide3")
    origin = default_origin(m)
    items = list(_items(STAIRS, m))
    runs = [item for item in items if not isinstance(item, Stop)]
    with _Recording() as pool:
        planned = list(plan_in_order(items, lambda run: RunTask(run, m, origin, PlanOptions(), "s"),
                                     is_run=lambda item: not isinstance(item, Stop), executor=pool, depth=4))
    assert pool.given and all(isinstance(arg, _Pickled) for arg in pool.given)
    inline = [plan_run(run, m, origin, PlanOptions()) for run in runs]
    got = [plan for _, plan in planned if plan is not None]
    assert [p.duration for p in got] == [p.duration for p in inline]


@pytest.mark.slow
def test_planners_die_with_a_killed_post(tmp_path):
    """kill -9 of ``post --jobs 2`` (or of a service worker) left its planners running forever."""
    import os
    import signal
    import subprocess
    import sys
    import time

    program = tmp_path / "long.ngc"
    program.write_text("G21 G90 G64 P0.01\nG0 X0 Y0 Z0\n" + "".join(
        f"G1 X{20 * (i % 2)} Y{(i % 40) * 0.5} F3000\nG4 P0.01\n" for i in range(4000)) + "M2\n")
    proc = subprocess.Popen([sys.executable, "-m", "modpkm_cnc", "post", str(program), "--machine",
                             "biglide3", "-o", str(tmp_path / "out.mcap"), "--jobs", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children() -> list[int]:
        out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(proc.pid)], capture_output=True, text=True)
        return [int(p) for p in out.stdout.split()]

    deadline = time.monotonic() + 60
    while len(kids := children()) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert len(kids) >= 2, "the planners never started"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 10
    alive = kids
    while alive and time.monotonic() < deadline:
        time.sleep(0.05)
        alive = [k for k in alive if _alive(k)]
    for k in alive:  # not left behind by a failing run either
        os.kill(k, signal.SIGKILL)
    assert not alive, f"planner processes {alive} outlived their post"


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for init to reap it counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.slow
def test_planners_work_when_post_is_pid_1(tmp_path):
    """In a container post may be pid 1: its planners (whose parent is then pid 1) took that for their
    parent's death and exited at once."""
    import shutil
    import subprocess
    import sys

    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "--pid", "--fork", "--mount-proc", "true"], capture_output=True).returncode != 0:
        pytest.skip("no unshare, or no right to make a pid namespace here")
    out = tmp_path / "out.mcap"
    run = subprocess.run(["unshare", "--pid", "--fork", "--mount-proc", sys.executable, "-m", "modpkm_cnc",
                          "post", str(SAMPLES / "pocket3.ngc"), "--machine", "biglide3", "-o", str(out),
                          "--jobs", "2"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert out.exists()
