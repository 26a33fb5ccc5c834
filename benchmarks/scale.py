"""Scale-out benchmark: jobs per minute with 1 and 2 workers on both job backends, and the speed-up of
one multi-run program planned on 1 versus 2 processes. One run, side by side; prints Markdown tables.

    python benchmarks/scale.py [--jobs 8] [--repeats 3]

(a) **Throughput**: ``--jobs`` real post jobs (a sample program on its machine) submitted at once
    through the API, wall time from the first submission to the last job's end -> jobs per minute. The
    embedded backend (SQLite + local worker processes) against the distributed one (Redis + ``modpkm-cnc
    worker`` hosts with one job at a time each, runs planned on the host's own runs node), each with 1
    and 2 workers; medians of ``--repeats`` rounds, the configurations alternating within a round.
(b) **Within one job**: ``post`` of a program with many runs between stops on 1 and on 2 local
    processes (``planners``), median wall time of ``--repeats``; the output is the same either way.

The distributed backend needs ``redis-server`` and the ``distributed`` extra; without them its rows say
so. This machine is shared and noisy: compare the ratios within one run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
REPO = _HERE.parent
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from fastapi.testclient import TestClient  # noqa: E402

from modpkm_cnc.planning import PostOptions, post  # noqa: E402
from modpkm_cnc.planning.post import fit_origin  # noqa: E402
from modpkm_cnc.service.app import Settings, create_app  # noqa: E402

SAMPLES = REPO / "gcode_samples"
CORPUS = REPO / ".." / "shared" / "gcode-corpus"
JOB = (SAMPLES / "simultaneous5.ngc", "biglide5")
# Programs whose runs are planned in comparable pieces (the longest run bounds the speed-up).
MULTI_RUN = [(CORPUS / "cam3" / "LHchips4_generic_iso.ngc", "biglide3"),
             (CORPUS / "cam3" / "fusion_metric_1108_wall.nc", "biglide3"),
             (SAMPLES / "contour3.ngc", "biglide3")]


def run_jobs(client: TestClient, count: int) -> float:
    """Submit ``count`` jobs at once; seconds until the last one ended (all must succeed)."""
    program, machine = JOB[0].read_text(), JOB[1]
    start = time.perf_counter()
    locations = []
    for i in range(count):
        r = client.post("/jobs", json={"machine": machine, "program": program, "program_name": f"j{i}.ngc"})
        assert r.status_code == 202, r.text
        locations.append(r.headers["location"])
    pending = set(locations)
    while pending:
        for location in list(pending):
            job = client.get(location).json()
            if job["state"] in ("succeeded", "failed", "cancelled"):
                if job["state"] != "succeeded":
                    raise RuntimeError(f"job {location} {job['state']}: {job.get('error')}")
                pending.discard(location)
        time.sleep(0.02)
    return time.perf_counter() - start


class Embedded:
    def __init__(self, workers: int, root: Path) -> None:
        self.settings = Settings(data_dir=root / f"embedded{workers}", workers=workers, poll=0.02, planners=1)

    def __enter__(self) -> TestClient:
        self.client = TestClient(create_app(self.settings))
        client = self.client.__enter__()
        deadline = time.monotonic() + 60
        while client.get("/healthz").json()["workers"] < self.settings.workers:
            if time.monotonic() > deadline:
                raise RuntimeError("embedded workers did not start")
            time.sleep(0.1)
        return client

    def __exit__(self, *exc: object) -> None:
        self.client.__exit__(None, None, None)


class Distributed:
    def __init__(self, workers: int, root: Path, redis_url: str) -> None:
        from redis_support import WorkerHost

        self.data = root / "shared"
        self.hosts = [WorkerHost(redis_url, self.data, f"b{workers}{i}", root / f"b{workers}{i}.log",
                                 planners=1) for i in range(workers)]
        self.settings = Settings(backend="celery", broker=redis_url, data_dir=self.data)

    def __enter__(self) -> TestClient:
        for host in self.hosts:
            host.start()
        self.client = TestClient(create_app(self.settings))
        return self.client.__enter__()

    def __exit__(self, *exc: object) -> None:
        self.client.__exit__(None, None, None)
        for host in self.hosts:
            host.stop()


def throughput(jobs: int, repeats: int, root: Path) -> list[tuple[str, int, float | None, str]]:
    redis = None
    try:
        from redis_support import RedisServer

        redis = RedisServer(root / "redis").start()
        note = ""
    except BaseException as exc:  # pytest.skip raises a BaseException subclass
        note = f"not run: {exc}"
    configs = [("embedded", 1), ("embedded", 2), ("celery", 1), ("celery", 2)]
    times: dict[tuple[str, int], list[float]] = {c: [] for c in configs}
    try:
        for _ in range(repeats):
            for backend, workers in configs:
                if backend == "celery" and redis is None:
                    continue
                setup = Embedded(workers, root) if backend == "embedded" else \
                    Distributed(workers, root, redis.url)  # type: ignore[union-attr]
                with setup as client:
                    run_jobs(client, 1)  # warm-up: imports, the first fork
                    times[(backend, workers)].append(run_jobs(client, jobs))
    finally:
        if redis is not None:
            redis.stop()
    rows = []
    for backend, workers in configs:
        t = times[(backend, workers)]
        rows.append((backend, workers, 60 * jobs / statistics.median(t) if t else None,
                     note if not t else f"median of {len(t)}"))
    return rows


def longest_share(program: Path, machine_name: str, origin: tuple[float, float, float]) -> tuple[int, float]:
    """Runs of the program and the longest run's share of the whole (inline) planning time."""
    from modpkm_cnc.interpreter import interpret
    from modpkm_cnc.kinematics import load_machine
    from modpkm_cnc.path import PathOptions, Stop, build_path
    from modpkm_cnc.planning.post import machine_origin
    from modpkm_cnc.planning.window import plan_run

    machine = load_machine(machine_name)
    options = PathOptions(path_tolerance=machine.path_tolerance,
                          orientation_tolerance=machine.orientation_tolerance, machine=machine.name)
    zero = machine_origin(machine, origin)
    times = []
    for item in build_path(interpret(program), axes=machine.axes, options=options, source=str(program)):
        if not isinstance(item, Stop):
            start = time.perf_counter()
            plan_run(item, machine, zero)
            times.append(time.perf_counter() - start)
    return len(times), max(times) / sum(times)


def within_job(repeats: int, root: Path) -> list[tuple[str, int, float, float, float]]:
    """(program, runs, longest run's share of the planning, median s on 1 and on 2 processes)."""
    rows = []
    for program, machine in (pm for pm in MULTI_RUN if pm[0].is_file()):
        origin = fit_origin(program, machine)
        runs, share = longest_share(program, machine, origin)
        times: dict[int, list[float]] = {1: [], 2: []}
        options = PostOptions(origin=origin)
        for _ in range(repeats):
            for n in (1, 2):
                start = time.perf_counter()
                post(program, machine, root / f"multi{n}.mcap", options=options, planners=n)
                times[n].append(time.perf_counter() - start)
        rows.append((program.name, runs, share, statistics.median(times[1]), statistics.median(times[2])))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=8, help="jobs per measurement (8)")
    ap.add_argument("--repeats", type=int, default=3, help="rounds (3)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        rows = throughput(args.jobs, args.repeats, root)
        multi = within_job(args.repeats, root)
    print(f"(a) {args.jobs} jobs of {JOB[0].name} on {JOB[1]} submitted at once\n")
    print("| backend | workers | jobs/min | vs 1 worker | note |")
    print("|---|---:|---:|---:|---|")
    base = {b: r for b, w, r, _ in rows if w == 1}
    for backend, workers, rate, note in rows:
        ratio = f"{rate / base[backend]:.2f}" if rate and base.get(backend) else "-"
        print(f"| {backend} | {workers} | {rate:.1f} | {ratio} | {note} |" if rate else
              f"| {backend} | {workers} | - | - | {note} |")
    print("\n(b) one job, post (wall s, whole pipeline) with its runs planned on 1 and 2 local processes\n")
    print("| program | runs | longest run, share of planning | 1 process s | 2 processes s | speed-up |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, runs, share, one, two in multi:
        print(f"| {name} | {runs} | {share:.0%} | {one:.2f} | {two:.2f} | {one / two:.2f} |")


if __name__ == "__main__":
    main()
