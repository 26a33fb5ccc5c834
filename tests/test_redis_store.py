"""The Redis job store against a real redis-server: the same life cycle as the SQLite store, owner
tokens, heartbeats, the reaper and the attempt limit."""

from __future__ import annotations

import time

import pytest
from redis_support import RedisServer

from modpkm_cnc.service.store import QueueFull


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = RedisServer(tmp_path_factory.mktemp("redis")).start()
    yield srv
    srv.stop()


@pytest.fixture
def store(server):
    from modpkm_cnc.service.redis_store import RedisJobStore

    s = RedisJobStore(server.url, prefix="t:", stale=0.4)
    s.redis.flushdb()
    return s


def _submit(store, n=1, max_queue=100):
    return [store.submit("biglide3", f"p{i}.ngc", f"G0 X{i}\n", {"servo_rate": 500.0}, max_queue)
            for i in range(n)]


def test_submit_get_page_and_counts(store):
    jobs = _submit(store, 3)
    got = store.get(jobs[0].id, with_program=True)
    assert (got.state, got.machine, got.program, got.options, got.attempts) == \
        ("queued", "biglide3", "G0 X0\n", {"servo_rate": 500.0}, 0)
    assert store.get(jobs[0].id).program is None and store.get("nope") is None
    page, total = store.page(limit=2)
    assert total == 3 and [j.id for j in page] == [jobs[2].id, jobs[1].id]  # newest first
    assert [j.id for j in store.page(limit=2, offset=2)[0]] == [jobs[0].id]
    assert store.counts()["queued"] == 3 and store.page(state="running") == ([], 0)


def test_a_full_queue_refuses(store):
    _submit(store, 2, max_queue=2)
    with pytest.raises(QueueFull, match="2 jobs waiting"):
        _submit(store, 1, max_queue=2)


def test_claim_progress_finish_with_owner_tokens(store):
    (job,) = _submit(store)
    what, mine = store.claim(job.id, 4242, 3)
    assert what == "claimed" and mine.state == "running" and mine.attempts == 1 and mine.program == "G0 X0\n"
    assert store.claim(job.id, 1, 3) == ("busy", None)  # its worker is alive
    store.report_progress(mine, "plan", {"interpret": 1.0, "plan": 0.5})
    assert store.get(job.id).progress == {"interpret": 1.0, "plan": 0.5} and not store.should_stop(mine)
    assert store.finish(mine, "succeeded", summary={"samples": 10}, result="x.mcap")
    done = store.get(job.id)
    assert (done.state, done.summary, done.result) == ("succeeded", {"samples": 10}, "x.mcap")
    assert done.finished >= done.started >= done.created
    assert not store.finish(mine, "failed")  # ended: nothing changes it any more
    assert store.claim(job.id, 1, 3) == ("succeeded", None)
    assert store.counts()["succeeded"] == 1 and store.counts()["running"] == 0


def test_a_lost_worker_gives_the_job_back_and_its_token_is_void(store):
    (job,) = _submit(store)
    _, first = store.claim(job.id, 1, 3)
    time.sleep(0.5)  # no heartbeat: the worker is lost
    assert store.reap(3) == [job.id] and store.get(job.id).state == "queued"
    _, second = store.claim(job.id, 2, 3)
    assert second.attempts == 2 and store.should_stop(first) and not store.should_stop(second)
    assert not store.heartbeat(first) and store.heartbeat(second)
    store.report_progress(first, "plan", {"plan": 0.9})  # ignored: not the owner
    assert store.get(job.id).progress == {}
    assert not store.finish(first, "succeeded") and store.finish(second, "succeeded")


def test_heartbeats_keep_a_long_job_its_own(store):
    (job,) = _submit(store)
    _, mine = store.claim(job.id, 1, 3)
    for _ in range(6):
        time.sleep(0.15)
        assert store.heartbeat(mine)
        assert store.reap(3) == [] and store.claim(job.id, 2, 3)[0] == "busy"


def test_a_job_that_keeps_losing_its_worker_ends_failed(store):
    (job,) = _submit(store)
    for attempt in (1, 2, 3):
        what, mine = store.claim(job.id, attempt, 3)
        assert what == "claimed" and mine.attempts == attempt
        time.sleep(0.5)
        assert store.reap(3) == ([job.id] if attempt < 3 else [])
    end = store.get(job.id)
    assert end.state == "failed" and end.error["type"] == "Interrupted" and "3 times" in end.error["message"]


def test_a_redelivered_message_takes_over_a_stale_job_itself(store):
    (job,) = _submit(store)
    store.claim(job.id, 1, 2)
    time.sleep(0.5)
    what, again = store.claim(job.id, 2, 2)  # before the reaper came by
    assert what == "claimed" and again.attempts == 2
    time.sleep(0.5)
    assert store.claim(job.id, 3, 2) == ("failed", None)


def test_cancel_queued_at_once_running_by_flag(store):
    queued, running = _submit(store, 2)
    assert store.request_cancel(queued.id).state == "cancelled"
    assert store.claim(queued.id, 1, 3) == ("cancelled", None)
    _, mine = store.claim(running.id, 1, 3)
    after = store.request_cancel(running.id)
    assert after.state == "running" and after.cancel_requested is not None and store.should_stop(mine)
    assert store.finish(mine, "cancelled") and store.get(running.id).state == "cancelled"


def test_a_lost_worker_of_a_cancelled_job_ends_it_cancelled(store):
    (job,) = _submit(store)
    store.claim(job.id, 1, 3)
    store.request_cancel(job.id)
    time.sleep(0.5)
    assert store.reap(3) == [] and store.get(job.id).state == "cancelled"
