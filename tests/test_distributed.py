"""The distributed backend end to end: the API (``--backend celery``) in this process, a real Redis and
two real worker hosts (``modpkm-cnc worker``, each one Celery node for jobs and one for runs), on
loopback. Workers are killed with SIGKILL, Redis is restarted, jobs that crash their worker fail."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from redis_support import RedisServer, WorkerHost

pytestmark = pytest.mark.slow

SAMPLES = Path(__file__).resolve().parents[1] / "gcode_samples"
STANDIN = "modpkm_cnc.service.standin:StandInPipeline"
STALE = 2.0  # s: a killed worker's job is given back within a few seconds


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Redis, a shared data folder and two worker hosts per pipeline (stand-in and real)."""
    root = tmp_path_factory.mktemp("cluster")
    redis = RedisServer(root / "redis").start()
    data = root / "data"
    hosts = {
        "standin": [WorkerHost(redis.url, data, f"s{i}", root / f"s{i}.log", pipeline=STANDIN, stale=STALE)
                    for i in (1, 2)],
    }
    started: list[WorkerHost] = []
    try:
        for host in hosts["standin"]:
            started.append(host.start())
        yield {"redis": redis, "data": data, "hosts": hosts, "root": root}
    finally:
        for host in started:
            host.stop()
        redis.stop()


def _client(cluster, pipeline: str | None):
    from modpkm_cnc.service.app import Settings, create_app

    settings = Settings(backend="celery", broker=cluster["redis"].url, data_dir=cluster["data"],
                        pipeline=pipeline, stale=STALE)
    return TestClient(create_app(settings))


@pytest.fixture
def standin(cluster):
    for host in cluster["hosts"]["standin"]:
        if not host.alive():  # killed by an earlier test
            host.start()
    with _client(cluster, STANDIN) as c:
        yield c


def _submit(client, program: str, machine: str = "demo-xy") -> str:
    r = client.post("/jobs", json={"machine": machine, "program": program, "program_name": "t.ngc"})
    assert r.status_code == 202, r.text
    return r.headers["location"]


def _wait(client, location, states=("succeeded", "failed", "cancelled"), timeout=60.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        job = client.get(location).json()
        if job["state"] in states:
            return job
        time.sleep(0.05)
    raise AssertionError(f"job still {job['state']} after {timeout} s: {job}")


def test_job_life_cycle_through_the_api(standin):
    assert standin.get("/healthz").json()["workers"] == 2
    location = _submit(standin, "(standin seconds=1)\nG0 X0 Y0\nG1 X10 Y5\nM2\n")
    running = _wait(standin, location, states=("running",))
    assert running["attempts"] == 1
    job = _wait(standin, location)
    assert job["state"] == "succeeded", job
    assert job["progress"]["stages"]["plan"] == 1.0 and job["summary"]["samples"] > 0
    mcap = standin.get(job["links"]["result.mcap"])
    assert mcap.status_code == 200 and mcap.content[:5] == b"\x89MCAP"
    lines = standin.get(job["links"]["stream"]).text.splitlines()
    assert json.loads(lines[-1]) == {"end": True, "count": job["summary"]["samples"]}
    assert standin.get("/jobs?state=succeeded").json()["total"] >= 1
    # A failing program ends failed with its line; a bad one is refused before it is queued.
    failed = _wait(standin, _submit(standin, "G0 X0 Y0\n(standin fail)\nM2\n"))
    assert failed["state"] == "failed" and failed["error"]["line"] == 2
    assert standin.post("/jobs", json={"machine": "demo-xy", "program": "G0 X0 Z1\n"}).status_code == 422


def test_cancel_a_running_and_a_queued_job(standin):
    first = [_submit(standin, "(standin seconds=20)\nG0 X1 Y1\nM2\n") for _ in range(2)]
    for location in first:
        _wait(standin, location, states=("running",))
    queued = _submit(standin, "G0 X2 Y2\nM2\n")  # both hosts are busy
    assert standin.get(queued).json()["state"] == "queued"
    assert standin.delete(queued).status_code == 200
    for location in first:
        assert standin.delete(location).status_code == 202
    for location in (*first, queued):
        assert _wait(standin, location, timeout=20)["state"] == "cancelled"


def test_kill_9_of_the_worker_host_running_a_job(cluster, standin):
    location = _submit(standin, "(standin seconds=4)\nG0 X0 Y0\nG1 X5 Y5\nM2\n")
    running = _wait(standin, location, states=("running",))
    job_id = running["id"]
    from modpkm_cnc.service.redis_store import RedisJobStore

    pid = RedisJobStore(cluster["redis"].url).get(job_id).worker_pid
    victim = next(h for h in cluster["hosts"]["standin"] if h.alive() and os.getpgid(pid) == h.pgid())
    victim.kill()
    started = time.monotonic()
    job = _wait(standin, location, timeout=60)
    assert job["state"] == "succeeded" and job["attempts"] == 2, job
    assert time.monotonic() - started < 30  # the other host took it over, within a few stale periods
    assert standin.get(job["links"]["result.mcap"]).status_code == 200


def test_a_job_that_keeps_crashing_its_worker_ends_failed(standin):
    job = _wait(standin, _submit(standin, "G0 X0 Y0\n(standin crash)\nM2\n"), timeout=90)
    assert job["state"] == "failed" and job["attempts"] == 3, job
    assert job["error"]["type"] == "Interrupted" and "3 times" in job["error"]["message"]
    # ... and the hosts still serve.
    assert _wait(standin, _submit(standin, "G0 X1 Y1\nM2\n"))["state"] == "succeeded"


def test_a_broker_restart_loses_no_acknowledged_job(cluster, standin):
    locations = [_submit(standin, f"(standin seconds=1.5)\nG0 X{i} Y0\nM2\n") for i in range(4)]
    _wait(standin, locations[0], states=("running", "succeeded"))
    cluster["redis"].stop()  # two are running, two are queued
    down = standin.get(locations[0])
    assert down.status_code == 503 and down.headers["retry-after"] == "5"
    cluster["redis"].start()
    jobs = [_wait(standin, location, timeout=90) for location in locations]
    assert [j["state"] for j in jobs] == ["succeeded"] * 4, jobs


def test_results_identical_to_the_embedded_backend(cluster, tmp_path):
    """The real pipeline: runs planned as sub-tasks on both hosts' runs nodes, stitched in order."""
    from modpkm_cnc.output import read_joint_stream
    from modpkm_cnc.planning import post
    from modpkm_cnc.service.app import Settings, create_app

    data = cluster["data"]
    hosts = [WorkerHost(cluster["redis"].url, data, f"r{i}", cluster["root"] / f"r{i}.log", stale=STALE)
             for i in (1, 2)]
    for host in cluster["hosts"]["standin"]:
        host.stop()  # the queue is shared: only real-pipeline hosts now
    try:
        for host in hosts:
            host.start()
        program = (SAMPLES / "contour3.ngc").read_text()
        with _client(cluster, None) as client:
            location = _submit(client, program, machine="biglide3")
            job = _wait(client, location, timeout=120)
            assert job["state"] == "succeeded", job
            (tmp_path / "celery.mcap").write_bytes(client.get(job["links"]["result.mcap"]).content)
            bad = _wait(client, _submit(client, (SAMPLES / "bad_out_of_workspace.ngc").read_text(),
                                        machine="biglide3"), timeout=120)
        # The embedded backend: the same job through the API on SQLite and a local worker process.
        with TestClient(create_app(Settings(data_dir=tmp_path / "embedded", workers=1, poll=0.02))) as local:
            done = _wait(local, _submit(local, program, machine="biglide3"), timeout=120)
            assert done["state"] == "succeeded", done
            (tmp_path / "service.mcap").write_bytes(local.get(done["links"]["result.mcap"]).content)
        embedded = post("t.ngc", "biglide3", tmp_path / "embedded.mcap", text=program, planners=1)
        a = read_joint_stream(tmp_path / "celery.mcap")
        for other in ("service.mcap", "embedded.mcap"):
            b = read_joint_stream(tmp_path / other)
            for key in ("t", "q", "qd", "qdd"):
                np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        expected = embedded.to_dict()
        for key in ("output", "compute_time_s"):
            expected.pop(key)
        got = {k: v for k, v in job["summary"].items() if k != "compute_time_s"}
        assert got == json.loads(json.dumps(expected))
        assert {k: v for k, v in done["summary"].items() if k != "compute_time_s"} == got
        assert embedded.runs >= 5
        assert bad["state"] == "failed" and bad["error"]["type"] == "PlanningError"
        assert bad["error"]["line"] == 13 and "stroke" in bad["error"]["message"]
        logs = "".join(h.log.read_text(errors="replace") for h in hosts)
        assert logs.count("modpkm.plan_run[") >= embedded.runs  # the runs were sub-tasks
    finally:
        for host in hosts:
            host.stop()
