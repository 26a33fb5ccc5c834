"""A real Redis server and real worker hosts (``modpkm-cnc worker``) on loopback, for the tests of the
distributed backend. Nothing here talks to anything but 127.0.0.1."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def need_redis() -> str:
    """The redis-server binary, and celery/redis importable; else the calling tests are skipped."""
    pytest.importorskip("celery", reason="the distributed extra is not installed")
    pytest.importorskip("redis", reason="the distributed extra is not installed")
    binary = shutil.which("redis-server")
    if binary is None:
        pytest.skip("redis-server is not installed (apt-get install redis-server)")
    return binary


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RedisServer:
    """``redis-server`` on a free loopback port, its append-only file in ``folder`` (fsync always, so
    a restart keeps every acknowledged write)."""

    def __init__(self, folder: Path) -> None:
        self.binary, self.folder, self.port = need_redis(), folder, free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None

    def start(self) -> RedisServer:
        self.folder.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            [self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.folder),
             "--appendonly", "yes", "--appendfsync", "always", "--save", "", "--protected-mode", "yes"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        import redis

        client = redis.Redis.from_url(self.url)
        deadline = time.monotonic() + 10
        while True:
            try:
                client.ping()
                return self
            except redis.ConnectionError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise RuntimeError("redis-server did not start") from None
                time.sleep(0.05)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # SIGTERM: Redis flushes its append-only file and exits
            self.proc.wait(10)

    def restart(self) -> None:
        self.stop()
        self.start()


class WorkerHost:
    """One ``modpkm-cnc worker`` in a process group of its own (its two Celery nodes and their pool
    processes included), so that it can be killed as a whole, like a host losing power."""

    def __init__(self, broker: str, data_dir: Path, name: str, log: Path, *, pipeline: str | None = None,
                 stale: float = 2.0, planners: int = 1) -> None:
        self.args = [sys.executable, "-m", "modpkm_cnc", "worker", "--broker", broker, "--data-dir",
                     str(data_dir), "--name", name, "--stale", str(stale), "--planners", str(planners),
                     "--allow-root"] + (["--pipeline", pipeline] if pipeline else [])
        self.broker, self.name, self.log = broker, name, log
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 60.0) -> WorkerHost:
        import redis

        client = redis.Redis.from_url(self.broker)
        for key in client.scan_iter(f"modpkm:node:*-{self.name}@*"):  # a killed host's, not yet expired
            client.delete(key)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(self.args, stdout=log, stderr=subprocess.STDOUT, env=env,
                                         start_new_session=True, cwd=REPO)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:  # both nodes announce themselves in Redis when ready
            if all(any(client.scan_iter(f"modpkm:node:{role}-{self.name}@*")) for role in ("jobs", "runs")):
                return self
            if self.proc.poll() is not None:
                raise RuntimeError(f"worker {self.name} exited: {self.tail()}")
            time.sleep(0.1)
        raise RuntimeError(f"worker {self.name} not ready: {self.tail()}")

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:]

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def pgid(self) -> int:
        assert self.proc is not None
        return self.proc.pid  # start_new_session: the group is the worker command's pid

    def kill(self) -> None:
        """kill -9 of every process of the host."""
        if self.proc is not None:
            try:
                os.killpg(self.pgid(), signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(10)

    def stop(self) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                pass
        self.kill()  # whatever is left of the group
