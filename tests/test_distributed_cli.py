"""The distributed backend's command line refuses what cannot work, with a clear message."""

from __future__ import annotations

import os

import pytest
from redis_support import free_port

from modpkm_cnc.cli import main


def _error(capsys, argv: list[str], monkeypatch) -> str:
    monkeypatch.delenv("MODPKM_BROKER", raising=False)
    assert main(argv) == 2
    return capsys.readouterr().err


def test_serve_celery_needs_a_broker(capsys, monkeypatch, tmp_path):
    err = _error(capsys, ["serve", "--backend", "celery", "--data-dir", str(tmp_path)], monkeypatch)
    assert "--backend celery needs --broker" in err and "Traceback" not in err


def test_worker_needs_a_reachable_broker(capsys, monkeypatch, tmp_path):
    pytest.importorskip("celery")
    assert "worker needs --broker" in _error(capsys, ["worker", "--data-dir", str(tmp_path)], monkeypatch)
    url = f"redis://127.0.0.1:{free_port()}/0"  # nothing listens there
    err = _error(capsys, ["worker", "--broker", url, "--data-dir", str(tmp_path)], monkeypatch)
    assert f"cannot reach the broker at {url}" in err


def test_worker_refuses_root_unless_told(capsys, monkeypatch, tmp_path):
    pytest.importorskip("celery")
    from redis_support import RedisServer

    if os.geteuid() != 0:
        pytest.skip("not root here")
    server = RedisServer(tmp_path / "redis").start()
    try:
        err = _error(capsys, ["worker", "--broker", server.url, "--data-dir", str(tmp_path)], monkeypatch)
        assert "refusing to run a worker as root" in err and "--allow-root" in err
    finally:
        server.stop()


def test_serve_celery_with_an_unreachable_broker_fails_at_start(tmp_path):
    pytest.importorskip("celery")
    from fastapi.testclient import TestClient

    from modpkm_cnc.errors import ModpkmError
    from modpkm_cnc.service.app import Settings, create_app

    url = f"redis://127.0.0.1:{free_port()}/0"
    settings = Settings(backend="celery", broker=url, data_dir=tmp_path)
    with pytest.raises(ModpkmError, match="cannot reach the broker"), TestClient(create_app(settings)):
        pass
