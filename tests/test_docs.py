"""The documentation: every internal link of README.md and docs/ resolves (file and anchor), the
README stays an entry page, and the MkDocs site builds without a warning with the API reference
rendered (headless Chromium, network off)."""

from __future__ import annotations

import functools
import http.server
import importlib.util
import re
import subprocess
import sys
import threading
import unicodedata
from pathlib import Path

import pytest

from tests.browser import chromium, console_errors, wait_for

ROOT = Path(__file__).resolve().parent.parent
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def slug(heading: str) -> str:
    """Python-Markdown's toc slug (MkDocs' default): ASCII, no punctuation, spaces to hyphens."""
    text = unicodedata.normalize("NFKD", heading).encode("ascii", "ignore").decode()
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def anchors(page: Path) -> set[str]:
    text = FENCE.sub("", page.read_text())
    return {slug(m.group(1).replace("`", "")) for m in re.finditer(r"^#{1,6} (.+?)\s*$", text, re.M)}


def links(page: Path) -> list[str]:
    text = FENCE.sub("", page.read_text())
    return [a or b for a, b in LINK.findall(text)]


def broken(page: Path) -> list[str]:
    out = []
    for target in links(page):
        if re.match(r"[a-z]+:", target):  # https:, mailto:: not ours to check
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            out.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            out.append(f"{target}: no heading #{anchor} in {dest.name}")
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_internal_link_resolves(page):
    assert broken(page) == []


def test_the_checker_sees_a_broken_file_and_a_broken_anchor(tmp_path):
    (tmp_path / "a.md").write_text("# A\n\n## Two words\n\n[ok](#two-words) [f](b.md) [x](#nope)\n")
    assert broken(tmp_path / "a.md") == ["b.md: no such file", "#nope: no heading #nope in a.md"]


def test_the_slug_is_the_toc_one():
    assert slug("VLM correspondence (method.md §5)") == "vlm-correspondence-methodmd-5"
    assert slug("API (OpenAPI 3.1: openapi/openapi.json, regenerate with make openapi)") == (
        "api-openapi-31-openapiopenapijson-regenerate-with-make-openapi"
    )


def test_the_readme_is_an_entry_page_linking_every_docs_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) < 300
    assert "make demo" in text and "make test" in text and "docs/img/report.png" in text
    linked = {Path(t.partition("#")[0]).name for t in links(ROOT / "README.md") if t.startswith("docs/")}
    pages = {p.name for p in (ROOT / "docs").glob("*.md")} - {"index.md"}
    assert pages <= linked, pages - linked


needs_mkdocs = pytest.mark.skipif(
    importlib.util.find_spec("mkdocs") is None, reason="mkdocs is not installed (pip install -e '.[dev]')"
)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    run = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    return out


@needs_mkdocs
def test_the_site_builds_strict_with_every_page(site):
    for page in ("index", "cli", "service", "api", "deployment"):
        assert (site / page / "index.html").exists() or (site / f"{page}.html").exists(), page
    assert (site / "openapi.json").read_bytes() == (ROOT / "openapi" / "openapi.json").read_bytes()


@needs_mkdocs
def test_the_api_reference_renders_offline(site):
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with chromium() as driver:
            driver.get(f"http://127.0.0.1:{server.server_port}/api/")
            count = (
                "const f = document.querySelector('iframe.swagger-ui-iframe');"
                "const d = f ? f.contentDocument : document;"
                "return d ? [...d.querySelectorAll('.opblock-summary-path')].map(e => e.textContent) : [];"
            )
            paths = wait_for(lambda: driver.execute_script(count), 60, "the API operations")
            assert "/register" in paths and "/jobs/{job_id}" in paths
            assert console_errors(driver) == []
    finally:
        server.shutdown()
