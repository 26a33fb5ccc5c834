"""The job store and the job runner, without HTTP and without worker processes."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from modpkm_cnc.output import read_joint_stream
from modpkm_cnc.service.jobs import clean_results, run_job
from modpkm_cnc.service.standin import StandInPipeline
from modpkm_cnc.service.store import JobStore, QueueFull

PROGRAM = "G0 X10 Y5\nG1 X20 F100\n"


@pytest.fixture
def store(tmp_path):
    return JobStore(tmp_path / "jobs.sqlite3")


def _submit(store, program=PROGRAM, max_queue=100):
    return store.submit("demo-xy", "p.ngc", program, {"servo_rate": 1000.0}, max_queue)


def test_submit_is_durable_and_ids_are_unguessable(store, tmp_path):
    ids = {_submit(store).id for _ in range(50)}
    assert len(ids) == 50 and all(len(i) >= 20 for i in ids)
    again = JobStore(tmp_path / "jobs.sqlite3")  # a fresh connection sees every committed job
    assert again.counts()["queued"] == 50
    job = again.get(next(iter(ids)), with_program=True)
    assert job.program == PROGRAM and job.options == {"servo_rate": 1000.0} and job.state == "queued"


def test_queue_limit(store):
    for _ in range(3):
        _submit(store, max_queue=3)
    with pytest.raises(QueueFull):
        _submit(store, max_queue=3)
    store.claim(1)  # a running job no longer waits
    _submit(store, max_queue=3)


def test_claim_is_fifo_and_exclusive(store):
    submitted = [_submit(store).id for _ in range(40)]
    claimed: list[str] = []
    lock = threading.Lock()

    def worker(pid):
        while (job := store.claim(pid)) is not None:
            with lock:
                claimed.append(job.id)

    threads = [threading.Thread(target=worker, args=(pid,)) for pid in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(claimed) == sorted(submitted)  # each job exactly once
    assert store.counts()["running"] == 40


def test_claim_order(store):
    first, second = _submit(store), _submit(store)
    assert store.claim(1).id == first.id and store.claim(1).id == second.id
    assert store.claim(1) is None


def test_owner_token_guards_a_requeued_job(store):
    _submit(store)
    stale = store.claim(1)
    assert store.recover(3) == 1  # the server restarted: the job waits again
    fresh = store.claim(2)
    assert fresh.id == stale.id and fresh.attempts == 2 and fresh.owner != stale.owner
    assert store.should_stop(stale) and not store.should_stop(fresh)
    assert not store.finish(stale, "succeeded", result="x.mcap")  # the straggler cannot end it
    store.report_progress(stale, "plan", {"plan": 0.5})
    assert store.get(fresh.id).progress == {}
    assert store.finish(fresh, "failed", error={"type": "X", "message": "m"})
    assert store.get(fresh.id).state == "failed"


def test_recover_bounded_retries_and_cancel(store):
    a, b, c = _submit(store), _submit(store), _submit(store)
    for _ in range(3):
        store.claim(7)
    store.request_cancel(c.id)
    # a and b have one attempt; with max_attempts=1 they fail, c was being cancelled
    assert store.recover(1, reason="crash") == 3
    assert store.get(a.id).state == "failed" and store.get(a.id).error["message"] == "crash"
    assert store.get(c.id).state == "cancelled"
    d = _submit(store)
    store.claim(8)
    store.claim(9)  # nothing left
    assert store.recover(3, worker_pid=9) == 0  # only the dead worker's jobs
    assert store.recover(3, worker_pid=8) == 1 and store.get(d.id).state == "queued"
    assert store.get(b.id).state == "failed"


def test_request_cancel(store):
    queued = _submit(store)
    assert store.request_cancel(queued.id).state == "cancelled"
    running = _submit(store)
    job = store.claim(1)
    after = store.request_cancel(running.id)
    assert after.state == "running" and after.cancel_requested is not None
    assert store.should_stop(job)
    assert store.request_cancel("nope") is None


def test_page(store):
    ids = [_submit(store).id for _ in range(7)]
    items, total = store.page(limit=3, offset=0)
    assert total == 7 and [j.id for j in items] == ids[::-1][:3]
    items, _ = store.page(limit=3, offset=6)
    assert [j.id for j in items] == [ids[0]]
    store.request_cancel(ids[2])
    items, total = store.page(state="cancelled")
    assert total == 1 and items[0].id == ids[2]


def _run(store, tmp_path, program):
    job_id = _submit(store, program).id
    job = store.claim(1)
    run_job(store, StandInPipeline(), job, tmp_path / "results")
    return store.get(job_id)


def test_run_job_success_writes_the_result_named_by_the_store(store, tmp_path):
    job = _run(store, tmp_path, PROGRAM)
    assert job.state == "succeeded" and job.progress["write"] == 1.0
    stream = read_joint_stream(tmp_path / "results" / job.id / job.result)
    assert job.summary["samples"] == len(stream.t) > 10
    # the stand-in's joints are the axes + 100 mm; its last point is X20 Y5
    np.testing.assert_allclose(stream.q[-1], [120.0, 105.0])
    assert list((tmp_path / "results" / job.id).iterdir()) == [tmp_path / "results" / job.id / job.result]


def test_run_job_failure_carries_the_line(store, tmp_path):
    job = _run(store, tmp_path, "G0 X1\n(standin fail)\n")
    assert job.state == "failed" and job.result is None
    assert job.error["type"] == "PlanningError" and job.error["line"] == 2 and job.error["file"] == "p.ngc"
    assert not (tmp_path / "results" / job.id).exists()  # no output, not even an empty folder


def test_run_job_honours_cancel(store, tmp_path):
    job_id = _submit(store, "(standin seconds=30)\nG0 X1\n").id
    job = store.claim(1)
    timer = threading.Timer(0.3, store.request_cancel, args=(job_id,))
    timer.start()
    run_job(store, StandInPipeline(), job, tmp_path / "results")
    assert store.get(job_id).state == "cancelled"


def test_run_job_stops_when_its_parent_is_gone(store, tmp_path):
    job_id = _submit(store, "(standin seconds=30)\nG0 X1\n").id
    job = store.claim(1)
    assert not run_job(store, StandInPipeline(), job, tmp_path / "results", alive=lambda: False)
    assert store.get(job_id).state == "running"  # left for the next server to re-queue
    store.recover(3)
    assert store.get(job_id).state == "queued"


def test_clean_results_keeps_only_named_results(store, tmp_path):
    job = _run(store, tmp_path, PROGRAM)
    results = tmp_path / "results"
    (results / job.id / ".partial.mcap.part").write_bytes(b"half")
    (results / "orphan").mkdir()
    (results / "orphan" / "x.mcap").write_bytes(b"x")
    clean_results(store, results)
    assert sorted(p.relative_to(results).as_posix() for p in results.rglob("*")) == \
        sorted([job.id, f"{job.id}/{job.result}"])


def _stream_file(path, t, batch_size=1000, rate=1000.0):
    """Samples at ``t`` = k / ``rate``."""
    from modpkm_cnc.output import JointStreamWriter

    q = np.column_stack([t * 10, -t])
    with JointStreamWriter(path, ("q1", "q2"), rate, batch_size=batch_size) as w:
        w.write(q, q, q)
        w.finish()
    return q


@pytest.mark.parametrize("warp", [False, True])
def test_iter_samples_resumes_at_any_index(tmp_path, warp):
    from modpkm_cnc.service.pipeline import iter_samples

    n = 35_000
    rate = 3000.0 if warp else 1000.0  # warp: a faster clock than the seek assumes, it lands past
    t = np.arange(n) / rate            # ``start`` and must fall back
    q = _stream_file(tmp_path / "s.mcap", t, batch_size=700, rate=rate)
    for start in (0, 1, 699, 700, 12_345, 20_000, n - 1, n, n + 10):
        blocks = list(iter_samples(tmp_path / "s.mcap", start, 1000.0))
        got_t = np.concatenate([b[1] for b in blocks]) if blocks else np.empty(0)
        np.testing.assert_array_equal(got_t, t[start:])
        if blocks:
            assert blocks[0][0] == start
            np.testing.assert_array_equal(np.concatenate([b[2] for b in blocks]), q[start:])
