"""From the multipart body of ``POST /register`` / ``POST /scans`` to a checked
:class:`jobs.submission.Submission`, and the Idempotency-Key of a submission.

The form streams to the store (:mod:`service.uploads`); then, before anything is recorded: the
inputs (a file or a stored scan per role), the options (parsed within bounds, refused when they
set a deployment-only field, merged onto the deployment's options with the presets expanded,
built into a configuration) and the callback URL are checked, each failure a problem document.
"""

from __future__ import annotations

import hashlib
import json

from fastapi import Request
from redis.asyncio import Redis
from starlette.concurrency import run_in_threadpool

from jobs.keys import idempotency_key
from jobs.redact import strip_paths
from jobs.settings import Settings
from jobs.store import LocalStore
from jobs.submission import Submission, Upload
from jobs.webhooks import CallbackRefused, check_callback_url
from prose.chain import Kind
from prose.config import ConfigError, MalformedDocument, build_config, json_object
from service.problems import ProblemError
from service.uploads import BadRequest, Form, read_form

#: The file parts and text fields of each kind of submission.
FILE_PARTS = {"registration": ("reference", "source"), "scan": ("capture",)}
TEXT_FIELDS = {
    "registration": ("options", "callback_url", "reference_scan", "source_scan"),
    "scan": ("options", "callback_url"),
}
#: The capture of a scan is stored, and parsed, as the job's reference.
_ROLE_OF = {"capture": "reference"}


async def read_submission_form(request: Request, kind: Kind, job_id: str, store: LocalStore, limit: int) -> Form:
    return await read_form(
        request.stream(),
        request.headers.get("content-type"),
        limit,
        FILE_PARTS[kind],
        TEXT_FIELDS[kind],
        lambda name, suffix: store.upload_path(job_id, _ROLE_OF.get(name, name), suffix),
    )


def inputs(kind: Kind, form: Form) -> tuple[dict[str, Upload], dict[str, str]]:
    """(role -> upload, role -> scan id) of the form; BadRequest when a role has neither or both."""
    if kind == "scan":
        if "capture" not in form.files:
            raise BadRequest("missing the 'capture' file part")
        f = form.files["capture"]
        return {"reference": Upload(f.path, f.sha256)}, {}
    uploads, scans = {}, {}
    for role in FILE_PARTS["registration"]:
        has_file, scan = role in form.files, (form.fields.get(f"{role}_scan") or "").strip()
        if has_file and scan:
            raise BadRequest(f"give either the '{role}' file or '{role}_scan', not both")
        if not has_file and not scan:
            raise BadRequest(f"missing '{role}': send a capture file part or a '{role}_scan' id")
        if has_file:
            uploads[role] = Upload(form.files[role].path, form.files[role].sha256)
        else:
            scans[role] = scan
    return uploads, scans


def options_problem(exc: ConfigError, settings: Settings) -> ProblemError:
    """400 for options that are no JSON object or lie beyond its bounds, 422 for a configuration
    that does not validate or sets what only the deployment sets."""
    detail = strip_paths(str(exc), [settings.store_dir])
    return ProblemError(400 if isinstance(exc, MalformedDocument) else 422, "invalid-options", detail)


def request_options(form: Form) -> dict:
    """The request's own options (bounded parse; MalformedDocument)."""
    return json_object(form.fields.get("options"), "options")


async def submission(form: Form, kind: Kind, job_id: str, owner: str, settings: Settings) -> Submission:
    uploads, scans = inputs(kind, form)
    try:
        options = settings.job_options(request_options(form))
        conf = build_config(options)
    except ConfigError as exc:
        raise options_problem(exc, settings) from None
    callback = (form.fields.get("callback_url") or "").strip() or None
    if callback:
        if not settings.webhook_secret:
            raise ProblemError(
                422,
                "callback-refused",
                "callback_url given but the server has no webhook secret configured (PROSE_WEBHOOK_SECRET)",
            )
        try:
            await run_in_threadpool(check_callback_url, callback, settings.allow_private_callbacks)
        except CallbackRefused as exc:
            raise ProblemError(422, "callback-refused", str(exc)) from None
    return Submission(job_id, kind, owner, conf, options, uploads, scans, callback)


def payload_digest(form: Form, scans: dict[str, str]) -> str:
    """What an Idempotency-Key stands for: the options, callback, uploaded bytes and scan ids."""
    doc = {
        "options": request_options(form),
        "callback_url": form.fields.get("callback_url"),
        "files": {n: f.sha256 for n, f in form.files.items()},
        "scans": scans,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


class IdempotencyClaim:
    """An ``Idempotency-Key`` header claimed for one new job, or found used before.

    :meth:`claim` returns the job id of an earlier request with the same key and payload (a
    replay), None when this request now owns the key; 422 when the key was used with another
    payload. :meth:`release` gives the key up (the job could not be created)."""

    def __init__(self, conn: Redis, header: str, owner: str, kind: str, ttl_s: int):
        if not 1 <= len(header) <= 255:
            raise ProblemError(400, "bad-idempotency-key", "Idempotency-Key must be 1 to 255 characters")
        self.conn, self.ttl_s = conn, ttl_s
        self.key = idempotency_key(owner, kind, hashlib.sha256(header.encode()).hexdigest())

    async def claim(self, digest: str, job_id: str) -> str | None:
        if await self.conn.set(self.key, json.dumps({"digest": digest, "job_id": job_id}), nx=True, ex=self.ttl_s):
            return None
        stored = json.loads(await self.conn.get(self.key) or "{}")
        if stored.get("digest") != digest:
            raise ProblemError(
                422,
                "idempotency-mismatch",
                "this Idempotency-Key was used with a different payload; use a new key for a new request",
            )
        return stored["job_id"]

    async def release(self) -> None:
        await self.conn.delete(self.key)
