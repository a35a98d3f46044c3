"""Property-based tests generated from the committed OpenAPI document (openapi/openapi.json).

Schemathesis draws requests for every operation (valid and invalid path parameters, multipart
bodies, headers) and sends them over HTTP to a real API process on a real redis-server (no
workers: jobs stay queued). Each response must not be a 5xx and must conform to the document:
its status code is documented, its content type and headers are the documented ones, and its body
validates against the response schema. The number of examples per operation is bounded so the
module runs in well under a minute.
"""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis")

from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error, positive_data_acceptance  # noqa: E402

from service.openapi import DEFAULT_PATH  # noqa: E402
from tests.service.conftest import start_service, stop_service  # noqa: E402

SCHEMA = schemathesis.openapi.from_path(DEFAULT_PATH)
#: Small uploads keep generated multipart bodies cheap; the limit itself is tested in test_api.py.
LIMIT = 1 << 20
#: Checks that cannot hold for an operation by design (everything else runs everywhere):
#: - /readyz answers its documented 503 while no worker listens (none run here; test_api.py
#:   covers the 200), so "no 5xx" does not apply to it;
#: - the upload routes: a schema-valid multipart body carries arbitrary bytes under an arbitrary
#:   file name, which the service must refuse (415 for a .png, 422 for a zip that is no capture).
EXCLUDED = {
    ("GET", "/readyz"): [not_a_server_error],
    ("POST", "/register"): [positive_data_acceptance],
    ("POST", "/scans"): [positive_data_acceptance],
}


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(
        tmp_path_factory.mktemp("schemathesis"),
        {"PROSE_MAX_UPLOAD_BYTES": str(LIMIT), "PROSE_RATE_LIMIT_PER_MINUTE": "0"},
    )
    yield s
    stop_service(s)


@pytest.fixture(scope="module")
def queued_job(svc, pair) -> str:
    """A registration that stays queued (no workers), so the job routes also answer 200/409."""
    with svc.client() as c:
        files = {r: (f"{r}.zip", pair[r].read_bytes(), "application/zip") for r in ("reference", "source")}
        r = c.post("/register", files=files)
        assert r.status_code == 202, r.text
        return r.json()["id"]


@SCHEMA.parametrize()
@settings(
    max_examples=50,
    deadline=None,
    derandomize=True,
    suppress_health_check=[
        HealthCheck.function_scoped_fixture,
        HealthCheck.too_slow,
        HealthCheck.filter_too_much,
        HealthCheck.data_too_large,
    ],
)
def test_api_conforms_to_its_openapi_document(case, svc):
    excluded = EXCLUDED.get((case.operation.method.upper(), case.operation.path), [])
    case.call_and_validate(base_url=svc.url, timeout=30, excluded_checks=excluded)


@pytest.mark.parametrize(
    "method,path",
    [
        ("GET", "/jobs/{job_id}"),
        ("GET", "/jobs/{job_id}/result"),
        ("GET", "/jobs/{job_id}/artifacts"),
        ("DELETE", "/jobs/{job_id}"),
    ],
)
def test_routes_of_an_existing_job_conform(svc, queued_job, method, path):
    """The generated ids are unknown (404); these cases use a real job: 200 (status), 409 (result)."""
    case = SCHEMA[path][method].Case(path_parameters={"job_id": queued_job})
    response = case.call_and_validate(base_url=svc.url, timeout=30)
    assert response.status_code == (409 if path.endswith("/result") else 200)
