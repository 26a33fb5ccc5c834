"""Pydantic models of the HTTP boundary (requests validated here; nothing else in the package uses them).

Lengths in mm, angles in degrees, rates in Hz, times as ISO 8601 UTC strings.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationInfo, field_validator

from modpkm_cnc.service.store import Job

MAX_BATCH = 10_000  # poses per kinematics request
MAX_PROGRAM_CHARS = 16 * 1024 * 1024

Name = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
JobId = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9_-]{16,64}$")]
Coordinate = Annotated[float, Field(ge=-1e6, le=1e6, allow_inf_nan=False, strict=True)]  # not true, "1"
State = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class PostOptionsIn(_In):
    """The options of ``post``; ``None`` means the machine's or the planner's default. Numbers are JSON
    numbers (strict: ``true`` is not 1 Hz, ``"1000"`` is not a number)."""

    # null is the default (the validator below): typed so that the schema says null is accepted
    servo_rate: float | None = Field(1000.0, ge=1, le=20_000, strict=True, description="Hz (null: 1000)")
    path_tolerance: float | None = Field(None, ge=0, le=100, strict=True, description="blend tolerance, mm")
    orientation_tolerance: float | None = Field(None, ge=0, le=90, strict=True,
                                                  description="blend tolerance, deg")
    feed_override: float | None = Field(1.0, ge=0.001, le=10, strict=True,
                                        description="factor on programmed feeds (null: 1)")
    origin: list[Coordinate] | None = Field(None, min_length=3, max_length=3,
                                            description="program zero X Y Z in the machine frame, mm")
    margin: float | None = Field(None, ge=0, lt=0.5, strict=True,
                                 description="fraction of the actuator limits kept in reserve")
    solver: Literal["closed-form", "toppra"] | None = Field(
        None, description="TOPP-RA solver: closed-form (default) or the toppra library (a reference)")

    @field_validator("servo_rate", "feed_override", mode="before")
    @classmethod
    def _null_is_default(cls, value: object, info: ValidationInfo) -> object:
        """``null`` means the default, as for the other options (they have one that is not None)."""
        return cls.model_fields[info.field_name].default if value is None else value


class JobIn(_In):
    """A job: the program text, the catalog machine and the options."""

    machine: Name
    program: str = Field(max_length=MAX_PROGRAM_CHARS, description="the G-code program text")
    program_name: Name = "program.ngc"
    options: PostOptionsIn = Field(default_factory=PostOptionsIn)


class ErrorOut(BaseModel):
    type: str
    message: str
    file: str | None = None
    line: int | None = None
    col: int | None = None
    model_config = ConfigDict(extra="allow")


class ProgressOut(BaseModel):
    stage: str | None = Field(description="the stage running now (or last)")
    stages: dict[str, float] = Field(description="fraction done, 0..1, of every stage seen so far")


class JobOut(BaseModel):
    id: str
    state: State
    machine: str
    program_name: str
    options: dict[str, Any]
    created: str
    started: str | None
    finished: str | None
    attempts: int
    cancel_requested: bool
    progress: ProgressOut
    summary: dict[str, Any] | None
    error: ErrorOut | None
    links: dict[str, str]

    @classmethod
    def of(cls, job: Job) -> JobOut:
        base = f"/jobs/{job.id}"
        links = {"self": base, "events": f"{base}/events"}
        if job.state == "succeeded":
            links |= {"result.mcap": f"{base}/result.mcap", "result.csv": f"{base}/result.csv",
                      "stream": f"{base}/stream"}
        return cls(
            id=job.id, state=job.state, machine=job.machine, program_name=job.program_name,
            options=job.options, created=_iso(job.created), started=_iso(job.started),
            finished=_iso(job.finished), attempts=job.attempts,
            cancel_requested=job.cancel_requested is not None,
            progress=ProgressOut(stage=job.stage, stages=job.progress or {}), summary=job.summary,
            error=ErrorOut(**job.error) if job.error else None, links=links,
        )


class JobPage(BaseModel):
    items: list[JobOut]
    total: int
    limit: int
    offset: int


class MachineOut(BaseModel):
    name: str
    axes: list[str]
    joint_names: list[str]
    description: str = ""


class PosesIn(_In):
    """Tool poses, one row per pose, in the machine's axis order (mm, deg)."""

    machine: Name
    poses: list[list[Coordinate]] = Field(min_length=1, max_length=MAX_BATCH)


class JointsIn(_In):
    """Joint values, one row per configuration, in the machine's joint order (mm or deg)."""

    machine: Name
    joints: list[list[Coordinate]] = Field(min_length=1, max_length=MAX_BATCH)


class IkOut(BaseModel):
    machine: str
    joint_names: list[str]
    joints: list[list[float]]


class FkOut(BaseModel):
    machine: str
    axes: list[str]
    poses: list[list[float]]


class HealthOut(BaseModel):
    status: Literal["ok"]
    workers: int
    jobs: dict[str, int]


def _iso(t: float | None) -> str | None:
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds") if t is not None else None
