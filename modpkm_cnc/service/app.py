"""The REST job service: FastAPI application over the job store and the worker pool.

Requests only ever name catalog machines and job ids; files are opened only under the data folder, by
names the service made itself. CPU-bound work runs in other processes: ``post`` in the worker pool
(:mod:`~modpkm_cnc.service.jobs`), the G-code check before queueing in the checker
(:mod:`~modpkm_cnc.service.checker`); the API process keeps the store reads, the streams and the
(bounded) kinematics batches, in its thread pool.
"""

from __future__ import annotations

import asyncio
import fcntl
import json
import logging
import re
import secrets
import time
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Query, Request, Security
from fastapi import Path as PathParam
from fastapi.concurrency import iterate_in_threadpool, run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from fastapi.security import APIKeyHeader
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from modpkm_cnc import __version__
from modpkm_cnc.errors import KinematicsError, ModpkmError
from modpkm_cnc.service.checker import Checker, CheckerUnavailable
from modpkm_cnc.service.jobs import WorkerConfig, WorkerPool, clean_results, error_info
from modpkm_cnc.service.models import (
    FkOut,
    HealthOut,
    IkOut,
    JobId,
    JobIn,
    JobOut,
    JobPage,
    JointsIn,
    MachineOut,
    Name,
    PosesIn,
    PostOptionsIn,
    State,
)
from modpkm_cnc.service.pipeline import Pipeline, iter_samples, load_pipeline
from modpkm_cnc.service.results import FolderResults
from modpkm_cnc.service.store import TERMINAL, Job, JobStore, QueueFull

log = logging.getLogger("modpkm_cnc.service")

EVENT_POLL = 0.25  # s between store reads of an events stream
KEEPALIVE = 15.0  # s between SSE comments while nothing changes


@dataclass(frozen=True)
class Settings:
    """Server configuration (CLI options and ``MODPKM_API_KEY``)."""

    data_dir: Path = Path("modpkm-data")
    workers: int = 1
    max_queue: int = 100  # waiting jobs; one more answers 429
    max_body: int = 16 * 1024 * 1024  # bytes per request body; more answers 413
    api_key: str | None = None  # required in X-API-Key on every mutating request when set
    pipeline: str | None = None  # "module:attribute" of a stand-in pipeline; None = the real one
    max_attempts: int = 3  # runs of a job interrupted by crashes before it fails
    cancel_grace: float = 10.0  # s a running job has to honour a cancel before its worker is killed
    checks: int = 1  # checker processes (G-code checks before queueing)
    check_timeout: float = 30.0  # s a check may take before it is killed and the job refused
    poll: float = 0.1  # s between queue polls of an idle worker
    planners: int = 1  # processes planning the runs of one job (embedded backend)
    backend: Literal["embedded", "celery"] = "embedded"
    broker: str | None = None  # celery: the Redis URL (broker, results and job store)
    stale: float = 30.0  # celery: s without a heartbeat before a running job's worker counts as lost


@dataclass(frozen=True)
class _State:
    """What the routes share, made by the lifespan."""

    settings: Settings
    store: JobStore
    pipeline: Pipeline
    results: Path
    pool: WorkerPool | None
    checker: Checker
    dispatch: Callable[[str], None] = lambda job_id: None  # wakes a worker for a queued job
    workers: Callable[[], int] = lambda: 0  # workers (embedded) or worker hosts (celery) alive


def lock_data_dir(data_dir: Path):
    """Create the data folder and hold an exclusive lock on it (one server per folder; the kernel
    releases it when the process dies). Returns the open lock file; close it to release."""
    try:
        (data_dir / "results").mkdir(parents=True, exist_ok=True)
        f = open(data_dir / "server.lock", "w")  # noqa: SIM115 - held for the server's lifetime
    except OSError as exc:
        raise ModpkmError(f"{data_dir}: cannot use as data folder: {exc.strerror or exc}") from None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise ModpkmError(f"{data_dir}: another server is using this data folder") from None
    return f


def create_app(settings: Settings | None = None) -> FastAPI:
    """The application; the store, recovery and the workers start with its lifespan."""
    settings = settings or Settings()

    if settings.backend == "celery":
        return _create(settings, _celery_lifespan(settings))

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        data = settings.data_dir
        lock = lock_data_dir(data)
        pool = checker = None
        try:
            pipeline = load_pipeline(settings.pipeline)
            await run_in_threadpool(pipeline.machines)  # read the catalog before the first request
            checker = Checker(settings.pipeline, settings.checks, settings.check_timeout)
            store = JobStore(data / "jobs.sqlite3")
            n = store.recover(settings.max_attempts, reason="the server stopped during the job")
            if n:
                log.warning("recovered %d interrupted job(s)", n)
            clean_results(store, data / "results")
            if settings.workers > 0:
                config = WorkerConfig(str(store.path), str(data / "results"), settings.pipeline,
                                      poll=settings.poll, planners=settings.planners)
                pool = WorkerPool(store, config, settings.workers, max_attempts=settings.max_attempts,
                                  cancel_grace=settings.cancel_grace)
                pool.start()
            app.state.s = _State(settings, store, pipeline, data / "results", pool, checker,
                                 workers=pool.alive if pool else lambda: 0)
            yield
        finally:
            if pool is not None:
                pool.stop()
            if checker is not None:
                checker.close()
            lock.close()

    return _create(settings, lifespan)


def _create(settings: Settings, lifespan) -> FastAPI:
    app = FastAPI(
        title="modpkm-cnc", version=__version__, lifespan=lifespan, max_body_size=settings.max_body,
        description="Jobs of the modpkm-cnc postprocessor: G-code + machine -> servo-rate joint setpoints.",
    )
    _routes(app)
    _document_job_body(app)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes each bad input back, and a non-finite number (1e999, NaN) in it
        # cannot be encoded: a 500 instead of the 422. The location and the message say enough.
        errors = [{k: v for k, v in e.items() if k not in ("input", "ctx", "url")} for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)
    if settings.backend == "celery":
        import redis

        @app.exception_handler(redis.ConnectionError)
        async def broker_down(request: Request, exc: Exception) -> JSONResponse:
            return JSONResponse({"detail": "the job store (Redis) is not reachable; try again"},
                                status_code=503, headers={"Retry-After": "5"})
    return app


def _celery_lifespan(settings: Settings):
    """The distributed backend: jobs in Redis, run by ``modpkm-cnc worker`` hosts (no local workers);
    results in the shared ``<data dir>/results``."""
    from modpkm_cnc.service import distributed

    if not settings.broker:
        raise ModpkmError("the celery backend needs a broker URL (--broker redis://HOST:PORT/DB)")
    config = distributed.Config(broker=settings.broker, data_dir=settings.data_dir,
                                pipeline=settings.pipeline, max_attempts=settings.max_attempts,
                                stale=settings.stale)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        distributed.configure(config)
        try:
            config.results.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ModpkmError(f"{config.data_dir}: cannot use as data folder: {exc.strerror or exc}") \
                from None
        store = config.store()
        try:
            await run_in_threadpool(store.ping)
        except Exception as exc:
            raise ModpkmError(f"cannot reach the broker at {settings.broker}: {exc}") from None
        pipeline = load_pipeline(settings.pipeline)
        await run_in_threadpool(pipeline.machines)
        checker = Checker(settings.pipeline, settings.checks, settings.check_timeout)
        reaper = distributed.Reaper(store, settings.max_attempts, every=max(0.5, settings.stale / 3))
        reaper.start()
        try:
            app.state.s = _State(settings, store, pipeline, config.results, None, checker,  # type: ignore[arg-type]
                                 dispatch=distributed.dispatch,
                                 workers=lambda: distributed.worker_hosts(store))
            yield
        finally:
            reaper.stop()
            checker.close()

    return lifespan


async def _state(request: Request) -> _State:  # async: no thread-pool hop for a lookup
    return request.app.state.s


St = Annotated[_State, Depends(_state)]
_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="set by MODPKM_API_KEY")


async def require_key(s: St, key: Annotated[str | None, Security(_key_header)]) -> None:
    """Mutating requests carry the configured API key (compared in constant time)."""
    expected = s.settings.api_key
    if expected and not (key and secrets.compare_digest(key.encode(), expected.encode())):
        raise HTTPException(401, "missing or wrong API key (X-API-Key)",
                            headers={"WWW-Authenticate": "APIKey"})


Mutating = [Depends(require_key)]


def _job(s: St, job_id: Annotated[JobId, PathParam()]) -> Job:
    job = s.store.get(job_id)
    if job is None:
        raise HTTPException(404, "no such job")
    return job


def _result(s: St, job: Annotated[Job, Depends(_job)]) -> tuple[Job, Path]:
    if job.state != "succeeded" or not job.result:
        raise HTTPException(409, f"the job is {job.state}: there is no result")
    path = FolderResults(s.results).open(job.id, job.result)
    if path is None:
        raise HTTPException(410, "the result file has been removed from the server")
    return job, path


def _catalog(s: _State, name: str) -> None:
    if name not in s.pipeline.machines():
        raise HTTPException(404, f"unknown machine {name!r}; GET /machines lists them")


def _safe_name(filename: str | None) -> str:
    """A label from an upload's file name: its last component, reduced to harmless characters."""
    base = re.sub(r"[^A-Za-z0-9_.-]", "_", re.split(r"[/\\]", filename or "")[-1])[-64:]
    stem, suffix = Path(base).stem.strip(".-_"), Path(base).suffix  # "é.ngc" is "program.ngc", not "ngc"
    return f"{stem or 'program'}{suffix if stem or suffix else '.ngc'}"[-64:].lstrip(".-_") or "program.ngc"


_FORM_FIELDS = ("program", "program_name", "machine", "options")


def _text_field(form, key: str) -> str | None:
    value = form.get(key)
    if isinstance(value, UploadFile):
        raise HTTPException(422, f"form field {key!r} must be text, not a file")
    return value


async def _read_job(request: Request) -> JobIn:
    """The job of a JSON body or of a form (``program`` file or text, ``machine``, ``options`` JSON)."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    try:
        if ctype == "application/json":
            return JobIn.model_validate_json(await request.body())
        if ctype in ("multipart/form-data", "application/x-www-form-urlencoded"):
            # A program sent as a text field may be as large as the body (whose limit answers 413).
            # one field more than we take, so that an unknown one gets its own answer (not "too many")
            async with request.form(max_files=1, max_fields=len(_FORM_FIELDS) + 1,
                                    max_part_size=1 << 40) as form:
                unknown = sorted(set(form.keys()) - set(_FORM_FIELDS))
                if unknown:  # as a JSON body's unknown key: not silently dropped
                    raise HTTPException(422, f"unknown form field(s) {unknown}: expected "
                                             f"{list(_FORM_FIELDS)}")
                upload, name = form.get("program"), _text_field(form, "program_name")
                if isinstance(upload, UploadFile):
                    raw = await upload.read()
                    name = name or _safe_name(upload.filename)
                    try:
                        upload = raw.decode("utf-8")
                    except UnicodeDecodeError:
                        upload = raw.decode("latin-1")  # old CAM output: comments in Latin-1
                try:
                    options = PostOptionsIn.model_validate_json(_text_field(form, "options") or "{}")
                except ValidationError as exc:  # located in the field, as in a JSON body
                    errors = exc.errors(include_url=False, include_input=False)
                    raise RequestValidationError([{**e, "loc": ("body", "options", *e["loc"])}
                                                  for e in errors]) from None
                fields = {"machine": _text_field(form, "machine"), "program": upload,
                          "program_name": name or "program.ngc", "options": options}
                return JobIn.model_validate({k: v for k, v in fields.items() if v is not None})
    except ValidationError as exc:
        # Without the input: a rejected program is not echoed back (and may not be valid text).
        raise RequestValidationError(exc.errors(include_url=False, include_input=False)) from None
    raise HTTPException(415, "send the job as application/json, multipart/form-data or a url-encoded form")


def _routes(app: FastAPI) -> None:
    @app.get("/healthz", response_model=HealthOut, tags=["service"])
    def healthz(s: St) -> HealthOut:
        return HealthOut(status="ok", workers=s.workers(), jobs=s.store.counts())

    @app.get("/machines", response_model=list[MachineOut], tags=["machines"])
    def machines(s: St) -> list[MachineOut]:
        return [_machine_out(s, name) for name in s.pipeline.machines()]

    @app.get("/machines/{name}", response_model=MachineOut, tags=["machines"])
    def machine(s: St, name: Annotated[Name, PathParam()]) -> MachineOut:
        _catalog(s, name)
        return _machine_out(s, name)

    @app.post("/jobs", status_code=202, response_model=JobOut, dependencies=Mutating, tags=["jobs"],
              responses={413: {"description": "body too large"}, 422: {"description": "bad job or G-code"},
                         429: {"description": "queue full"}})
    async def submit(request: Request, s: St) -> JSONResponse:
        """Queue a job; the answer is sent only after the job is committed to the store."""
        job = await _read_job(request)
        _catalog(s, job.machine)
        try:
            error = await run_in_threadpool(s.checker.check, job.program_name, job.program, job.machine)
        except CheckerUnavailable as exc:
            raise HTTPException(503, str(exc), headers={"Retry-After": "5"}) from None
        if error is not None:  # GCodeError with its line and column, a check timeout, a bad machine file
            raise HTTPException(422, error)
        try:
            stored = await run_in_threadpool(
                s.store.submit, job.machine, job.program_name, job.program, job.options.model_dump(),
                s.settings.max_queue)
        except QueueFull as exc:
            raise HTTPException(429, str(exc), headers={"Retry-After": "5"}) from None
        try:
            await run_in_threadpool(s.dispatch, stored.id)
        except Exception as exc:
            log.error("job %s: cannot be dispatched: %s", stored.id, exc)
            await run_in_threadpool(s.store.request_cancel, stored.id)
            raise HTTPException(503, "the job queue is not reachable; try again",
                                headers={"Retry-After": "5"}) from None
        return JSONResponse(JobOut.of(stored).model_dump(mode="json"), status_code=202,
                            headers={"Location": f"/jobs/{stored.id}"})

    @app.get("/jobs", response_model=JobPage, tags=["jobs"])
    def jobs(s: St, state: State | None = None, limit: Annotated[int, Query(ge=1, le=200)] = 50,
             offset: Annotated[int, Query(ge=0, le=10**9)] = 0) -> JobPage:
        items, total = s.store.page(state=state, limit=limit, offset=offset)
        return JobPage(items=[JobOut.of(j) for j in items], total=total, limit=limit, offset=offset)

    @app.get("/jobs/{job_id}", response_model=JobOut, tags=["jobs"])
    def job(job: Annotated[Job, Depends(_job)]) -> JobOut:
        return JobOut.of(job)

    @app.delete("/jobs/{job_id}", response_model=JobOut, dependencies=Mutating, tags=["jobs"],
                responses={202: {"description": "cancel requested of a running job"},
                           409: {"description": "the job has already ended"}})
    def cancel(s: St, job: Annotated[Job, Depends(_job)]) -> JSONResponse:
        if job.state in TERMINAL:
            raise HTTPException(409, f"the job has already ended ({job.state})")
        after = s.store.request_cancel(job.id)
        assert after is not None
        return JSONResponse(JobOut.of(after).model_dump(mode="json"),
                            status_code=200 if after.state in TERMINAL else 202)

    @app.get("/jobs/{job_id}/result.mcap", tags=["results"], response_class=FileResponse,
             responses={200: {"content": {"application/octet-stream": {}}},
                        409: {"description": "no result"}})
    def result_mcap(result: Annotated[tuple[Job, Path], Depends(_result)]) -> FileResponse:
        job, path = result
        return FileResponse(path, media_type="application/octet-stream", filename=f"{job.id}.mcap")

    @app.get("/jobs/{job_id}/result.csv", tags=["results"], response_class=StreamingResponse,
             responses={200: {"content": {"text/csv": {}}}, 409: {"description": "no result"}})
    def result_csv(s: St, result: Annotated[tuple[Job, Path], Depends(_result)]) -> StreamingResponse:
        """The joint stream as CSV: ``t`` (s) and one column per joint (mm or deg), made on demand."""
        job, path = result
        names = s.pipeline.machine(job.machine).joint_names
        return StreamingResponse(_csv(path, names, job.options.get("servo_rate", 1000.0)),
                                 media_type="text/csv",
                                 headers={"Content-Disposition": f'attachment; filename="{job.id}.csv"'})

    @app.get("/jobs/{job_id}/result.ngc", tags=["results"], responses={404: {"description": "not available"}})
    def result_ngc(job: Annotated[Job, Depends(_job)]) -> None:
        raise HTTPException(404, "not available: the joint-space G-code export is not implemented yet")

    @app.get("/jobs/{job_id}/events", response_class=EventSourceResponse, tags=["jobs"])
    async def events(s: St, job: Annotated[Job, Depends(_job)]) -> AsyncIterator[ServerSentEvent]:
        """The job as ``progress`` events whenever it changes, and a last ``end`` event."""
        last, quiet_since, n = None, time.monotonic(), 0
        while True:
            current = await run_in_threadpool(s.store.get, job.id)
            assert current is not None
            snapshot = JobOut.of(current).model_dump(mode="json")
            if snapshot != last:
                n, last, quiet_since = n + 1, snapshot, time.monotonic()
                yield ServerSentEvent(data=snapshot, event="end" if current.state in TERMINAL else "progress",
                                      id=str(n))
            elif time.monotonic() - quiet_since > KEEPALIVE:
                quiet_since = time.monotonic()
                yield ServerSentEvent(comment="keep-alive")
            if current.state in TERMINAL:
                return
            await asyncio.sleep(EVENT_POLL)

    @app.get("/jobs/{job_id}/stream", tags=["results"],
             responses={200: {"content": {"application/x-ndjson": {}}}, 409: {"description": "no result"}})
    def stream(
        s: St, result: Annotated[tuple[Job, Path], Depends(_result)],
        start: Annotated[int, Query(alias="from", ge=0, le=10**12, description="first sample index")] = 0,
        pace: Literal["fast", "realtime"] = "fast",
        block: Annotated[int, Query(ge=1, le=10_000, description="samples per line")] = 100,
    ) -> StreamingResponse:
        """The joint setpoints in order as NDJSON: a header line, then ``{"index", "t", "q"}`` lines of
        ``block`` samples (``t`` s, ``q`` rows in joint order), then ``{"end": true, "count"}``.
        ``pace=realtime`` sends each line when its first sample is due; ``from`` resumes at a sample."""
        job, path = result
        names = s.pipeline.machine(job.machine).joint_names
        header = {"job": job.id, "machine": job.machine, "joint_names": list(names), "from": start,
                  "servo_rate": job.options.get("servo_rate", 1000.0)}
        blocks = _blocks(path, start, header["servo_rate"], block)
        return StreamingResponse(_ndjson(header, blocks, pace == "realtime"),
                                 media_type="application/x-ndjson")

    @app.post("/kinematics/ik", response_model=IkOut, dependencies=Mutating, tags=["kinematics"])
    def ik(s: St, body: PosesIn) -> IkOut:
        """Joint values of up to ``MAX_BATCH`` tool poses (rows in the machine's axis order, mm/deg)."""
        info = _machine_info(s, body.machine)
        poses = _rows(body.poses, len(info.axes), "poses")
        joints = _kinematics(s.pipeline.inverse, body.machine, poses)
        return IkOut(machine=body.machine, joint_names=list(info.joint_names), joints=joints.tolist())

    @app.post("/kinematics/fk", response_model=FkOut, dependencies=Mutating, tags=["kinematics"])
    def fk(s: St, body: JointsIn) -> FkOut:
        """Tool poses of up to ``MAX_BATCH`` joint configurations (rows in joint order, mm/deg)."""
        info = _machine_info(s, body.machine)
        joints = _rows(body.joints, len(info.joint_names), "joints")
        poses = _kinematics(s.pipeline.forward, body.machine, joints)
        return FkOut(machine=body.machine, axes=list(info.axes), poses=poses.tolist())


def _machine_out(s: _State, name: str) -> MachineOut:
    info = s.pipeline.machine(name)
    return MachineOut(name=info.name, axes=list(info.axes), joint_names=list(info.joint_names),
                      description=info.description)


def _machine_info(s: _State, name: str):
    _catalog(s, name)
    return s.pipeline.machine(name)


def _rows(rows: list[list[float]], width: int, what: str) -> np.ndarray:
    a = np.array(rows, dtype=object)
    if a.ndim != 2 or a.shape[1] != width:
        raise HTTPException(422, f"{what}: every row must have {width} values")
    return a.astype(float)


def _kinematics(fn, machine: str, rows: np.ndarray) -> np.ndarray:
    try:
        return fn(machine, rows)
    except KinematicsError as exc:
        raise HTTPException(422, error_info(exc)) from None


def _blocks(path: Path, start: int, rate: float, block: int) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """The stored batches re-cut into blocks of ``block`` samples (the last one may be shorter)."""
    first, ts, qs, held = start, [], [], 0
    for _, t, q in iter_samples(path, start, rate):
        ts.append(t)
        qs.append(q)
        held += len(t)
        if held >= block:
            t_all, q_all = np.concatenate(ts), np.concatenate(qs)
            cut = held - held % block
            for i in range(0, cut, block):
                yield first + i, t_all[i:i + block], q_all[i:i + block]
            first += cut
            ts, qs, held = [t_all[cut:]], [q_all[cut:]], held - cut
    if held:
        yield first, np.concatenate(ts), np.concatenate(qs)


async def _ndjson(header: dict, blocks: Iterator, realtime: bool) -> AsyncIterator[str]:
    yield json.dumps(header) + "\n"
    count, t0, wall0 = 0, None, time.monotonic()
    async for first, t, q in iterate_in_threadpool(blocks):
        if realtime:
            t0 = t[0] if t0 is None else t0
            delay = (t[0] - t0) - (time.monotonic() - wall0)
            if delay > 0:
                await asyncio.sleep(delay)
        count += len(t)
        yield json.dumps({"index": first, "t": t.tolist(), "q": q.tolist()}) + "\n"
    yield json.dumps({"end": True, "count": count}) + "\n"


def _csv(path: Path, names: tuple[str, ...], rate: float) -> Iterator[str]:
    yield ",".join(("t", *names)) + "\n"
    for _, t, q in iter_samples(path, 0, rate):
        # One formatting operation per block (twice as fast as np.savetxt's loop over rows).
        row = ",".join(["%.10g"] * (1 + q.shape[1])) + "\n"
        yield (row * len(t)) % tuple(np.column_stack([t, q]).ravel().tolist())


def _document_job_body(app: FastAPI) -> None:
    """``POST /jobs`` reads its body itself (JSON or multipart): describe both in the OpenAPI schema."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = base()
        job = JobIn.model_json_schema(ref_template="#/components/schemas/{model}")
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.update(job.pop("$defs", {}))
        components["JobIn"] = job
        form = {"type": "object", "required": ["machine", "program"], "properties": {
            "machine": {"type": "string"}, "program": {"type": "string", "format": "binary"},
            "program_name": {"type": "string"},
            "options": {"type": "string", "description": "PostOptionsIn as JSON"}}}
        schema["paths"]["/jobs"]["post"]["requestBody"] = {"required": True, "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/JobIn"}},
            "multipart/form-data": {"schema": form}}}
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


__all__ = ["Settings", "create_app", "lock_data_dir"]
