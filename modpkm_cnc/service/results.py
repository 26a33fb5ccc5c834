"""Where job results live. The service needs four things of a results store, and nothing else, so that
an object store can stand in for the shared folder: a local path for a worker to write one attempt's
output to, publishing that output as the job's result, a local file to serve a result from, and
discarding an attempt's output."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Protocol


class ResultStore(Protocol):
    def output_path(self, job_id: str, attempt: str) -> Path:
        """A local path for the output of one attempt (written atomically by the pipeline)."""

    def publish(self, job_id: str, path: Path) -> str:
        """Make the finished output at ``path`` available; the result's name to record in the job."""

    def open(self, job_id: str, name: str) -> Path | None:
        """A local file with the result ``name`` of the job; None if it has been removed."""

    def discard(self, job_id: str, path: Path) -> None:
        """Drop an attempt's output (failed, cancelled or superseded)."""


class FolderResults:
    """Results as ``<root>/<job id>/<attempt token>.mcap`` in a folder every host of the service sees."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def output_path(self, job_id: str, attempt: str) -> Path:
        folder = self.root / job_id
        folder.mkdir(parents=True, exist_ok=True)
        return folder / f"{attempt}.mcap"

    def publish(self, job_id: str, path: Path) -> str:
        return path.name  # already in place

    def open(self, job_id: str, name: str) -> Path | None:
        path = self.root / job_id / name
        return path if path.is_file() else None

    def discard(self, job_id: str, path: Path) -> None:
        path.unlink(missing_ok=True)
        with contextlib.suppress(OSError):  # the job's folder too, once nothing is left in it
            path.parent.rmdir()
