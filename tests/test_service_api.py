"""The REST API in-process (TestClient) on the stand-in pipeline, with a real worker process."""

from __future__ import annotations

import io
import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from modpkm_cnc.cli import main
from modpkm_cnc.output import iter_joint_batches
from modpkm_cnc.service.app import Settings, create_app

STANDIN = "modpkm_cnc.service.standin:StandInPipeline"
PROGRAM = "G0 X10 Y5\nG1 X20 F100\nG1 Y-5\n"
KEY = "s3cret-key"


def _client(tmp_path, **kw) -> TestClient:
    settings = Settings(data_dir=tmp_path, pipeline=STANDIN, poll=0.02, **kw)
    return TestClient(create_app(settings))


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with _client(tmp_path_factory.mktemp("api"), workers=1) as c:
        yield c


@pytest.fixture(scope="module")
def idle(tmp_path_factory):
    """No workers: jobs stay queued; small limits."""
    with _client(tmp_path_factory.mktemp("idle"), workers=0, max_queue=3, max_body=4096) as c:
        yield c


def wait(client, location, states=("succeeded", "failed", "cancelled"), timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        job = client.get(location).json()
        if job["state"] in states:
            return job
        time.sleep(0.05)
    raise AssertionError(f"job still {job['state']}")


def submit(client, program=PROGRAM, **kw):
    body = {"machine": "demo-xy", "program": program} | kw
    return client.post("/jobs", json=body)


def test_health_and_machines(client):
    health = client.get("/healthz").json()
    assert health["status"] == "ok" and health["workers"] == 1
    machines = client.get("/machines").json()
    assert {m["name"] for m in machines} == {"demo-xy", "demo-xyz"}
    assert client.get("/machines/demo-xyz").json()["axes"] == ["X", "Y", "Z"]
    assert client.get("/docs").status_code == 200


@pytest.mark.parametrize("name", ["nope", "..", "..%2F..%2Fetc%2Fpasswd", "%2Fetc%2Fpasswd", "a" * 65])
def test_machine_names_only_from_the_catalog(client, name):
    assert client.get(f"/machines/{name}").status_code in (404, 422)
    r = submit(client, machine=name.replace("%2F", "/"))
    assert r.status_code in (404, 422)


def test_life_cycle(client):
    r = submit(client, options={"servo_rate": 500})
    assert r.status_code == 202
    location = r.headers["location"]
    assert location == f"/jobs/{r.json()['id']}" and r.json()["state"] in ("queued", "running")
    job = wait(client, location)
    assert job["state"] == "succeeded" and job["attempts"] == 1 and job["error"] is None
    assert job["progress"]["stages"]["write"] == 1.0
    assert job["summary"]["servo_rate_hz"] == 500

    mcap = client.get(f"{location}/result.mcap")
    assert mcap.status_code == 200
    path = client.app.state.s.results / "downloaded.mcap"
    path.write_bytes(mcap.content)
    t = np.concatenate([b.t for b in iter_joint_batches(path)])
    q = np.concatenate([b.q for b in iter_joint_batches(path)])
    path.unlink()
    assert len(t) == job["summary"]["samples"]
    np.testing.assert_allclose(q[-1], [120.0, 95.0])  # X20 Y-5 + 100 mm

    csv = client.get(f"{location}/result.csv")
    assert csv.headers["content-type"].startswith("text/csv")
    lines = csv.text.splitlines()
    assert lines[0] == "t,q1,q2"
    table = np.loadtxt(io.StringIO(csv.text), delimiter=",", skiprows=1)
    np.testing.assert_allclose(table, np.column_stack([t, q]), rtol=1e-9)

    assert client.get(f"{location}/result.ngc").status_code == 404
    assert "not available" in client.get(f"{location}/result.ngc").json()["detail"]


def _stream(client, location, **params):
    r = client.get(f"{location}/stream", params=params)
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ndjson")
    lines = [json.loads(line) for line in r.text.splitlines()]
    header, body, end = lines[0], lines[1:-1], lines[-1]
    t = np.concatenate([b["t"] for b in body]) if body else np.empty(0)
    q = np.concatenate([b["q"] for b in body]) if body else np.empty((0, 2))
    assert end == {"end": True, "count": len(t)}
    assert [b["index"] for b in body] == list(np.cumsum([0] + [len(b["t"]) for b in body])[:-1]
                                              + params.get("from", 0))
    return header, t, q


def test_stream_is_ordered_and_resumable(client):
    location = submit(client).headers["location"]
    wait(client, location)
    header, t, q = _stream(client, location, block=7)
    assert header["joint_names"] == ["q1", "q2"]
    assert np.all(np.diff(t) > 0)
    for start in (0, 1, 250, len(t) - 1, len(t), len(t) + 5):
        _, t2, q2 = _stream(client, location, **{"from": start, "block": 64})
        np.testing.assert_array_equal(t2, t[start:])
        np.testing.assert_array_equal(q2, q[start:])


def test_stream_realtime_takes_the_motion_time(client):
    location = submit(client, program="G0 X5\n").headers["location"]  # 50 ms of motion
    job = wait(client, location)
    began = time.monotonic()
    _, t, _ = _stream(client, location, pace="realtime", block=10)
    elapsed = time.monotonic() - began
    assert len(t) == job["summary"]["samples"]
    assert elapsed >= t[-10] - t[0] - 0.01  # the last line waits for its first sample


def test_events_end_with_the_final_state(client):
    location = submit(client, program="(standin seconds=0.6)\nG0 X1\n").headers["location"]
    r = client.get(f"{location}/events")
    assert r.headers["content-type"].startswith("text/event-stream")
    events = [block for block in r.text.split("\n\n") if block.strip()]
    kinds = [line.split(": ", 1)[1] for e in events for line in e.splitlines() if line.startswith("event:")]
    datas = [json.loads(line.split(": ", 1)[1]) for e in events for line in e.splitlines()
             if line.startswith("data:")]
    assert kinds[-1] == "end" and set(kinds[:-1]) <= {"progress"} and len(kinds) >= 2
    assert datas[-1]["state"] == "succeeded"
    fractions = [d["progress"]["stages"].get("plan", 0) for d in datas]
    assert fractions == sorted(fractions)  # progress never goes back


def test_multipart_upload(client):
    r = client.post("/jobs", data={"machine": "demo-xy", "options": json.dumps({"feed_override": 0.5})},
                    files={"program": ("../../../etc/passwd", PROGRAM.encode(), "text/plain")})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["program_name"] == "passwd" and job["options"]["feed_override"] == 0.5
    assert wait(client, r.headers["location"])["state"] == "succeeded"
    # a misspelt field is an error, as an unknown key of a JSON body, and option errors name the field
    r = client.post("/jobs", data={"machine": "demo-xy", "progam_name": "x.ngc"},
                    files={"program": ("p.ngc", PROGRAM.encode())})
    assert r.status_code == 422 and "progam_name" in r.json()["detail"]
    r = client.post("/jobs", data={"machine": "demo-xy", "options": '{"servo_rate": NaN}'},
                    files={"program": ("p.ngc", PROGRAM.encode())})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][:2] == ["body", "options"]
    every = {"machine": "demo-xy", "program": PROGRAM, "program_name": "p.ngc", "options": "{}", "foo": "1"}
    r = client.post("/jobs", data=every)  # all four known fields and one more: still the unknown one's 422
    assert r.status_code == 422 and "foo" in r.json()["detail"]


def test_gcode_errors_are_line_numbered(client):
    r = submit(client, program="G0 X1\nG1 X2 Y3 F100\nG1 X4 Z5\n")
    assert r.status_code == 422
    err = r.json()["detail"]
    assert err["type"] == "GCodeError" and err["line"] == 3 and "Z" in err["message"]
    r = submit(client, program="G0 X1\n\n  G1 X2 $\n")
    assert r.status_code == 422 and r.json()["detail"]["line"] == 3 and r.json()["detail"]["col"] == 9


def test_failed_job_reports_the_line(client):
    location = submit(client, program="G0 X1\nG1 X2\n(standin fail)\n").headers["location"]
    job = wait(client, location)
    assert job["state"] == "failed" and job["error"]["line"] == 3 and job["error"]["type"] == "PlanningError"
    assert client.get(f"{location}/result.mcap").status_code == 409


def test_cancel_running_job(client):
    location = submit(client, program="(standin seconds=60)\nG0 X1\n").headers["location"]
    wait(client, location, states=("running",))
    r = client.delete(location)
    assert r.status_code == 202 and r.json()["cancel_requested"]
    job = wait(client, location, timeout=5)
    assert job["state"] == "cancelled"
    assert client.delete(location).status_code == 409
    assert client.get(f"{location}/stream").status_code == 409


@pytest.mark.slow
def test_worker_crash_is_recovered(client):
    location = submit(client, program="G0 X1\n(standin crash)\n").headers["location"]
    job = wait(client, location, timeout=30)
    # the worker dies on every attempt: the job fails with a reason after the bounded retries
    assert job["state"] == "failed" and job["attempts"] == 3
    assert job["error"]["type"] == "Interrupted"
    assert submit(client).status_code == 202  # a new worker took over
    newest = client.get("/jobs?limit=1").json()["items"][0]["links"]["self"]
    assert wait(client, newest)["state"] == "succeeded"


def test_a_job_that_ignores_its_cancel_is_killed(tmp_path):
    with _client(tmp_path, workers=1, cancel_grace=0.5) as c:
        location = submit(c, program="(standin stubborn=60)\nG0 X1\n").headers["location"]
        wait(c, location, states=("running",))
        assert c.delete(location).status_code == 202
        began = time.monotonic()
        assert wait(c, location, timeout=10)["state"] == "cancelled"
        assert time.monotonic() - began < 5
        # the worker was replaced and takes the next job
        assert wait(c, submit(c).headers["location"], timeout=20)["state"] == "succeeded"


def test_a_check_that_overruns_is_refused_and_the_checker_replaced(tmp_path):
    with _client(tmp_path, workers=0, check_timeout=0.5) as c:
        began = time.monotonic()
        r = submit(c, program="(standin checkslow=30)\nG0 X1\n")
        assert r.status_code == 422 and r.json()["detail"]["type"] == "CheckTimeout"
        assert time.monotonic() - began < 5
        assert submit(c).status_code == 202  # a fresh checker process answers the next one
        r = submit(c, program="G0 X1\nG1 X2 $\n")
        assert r.status_code == 422 and r.json()["detail"]["line"] == 2


def test_listing_is_paged(client):
    page = client.get("/jobs", params={"limit": 2}).json()
    assert len(page["items"]) == 2 and page["total"] >= 2
    rest = client.get("/jobs", params={"limit": 200, "offset": 2}).json()
    ids = [j["id"] for j in page["items"] + rest["items"]]
    assert len(ids) == len(set(ids)) == page["total"]
    assert client.get("/jobs", params={"limit": 0}).status_code == 422
    assert client.get("/jobs", params={"state": "exploded"}).status_code == 422


def test_unknown_and_malformed_job_ids(client):
    assert client.get("/jobs/" + "A" * 22).status_code == 404
    for bad in ("..%2F..%2Fjobs.sqlite3", "x", "%00" * 20, "a" * 100):
        assert client.get(f"/jobs/{bad}").status_code in (404, 422)
        assert client.get(f"/jobs/{bad}/result.mcap").status_code in (404, 422)


@pytest.mark.parametrize("body", [
    {"machine": "demo-xy"},
    {"machine": "demo-xy", "program": 12},
    {"machine": ["demo-xy"], "program": "G0 X1"},
    {"machine": "demo-xy", "program": "G0 X1", "options": {"servo_rate": "fast"}},
    {"machine": "demo-xy", "program": "G0 X1", "options": {"servo_rate": 1e308}},
    {"machine": "demo-xy", "program": "G0 X1", "options": {"servo_rate": -1}},
    {"machine": "demo-xy", "program": "G0 X1", "options": {"servo_rate": 1e-300}},
    {"machine": "demo-xy", "program": "G0 X1", "options": {"servo_rate": True}},
    {"machine": "demo-xy", "program": "G0 X1", "options": {"feed_override": "2"}},
    {"machine": "demo-xy", "program": "G0 X1", "options": {"feed_override": 1e-6}},
    {"machine": "demo-xy", "program": "G0 X1", "options": {"origin": [1, 2]}},
    {"machine": "demo-xy", "program": "G0 X1", "options": {"shell": "rm -rf /"}},
    {"machine": "demo-xy", "program": "G0 X1", "program_name": "../../x"},
])
def test_malformed_jobs_are_422(client, body):
    r = client.post("/jobs", json=body)
    assert r.status_code == 422, r.text


def test_hostile_bodies(client):
    assert client.post("/jobs", content=b"{not json", headers={"content-type": "application/json"}
                       ).status_code == 422
    assert client.post("/jobs", content=b'{"machine": "demo-xy", "program": "G0 X1", "options": '
                       b'{"servo_rate": 1' + b"0" * 5000 + b"}}",
                       headers={"content-type": "application/json"}).status_code == 422
    assert client.post("/jobs", content=b"G0 X1", headers={"content-type": "text/plain"}).status_code == 415
    broken = {"content-type": "multipart/form-data; boundary=x"}
    assert client.post("/jobs", content=b"--x\r\n", headers=broken).status_code in (400, 422)


@pytest.mark.parametrize("kw", [
    {"files": [("program", ("p.ngc", b"G0 X1\n")), ("program", ("q.ngc", b"G0 X2\n"))]},
    {"data": {"program": "G0 X1\n"}, "files": {"machine": ("m", b"demo-xy")}},
    {"data": {"machine": "demo-xy", "program": "G0 X1\n"}, "files": {"options": ("o.json", b"{}")}},
    {"data": {"machine": "demo-xy", "options": "{{"}, "files": {"program": ("p.ngc", b"G0 X1\n")}},
    {"data": {"machine": "demo-xy", "options": "[1]"}, "files": {"program": ("p.ngc", b"G0 X1\n")}},
    {"data": {"machine": "demo-xy"}, "files": {"program": ("p.ngc", bytes(range(256)))}},
    {"data": {f"field{i}": "x" for i in range(10)}},
    {"data": {"machine": "demo-xy"}},
])
def test_hostile_forms_are_4xx(client, kw):
    r = client.post("/jobs", **kw)
    assert r.status_code in (400, 422), r.text


def test_url_encoded_form_and_undecodable_json(client):
    r = client.post("/jobs", data={"machine": "demo-xy", "program": PROGRAM})
    assert r.status_code == 202 and r.json()["program_name"] == "program.ngc"
    long = "G21 G90\n" + "G1 X1 F600\nG1 X0\n" * 5000 + "M2\n"  # 100 kB as a text field, under the limit
    r = client.post("/jobs", data={"machine": "demo-xy", "program": long})
    assert r.status_code == 202, r.text
    r = client.post("/jobs", content=b'{"machine": "\xff\xfe"}', headers={"content-type": "application/json"})
    assert r.status_code == 422
    secret = "G0 X1 (" + "x" * 50 + ")"
    r = client.post("/jobs", json={"machine": "demo-xy", "program": secret, "oops": 1})
    assert r.status_code == 422 and secret not in r.text  # rejected programs are not echoed


def test_kinematics_round_trip(client):
    rng = np.random.default_rng(1)
    poses = rng.uniform(-500, 500, size=(200, 2))
    ik = client.post("/kinematics/ik", json={"machine": "demo-xy", "poses": poses.tolist()})
    assert ik.status_code == 200 and ik.json()["joint_names"] == ["q1", "q2"]
    fk = client.post("/kinematics/fk", json={"machine": "demo-xy", "joints": ik.json()["joints"]})
    np.testing.assert_allclose(fk.json()["poses"], poses, atol=1e-9)


def test_kinematics_limits(client):
    def ik(poses):
        return client.post("/kinematics/ik", json={"machine": "demo-xy", "poses": poses})

    bad = ik([[0, 0], [2000, 0]])
    assert bad.status_code == 422 and bad.json()["detail"]["index"] == 1
    for poses in ([[0, 0, 0]], [[0, 0], [1]], [], [[0, 0]] * 10_001, [[1e300, 0]], [["1", None]],
                  [[True, 0]], [["1", 0]]):
        assert ik(poses).status_code == 422
    # numbers JSON can write but a float cannot hold, and NaN: a 422 naming the place, not a 500
    for text in ("1e999", "-1e999", "NaN", "Infinity"):
        for route, key in (("ik", "poses"), ("fk", "joints")):
            body = f'{{"machine": "demo-xy", "{key}": [[{text}, 0]]}}'
            r = client.post(f"/kinematics/{route}", content=body,
                            headers={"content-type": "application/json"})
            assert r.status_code == 422, (route, text, r.text)
            assert r.json()["detail"][0]["loc"][:2] == ["body", key]


def test_null_options_are_the_defaults(client):
    r = submit(client, options={"servo_rate": None, "feed_override": None, "margin": None})
    assert r.status_code == 202, r.text
    job = wait(client, r.headers["location"])
    assert job["state"] == "succeeded" and job["options"]["servo_rate"] == 1000.0
    assert job["options"]["feed_override"] == 1.0
    assert submit(client, options={"origin": [True, 0, 0]}).status_code == 422
    assert submit(client, options={"origin": [0, 0, "0"]}).status_code == 422


def test_stream_blocks_are_the_size_asked_across_stored_batches(client):
    location = submit(client, program="G0 X10 Y5\nG1 X300 F100\n").headers["location"]  # 2.9 s: 3 batches
    wait(client, location)
    for block in (1500, 300, 1000, 7):
        r = client.get(f"{location}/stream", params={"block": block, "from": 17})
        sizes = [len(json.loads(line)["t"]) for line in r.text.splitlines()[1:-1]]
        assert sizes[:-1] == [block] * (len(sizes) - 1) and 0 < sizes[-1] <= block, (block, sizes[:5])
        assert sum(sizes) > 2500


def test_full_queue_answers_429(idle):
    codes = [submit(idle).status_code for _ in range(5)]
    assert codes == [202, 202, 202, 429, 429]
    queued = idle.get("/jobs", params={"state": "queued"}).json()["items"]
    r = idle.delete(queued[0]["links"]["self"])
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    assert submit(idle).status_code == 202
    assert idle.get(f"{queued[1]['links']['self']}/result.csv").status_code == 409


def test_oversized_bodies_answer_413(idle):
    big = "G0 X1\n" * 1000  # 6 kB > 4 kB
    assert submit(idle, program=big).status_code == 413
    r = idle.post("/jobs", data={"machine": "demo-xy"}, files={"program": ("p.ngc", big.encode())})
    assert r.status_code == 413

    def chunks():  # no Content-Length: the limit holds while reading
        for _ in range(100):
            yield b"G0 X1\n" * 20

    r = idle.post("/jobs", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_api_key(tmp_path):
    with _client(tmp_path, workers=0, api_key=KEY) as c:
        assert submit(c).status_code == 401
        assert c.post("/jobs", json={"machine": "demo-xy", "program": "G0 X1"},
                      headers={"X-API-Key": "wrong"}).status_code == 401
        assert c.post("/jobs", json={"machine": "demo-xy", "program": "G0 X1"},
                      headers={"X-API-Key": "ünïcode".encode()}).status_code == 401
        r = c.post("/jobs", json={"machine": "demo-xy", "program": "G0 X1"}, headers={"X-API-Key": KEY})
        assert r.status_code == 202
        location = r.headers["location"]
        assert c.get(location).status_code == 200  # reading needs no key
        assert c.delete(location).status_code == 401
        assert c.post("/kinematics/ik", json={"machine": "demo-xy", "poses": [[0, 0]]}).status_code == 401
        assert c.delete(location, headers={"X-API-Key": KEY}).status_code == 200


def test_one_server_per_data_folder(tmp_path):
    with _client(tmp_path, workers=0):
        with pytest.raises(Exception, match="another server"):
            with _client(tmp_path, workers=0):
                pass


def test_removed_result_file_answers_410(client):
    location = submit(client).headers["location"]
    job = wait(client, location)
    s = client.app.state.s
    (s.results / job["id"] / s.store.get(job["id"]).result).unlink()
    assert client.get(f"{location}/result.mcap").status_code == 410
    assert client.get(f"{location}/stream").status_code == 410


def test_serve_command_errors_are_clean(tmp_path, capsys):
    assert main(["serve", "--port", "70000", "--data-dir", str(tmp_path)]) == 2
    (tmp_path / "file").write_text("x")
    assert main(["serve", "--data-dir", str(tmp_path / "file" / "sub")]) == 2
    with _client(tmp_path / "busy", workers=0):
        assert main(["serve", "--data-dir", str(tmp_path / "busy")]) == 2
    err = capsys.readouterr().err
    assert "not a TCP port" in err and "cannot use as data folder" in err and "another server" in err
    assert "Traceback" not in err


@pytest.mark.parametrize(("filename", "label"), [
    ("é.ngc", "program.ngc"), ("../../../etc/passwd", "passwd"), (".bashrc", "bashrc"),
    ("a b.ngc", "a_b.ngc"), (None, "program.ngc"), ("..", "program.ngc"), ("C:\\cam\\part 1.nc", "part_1.nc"),
    ("x" * 100 + ".ngc", "x" * 60 + ".ngc"), ("é." + "a" * 62, "m." + "a" * 62),
])
def test_upload_labels_keep_a_name_and_the_extension(filename, label):
    from modpkm_cnc.service.app import _safe_name

    assert _safe_name(filename) == label
