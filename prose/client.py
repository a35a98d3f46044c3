"""A small client of the PROSE service: submit, wait with backoff, fetch the result.

```python
from prose.client import Client
with Client("http://127.0.0.1:8000", api_key="...") as c:
    job = c.submit("ref.zip", "src.zip", options={"registration": {"icp": True}})
    status = c.wait(job["id"])          # raises ServiceError when the job failed or was canceled
    result = c.result(job["id"])        # the prose.result/1 document
```
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # imported where used: httpx costs 0.09 s that `prose register` does not need
    import httpx


class ServiceError(RuntimeError):
    """An error answer of the service (its problem document) or a job that did not succeed."""

    def __init__(self, message: str, status: int | None = None, problem: dict | None = None):
        super().__init__(message)
        self.status, self.problem = status, problem or {}


class ServiceUnavailable(RuntimeError):
    """A service process exited, or did not answer, before it was up."""


def wait_until_up(
    url: str, path: str = "/healthz", process=None, timeout_s: float = 30.0, interval_s: float = 0.2
) -> None:
    """Poll ``GET url + path`` until it answers 200 (``/healthz``: the API runs; ``/readyz``: it
    can also take jobs). ``process``: the ``subprocess.Popen`` serving it; its exit ends the wait
    at once. Raises :class:`ServiceUnavailable` with what happened."""
    import httpx

    target = url.rstrip("/") + path
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise ServiceUnavailable(
                f"the service process exited with code {process.returncode} before GET {target} answered 200"
            )
        try:
            if httpx.get(target, timeout=max(1.0, interval_s)).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(interval_s)
    raise ServiceUnavailable(f"GET {target} did not answer 200 within {timeout_s:.0f} s")


class Client:
    def __init__(self, url: str, api_key: str | None = None, timeout_s: float = 60.0):
        import httpx

        headers = {"X-API-Key": api_key} if api_key else {}
        self.http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.http.close()

    def _check(self, resp: httpx.Response) -> dict:
        if resp.status_code >= 400:
            try:
                problem = resp.json()
            except ValueError:
                problem = {"detail": resp.text}
            raise ServiceError(
                f"{resp.request.method} {resp.request.url.path}: {resp.status_code} {problem.get('detail', '')}",
                resp.status_code,
                problem,
            )
        return resp.json()

    def submit(
        self,
        reference: str | Path | None = None,
        source: str | Path | None = None,
        *,
        reference_scan: str | None = None,
        source_scan: str | None = None,
        options: dict | None = None,
        callback_url: str | None = None,
        idempotency_key: str | None = None,
    ) -> dict:
        """POST /register; a capture is a file path or, with ``*_scan``, a stored scan id."""
        data: dict[str, str] = {}
        if options:
            data["options"] = json.dumps(options)
        if callback_url:
            data["callback_url"] = callback_url
        for role, scan in (("reference", reference_scan), ("source", source_scan)):
            if scan:
                data[f"{role}_scan"] = scan
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        handles = {}
        try:
            for role, path in (("reference", reference), ("source", source)):
                if path is not None:
                    handles[role] = (Path(path).name, open(path, "rb"), "application/octet-stream")
            return self._check(self.http.post("/register", data=data, files=handles, headers=headers))
        finally:
            for _, fh, _ in handles.values():
                fh.close()

    def scan(self, capture: str | Path, options: dict | None = None) -> dict:
        with open(capture, "rb") as fh:
            data = {"options": json.dumps(options)} if options else {}
            return self._check(
                self.http.post(
                    "/scans", data=data, files={"capture": (Path(capture).name, fh, "application/octet-stream")}
                )
            )

    def status(self, job_id: str, kind: str = "jobs") -> dict:
        return self._check(self.http.get(f"/{kind}/{job_id}"))

    def wait(
        self,
        job_id: str,
        timeout_s: float = 3600.0,
        kind: str = "jobs",
        max_delay_s: float = 10.0,
        on_status: Callable[[dict], None] | None = None,
    ) -> dict:
        """Poll until the job ends, backing off (with jitter) from the server's Retry-After up to
        ``max_delay_s``; raises ServiceError when it failed or was canceled, TimeoutError on timeout.
        ``on_status`` sees every polled status body (``prose.progress.JobFollower`` shows it)."""
        deadline = time.monotonic() + timeout_s
        delay = 0.2
        while True:
            resp = self.http.get(f"/{kind}/{job_id}")
            body = self._check(resp)
            if on_status is not None:
                on_status(body)
            if body["status"] == "succeeded":
                return body
            if body["status"] in ("failed", "canceled"):
                detail = (body.get("error") or {}).get("detail", body["status"])
                raise ServiceError(f"job {job_id} {body['status']}: {detail}", problem=body.get("error"))
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {body['status']} after {timeout_s} s")
            hint = float(resp.headers.get("retry-after", delay))
            time.sleep(min(max_delay_s, max(delay, hint * 0.5)) * random.uniform(0.8, 1.2))
            delay = min(max_delay_s, delay * 1.5)

    def result(self, job_id: str) -> dict[str, Any]:
        return self._check(self.http.get(f"/jobs/{job_id}/result"))

    def report(self, job_id: str) -> str:
        """The job's HTML report (``GET /jobs/{id}/report``)."""
        resp = self.http.get(f"/jobs/{job_id}/report")
        if resp.status_code >= 400:
            self._check(resp)
        return resp.text

    def cancel(self, job_id: str) -> dict:
        return self._check(self.http.delete(f"/jobs/{job_id}"))
