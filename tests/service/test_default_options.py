"""PROSE_DEFAULT_OPTIONS: the deployment's configuration under every submission's options."""

from __future__ import annotations

import json

import pytest

from jobs.records import JobRecords
from jobs.settings import Settings
from prose.config import PRESETS, ConfigError
from tests.service.conftest import start_service, stop_service

DEFAULTS = {
    "preset": "method-registration",
    "vlm": {"base_url": "http://vlm:8000/v1", "model": "served-model", "max_images_per_request": 4},
    "fusion": {"knn": 4},
}
MERGED_VLM = {"base_url": "http://vlm:8000/v1", "model": "served-model", "max_images_per_request": 4}


def test_submission_options_win_over_the_defaults_key_by_key():
    s = Settings(default_options=DEFAULTS)
    assert s.job_options({"fusion": {"knn": 3}, "listing": {"backend": "off"}}) == {
        **PRESETS["method-registration"],
        "vlm": MERGED_VLM,
        "fusion": {"knn": 3},
        "listing": {"backend": "off"},
    }
    assert s.job_options({"preset": "cpu"}) == {"vlm": MERGED_VLM, "fusion": {"knn": 4}}  # the request's preset
    assert s.default_options == DEFAULTS  # not mutated
    with pytest.raises(ConfigError, match=r"^options set vlm\.model: chosen by the deployment only"):
        s.job_options({"vlm": {"model": "mine"}})


def test_default_options_that_do_not_build_refuse_to_start():
    with pytest.raises(ValueError, match=r"PROSE_DEFAULT_OPTIONS: unknown preset 'nope'"):
        Settings(default_options={"preset": "nope"})
    with pytest.raises(ValueError, match=r"PROSE_DEFAULT_OPTIONS: invalid configuration: fusion\.knn"):
        Settings(default_options={"fusion": {"knn": 0}})


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(tmp_path_factory.mktemp("defaults"), {"PROSE_DEFAULT_OPTIONS": json.dumps(DEFAULTS)})
    yield s
    stop_service(s)


def test_the_job_record_carries_the_merged_options(svc, pair):
    files = {r: (f"{r}.zip", pair[r].read_bytes(), "application/zip") for r in ("reference", "source")}
    with svc.client() as c:
        r = c.post("/register", files=files, data={"options": json.dumps({"fusion": {"knn": 3}})})
        assert r.status_code == 202, r.text
        bad = c.post("/register", files=files, data={"options": json.dumps({"fusion": {"knn": 0}})})
        refused = c.post("/register", files=files, data={"options": json.dumps({"vlm": {"model": "mine"}})})
    rec = JobRecords(svc.conn()).get(r.json()["id"])
    assert rec.options["vlm"] == MERGED_VLM and rec.options["fusion"] == {"knn": 3}
    assert rec.options["registration"] == PRESETS["method-registration"]["registration"]  # the deployment's preset
    assert "preset" not in rec.options
    assert bad.status_code == 422 and "fusion.knn" in bad.json()["detail"]
    assert refused.status_code == 422 and refused.json()["detail"].startswith("options set vlm.model: ")
