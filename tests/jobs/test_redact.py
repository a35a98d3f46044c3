"""Server paths out of client-facing messages (jobs.redact)."""

from __future__ import annotations

from jobs.redact import strip_paths

STORE = "/srv/prose-store"


def test_uploads_and_extraction_folders_leave_the_clients_own_names():
    assert strip_paths(f"{STORE}/uploads/job_1/reference.zip: not a zip", [STORE]) == "reference.zip: not a zip"
    assert strip_paths("/tmp/prose-capture-x1y2/images/0001.png is truncated", [STORE], ["/tmp"]) == (
        "images/0001.png is truncated"
    )


def test_other_server_paths_are_hidden_urls_and_api_routes_are_kept():
    text = (
        f"artifact {STORE}/artifacts/decode/abc is missing; weights '/models/vggt.pt' not in the cache "
        "(/root/.cache/huggingface/hub); server http://10.0.0.2:8000/v1/chat/completions answered 500, up to /v1"
    )
    assert strip_paths(text, [STORE], []) == (
        "artifact artifacts/decode/abc is missing; weights '<server>/vggt.pt' not in the cache "
        "(<server>/hub); server http://10.0.0.2:8000/v1/chat/completions answered 500, up to /v1"
    )


def test_a_store_given_through_a_symlink_is_stripped_both_ways(tmp_path):
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real)
    message = f"{real}/uploads/job_2/source.mp4: bad header"
    assert strip_paths(message, [tmp_path / "link"], []) == "source.mp4: bad header"
