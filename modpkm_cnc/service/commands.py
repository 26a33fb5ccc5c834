"""``modpkm-cnc serve``: the REST job service under uvicorn; ``modpkm-cnc worker``: a worker host of
the distributed backend."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from modpkm_cnc.errors import ModpkmError


def _count(limit: int):
    def parse(text: str) -> int:
        value = int(text)
        if not 0 <= value <= limit:
            raise argparse.ArgumentTypeError(f"must be in 0..{limit}")
        return value

    return parse


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="the REST job service (OpenAPI docs at /docs)",
                       description="Serve the REST job API. Set MODPKM_API_KEY to require an X-API-Key "
                                   "header on every mutating request.")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    p.add_argument("--data-dir", type=Path, default=Path("modpkm-data"),
                   help="folder of the job database and results (default ./modpkm-data)")
    p.add_argument("--workers", type=_count(256), default=max(1, (os.cpu_count() or 2) - 1),
                   help="worker processes running jobs (default: CPUs - 1)")
    p.add_argument("--max-queue", type=_count(10**6), default=100,
                   help="waiting jobs before 429 (default 100)")
    p.add_argument("--max-upload-mb", type=float, default=16.0, help="request body limit, MiB (default 16)")
    p.add_argument("--planners", type=_count(256), default=None,
                   help="processes planning the runs of one job (default: CPUs / workers, at least 1)")
    p.add_argument("--backend", choices=("embedded", "celery"), default="embedded",
                   help="embedded: SQLite and local workers (default); celery: jobs in Redis, run by "
                        "'modpkm-cnc worker' hosts sharing --data-dir")
    p.add_argument("--broker", metavar="URL", default=os.environ.get("MODPKM_BROKER"),
                   help="celery backend: Redis URL, e.g. redis://redis:6379/0 (or MODPKM_BROKER)")
    p.add_argument("--stale", type=float, default=30.0, metavar="S",
                   help="celery backend: s without a heartbeat before a job's worker counts as lost (30)")
    p.add_argument("--pipeline", default=None, help=argparse.SUPPRESS)  # stand-in for tests: module:attr
    p.set_defaults(func=_serve)

    w = sub.add_parser("worker", help="a worker host of the distributed (celery) job service",
                       description="Run jobs of 'modpkm-cnc serve --backend celery': one Celery node "
                                   "for jobs and one for the runs of jobs, until stopped (SIGTERM).")
    w.add_argument("--broker", metavar="URL", default=os.environ.get("MODPKM_BROKER"),
                   help="Redis URL, e.g. redis://redis:6379/0 (or MODPKM_BROKER)")
    w.add_argument("--data-dir", type=Path, default=Path("modpkm-data"),
                   help="the results folder shared with the API hosts (default ./modpkm-data)")
    w.add_argument("--jobs", type=_count(64), default=1, help="jobs run at once on this host (default 1)")
    w.add_argument("--planners", type=_count(256), default=os.cpu_count() or 1,
                   help="processes planning runs of jobs on this host (default: CPUs)")
    w.add_argument("--name", default=None, help="node name (default: host name and pid)")
    w.add_argument("--stale", type=float, default=30.0, metavar="S",
                   help="as the API's --stale (the worker beats every S/15 s)")
    w.add_argument("--allow-root", action="store_true",
                   help="run as root anyway (Celery refuses: sub-tasks are pickles; prefer a plain user)")
    w.add_argument("--pipeline", default=None, help=argparse.SUPPRESS)
    w.set_defaults(func=_worker)


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from modpkm_cnc.service.app import Settings, create_app, lock_data_dir

    if not 0 < args.port < 65536:
        raise ModpkmError(f"--port {args.port}: not a TCP port")
    if not 0 < args.max_upload_mb <= 4096:
        raise ModpkmError(f"--max-upload-mb {args.max_upload_mb}: must be in (0, 4096]")
    if args.backend == "celery" and not args.broker:
        raise ModpkmError("--backend celery needs --broker redis://HOST:PORT/DB (or MODPKM_BROKER)")
    if not args.stale > 0:
        raise ModpkmError(f"--stale {args.stale}: must be > 0 s")
    planners = args.planners or max(1, (os.cpu_count() or 1) // max(1, args.workers))
    if args.backend == "embedded":
        lock_data_dir(args.data_dir).close()  # a clear message now rather than a failed startup later
    settings = Settings(data_dir=args.data_dir, workers=args.workers, max_queue=args.max_queue,
                        max_body=int(args.max_upload_mb * 1024 * 1024),
                        api_key=os.environ.get("MODPKM_API_KEY") or None, pipeline=args.pipeline,
                        planners=planners, backend=args.backend, broker=args.broker, stale=args.stale)
    # A realtime stream can last as long as the job's motion: do not let it hold up a shutdown.
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="info",
                timeout_graceful_shutdown=5)
    return 0


def _worker(args: argparse.Namespace) -> int:
    if not args.broker:
        raise ModpkmError("worker needs --broker redis://HOST:PORT/DB (or MODPKM_BROKER)")
    if not args.stale > 0:
        raise ModpkmError(f"--stale {args.stale}: must be > 0 s")
    if args.jobs < 1 or args.planners < 1:
        raise ModpkmError("--jobs and --planners must be at least 1")
    try:
        import celery  # noqa: F401
        import redis
    except ImportError as exc:
        raise ModpkmError(f"the distributed backend needs {exc.name}: pip install 'modpkm-cnc[distributed]'"
                          ) from None
    from modpkm_cnc.service.distributed import Config, run_worker_host

    try:
        redis.Redis.from_url(args.broker, socket_connect_timeout=5).ping()
    except (redis.RedisError, ValueError) as exc:
        raise ModpkmError(f"cannot reach the broker at {args.broker}: {exc}") from None
    config = Config(broker=args.broker, data_dir=args.data_dir, pipeline=args.pipeline,
                    heartbeat=args.stale / 15, stale=args.stale)
    if os.geteuid() == 0 and not args.allow_root:
        raise ModpkmError("refusing to run a worker as root: its broker carries pickles (use a plain user, "
                          "or --allow-root on a broker only the service's hosts can reach)")
    return run_worker_host(config, args.jobs, args.planners, args.name, allow_root=args.allow_root)
