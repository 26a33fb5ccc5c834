"""Interpreter throughput and memory: ours against LinuxCNC ``rs274 -g`` and the PyPI parser pygcode.

For each program (the large/ corpus files and a long CAM program) it measures, as medians of
``--repeats`` runs (the three tools in turn, run after run, so that the load of a shared machine
falls on all of them alike):

* ours: ``modpkm_cnc.interpreter.interpret`` consumed move by move in this process (lines/s);
* rs274: the whole ``rs274 -g FILE OUT`` process, start-up included, trace written to a temp file;
* pygcode 0.2.1: ``pygcode.Line(text)`` per line (tokenising only, which is all it does cheaply);

and the peak RSS of a child process running our interpreter on the program and on the program
repeated 4 times (program ends removed, one M2 at the end), against a child that only imports the
package: the interpreter's own memory must stay flat in program length.

Usage: ``python benchmarks/interpreter.py [--repeats N] [--quick] [PROGRAM ...]`` (programs as paths
relative to ../shared/gcode-corpus). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CORPUS_DIR = REPO / ".." / "shared" / "gcode-corpus"
PROGRAMS = ("large/stellabee1.ngc", "large/vectric_rotary_skull_finishing.gcode",
            "cam3/cameo_iso_nnumbered.nc")
QUICK_PROGRAMS = ("cam3/cameo_iso_nnumbered.nc",)
_PROGRAM_END = re.compile(r"^\s*(?:N\d+\s*)?(?:M0*2|M30)\b|^\s*%\s*$", re.IGNORECASE)


@dataclass(frozen=True, slots=True)
class Result:
    """Medians for one program: lines/s of each tool, peak RSS in MiB (nan when unavailable)."""

    program: str
    lines: int
    moves: int
    ours: float
    rs274: float
    pygcode: float
    rss_base: float
    rss_1x: float
    rss_4x: float


def interleaved_medians(runs: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median wall time (s) of each run, the runs taken in turn ``repeats`` times: on a shared
    machine a change of load then falls on every tool alike, not on whichever ran during it."""
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def count_ours(path: Path) -> int:
    from modpkm_cnc.interpreter import interpret

    n = 0
    for _ in interpret(path):
        n += 1
    return n


def run_rs274(path: Path, workdir: Path) -> None:
    # rs274 standalone refuses a program without M2/%: that is the program's business, not timed here.
    # A private HOME: rs274 keeps its tool table in $HOME/.tool.mmap, shared with concurrent runs.
    subprocess.run(["rs274", "-g", str(path), str(workdir / "trace.txt")], stdin=subprocess.DEVNULL,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=workdir, check=False,
                   env={**os.environ, "HOME": str(workdir)})


def tokenise_pygcode(lines: list[str]) -> int:
    import pygcode

    bad = 0
    for text in lines:
        try:
            pygcode.Line(text)
        except Exception:  # noqa: BLE001 - pygcode rejects words it does not know; count, go on
            bad += 1
    return bad


def repeated(path: Path, times: int, out: Path) -> Path:
    """The program ``times`` times over with its ends (M2/M30/%) removed and one M2 at the end."""
    body = [ln for ln in path.read_text(errors="replace").splitlines() if not _PROGRAM_END.match(ln)]
    out.write_text("\n".join(body * times) + "\nM2\n")
    return out


_CHILD = """
import sys
from pathlib import Path
sys.path.insert(0, {repo!r})
from modpkm_cnc.interpreter import interpret
if len(sys.argv) > 1:
    n = 0
    for _ in interpret(Path(sys.argv[1])):
        n += 1
# VmHWM: the peak RSS of this process image only (ru_maxrss would include the forking parent's)
print(next(ln.split()[1] for ln in open("/proc/self/status") if ln.startswith("VmHWM:")))
"""


def child_peak_rss(program: Path | None) -> float:
    """Peak resident set size (MiB) of a fresh Python running our interpreter on ``program``."""
    argv = [sys.executable, "-c", _CHILD.format(repo=str(REPO))] + ([str(program)] if program else [])
    proc = subprocess.run(argv, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        err = proc.stderr.strip().splitlines()
        print(f"  memory child failed: {err[-1] if err else proc.returncode}", file=sys.stderr)
        return float("nan")
    return int(proc.stdout.split()[-1]) / 1024.0  # kB -> MiB


def measure(rel: str, repeats: int) -> Result:
    path = CORPUS_DIR / rel
    lines = path.read_text(errors="replace").splitlines()
    print(f"{rel}: {len(lines)} lines", file=sys.stderr)
    moves = count_ours(path)  # also warms the import and the file cache
    with tempfile.TemporaryDirectory(prefix="bench-rs274-") as tmp:
        work = Path(tmp)
        runs: dict[str, Callable[[], object]] = {"ours": lambda: count_ours(path),
                                                 "pygcode": lambda: tokenise_pygcode(lines)}
        if shutil.which("rs274") is not None:
            runs["rs274"] = lambda: run_rs274(path, work)
        seconds = interleaved_medians(runs, repeats)
        ours, pyg, rs274 = seconds["ours"], seconds["pygcode"], seconds.get("rs274", float("nan"))
        rss_base = child_peak_rss(None)
        rss_1x = child_peak_rss(repeated(path, 1, work / "x1.ngc"))
        rss_4x = child_peak_rss(repeated(path, 4, work / "x4.ngc"))
    n = len(lines)
    return Result(rel, n, moves, n / ours, n / rs274, n / pyg, rss_base, rss_1x, rss_4x)


def markdown(results: list[Result], repeats: int) -> str:
    head = (
        f"Medians of {repeats} runs taken in turn, one core. Lines/s = physical lines of the file / wall "
        "time. "
        "rs274: whole process; ours: in-process iteration over the moves; pygcode: `Line()` per line. "
        "RSS: peak resident memory (VmHWM) of a child running ours (base = import only).\n\n"
        "| program | lines | moves | ours lines/s | rs274 lines/s | pygcode lines/s | ours/rs274 "
        "| ours/pygcode | RSS base MiB | RSS 1× MiB | RSS 4× MiB | 4× − 1× MiB |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    rows = []
    for r in results:
        rows.append(
            f"| `{r.program}` | {r.lines} | {r.moves} | {r.ours:,.0f} | {r.rs274:,.0f} | {r.pygcode:,.0f} "
            f"| {r.ours / r.rs274:.2f} | {r.ours / r.pygcode:.1f} | {r.rss_base:.0f} | {r.rss_1x:.0f} "
            f"| {r.rss_4x:.0f} | {r.rss_4x - r.rss_1x:+.1f} |"
        )
    return head + "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("programs", nargs="*", help="corpus-relative paths (default: large/ + a CAM program)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="only the CAM program")
    args = parser.parse_args(argv)
    if not CORPUS_DIR.is_dir():
        print("the shared corpus ../shared/gcode-corpus is absent", file=sys.stderr)
        return 1
    sys.path.insert(0, str(REPO))
    programs = args.programs or (QUICK_PROGRAMS if args.quick else PROGRAMS)
    results = [measure(p, max(1, args.repeats)) for p in programs]
    print(markdown(results, args.repeats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
