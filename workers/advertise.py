"""What this worker can run, checked at start and advertised in Redis with a heartbeat.

:func:`capabilities` runs the model checks of every model the deployment's configuration can
load on a stage of this worker's queues (``prose.models.availability``: weights present without
downloading first, then the device and the packages); the backends that need no model are always
there. torch is imported only here, only on a worker serving a model stage, and only once some
model's weights are present (importing it takes seconds; without weights nothing can run anyway).
:func:`start_heartbeat` writes the record and refreshes it every ``HEARTBEAT_S`` until stopped,
then withdraws it (:mod:`jobs.capabilities` is the format the API reads).
"""

from __future__ import annotations

import importlib.util
import logging
import os
import socket
import sys
import threading
import time
from typing import get_args

from pydantic import BaseModel
from redis import Redis

from jobs.capabilities import HEARTBEAT_S, Capabilities, Device, ModelCheck, advertise, prune, withdraw
from jobs.settings import Settings
from prose.chain import BY_NAME, STAGES
from prose.config import ConfigError, PipelineConfig
from prose.models.availability import ModelNeed, check_model, model_candidates

log = logging.getLogger("prose.worker")


def _check(conf: PipelineConfig, need: ModelNeed) -> tuple[ModelCheck, bool]:
    """The checks of one model, weights first (cheap), then everything (may import torch);
    returns (the outcome, whether the weights are present)."""
    for weights_only in (True, False):
        try:
            check_model(conf, need, weights_only=weights_only)
        except (ConfigError, ImportError) as exc:
            failed = ModelCheck(stage=need.stage, backend=need.backend, model=need.model, ok=False, reason=str(exc))
            return failed, not weights_only
    return ModelCheck(stage=need.stage, backend=need.backend, model=need.model, ok=True), True


def model_checks(conf: PipelineConfig, queues: list[str]) -> tuple[list[ModelCheck], bool]:
    """The checks of every model a stage on ``queues`` can load under ``conf``, and whether any
    model's weights are present."""
    done = [_check(conf, need) for need in model_candidates(conf) if BY_NAME[need.stage].queue in queues]
    return [check for check, _ in done], any(present for _, present in done)


def stage_backends(queues: list[str], checks: list[ModelCheck]) -> dict[str, list[str]]:
    """Stage -> the backends of its configuration section this worker can run: every backend that
    needs no model, and the model backends whose checks passed."""
    model_backends = {(c.stage, c.backend) for c in checks}
    runnable = {(c.stage, c.backend) for c in checks if c.ok}
    out: dict[str, list[str]] = {}
    for stage in STAGES:
        if stage.queue not in queues:
            continue
        for section in stage.config[:1]:
            field = PipelineConfig.model_fields[section].annotation
            if isinstance(field, type) and issubclass(field, BaseModel) and "backend" in field.model_fields:
                names = get_args(field.model_fields["backend"].annotation)
                out[stage.name] = [
                    b for b in names if (stage.name, b) not in model_backends or (stage.name, b) in runnable
                ]
    return out


def probe_device() -> Device:
    """The accelerator torch sees (imports torch: only call where a model can run)."""
    if importlib.util.find_spec("torch") is None:
        return Device(kind="cpu")
    import torch

    if not torch.cuda.is_available():
        return Device(kind="cpu", torch=torch.__version__)
    props = torch.cuda.get_device_properties(0)
    return Device(kind="cuda", name=props.name, memory_gb=round(props.total_memory / 2**30, 1), torch=torch.__version__)


def host_memory_gb() -> tuple[float | None, float | None]:
    """(total, available) memory of this host, GiB (Linux /proc/meminfo; None elsewhere)."""
    try:
        with open("/proc/meminfo") as fh:
            fields = {line.split(":")[0]: int(line.split()[1]) for line in fh if line.split()[1:2]}
    except OSError:
        return None, None
    gib = lambda kib: round(kib / 2**20, 1) if kib is not None else None  # noqa: E731
    return gib(fields.get("MemTotal")), gib(fields.get("MemAvailable"))


def _weights_cache() -> str | None:
    try:
        from huggingface_hub import constants
    except ImportError:
        return None
    return str(constants.HF_HUB_CACHE)


def capabilities(name: str, queues: list[str], settings: Settings) -> Capabilities:
    """The advertisement of a worker named ``name`` on ``queues``, from this host's checks under
    the deployment's configuration (PROSE_DEFAULT_OPTIONS on the defaults)."""
    checks, weights_present = model_checks(settings.deployment_config(), queues)
    if not checks:  # no model stage on these queues: the CPU path only
        device = Device(kind="cpu")
    else:
        device = probe_device() if weights_present or "torch" in sys.modules else Device(kind="not probed")
    total, available = host_memory_gb()
    now = time.time()
    return Capabilities(
        name=name,
        queues=list(queues),
        host=socket.gethostname(),
        pid=os.getpid(),
        started_at=now,
        heartbeat_at=now,
        backends=stage_backends(queues, checks),
        models=checks,
        weights_cache=_weights_cache() if checks else None,
        vlm_endpoints=settings.vlm_endpoint_names if "vlm" in queues else [],
        device=device,
        memory_gb=total,
        memory_available_gb=available,
    )


class Heartbeat:
    """Advertises ``caps`` now and every ``every_s`` from a daemon thread (its own Redis
    connection, so a forked work-horse never shares it) until :meth:`stop`, which withdraws it."""

    def __init__(self, redis_url: str, caps: Capabilities, every_s: float = HEARTBEAT_S):
        self.conn = Redis.from_url(redis_url, socket_connect_timeout=2, socket_timeout=5)
        self.caps, self.every_s = caps, every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="prose-heartbeat", daemon=True)

    def start(self) -> Heartbeat:
        for check in self.caps.models:  # the operator's view of what the API's 503 summarises
            if check.ok:
                log.info("worker %s runs %s.backend=%s (%s)", self.caps.name, check.stage, check.backend, check.model)
            else:
                log.info(
                    "worker %s cannot run %s.backend=%s: %s", self.caps.name, check.stage, check.backend, check.reason
                )
        try:
            prune(self.conn)
            advertise(self.conn, self.caps)
        except Exception as exc:  # noqa: BLE001 - Redis down at start: the loop retries
            log.warning("worker advertisement failed: %s", exc)
        self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.wait(self.every_s):
            try:
                advertise(self.conn, self.caps)
            except Exception as exc:  # noqa: BLE001 - Redis down: the next beat retries
                log.warning("worker heartbeat failed: %s", exc)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=self.every_s + 5)
        try:
            withdraw(self.conn, self.caps.name)
        except Exception as exc:  # noqa: BLE001 - Redis down: the record goes stale instead
            log.warning("worker advertisement not withdrawn: %s", exc)
