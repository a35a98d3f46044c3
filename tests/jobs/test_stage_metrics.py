"""Stage-run outcomes (:mod:`jobs.metrics`) on a real Redis: the first completion of a stage of a
job is told apart from a second one, which is what ``outcome="repeated"`` counts."""

from __future__ import annotations

import pytest

from jobs.metrics import OUTCOMES, first_completion, record_stage, stage_runs


def test_only_the_first_completion_of_a_stage_counts(conn):
    assert first_completion(conn, "j1", "reference", "geometry", ttl_s=60) is True
    assert first_completion(conn, "j1", "reference", "geometry", ttl_s=60) is False  # a second execution
    assert first_completion(conn, "j1", "source", "geometry", ttl_s=60) is True  # the other capture
    assert first_completion(conn, "j1", None, "registration", ttl_s=60) is True
    assert first_completion(conn, "j2", "reference", "geometry", ttl_s=60) is True  # another job
    assert 0 < conn.ttl("prose:job:j1:runs") <= 60


def test_stage_runs_by_outcome(conn):
    for outcome in ("computed", "cached", "cached", "repeated"):
        record_stage(conn, "decode", 0.5, outcome)
    assert stage_runs(conn, "decode") == {"computed": 1, "cached": 2, "repeated": 1, "redelivered": 0}
    assert stage_runs(conn, "geometry") == dict.fromkeys(OUTCOMES, 0)
    with pytest.raises(ValueError, match="unknown stage outcome 'twice'"):
        record_stage(conn, "decode", 0.5, "twice")
