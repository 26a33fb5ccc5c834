"""The service as deployed: ``python -m modpkm_cnc serve`` in a subprocess on loopback, over real HTTP.

The server runs the stand-in pipeline (see :mod:`modpkm_cnc.service.standin`), so these tests are
about the service: life cycle, concurrency, responsiveness while workers are busy, crash recovery
after ``kill -9`` of the server and its workers, and an OpenAPI fuzz run without any 5xx.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from modpkm_cnc.output import iter_joint_batches

ROOT = Path(__file__).resolve().parents[1]
STANDIN = "modpkm_cnc.service.standin:StandInPipeline"
PROGRAM = "G0 X10 Y5\nG1 X20 F100\n"
DONE = ("succeeded", "failed", "cancelled")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """One server process group; ``kill()`` is ``kill -9`` of the server and every worker."""

    def __init__(self, data_dir: Path, workers: int = 1, *, pipeline: str | None = STANDIN,
                 env: dict | None = None) -> None:
        self.data_dir, self.port = data_dir, _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = open(data_dir.parent / f"{data_dir.name}-server-{self.port}.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "modpkm_cnc", "serve", "--port", str(self.port), "--data-dir",
             str(data_dir), "--workers", str(workers), *(["--pipeline", pipeline] if pipeline else [])],
            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
            stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True,
        )
        self.http = httpx.Client(base_url=self.base, timeout=10.0)
        self._wait_ready(workers)

    def _wait_ready(self, workers: int, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise AssertionError(f"server exited with {self.proc.returncode}")
            try:
                if self.http.get("/healthz").json()["workers"] == workers:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise AssertionError("server did not become ready")

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)
        self.http.close()
        self.log.close()

    def wait(self, location: str, states=DONE, timeout: float = 30.0) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            job = self.http.get(location).json()
            if job["state"] in states:
                return job
            time.sleep(0.05)
        raise AssertionError(f"{location} still {job['state']}")

    def submit(self, program: str = PROGRAM, **kw) -> httpx.Response:
        return self.http.post("/jobs", json={"machine": "demo-xy", "program": program} | kw)


def _group_gone(pgid: int, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("srv") / "data", 2)
    yield s
    s.kill()


@pytest.mark.slow
def test_life_cycle_over_http(server, tmp_path):
    r = server.submit()
    assert r.status_code == 202
    location = r.headers["location"]
    job = server.wait(location)
    assert job["state"] == "succeeded"
    mcap = tmp_path / "r.mcap"
    mcap.write_bytes(server.http.get(f"{location}/result.mcap").content)
    t = np.concatenate([b.t for b in iter_joint_batches(mcap)])
    assert len(t) == job["summary"]["samples"]
    with server.http.stream("GET", f"{location}/stream", params={"from": 100, "block": 50}) as resp:
        lines = [json.loads(line) for line in resp.iter_lines() if line]
    streamed = np.concatenate([b["t"] for b in lines[1:-1]])
    np.testing.assert_array_equal(streamed, t[100:])
    with server.http.stream("GET", f"{location}/events") as resp:
        events = [line for line in resp.iter_lines() if line.startswith("event:")]
    assert events == ["event: end"]  # the job had already ended


@pytest.mark.slow
def test_concurrent_submissions_and_prompt_status(server):
    def submit(i):
        return server.submit(f"(standin seconds=0.3)\nG0 X{i} Y{i}\n")

    with ThreadPoolExecutor(20) as pool:
        responses = list(pool.map(submit, range(20)))
    assert [r.status_code for r in responses] == [202] * 20
    locations = [r.headers["location"] for r in responses]
    assert len(set(locations)) == 20
    # both workers are busy now; status requests are still answered at once
    latencies = []
    for location in locations[:10] * 2:
        began = time.perf_counter()
        assert server.http.get(location).status_code == 200
        latencies.append(time.perf_counter() - began)
    assert server.http.get("/healthz").json()["jobs"]["running"] >= 1
    assert max(latencies) < 0.5, latencies
    jobs = [server.wait(loc, timeout=60) for loc in locations]
    assert all(j["state"] == "succeeded" for j in jobs)
    # each job's result is its own program's: the last point is X=i, Y=i (+100 mm)
    for i, loc in enumerate(locations):
        last = server.http.get(f"{loc}/result.csv").text.strip().splitlines()[-1].split(",")
        assert [float(v) for v in last[1:]] == [100.0 + i, 100.0 + i]


@pytest.mark.slow
def test_kill_9_during_a_job_loses_nothing(tmp_path):
    data = tmp_path / "data"
    first = Server(data, 1)
    running = first.submit("(standin seconds=2)\nG0 X7 Y3\n").headers["location"]
    waiting = first.submit("G0 X1 Y2\n").headers["location"]
    first.wait(running, states=("running",))
    time.sleep(0.3)
    pgid = first.proc.pid
    first.kill()
    assert _group_gone(pgid), "a worker outlived the kill"

    second = Server(data, 1)
    try:
        # nothing vanished; the interrupted job runs again, and no result is served before it ends
        assert second.http.get("/jobs").json()["total"] == 2
        job = second.http.get(running).json()
        assert job["state"] in ("queued", "running")
        assert second.http.get(f"{running}/result.mcap").status_code == 409
        job = second.wait(running)
        assert job["state"] == "succeeded" and job["attempts"] == 2
        assert second.wait(waiting)["state"] == "succeeded"
        last = second.http.get(f"{running}/result.csv").text.strip().splitlines()[-1].split(",")
        assert [float(v) for v in last[1:]] == [107.0, 103.0]
        leftovers = [p.name for p in (data / "results").rglob("*.part")]
        assert leftovers == []
    finally:
        second.kill()


@pytest.mark.slow
def test_orphaned_workers_stop_and_their_job_runs_again(tmp_path):
    data = tmp_path / "data"
    first = Server(data, 1)
    location = first.submit("(standin seconds=30)\nG0 X4 Y4\n").headers["location"]
    first.wait(location, states=("running",))
    os.kill(first.proc.pid, signal.SIGKILL)  # the server only: its worker must notice and stop
    first.proc.wait(10)
    assert _group_gone(first.proc.pid), "the worker kept running without its server"
    first.kill()
    second = Server(data, 1)
    try:
        job = second.http.get(location).json()
        assert job["state"] in ("queued", "running") and not job["cancel_requested"]
        assert second.http.delete(location).status_code in (200, 202)  # and it can still be cancelled
        assert second.wait(location)["state"] == "cancelled"
    finally:
        second.kill()


@pytest.mark.slow
def test_real_postprocessor_over_http(tmp_path):
    pytest.importorskip("modpkm_cnc.planning.post", reason="the planning stage is not there yet")
    s = Server(tmp_path / "data", 1, pipeline=None)  # the default pipeline
    try:
        names = {m["name"] for m in s.http.get("/machines").json()}
        assert "biglide3" in names and "demo-xy" not in names
        r = s.http.post("/jobs", json={"machine": "biglide3", "program": "G21 G90\nG0 X0 Y0 Z0\n"
                                       "G1 X10 Y5 Z-2 F900\nG1 X0 Y0 Z0\nM2\n"})
        assert r.status_code == 202, r.text
        job = s.wait(r.headers["location"], timeout=60)
        assert job["state"] == "succeeded", job["error"]
        lines = s.http.get(f"{r.headers['location']}/stream", params={"block": 1000}).text.splitlines()
        assert json.loads(lines[-1]) == {"end": True, "count": job["summary"]["samples"]}
    finally:
        s.kill()


@pytest.mark.slow
def test_api_key_from_the_environment(tmp_path):
    s = Server(tmp_path / "data", 0, env={"MODPKM_API_KEY": "k3y"})
    try:
        assert s.submit().status_code == 401
        body = {"machine": "demo-xy", "program": "G0 X1"}
        r = s.http.post("/jobs", json=body, headers={"X-API-Key": "k3y"})
        assert r.status_code == 202
        assert s.http.get(r.headers["location"]).status_code == 200
    finally:
        s.kill()


try:
    import schemathesis
except ImportError:  # the fuzz run is optional
    schemathesis = None

if schemathesis is None:
    @pytest.mark.skip(reason="the OpenAPI fuzz run needs schemathesis")
    def test_fuzz_no_server_errors():
        pass
else:
    from hypothesis import HealthCheck, settings

    @pytest.fixture(scope="module")
    def api_schema(server):
        return schemathesis.openapi.from_url(f"{server.base}/openapi.json")

    @pytest.mark.slow
    @schemathesis.pytest.from_fixture("api_schema").parametrize()
    @settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    def test_fuzz_no_server_errors(case):
        response = case.call(timeout=10)
        assert response.status_code < 500, \
            f"{case.method} {case.formatted_path}: {response.status_code} {response.text[:300]}"
