"""``modpkm-cnc serve``: the REST job service under uvicorn."""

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
    p.add_argument("--pipeline", default=None, help=argparse.SUPPRESS)  # stand-in for tests: module:attr
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from modpkm_cnc.service.app import Settings, create_app, lock_data_dir

    if not 0 < args.port < 65536:
        raise ModpkmError(f"--port {args.port}: not a TCP port")
    if not 0 < args.max_upload_mb <= 4096:
        raise ModpkmError(f"--max-upload-mb {args.max_upload_mb}: must be in (0, 4096]")
    lock_data_dir(args.data_dir).close()  # a clear message now rather than a failed startup later
    settings = Settings(data_dir=args.data_dir, workers=args.workers, max_queue=args.max_queue,
                        max_body=int(args.max_upload_mb * 1024 * 1024),
                        api_key=os.environ.get("MODPKM_API_KEY") or None, pipeline=args.pipeline)
    # A realtime stream can last as long as the job's motion: do not let it hold up a shutdown.
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="info",
                timeout_graceful_shutdown=5)
    return 0
