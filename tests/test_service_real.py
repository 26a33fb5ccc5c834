"""The service end to end on the real postprocessor (the default pipeline) and the shipped catalog."""

from __future__ import annotations

import io
import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from modpkm_cnc.output import read_joint_stream
from modpkm_cnc.service.app import Settings, create_app

pytest.importorskip("modpkm_cnc.planning.post", reason="the planning stage is not there yet")

PROGRAM = "G21 G90 G17\nG0 X0 Y0\nG1 X20 Y10 F1200\nG1 X-20 Y0\nG1 X0 Y-10\nM2\n"


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    settings = Settings(data_dir=tmp_path_factory.mktemp("real"), workers=1, poll=0.02)
    with TestClient(create_app(settings)) as c:
        yield c


def wait(client, location, timeout=60.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        job = client.get(location).json()
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.05)
    raise AssertionError(f"job still {job['state']}")


def test_catalog_is_the_shipped_one(client):
    names = {m["name"] for m in client.get("/machines").json()}
    assert {"biglide2", "biglide5", "orthoglide"} <= names
    five = client.get("/machines/biglide5").json()
    assert five["axes"] == ["X", "Y", "Z", "A", "B"] and len(five["joint_names"]) == 5


def test_post_job_end_to_end(client, tmp_path):
    r = client.post("/jobs", json={"machine": "biglide2", "program": PROGRAM, "program_name": "square.ngc",
                                   "options": {"servo_rate": 500}})
    assert r.status_code == 202, r.text
    job = wait(client, r.headers["location"])
    assert job["state"] == "succeeded", job["error"]
    assert set(job["progress"]["stages"]) >= {"interpret", "write"}
    assert all(v == 1.0 for v in job["progress"]["stages"].values())
    assert "output" not in job["summary"]  # no server path leaks
    path = tmp_path / "r.mcap"
    path.write_bytes(client.get(f"{r.headers['location']}/result.mcap").content)
    stream = read_joint_stream(path)
    assert stream.servo_rate == 500 and len(stream.t) == job["summary"]["samples"]
    np.testing.assert_allclose(np.diff(stream.t), 1 / 500, rtol=1e-9)
    # the CSV and the NDJSON stream are the same samples as the MCAP
    table = np.loadtxt(io.StringIO(client.get(f"{r.headers['location']}/result.csv").text),
                       delimiter=",", skiprows=1)
    np.testing.assert_allclose(table, np.column_stack([stream.t, stream.q]), rtol=1e-9)
    k = len(stream.t) // 3
    lines = client.get(f"{r.headers['location']}/stream", params={"from": k, "block": 250}).text.splitlines()
    q = np.concatenate([json.loads(line)["q"] for line in lines[1:-1]])
    np.testing.assert_array_equal(q, stream.q[k:])
    # the joint stream ends where the program does (X0 Y-10), checked through the forward kinematics
    fk = client.post("/kinematics/fk", json={"machine": "biglide2", "joints": [stream.q[-1].tolist()]}).json()
    origin = np.array(job["summary"]["origin"][:2])
    np.testing.assert_allclose(np.array(fk["poses"][0]) - origin, [0.0, -10.0], atol=1e-6)


def test_gcode_is_checked_before_queueing(client):
    before = client.get("/jobs").json()["total"]
    r = client.post("/jobs", json={"machine": "biglide2", "program": "G0 X0 Y0\nG1 X10 Z5 F100\n"})
    assert r.status_code == 422 and r.json()["detail"]["line"] == 2 and "Z" in r.json()["detail"]["message"]
    r = client.post("/jobs", json={"machine": "biglide2", "program": "G0 X0\nG1 X10 F100\nG7000\n"})
    assert r.status_code == 422 and r.json()["detail"]["type"] == "GCodeError"
    assert r.json()["detail"]["line"] == 3
    assert client.get("/jobs").json()["total"] == before  # nothing was queued


def test_a_hostile_loop_is_refused_within_the_check_time(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, workers=0, check_timeout=2.0))) as c:
        began = time.monotonic()
        loop = "G0 X0 Y0\nO100 while [1]\nG1 X1 F100\nG1 X0\nO100 endwhile\nM2\n"
        r = c.post("/jobs", json={"machine": "biglide2", "program": loop})
        assert r.status_code == 422 and r.json()["detail"]["type"] == "CheckTimeout"
        assert time.monotonic() - began < 10


def test_kinematics_round_trip_on_a_real_machine(client):
    rng = np.random.default_rng(3)
    info = client.get("/machines/orthoglide").json()
    joints = client.post("/kinematics/ik", json={"machine": "orthoglide", "poses": [[0.0, 0.0, 0.0]]}).json()
    assert len(joints["joints"][0]) == len(info["joint_names"])
    poses = rng.uniform(-30, 30, size=(50, 3))
    ik = client.post("/kinematics/ik", json={"machine": "orthoglide", "poses": poses.tolist()})
    assert ik.status_code == 200, ik.text
    fk = client.post("/kinematics/fk", json={"machine": "orthoglide", "joints": ik.json()["joints"]})
    np.testing.assert_allclose(fk.json()["poses"], poses, atol=1e-6)
    far = client.post("/kinematics/ik", json={"machine": "orthoglide", "poses": [[0, 0, 0], [5000, 0, 0]]})
    assert far.status_code == 422 and far.json()["detail"]["index"] == 1
