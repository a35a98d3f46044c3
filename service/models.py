"""Response schemas of the API (they make the OpenAPI document; handlers return plain dicts).

A job's progress entries are the records' own :class:`jobs.records.StageProgress`."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from jobs.records import StageProgress, Status


class Links(BaseModel):
    self: str
    result: str | None = None
    report: str | None = None
    artifacts: str | None = None


class Accepted(BaseModel):
    id: str
    status: Status
    created_at: str = Field(description="ISO 8601 UTC.")
    links: Links


class JobStatus(BaseModel):
    id: str
    kind: Literal["registration"]
    status: Status
    stage: str | None = Field(None, description="The stage that started last.")
    progress: list[StageProgress]
    error: dict[str, Any] | None = Field(None, description="Problem details of the failure or cancellation.")
    result: dict[str, Any] | None = Field(None, description="The prose.result/1 document, once succeeded.")
    created_at: str
    updated_at: str | None = None
    links: Links


class ScanStatus(BaseModel):
    id: str
    kind: Literal["scan"]
    status: Status
    stage: str | None = None
    progress: list[StageProgress]
    error: dict[str, Any] | None = None
    scene_graph: dict[str, Any] | None = Field(None, description="The capture's scene graph, once succeeded.")
    input: dict[str, Any] | None = None
    created_at: str
    updated_at: str | None = None
    links: Links


class Artifact(BaseModel):
    name: str
    media_type: str
    size: int
    href: str


class ArtifactList(BaseModel):
    artifacts: list[Artifact]


class Health(BaseModel):
    status: Literal["ok"]


class WorkerModel(BaseModel):
    stage: str
    backend: str
    model: str = Field(description="Weights id (hub id, or the file name of a local checkpoint).")


class WorkerDevice(BaseModel):
    kind: Literal["cuda", "cpu", "not probed"] = Field(
        description="'not probed': the worker has no model weights, so it did not import torch."
    )
    name: str | None = None
    memory_gb: float | None = None
    torch: str | None = None


class WorkerCapabilities(BaseModel):
    """What one live worker advertises (jobs.capabilities)."""

    name: str
    queues: list[str]
    backends: dict[str, list[str]] = Field(description="Stage -> the backends this worker can run.")
    models: list[WorkerModel] = Field(description="The models whose checks passed on the worker.")
    vlm_endpoints: list[str]
    device: WorkerDevice
    memory_gb: float | None
    heartbeat_age_s: float


class Ready(BaseModel):
    status: Literal["ready"]
    redis: Literal["ok"]
    workers: dict[str, int]
    capabilities: list[WorkerCapabilities] = Field(description="What the live workers advertise they can run.")
