"""PROSE_DEFAULT_OPTIONS: the deployment's configuration under every submission's options."""

from __future__ import annotations

import json

import pytest

from jobs.records import JobRecords
from jobs.settings import Settings
from tests.service.conftest import start_service, stop_service

DEFAULTS = {"vlm": {"base_url": "http://vlm:8000/v1", "model": "served-model", "max_images_per_request": 4}}


def test_submission_options_win_over_the_defaults_key_by_key():
    s = Settings(default_options=DEFAULTS)
    assert s.with_default_options({"vlm": {"model": "mine"}, "listing": {"backend": "off"}}) == {
        "vlm": {"base_url": "http://vlm:8000/v1", "model": "mine", "max_images_per_request": 4},
        "listing": {"backend": "off"},
    }
    assert s.with_default_options({}) == DEFAULTS and s.default_options == DEFAULTS  # not mutated


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(tmp_path_factory.mktemp("defaults"), {"PROSE_DEFAULT_OPTIONS": json.dumps(DEFAULTS)})
    yield s
    stop_service(s)


def test_the_job_record_carries_the_merged_options(svc, pair):
    files = {r: (f"{r}.zip", pair[r].read_bytes(), "application/zip") for r in ("reference", "source")}
    with svc.client() as c:
        r = c.post("/register", files=files, data={"options": json.dumps({"vlm": {"model": "mine"}})})
        assert r.status_code == 202, r.text
        bad = c.post("/register", files=files, data={"options": json.dumps({"vlm": {"max_images_per_request": 0}})})
    rec = JobRecords(svc.conn()).get(r.json()["id"])
    assert rec.options["vlm"] == {"base_url": "http://vlm:8000/v1", "model": "mine", "max_images_per_request": 4}
    assert bad.status_code == 422 and "vlm.max_images_per_request" in bad.json()["detail"]
