"""Planning benchmark: cycle time against a derated Cartesian planner, optimality gap, end-to-end
throughput and memory. One run; prints a Markdown table (medians where there are several values).

    python benchmarks/planning.py [--quick] [--fine 4] [-o benchmarks/planning.md]

(a) **Cartesian**: a conventional planner sees only the tool path. To be safe on a parallel machine it
    must be given Cartesian limits that keep the actuators within theirs everywhere in the workspace:
    with M the pose-to-joint map (inverse Jacobian at the tip; rotations made homogeneous in mm with the
    lever arm h, the paper's characteristic length) and D the diagonal of the actuator limits,
    sigma = max over a grid of the workspace box of the largest singular value of D^-1 M. The Cartesian
    planner then plans the same blended path with TOPP-RA under a pose-speed cap |x'| <= 1/sigma_v
    (2-norm) and per-axis accelerations |x''_i| <= 1/(sigma_a sqrt(n)) (the box inside the ball
    |x''| <= 1/sigma_a), plus the programmed feeds; we report T_cartesian / T_ours. (The velocity
    product term of the joint acceleration is ignored, in the Cartesian planner's favour.)
(b) **Gap**: our plan against our own solve on a grid ``--fine`` times finer (stage length and turning),
    (T_ours - T_fine) / T_fine in %.
(c) **End to end**: ``post`` at 1 kHz to a temporary MCAP (interpret, path, plan, sample, check,
    write): G-code lines and machining seconds per CPU second of the process (median of 3), on the
    sample programs and the corpus CAM programs (full mode), with medians per group. Lines per second
    mean little on a program of few long moves (pocket3: 146 lines, 48 s of machining); the target is
    meant for CAM output of many short lines. The import of the pipeline (toppra, scipy, ...) is measured
    once in a fresh process and not counted per program: a service worker imports once.
(d) **Memory**: peak RSS of a fresh process posting a program once and the same program four times
    over (one text), to show that memory does not grow with the program.

Corpus programs are read from ``../shared/gcode-corpus`` beside the repository (skipped when absent)
and placed with :func:`~modpkm_cnc.planning.post.fit_origin` (their extent centred in the workspace).
None of the corpus's cam45/ programs fits biglide4 or biglide5 (rotary wraps: A is not an axis of
biglide4, and they leave biglide5's strokes; the LinuxCNC ones use M428), so the 4- and 5-axis rows are
the sample programs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import nnls

# Run as a script, this file's folder comes first on sys.path, where benchmarks/mcap.py would shadow the
# mcap package: take the folder off and put the repository on.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
REPO = _HERE.parent
sys.path.insert(0, str(REPO))

from modpkm_cnc.errors import ModpkmError  # noqa: E402
from modpkm_cnc.interpreter import interpret  # noqa: E402
from modpkm_cnc.kinematics import Machine, load_machine  # noqa: E402
from modpkm_cnc.path import PathOptions, Run, build_path  # noqa: E402
from modpkm_cnc.planning import PostOptions, post  # noqa: E402
from modpkm_cnc.planning.joint_path import JointSpace  # noqa: E402
from modpkm_cnc.planning.post import _with_tool, fit_origin, machine_origin  # noqa: E402
from modpkm_cnc.planning.topp import PlanOptions  # noqa: E402
from modpkm_cnc.planning.window import plan_grid, plan_run, run_gridpoints  # noqa: E402

SAMPLES = REPO / "gcode_samples"
CORPUS = REPO / ".." / "shared" / "gcode-corpus"

# (label, path, machine, placed by fit_origin?)
PROGRAMS = [
    ("pocket3 (3-axis)", SAMPLES / "pocket3.ngc", "biglide3", False),
    ("contour3 (3-axis)", SAMPLES / "contour3.ngc", "biglide3", False),
    ("simultaneous4 (4-axis)", SAMPLES / "simultaneous4.ngc", "biglide4", False),
    ("simultaneous5 (5-axis)", SAMPLES / "simultaneous5.ngc", "biglide5", False),
    ("cam3/scorpion", CORPUS / "cam3" / "scorpion.nc", "biglide3", True),
    ("cam3/fusion_3018_adaptive_slot", CORPUS / "cam3" / "fusion_3018_adaptive_slot.nc", "biglide3", True),
    ("cam3/camotics_tpl_engrave", CORPUS / "cam3" / "camotics_tpl_engrave.ngc", "biglide3", True),
]
PROGRAMS += [(f"cam3/{Path(name).stem}", CORPUS / "cam3" / name, "biglide3", True) for name in (
    "vcarve_cereal.ngc", "jscut_tball.gcode", "openvoronoi_vcarve.ngc", "LHchips4_generic_iso.ngc",
    "cameo_iso_nnumbered.nc",
)]
# End to end only (once: 169k lines, 21 minutes of machining; a 4x finer solve would take many minutes).
THROUGHPUT_ONLY = [("large/stellabee1", CORPUS / "large" / "stellabee1.ngc", "biglide3", False)]
MEMORY_PROGRAM = ("cam3/fusion_3018_adaptive_slot", CORPUS / "cam3" / "fusion_3018_adaptive_slot.nc",
                  "biglide3")


# -- (a) the derated Cartesian planner -------------------------------------------------------------


@dataclass(frozen=True)
class CartesianMachine:
    """Identity kinematics: the planner's "joints" are the pose axes, with the derated limits."""

    name: str
    axes: tuple[str, ...]
    vmax: np.ndarray
    amax: np.ndarray

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.axes

    def inverse_derivatives(self, poses, d1, d2, check: bool = True):
        return np.asarray(poses, float), np.asarray(d1, float), np.asarray(d2, float)

    def check(self, poses) -> None:
        return None


class SpeedCappedRun:
    """A run whose speed limit also caps the weighted pose speed |w * dx/dt| (2-norm, mm/s)."""

    def __init__(self, run: Run, cap: float, weights: np.ndarray) -> None:
        self._run, self._cap, self._w = run, cap, weights

    def __getattr__(self, name: str):
        return getattr(self._run, name)

    def speed_limit(self, s: np.ndarray) -> np.ndarray:
        speed = np.linalg.norm(self._run.evaluate(s, 1) * self._w, axis=1)
        return np.minimum(self._run.speed_limit(s), self._cap / np.maximum(speed, 1e-12))


def pose_weights(machine: Machine) -> np.ndarray:
    """mm per pose unit: 1 on X Y Z, the lever arm h (mm per rad) in mm per degree on the rotary axes,
    the paper's characteristic length that makes the pose homogeneous."""
    per_deg = machine.lever_arm * np.pi / 180
    return np.array([1.0 if a in "XYZ" else per_deg for a in machine.axes])


def amplification(machine: Machine, limits: np.ndarray, points: int = 7) -> float:
    """max over a grid of the workspace box of the largest singular value of
    diag(limits)^-1 · dq/dx · diag(weights)^-1 (joint rates per limit, per mm/s of homogeneous pose)."""
    axes = [np.linspace(lo, hi, points) for lo, hi in zip(machine.workspace_lo, machine.workspace_hi,
                                                          strict=True)]
    poses = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    jac = machine.jacobian(poses, at="tip")          # (N, naxes, nj): actuator -> pose rates
    to_joint = np.linalg.inv(jac) / limits[None, :, None] / pose_weights(machine)[None, None, :]
    return float(np.linalg.svd(to_joint, compute_uv=False).max())


def cartesian_twin(machine: Machine) -> tuple[CartesianMachine, float]:
    """The derated Cartesian machine and its homogeneous pose-speed cap (mm/s)."""
    sigma_v = amplification(machine, np.asarray(machine.vmax, float))
    sigma_a = amplification(machine, np.asarray(machine.amax, float))
    n = len(machine.axes)
    acc = 1.0 / (sigma_a * np.sqrt(n) * pose_weights(machine))
    twin = CartesianMachine(f"{machine.name}-cartesian", tuple(machine.axes), np.full(n, 1e12), acc)
    return twin, 1 / sigma_v


# -- per-program measurements ------------------------------------------------------------------------


def runs_of(path: Path, machine: Machine):
    path_options = PathOptions(path_tolerance=machine.path_tolerance,
                               orientation_tolerance=machine.orientation_tolerance, machine=machine.name)
    for item in build_path(interpret(path), axes=machine.axes, options=path_options, source=str(path)):
        if isinstance(item, Run):
            yield item


def plan_total(path: Path, machine: Machine, origin: np.ndarray, planner: str, opts: PlanOptions,
               counts: dict | None = None) -> float:
    """Summed run durations (s) of ``planner`` ("ours" or "cartesian") over the program; ``counts``
    gets the gridpoints of our plans."""
    total = 0.0
    if planner == "cartesian":
        cart, vcap = cartesian_twin(machine)
        weights = pose_weights(machine)
    for run in runs_of(path, machine):
        if planner == "ours":
            plan = plan_run(run, _with_tool(machine, run, {}), origin, opts, file=str(path))
            total += plan.duration
            if counts is not None:
                counts["gridpoints"] = counts.get("gridpoints", 0) + plan.gridpoints
        else:
            space = JointSpace(SpeedCappedRun(run, vcap, weights), cart, origin)
            total += plan_grid(space, run_gridpoints(space, opts), opts, str(path)).duration
    return total


def attempt(fn, *args) -> float | str:
    """The value, or the first line of the error a planner raised."""
    try:
        return fn(*args)
    except ModpkmError as exc:
        return str(exc).replace(f"{REPO}/", "").splitlines()[0][:120]


def end_to_end(path: Path, machine: str, origin, repeat: int = 3) -> dict[str, float]:
    """Median G-code lines and machining seconds per CPU second of this process over ``repeat`` posts
    with one planner (CPU time, not wall time: the benchmark machine is shared), and the median wall
    time of as many posts with one planner process per CPU (``post --jobs``' default)."""
    rates, speeds, walls = [], [], []
    jobs = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeat):
            start = time.process_time()
            s = post(path, machine, Path(tmp) / "out.mcap", options=PostOptions(origin=origin))
            cpu = time.process_time() - start
            rates.append(s.lines / cpu)
            speeds.append(s.cycle_time_s / cpu)
            start = time.perf_counter()
            post(path, machine, Path(tmp) / "out.mcap", options=PostOptions(origin=origin), planners=jobs)
            walls.append(time.perf_counter() - start)
    return {"lines": s.lines, "lines_per_s": statistics.median(rates), "realtime": statistics.median(speeds),
            "cycle": s.cycle_time_s, "samples": s.samples, "cpu": s.lines / statistics.median(rates),
            "wall_jobs": jobs, "wall_lines_per_s": s.lines / statistics.median(walls)}


IMPORT_CHILD = """
import time
start = time.process_time()
import modpkm_cnc.interpreter, modpkm_cnc.kinematics, modpkm_cnc.path, modpkm_cnc.planning.post
print(time.process_time() - start)
"""


def import_seconds(repeat: int = 3) -> float:
    """Median CPU seconds of a fresh process importing what ``post`` needs (the fixed cost per process)."""
    paths = [str(REPO), os.environ.get("PYTHONPATH", "")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in paths if p)}
    runs = [float(subprocess.run([sys.executable, "-c", IMPORT_CHILD], capture_output=True, text=True,
                                 check=True, env=env).stdout.split()[-1]) for _ in range(repeat)]
    return statistics.median(runs)


def repeated_text(path: Path, times: int) -> str:
    """The program ``times`` over as one text: program ends (M2, M30, %) kept only in the last copy."""
    lines = path.read_text(errors="replace").splitlines()
    ends = {"M2", "M02", "M30", "%"}
    body = [ln for ln in lines if ln.strip().upper() not in ends]
    return "\n".join(body * times + ["M2", ""])


def memory_child(path: str, machine: str, times: int) -> None:
    """In a fresh process: post the program ``times`` over; print peak RSS (kB) and counts as JSON."""
    origin = fit_origin(path, machine)
    text = repeated_text(Path(path), times)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.process_time()
        s = post(path, machine, Path(tmp) / "out.mcap", text=text, options=PostOptions(origin=origin))
        seconds = time.process_time() - start
    print(json.dumps({"rss_kb": peak_rss_kb(), "lines": s.lines, "samples": s.samples, "seconds": seconds}))


def peak_rss_kb() -> int:
    """Peak resident set of this process (kB). Linux keeps ru_maxrss across fork and exec, so a child of
    a big parent would report the parent's; VmHWM belongs to the process's own address space."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def memory(path: Path, machine: str, times: int) -> dict:
    cmd = [sys.executable, __file__, "--memory-child", str(path), machine, str(times)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, env={**os.environ})
    return json.loads(out.stdout.strip().splitlines()[-1])


# -- report ------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="samples only, one repetition, no memory test")
    ap.add_argument("--fine", type=float, default=4.0, help="grid refinement of the reference solve")
    ap.add_argument("--fast-override", type=float, default=10.0,
                    help="feed override of the limit-bound comparison (10: feeds hardly limit)")
    ap.add_argument("-o", "--output", type=Path, help="also write the Markdown report here")
    ap.add_argument("--memory-child", nargs=3, metavar=("FILE", "MACHINE", "TIMES"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.memory_child:
        memory_child(args.memory_child[0], args.memory_child[1], int(args.memory_child[2]))
        return 0

    have_corpus = CORPUS.is_dir() and not args.quick
    programs = [p for p in PROGRAMS if p[1].is_relative_to(SAMPLES) or have_corpus]
    throughput = programs + (THROUGHPUT_ONLY if have_corpus else [])
    base = PlanOptions()
    fine = PlanOptions(ds_max=base.ds_max / args.fine, dtheta=base.dtheta / args.fine,
                       window_stages=int(base.window_stages * args.fine),
                       min_stages_per_piece=int(base.min_stages_per_piece * args.fine),
                       stages_per_limited_blend=int(base.stages_per_limited_blend * args.fine))
    fast = PlanOptions(feed_override=args.fast_override)
    machines: dict[str, Machine] = {}
    rows = []
    for label, path, mname, fit in throughput:
        m = machines.setdefault(mname, load_machine(mname))
        origin_xyz = fit_origin(path, m) if fit else None
        origin = machine_origin(m, origin_xyz)
        row = {"label": label, "machine": mname, "axes": len(m.axes)}
        if (label, path, mname, fit) in programs:
            counts: dict = {}
            row["ours"] = attempt(plan_total, path, m, origin, "ours", base, counts)
            row["gridpoints"] = counts.get("gridpoints")
            row["fine"] = attempt(plan_total, path, m, origin, "ours", fine)
            row["cart"] = attempt(plan_total, path, m, origin, "cartesian", base)
            row["ours_fast"] = attempt(plan_total, path, m, origin, "ours", fast)
            row["cart_fast"] = attempt(plan_total, path, m, origin, "cartesian", fast)
        once = args.quick or "cameo" in label or "large" in label
        row["e2e"] = attempt(end_to_end, path, mname, origin_xyz, 1 if once else 3)
        rows.append(row)
        print(f"done {label}", file=sys.stderr, flush=True)

    imports = import_seconds(1 if args.quick else 3)
    mem = []
    if have_corpus:
        for times in (1, 4):
            mem.append((times, memory(MEMORY_PROGRAM[1], MEMORY_PROGRAM[2], times)))

    report = render(rows, mem, args.fine, args.fast_override, imports)
    print(report)
    if args.output:
        args.output.write_text(report)
    return 0


def _num(x) -> bool:
    return isinstance(x, float | int)


def _ratio(a, b) -> float | None:
    return a / b if _num(a) and _num(b) and b > 0 else None


def render(rows: list[dict], mem: list, fine: float, fast: float, imports: float) -> str:
    def med(xs, fmt: str = ".3g"):
        xs = [x for x in xs if x is not None]
        return format(statistics.median(xs), fmt) if xs else "-"

    def cell(x, fmt: str) -> str:
        if x is None:
            return "-"
        return format(x, fmt) if _num(x) else "fails"

    out = [
        f"| program | machine | T ours s | gap % (x{fine:g} grid) | T Cartesian s | Cartesian / ours "
        f"| T ours s at x{fast:g} feed | T Cartesian s at x{fast:g} | Cartesian / ours at x{fast:g} |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    failures = []
    gaps, r3, r5, r3f, r5f = [], [], [], [], []
    for r in rows:
        for key in ("ours", "fine", "cart", "ours_fast", "cart_fast", "e2e"):
            if isinstance(r.get(key), str):
                failures.append(f"- {r['label']}, {key}: {r[key]}")
        if "ours" not in r:
            continue
        gap = None
        if _num(r.get("ours")) and _num(r.get("fine")):
            gap = (r["ours"] - r["fine"]) / r["fine"] * 100
        ratio = _ratio(r.get("cart"), r.get("ours"))
        ratio_fast = _ratio(r.get("cart_fast"), r.get("ours_fast"))
        gaps.append(gap)
        (r5 if r["axes"] >= 4 else r3).append(ratio)
        (r5f if r["axes"] >= 4 else r3f).append(ratio_fast)
        out.append(
            f"| {r['label']} | {r['machine']} "
            f"| {cell(r.get('ours'), '.3f')} | {cell(gap, '.3f')} | {cell(r.get('cart'), '.3f')} "
            f"| {cell(ratio, '.2f')} | {cell(r.get('ours_fast'), '.3f')} | {cell(r.get('cart_fast'), '.3f')} "
            f"| {cell(ratio_fast, '.2f')} |")
    real = [g for g in gaps if g is not None]
    out += [
        "",
        f"Optimality gap: median {med(gaps)} %, worst {max(real):.3g} % (target < 1 % on every program); "
        f"Cartesian / ours {med(r5)} on 4-5-axis work as programmed, {med(r5f)} at x{fast:g} feed "
        f"(target >= 1.5); on 3-axis work {med(r3)} and {med(r3f)}." if real else "",
        "",
        "| program | machine | lines | machining s | samples per line | gridpoints per line | CPU s "
        "| lines per CPU s | machining s per CPU s | lines per wall s, one planner per CPU |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    groups: dict[str, list[dict]] = {"sample programs": [], "corpus CAM programs": []}
    fit: list[tuple[int, int, int, float]] = []
    for r in rows:
        e = r["e2e"] if isinstance(r["e2e"], dict) else None
        if e is None:
            out.append(f"| {r['label']} | {r['machine']} | - | - | - | - | - | fails | fails | fails |")
            continue
        group = "corpus CAM programs" if r["label"].startswith(("cam", "large")) else "sample programs"
        groups[group].append(e)
        grid = r.get("gridpoints")
        if grid:
            fit.append((grid, e["samples"], e["lines"], e["cpu"]))
        out.append(f"| {r['label']} | {r['machine']} | {e['lines']} | {e['cycle']:.1f} "
                   f"| {e['samples'] / e['lines']:.1f} | {cell(grid and grid / e['lines'], '.1f')} "
                   f"| {e['cpu']:.2f} | {e['lines_per_s']:.0f} | {e['realtime']:.1f} "
                   f"| {e['wall_lines_per_s']:.0f} ({e['wall_jobs']}) |")
    out.append("")
    for name, es in groups.items():
        if es:
            lines, cpu, cycle = (sum(e[k] for e in es) for k in ("lines", "cpu", "cycle"))
            rate, speed = med([e["lines_per_s"] for e in es], ".0f"), med([e["realtime"] for e in es], ".1f")
            wall = med([e["wall_lines_per_s"] for e in es], ".0f")
            out.append(f"End to end on the {len(es)} {name}: median {rate} G-code lines per CPU s "
                       f"(target >= 10 000), {wall} per wall s with one planner per CPU, {speed} "
                       f"machining s per CPU s at 1 kHz; all together {lines / cpu:.0f} lines and "
                       f"{cycle / cpu:.1f} machining s per CPU s.")
    if len(fit) >= 8:
        # Where the time goes: CPU s ~ a·gridpoints + b·samples + c·lines (a, b, c >= 0), fitted over the
        # programs with relative residuals (each program weighs the same).
        g, smp, lines, cpu = (np.array(col, dtype=float) for col in zip(*fit, strict=True))
        (a, b, c), _ = nnls(np.column_stack([g, smp, lines]) / cpu[:, None], np.ones_like(cpu))
        out.append(f"Cost model (non-negative fit over {len(fit)} programs): CPU s = {a * 1e6:.1f} µs per "
                   f"final gridpoint + {b * 1e6:.2f} µs per sample + {c * 1e6:.1f} µs per line, so "
                   f"lines per CPU s = 10⁶ / ({a * 1e6:.1f}·gridpoints per line + {b * 1e6:.2f}·samples per "
                   f"line + {c * 1e6:.1f}); 10 000 lines/s needs that sum under 100.")
    out.append(f"Import of the pipeline, once per process and not counted above: {imports:.2f} CPU s.")
    if failures:
        out += ["", "Failures:", *failures]
    if mem:
        out += ["", "| program copies | lines | samples | peak RSS MB | CPU s |",
                "|---:|---:|---:|---:|---:|"]
        for times, m in mem:
            out.append(f"| {times} | {m['lines']} | {m['samples']} | {m['rss_kb'] / 1024:.0f} "
                       f"| {m['seconds']:.1f} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    sys.exit(main())
