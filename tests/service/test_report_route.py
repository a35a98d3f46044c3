"""``GET /jobs/{id}/report``, ``prose submit`` following a job's progress, and the API's /docs page
rendered in headless Chromium with no internet (its assets served by the API itself)."""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest

from jobs.store import LocalStore
from prose.io import report
from service.routes.docs import ASSETS_URL
from tests.browser import chromium, console_errors, save_screenshot, wait_for
from tests.service.conftest import start_service, stop_service, wait_workers


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(tmp_path_factory.mktemp("report"), workers=[["gpu"], ["vlm"], ["cpu"]])
    wait_workers(s)
    yield s
    stop_service(s)


@pytest.fixture(scope="module")
def submitted(svc, pair, tmp_path_factory) -> dict:
    """``prose submit --report``: its output, stderr (the progress) and the files it wrote."""
    out = tmp_path_factory.mktemp("submit")
    argv = [sys.executable, "-m", "prose.cli", "submit", str(pair["reference"]), str(pair["source"])]
    argv += ["--url", svc.url, "-o", str(out / "result.json"), "--report", str(out / "report.html")]
    run = subprocess.run(argv, env=svc.env, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr
    job_id = run.stderr.split("submitted ", 1)[1].split(";", 1)[0]
    return {"run": run, "id": job_id, "out": out}


def test_submit_follows_the_progress_and_fetches_the_report(submitted):
    run, out = submitted["run"], submitted["out"]
    assert run.stdout.strip() == f"valid; wrote {out / 'result.json'}"
    lines = run.stderr.splitlines()
    done = [line for line in lines if " done" in line and line.startswith("[")]
    # 13 stage runs (5 stages x 2 captures + 3 pair stages), each reported once, in order of ending
    assert len(done) == 13, run.stderr
    assert any(line.startswith("[13/13] finalize done") for line in done), done
    assert any("geometry (reference) done in" in line for line in done)
    assert f"wrote the report {out / 'report.html'}" in lines
    assert (out / "report.html").read_text().startswith("<!DOCTYPE html>")


def test_submit_quiet_prints_no_progress(svc, pair, tmp_path):
    argv = [sys.executable, "-m", "prose.cli", "submit", str(pair["reference"]), str(pair["source"])]
    argv += ["--url", svc.url, "-o", str(tmp_path / "r.json"), "--quiet"]
    run = subprocess.run(argv, env=svc.env, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0 and run.stderr == "", run.stderr


def test_report_route(svc, submitted):
    jid = submitted["id"]
    with svc.client() as c:
        doc = c.get(f"/jobs/{jid}/result").json()
        r = c.get(f"/jobs/{jid}/report")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "default-src 'none'" in r.headers["content-security-policy"]
        assert r.text == (submitted["out"] / "report.html").read_text()
        for name, value in report.counts(doc).items():
            assert f'data-count="{name}">{value}<' in r.text
        assert "https://" not in r.text.split("<body>", 1)[1].split("<script", 1)[0]  # nothing linked outside
        # A job folder without report.html (finished before reports existed): rendered from its files.
        (LocalStore(svc.store).job_dir(jid) / "report.html").unlink()
        again = c.get(f"/jobs/{jid}/report")
        assert again.status_code == 200 and 'data-count="correspondences"' in again.text
        missing = c.get("/jobs/job_nope/report")
        assert missing.status_code == 404 and missing.headers["content-type"] == "application/problem+json"


def test_report_of_a_running_job_is_409(svc, pair):
    svc.arm("decode")
    tag = b"report-409"  # a zip comment: new bytes, so decode runs (and holds) instead of being cached
    files = {
        r: (f"{r}.zip", pair[r].read_bytes()[:-2] + len(tag).to_bytes(2, "little") + tag, "application/zip")
        for r in ("reference", "source")
    }
    with svc.client() as c:
        jid = c.post("/register", files=files).json()["id"]
        r = c.get(f"/jobs/{jid}/report")
        assert r.status_code == 409 and r.headers["retry-after"] == "1"
        assert r.json()["detail"].startswith(f"job {jid} is ")
        c.delete(f"/jobs/{jid}")


def test_docs_page_renders_offline_in_chromium(svc, tmp_path):
    assets = httpx.get(f"{svc.url}{ASSETS_URL}/swagger-ui-bundle.js", timeout=30)
    assert assets.status_code == 200 and len(assets.content) > 500_000
    page = httpx.get(f"{svc.url}/docs", timeout=30).text
    assert f"{ASSETS_URL}/swagger-ui-bundle.js" in page and "cdn." not in page
    with chromium() as driver:
        driver.get(f"{svc.url}/docs")
        count = "return document.querySelectorAll('.opblock').length"
        n = wait_for(lambda: driver.execute_script(count), 60, "the operations list")
        save_screenshot(driver, tmp_path / "docs.png")
        paths = driver.execute_script(
            "return [...document.querySelectorAll('.opblock-summary-path')].map(e => e.textContent)"
        )
        assert n >= 10 and "/register" in paths and "/jobs/{job_id}/report" in paths
        assert console_errors(driver) == []
    assert httpx.get(f"{svc.url}/redoc", timeout=30).status_code == 404  # its bundle would fetch from a CDN
