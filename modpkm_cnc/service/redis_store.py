"""The job store of the distributed backend: the same jobs as :mod:`~modpkm_cnc.service.store`, in Redis.

Every host (API servers, worker hosts) sees the same store. A job is a hash ``<prefix>job:<id>``; the
sorted sets ``<prefix>jobs`` and ``<prefix>state:<state>`` (score = submission number) give the pages
and the counts. Each state change is one Lua script, so it is atomic across hosts, and times come from
the Redis server's clock (hosts' clocks may disagree).

A running job carries its worker's ``owner`` token and a ``heartbeat`` the worker refreshes; a job whose
heartbeat has gone stale lost its worker (host gone, process killed) and :meth:`RedisJobStore.reap` gives
it back to the queue, or ends it as failed after ``max_attempts``. The Celery message of a job is only a
wake-up call: whatever Celery delivers twice, the store decides who runs what.
"""

from __future__ import annotations

import json
import logging
import secrets
import time
from collections.abc import Mapping
from typing import Any

import redis

from modpkm_cnc.service.store import STATES, TERMINAL, Job, QueueFull

log = logging.getLogger("modpkm_cnc.service")
FINISH_PATIENCE = 300.0  # s a finished job waits for Redis to come back to record its end

_LIB = """
local P = ARGV[1]
local function now()
  local t = redis.call('TIME')
  return tonumber(t[1]) + tonumber(t[2]) / 1e6
end
local function move(id, from, to)
  local seq = redis.call('HGET', P .. 'job:' .. id, 'seq')
  redis.call('ZREM', P .. 'state:' .. from, id)
  redis.call('ZADD', P .. 'state:' .. to, seq, id)
  redis.call('HSET', P .. 'job:' .. id, 'state', to)
end
local function fail(id, message)
  local k = P .. 'job:' .. id
  redis.call('HSET', k, 'finished', now(), 'error',
             cjson.encode({type = 'Interrupted', message = message}))
  redis.call('HDEL', k, 'owner')
  move(id, 'running', 'failed')
end
local function lost(id, max_attempts)
  -- a running job whose worker is gone: 'cancelled' | 'failed' | 'requeue'
  local k = P .. 'job:' .. id
  local j = redis.call('HMGET', k, 'attempts', 'cancel_requested')
  if j[2] then
    redis.call('HSET', k, 'finished', now())
    redis.call('HDEL', k, 'owner')
    move(id, 'running', 'cancelled')
    return 'cancelled'
  end
  if tonumber(j[1]) >= max_attempts then
    fail(id, 'the worker was lost during the job, ' .. j[1] .. ' times')
    return 'failed'
  end
  return 'requeue'
end
"""

_SUBMIT = _LIB + """
local id, max_queue = ARGV[2], tonumber(ARGV[7])
local waiting = redis.call('ZCARD', P .. 'state:queued')
if waiting >= max_queue then return -1 - waiting end
local seq = redis.call('INCR', P .. 'seq')
redis.call('HSET', P .. 'job:' .. id, 'id', id, 'state', 'queued', 'machine', ARGV[3],
           'program_name', ARGV[4], 'program', ARGV[5], 'options', ARGV[6], 'created', now(),
           'attempts', 0, 'progress', '{}', 'seq', seq)
redis.call('ZADD', P .. 'jobs', seq, id)
redis.call('ZADD', P .. 'state:queued', seq, id)
return seq
"""

_CLAIM = _LIB + """
local id, owner, pid = ARGV[2], ARGV[3], ARGV[4]
local max_attempts, stale = tonumber(ARGV[5]), tonumber(ARGV[6])
local k = P .. 'job:' .. id
local j = redis.call('HMGET', k, 'state', 'heartbeat')
if not j[1] then return 'gone' end
if j[1] == 'running' then
  if now() - tonumber(j[2] or 0) < stale then return 'busy' end
  local what = lost(id, max_attempts)
  if what ~= 'requeue' then return what end
  move(id, 'running', 'queued')
elseif j[1] ~= 'queued' then
  return j[1]
end
local t = now()
redis.call('HINCRBY', k, 'attempts', 1)
redis.call('HSET', k, 'owner', owner, 'worker_pid', pid, 'started', t, 'heartbeat', t, 'progress', '{}')
redis.call('HDEL', k, 'stage')
move(id, 'queued', 'running')
return 'claimed'
"""

_REAP = _LIB + """
local max_attempts, stale = tonumber(ARGV[2]), tonumber(ARGV[3])
local t, requeued = now(), {}
for _, id in ipairs(redis.call('ZRANGE', P .. 'state:running', 0, -1)) do
  local hb = tonumber(redis.call('HGET', P .. 'job:' .. id, 'heartbeat') or 0)
  if t - hb >= stale and lost(id, max_attempts) == 'requeue' then
    redis.call('HDEL', P .. 'job:' .. id, 'owner', 'worker_pid')
    move(id, 'running', 'queued')
    table.insert(requeued, id)
  end
end
return requeued
"""

_OWNED = """
local k = P .. 'job:' .. ARGV[2]
local j = redis.call('HMGET', k, 'owner', 'state')
if j[1] ~= ARGV[3] or j[2] ~= 'running' then return 0 end
"""

_PROGRESS = _LIB + _OWNED + """
redis.call('HSET', k, 'stage', ARGV[4], 'progress', ARGV[5], 'heartbeat', now())
return 1
"""

_HEARTBEAT = _LIB + _OWNED + """
redis.call('HSET', k, 'heartbeat', now())
return 1
"""

_FINISH = _LIB + _OWNED + """
redis.call('HSET', k, 'finished', now())
for i = 5, #ARGV, 2 do redis.call('HSET', k, ARGV[i], ARGV[i + 1]) end
move(ARGV[2], 'running', ARGV[4])
return 1
"""

_CANCEL = _LIB + """
local k = P .. 'job:' .. ARGV[2]
local j = redis.call('HMGET', k, 'state', 'cancel_requested')
if j[1] == 'queued' then
  redis.call('HSET', k, 'finished', now())
  move(ARGV[2], 'queued', 'cancelled')
elseif j[1] == 'running' and not j[2] then
  redis.call('HSET', k, 'cancel_requested', now())
end
return 1
"""

_FLOATS = ("created", "started", "finished", "cancel_requested")
_JSON = ("options", "progress", "summary", "error")


def _job(h: Mapping[str, str], with_program: bool) -> Job:
    def num(key: str, kind=float):
        return kind(h[key]) if key in h else None

    return Job(
        id=h["id"], state=h["state"], machine=h["machine"], program_name=h["program_name"],
        options=json.loads(h["options"]), **{k: num(k) for k in _FLOATS}, attempts=int(h["attempts"]),
        owner=h.get("owner"), worker_pid=num("worker_pid", int), stage=h.get("stage"),
        progress=json.loads(h.get("progress", "{}")),
        summary=json.loads(h["summary"]) if "summary" in h else None,
        error=json.loads(h["error"]) if "error" in h else None, result=h.get("result"),
        program=h.get("program") if with_program else None,
    )


class RedisJobStore:
    """The :class:`~modpkm_cnc.service.store.JobStore` interface over Redis at ``url``.

    ``stale``: s without a heartbeat after which a running job's worker counts as lost.
    """

    def __init__(self, url: str, *, prefix: str = "modpkm:", stale: float = 30.0) -> None:
        self.url, self.prefix, self.stale = url, prefix, stale
        self.redis = redis.Redis.from_url(url, decode_responses=True, socket_timeout=10,
                                          socket_connect_timeout=5, health_check_interval=30)
        scripts = {"submit": _SUBMIT, "claim": _CLAIM, "reap": _REAP, "progress": _PROGRESS,
                   "heartbeat": _HEARTBEAT, "finish": _FINISH, "cancel": _CANCEL}
        self._scripts = {name: self.redis.register_script(code) for name, code in scripts.items()}

    def _run(self, name: str, *args: Any) -> Any:
        return self._scripts[name](args=[self.prefix, *args])

    # --- the API side -------------------------------------------------------------------------------

    def submit(self, machine: str, program_name: str, program: str, options: Mapping[str, Any],
               max_queue: int) -> Job:
        job_id = secrets.token_urlsafe(16)
        seq = self._run("submit", job_id, machine, program_name, program, json.dumps(dict(options)),
                        max_queue)
        if seq < 0:
            raise QueueFull(f"the queue is full ({-1 - seq} jobs waiting)")
        job = self.get(job_id)
        assert job is not None
        return job

    def get(self, job_id: str, *, with_program: bool = False) -> Job | None:
        h = self.redis.hgetall(self.prefix + "job:" + job_id)
        return _job(h, with_program) if h else None

    def page(self, *, state: str | None = None, limit: int = 50, offset: int = 0) -> tuple[list[Job], int]:
        """Newest first; also the total count of the selection."""
        key = self.prefix + (f"state:{state}" if state else "jobs")
        ids = self.redis.zrevrange(key, offset, offset + limit - 1)
        pipe = self.redis.pipeline(transaction=False)
        for job_id in ids:
            pipe.hgetall(self.prefix + "job:" + job_id)
        jobs = [_job(h, False) for h in pipe.execute() if h]
        return jobs, int(self.redis.zcard(key))

    def counts(self) -> dict[str, int]:
        pipe = self.redis.pipeline(transaction=False)
        for s in STATES:
            pipe.zcard(self.prefix + f"state:{s}")
        return dict(zip(STATES, map(int, pipe.execute()), strict=True))

    def request_cancel(self, job_id: str) -> Job | None:
        self._run("cancel", job_id)
        return self.get(job_id)

    def reap(self, max_attempts: int) -> list[str]:
        """Running jobs whose worker is lost: re-queued (their ids, to dispatch again), or ended as
        cancelled (a cancel was requested) or failed (``max_attempts`` reached)."""
        return list(self._run("reap", max_attempts, self.stale))

    # --- the worker side ----------------------------------------------------------------------------

    def claim(self, job_id: str, worker_pid: int, max_attempts: int) -> tuple[str, Job | None]:
        """Take the job: ``("claimed", job)`` with a fresh owner token; otherwise why not and None:
        ``"busy"`` (its worker is alive), ``"gone"``, or the state it ended in (perhaps just now, as
        the last of ``max_attempts`` lost attempts)."""
        owner = secrets.token_hex(8)
        what = self._run("claim", job_id, owner, worker_pid, max_attempts, self.stale)
        return what, (self.get(job_id, with_program=True) if what == "claimed" else None)

    # A worker keeps working through a restart of Redis: progress is skipped, the end is retried.

    def report_progress(self, job: Job, stage: str, progress: Mapping[str, float]) -> None:
        try:
            self._run("progress", job.id, job.owner, stage, json.dumps(dict(progress)))
        except redis.ConnectionError as exc:
            log.warning("job %s: progress not recorded: %s", job.id, exc)

    def heartbeat(self, job: Job) -> bool:
        """Refresh the job's heartbeat; False if the job is no longer this worker's."""
        return bool(self._run("heartbeat", job.id, job.owner))

    def should_stop(self, job: Job) -> bool:
        try:
            owner, state, cancel = self.redis.hmget(self.prefix + "job:" + job.id,
                                                    "owner", "state", "cancel_requested")
        except redis.ConnectionError:
            return False  # asked again a moment later
        return owner != job.owner or state != "running" or cancel is not None

    def finish(self, job: Job, state: str, *, summary: Mapping[str, Any] | None = None,
               error: Mapping[str, Any] | None = None, result: str | None = None) -> bool:
        assert state in TERMINAL
        fields: list[str] = []
        for key, value in (("summary", summary), ("error", error)):
            if value is not None:
                fields += [key, json.dumps(value)]
        if result is not None:
            fields += ["result", result]
        deadline, wait = time.monotonic() + FINISH_PATIENCE, 0.5
        while True:
            try:
                return bool(self._run("finish", job.id, job.owner, state, *fields))
            except redis.ConnectionError as exc:
                if time.monotonic() > deadline:
                    raise
                log.warning("job %s: end not recorded yet (%s): retrying", job.id, exc)
                time.sleep(wait)
                wait = min(2 * wait, 5.0)

    def ping(self) -> None:
        self.redis.ping()
