"""Exactly once per stage under load (issue 13): 20 registrations at once (four different pairs,
five jobs each, so stages are both computed and reused), two workers on every queue (each running
its own stall sweep, as does the pool), and every stage of every job runs once."""

from __future__ import annotations

import pytest
from prometheus_client.parser import text_string_to_metric_families

from jobs.metrics import OUTCOMES
from jobs.queues import QUEUES
from tests.service.conftest import start_service, stop_service, variant, wait_workers

JOBS = 20


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(tmp_path_factory.mktemp("exactly-once"), workers=[list(QUEUES), list(QUEUES)])
    wait_workers(s)
    yield s
    stop_service(s)


def stage_runs(metrics_text: str) -> dict[tuple[str, str], float]:
    """``(stage, outcome) -> count`` of ``prose_stage_runs_total`` in a /metrics answer."""
    return {
        (sample.labels["stage"], sample.labels["outcome"]): sample.value
        for family in text_string_to_metric_families(metrics_text)
        if family.name == "prose_stage_runs"
        for sample in family.samples
        if sample.name == "prose_stage_runs_total"
    }


def test_twenty_concurrent_jobs_run_each_stage_once(svc, pair):
    inputs = [variant(pair, f"pair-{i}") for i in range(4)]
    with svc.client() as c:
        ids = [c.post("/register", files=inputs[i % 4]).json()["id"] for i in range(JOBS)]
        jobs = [svc.wait(c, f"/jobs/{jid}", timeout=900) for jid in ids]
        runs = stage_runs(c.get("/metrics").text)
    print("prose_stage_runs_total:", {f"{s}|{o}": int(n) for (s, o), n in sorted(runs.items())})
    assert [j["status"] for j in jobs] == ["succeeded"] * JOBS, [j["error"] for j in jobs if j["error"]]
    ran = [p for j in jobs for p in j["progress"] if not p.get("skipped")]
    assert {p["attempts"] for p in ran} == {1}  # no stage job started twice
    per_stage: dict[str, int] = {}
    for p in ran:
        per_stage[p["stage"]] = per_stage.get(p["stage"], 0) + 1
    assert {s for s, _ in runs} == set(per_stage)
    for stage, count in per_stage.items():
        assert runs[(stage, "repeated")] == runs[(stage, "redelivered")] == 0, (stage, runs)
        assert runs[(stage, "computed")] + runs[(stage, "cached")] == count, (stage, runs)
    assert {o for _, o in runs} == set(OUTCOMES)
    assert runs[("decode", "computed")] >= 4 and runs[("decode", "cached")] >= 1  # both kinds of run happened
