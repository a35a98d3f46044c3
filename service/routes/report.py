"""``GET /jobs/{id}/report``: the HTML report of a succeeded registration (``prose.io.report``),
under the same key and ownership rules as its result.

The finalize stage writes ``report.html`` into the job folder; a job finished before reports
existed has none, and its page is rendered from the job's saved result files instead. The page
is self-contained, and its Content-Security-Policy lets it fetch nothing: a report viewed from
the API cannot reach out either.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import HTMLResponse
from starlette.concurrency import run_in_threadpool

from prose.io.result import REPORT, Result
from service.deps import OwnedJob, StoreDep
from service.problems import ProblemError, responses
from service.views import require_succeeded

router = APIRouter(prefix="/jobs")

#: Inline scripts, styles and data: images only; no connection, frame or form anywhere.
CSP = (
    "default-src 'none'; script-src 'unsafe-inline' 'unsafe-eval'; style-src 'unsafe-inline'; "
    "img-src data: blob:; font-src data:; worker-src blob:; base-uri 'none'; form-action 'none'; "
    "frame-ancestors 'none'"
)


def report_page(job_dir: Path) -> str | None:
    """The job's report: its ``report.html``, else rendered from its result files; None when the
    result was deleted (retention)."""
    page = job_dir / REPORT
    if page.is_file():
        return page.read_text(encoding="utf-8")
    if not (job_dir / "result.json").is_file():
        return None
    return Result.load(job_dir).report_html()


@router.get(
    "/{job_id}/report",
    response_class=HTMLResponse,
    responses={200: {"content": {"text/html": {}}}, **responses(401, 404, 409, 503)},
    summary="The HTML report of a succeeded job: verdict, top-down view, clouds, matches, changes, timings",
)
async def report(rec: OwnedJob, store: StoreDep):
    require_succeeded(rec)
    page = await run_in_threadpool(report_page, store.job_dir(rec.id))
    if page is None:
        raise ProblemError(404, "not-found", f"the result of job {rec.id} was deleted (retention)")
    return HTMLResponse(page, headers={"Content-Security-Policy": CSP, "Cache-Control": "private, max-age=300"})
