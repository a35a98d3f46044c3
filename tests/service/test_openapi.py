"""The committed OpenAPI document matches the app (regenerate with `make openapi`)."""

from __future__ import annotations

import json

from service.openapi import DEFAULT_PATH, spec_text


def test_committed_spec_has_no_drift():
    committed = DEFAULT_PATH.read_text(encoding="utf-8")
    assert committed == spec_text(), "openapi/openapi.json is stale: run `make openapi` and commit it"


def test_spec_documents_every_route_and_error():
    spec = json.loads(DEFAULT_PATH.read_text(encoding="utf-8"))
    assert spec["openapi"].startswith("3.1")
    ops = {(path, method) for path, methods in spec["paths"].items() for method in methods}
    assert ops == {
        ("/register", "post"),
        ("/scans", "post"),
        ("/scans/{scan_id}", "get"),
        ("/jobs/{job_id}", "get"),
        ("/jobs/{job_id}", "delete"),
        ("/jobs/{job_id}/result", "get"),
        ("/jobs/{job_id}/artifacts", "get"),
        ("/jobs/{job_id}/artifacts/{name}", "get"),
        ("/healthz", "get"),
        ("/readyz", "get"),
        ("/metrics", "get"),
    }
    register = spec["paths"]["/register"]["post"]
    assert set(register["responses"]) == {"202", "400", "401", "404", "409", "413", "415", "422", "429", "503"}
    assert "multipart/form-data" in register["requestBody"]["content"]
    assert register["responses"]["413"]["content"] == {
        "application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}
    }


def test_spec_documents_the_presets_and_the_trust_boundary_of_options():
    """Issue 12 item 2: ``{"preset": ...}`` in options, with every preset name of ``prose register
    --preset``; and that deployment-only fields are refused."""
    from prose.config import PRESETS

    spec = json.loads(DEFAULT_PATH.read_text(encoding="utf-8"))
    for path in ("/register", "/scans"):
        schema = spec["paths"][path]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
        text = schema["properties"]["options"]["description"]
        assert '{"preset": "foundation", ...}' in text, path
        assert ", ".join(sorted(PRESETS)) in text, path
        assert "setting one is a 422" in text and "vlm.endpoint" in text, path
