"""The workers' advertisements (jobs.capabilities): liveness, matching a submission's models, the
503 detail, what /readyz shows; on a real redis-server."""

from __future__ import annotations

import time

from jobs.capabilities import (
    LIVE_S,
    Capabilities,
    Device,
    ModelCheck,
    advertise,
    no_worker_detail,
    parse,
    prune,
    public_view,
    unmet,
    withdraw,
)
from jobs.keys import WORKERS
from prose.models.availability import ModelNeed

VGGT = ModelNeed("geometry", "vggt", "facebook/VGGT-1B")
SAM3 = ModelNeed("segmentation", "sam3", "/models/sam3")


def worker(name: str, queues: list[str], *checks: ModelCheck, cache: str | None = "/hub") -> Capabilities:
    now = time.time()
    return Capabilities(
        name=name,
        queues=queues,
        host="h",
        pid=1,
        started_at=now,
        heartbeat_at=now,
        backends={},
        models=list(checks),
        weights_cache=cache,
        device=Device(kind="cpu"),
    )


def check(need: ModelNeed, ok: bool, reason: str | None = None) -> ModelCheck:
    return ModelCheck(stage=need.stage, backend=need.backend, model=need.model, ok=ok, reason=reason)


def test_a_need_is_met_only_by_a_worker_of_its_queue_whose_check_passed():
    gpu = worker("gpu-1", ["gpu"], check(VGGT, True), check(SAM3, False, "no weights"))
    wrong_queue = worker("cpu-1", ["cpu"], check(SAM3, True))
    assert unmet([VGGT, SAM3, VGGT], [gpu, wrong_queue]) == [SAM3]
    other_weights = ModelNeed("geometry", "vggt", "/models/vggt.pt")
    assert unmet([other_weights], [gpu]) == [other_weights]
    assert unmet([VGGT, SAM3], []) == [VGGT, SAM3]


def test_advertise_parse_liveness_withdraw_and_prune(conn):
    advertise(conn, worker("gpu-1", ["gpu"], check(VGGT, True)))
    stale = worker("gpu-old", ["gpu"]).model_copy(update={"heartbeat_at": time.time() - 2 * 3600})
    conn.hset(WORKERS, stale.name, stale.model_dump_json())
    conn.hset(WORKERS, "garbled", "{not json")
    assert [c.name for c in parse(conn.hgetall(WORKERS))] == ["gpu-1"]
    assert [c.name for c in parse(conn.hgetall(WORKERS), live_only=False)] == ["gpu-1", "gpu-old"]
    assert [c.name for c in parse(conn.hgetall(WORKERS), now=time.time() + LIVE_S + 1)] == []
    assert prune(conn) == ["gpu-old"]
    withdraw(conn, "gpu-1")
    assert set(conn.hkeys(WORKERS)) == {b"garbled"}


def test_the_503_detail_names_the_model_what_to_start_and_why_each_worker_cannot():
    reason = "geometry.model.weights = 'facebook/VGGT-1B': not in the local hub cache (/srv/hf/hub)"
    gpu = worker("gpu-1", ["gpu"], check(VGGT, False, reason), cache="/srv/hf/hub")
    # The client reads it: the server's paths are reduced to their last name.
    assert no_worker_detail([VGGT], [gpu, worker("cpu-1", ["cpu"])]) == (
        "no worker on queue gpu can run geometry.backend=vggt with weights facebook/VGGT-1B: start one "
        "(prose worker --queues gpu) with the weights in its Hugging Face cache (<server>/hub) or at that path "
        '(docs/service.md, "Workers advertise what they run"); live workers on gpu: gpu-1: geometry.model.weights = '
        "'facebook/VGGT-1B': not in the local hub cache (<server>/hub)"
    )
    assert no_worker_detail([SAM3], []).endswith("; no worker on queue gpu has advertised in the last 15 s")


def test_readyz_shows_what_runs_without_reasons_or_server_paths():
    gpu = worker("gpu-1", ["gpu"], check(VGGT, True), check(SAM3, True), check(VGGT, False, "secret /etc/x reason"))
    view = public_view(gpu, now=gpu.heartbeat_at + 2)
    assert view["models"] == [
        {"stage": "geometry", "backend": "vggt", "model": "facebook/VGGT-1B"},
        {"stage": "segmentation", "backend": "sam3", "model": "<server>/sam3"},
    ]
    assert view["heartbeat_age_s"] == 2.0 and "reason" not in str(view) and "/hub" not in str(view)
