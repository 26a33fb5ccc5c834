"""Benchmark of the REST job service on loopback: latency under load, job throughput, stream throughput.

Starts ``python -m modpkm_cnc serve`` on a free loopback port with a fresh data folder, then
1. 50 concurrent clients submit jobs (a small real program) while the workers are busy: submit latency;
2. the same 50 clients poll job status while the workers are still busy: status latency;
3. jobs per minute: from the first submission until every job has ended;
4. stream throughput: the joint setpoints of one long job over ``GET /jobs/{id}/stream?pace=fast``.
Prints a Markdown table. Every phase is bounded in count and time. Clients are Python threads on the
same machine, so the latencies include the client's own cost.

    python benchmarks/service.py [--clients 50] [--jobs-per-client 2] [--workers 1] [--pipeline M:A]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SMALL = "G21 G90 G17\nG0 X0 Y0\nG1 X20 Y10 F1200\nG1 X-20 Y0\nG1 X0 Y-10\nM2\n"
# A long, slow job for the stream: back and forth at a low feed (about 150 s of motion, 1 kHz samples).
LONG = "G21 G90\nG0 X0 Y0\n" + "".join(f"G1 X{40 * (i % 2) - 20} Y{i % 7 - 3} F300\n"
                                       for i in range(20)) + "M2\n"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pcts(samples: list[float]) -> tuple[float, float]:
    a = np.array(samples) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def _wait_all(http: httpx.Client, locations: list[str], deadline: float) -> dict[str, int]:
    states: dict[str, str] = {}
    while time.monotonic() < deadline:
        for loc in locations:
            if states.get(loc) not in ("succeeded", "failed", "cancelled"):
                states[loc] = http.get(loc).json()["state"]
        if all(s in ("succeeded", "failed", "cancelled") for s in states.values()):
            break
        time.sleep(0.2)
    return {s: list(states.values()).count(s) for s in set(states.values())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--jobs-per-client", type=int, default=2)
    ap.add_argument("--polls-per-client", type=int, default=10)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--machine", default="biglide2")
    ap.add_argument("--pipeline", default=None, help="module:attr of a stand-in pipeline (default: real)")
    ap.add_argument("--timeout", type=float, default=300.0, help="s for all jobs to end")
    args = ap.parse_args()

    data = Path(tempfile.mkdtemp(prefix="modpkm-bench-"))
    port = _free_port()
    cmd = [sys.executable, "-m", "modpkm_cnc", "serve", "--port", str(port), "--data-dir", str(data / "d"),
           "--workers", str(args.workers), "--max-queue", "100000"]
    cmd += ["--pipeline", args.pipeline] if args.pipeline else []
    log = open(data / "server.log", "w")  # noqa: SIM115
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    limits = httpx.Limits(max_connections=args.clients + 4, max_keepalive_connections=args.clients + 4)
    http = httpx.Client(base_url=base, timeout=30.0, limits=limits)
    try:
        for _ in range(600):
            try:
                if http.get("/healthz").json()["workers"] == args.workers:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        body = {"machine": args.machine, "program": SMALL}

        # keep the workers busy with the long job first, then load the API
        long_loc = http.post("/jobs", json=body | {"program": LONG}).headers["location"]

        def submit_many(_):
            out = []
            for _ in range(args.jobs_per_client):
                began = time.perf_counter()
                r = http.post("/jobs", json=body)
                out.append((time.perf_counter() - began, r.status_code, r.headers.get("location")))
            return out

        began = time.monotonic()
        with ThreadPoolExecutor(args.clients) as pool:
            subs = [x for chunk in pool.map(submit_many, range(args.clients)) for x in chunk]
        codes = {c for _, c, _ in subs}
        locations = [loc for _, c, loc in subs if c == 202]

        def poll_many(i):
            out = []
            for k in range(args.polls_per_client):
                loc = locations[(i * args.polls_per_client + k) % len(locations)]
                t0 = time.perf_counter()
                http.get(loc)
                out.append(time.perf_counter() - t0)
            return out

        busy = http.get("/healthz").json()["jobs"]
        with ThreadPoolExecutor(args.clients) as pool:
            polls = [x for chunk in pool.map(poll_many, range(args.clients)) for x in chunk]

        ended = _wait_all(http, [long_loc, *locations], time.monotonic() + args.timeout)
        elapsed = time.monotonic() - began
        per_minute = sum(ended.values()) / elapsed * 60

        long_job = http.get(long_loc).json()
        stream_rows = []
        for block in (100, 1000):
            t0 = time.perf_counter()
            n = 0
            with http.stream("GET", f"{long_loc}/stream", params={"block": block}) as r:
                for line in r.iter_lines():
                    if line.startswith('{"index"'):
                        n += len(json.loads(line)["t"])
            stream_rows.append((block, n, n / (time.perf_counter() - t0)))
        t0 = time.perf_counter()
        csv_rows = http.get(f"{long_loc}/result.csv").text.count("\n") - 1
        csv_rate = csv_rows / (time.perf_counter() - t0)

        sp50, sp99 = _pcts([s for s, _, _ in subs])
        qp50, qp99 = _pcts(polls)
        print(f"modpkm-cnc service on loopback: {args.clients} clients, {args.workers} worker(s), "
              f"pipeline {args.pipeline or 'real'}, machine {args.machine}, {os.cpu_count()} CPUs\n")
        print("| measure | value |\n|---|---:|")
        print(f"| submissions (answers {sorted(codes)}) | {len(subs)} |")
        print(f"| submit latency p50 / p99, ms | {sp50:.1f} / {sp99:.1f} |")
        print(f"| status latency p50 / p99, ms ({len(polls)} requests; jobs then {busy}) | "
              f"{qp50:.1f} / {qp99:.1f} |")
        print(f"| jobs ended ({ended}) in s | {elapsed:.1f} |")
        print(f"| jobs per minute | {per_minute:.1f} |")
        samples = (long_job.get("summary") or {}).get("samples")
        for block, n, rate in stream_rows:
            print(f"| stream, {block} samples per line: samples/s ({n} of {samples}) | {rate:,.0f} |")
        print(f"| result.csv: rows/s ({csv_rows} rows) | {csv_rate:,.0f} |")
    finally:
        http.close()
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
