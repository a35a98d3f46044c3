"""Completion webhooks, signed per the Standard Webhooks scheme.

Headers: ``webhook-id`` (the same on every retry of one message), ``webhook-timestamp`` (Unix
seconds) and ``webhook-signature: v1,<base64 HMAC-SHA256(key, "<id>.<timestamp>.<body>")>``,
where ``key`` is the base64-decoded part of a ``whsec_...`` secret (any other secret is used as
its UTF-8 bytes). Delivery runs as a ``cpu`` queue job; non-2xx answers and network errors are
retried ``PROSE_WEBHOOK_ATTEMPTS`` times in all, with doubling delays. The callback URL is
checked again at delivery (its DNS may have changed since submission).

The message: ``{type: "<kind>.<status>", timestamp, data: {id, kind, status, links, error}}``,
with the links of the job's status body (:func:`jobs.records.resource_links`).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import ipaddress
import json
import logging
import socket
import time
from urllib.parse import urlsplit

import httpx
from redis import Redis

from jobs.queues import WEBHOOK_FUNC, current_job, queue
from jobs.records import JobRecord, JobRecords, WebhookDelivery, resource_links
from jobs.settings import Settings, get_settings

log = logging.getLogger("prose.webhooks")


class CallbackRefused(ValueError):
    """A callback URL the service will not call (the message says why)."""


def secret_key(secret: str) -> bytes:
    if secret.startswith("whsec_"):
        return base64.b64decode(secret[len("whsec_") :])
    return secret.encode()


def sign(secret: str, msg_id: str, timestamp: int, body: bytes) -> str:
    mac = hmac.new(secret_key(secret), f"{msg_id}.{timestamp}.".encode() + body, hashlib.sha256).digest()
    return "v1," + base64.b64encode(mac).decode()


def check_callback_url(url: str, allow_private: bool) -> None:
    """Refuse non-http(s) URLs, credentials in the URL and, unless allowed, hosts that resolve to
    loopback, private, link-local, multicast or reserved addresses."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise CallbackRefused(f"callback_url must be an absolute http(s) URL, got {url!r}")
    if parts.username or parts.password:
        raise CallbackRefused("callback_url must not carry credentials")
    try:
        infos = socket.getaddrinfo(
            parts.hostname, parts.port or (443 if parts.scheme == "https" else 80), type=socket.SOCK_STREAM
        )
    except socket.gaierror as exc:
        raise CallbackRefused(f"callback_url host {parts.hostname!r} does not resolve ({exc.strerror})") from None
    if allow_private:
        return
    for info in infos:
        addr = ipaddress.ip_address(info[4][0])
        if not addr.is_global:
            raise CallbackRefused(
                f"callback_url host {parts.hostname!r} resolves to {addr}, a loopback/private/reserved address; "
                "such callbacks are refused unless PROSE_ALLOW_PRIVATE_CALLBACKS=true"
            )


def enqueue_delivery(conn: Redis, rec: JobRecord, settings: Settings) -> None:
    """Queue the completion webhook of ``rec`` when it has a callback URL (the delivery reads the
    record again, so it reports the status stored by then)."""
    if not rec.callback_url:
        return
    queue(conn, "cpu").enqueue(
        WEBHOOK_FUNC,
        args=(rec.id,),
        job_id=f"{rec.id}-webhook",
        job_timeout=settings.stage_timeout("webhook"),
        result_ttl=3600,
    )


def payload(rec: JobRecord) -> dict:
    data = {"id": rec.id, "kind": rec.kind, "status": rec.status, "links": resource_links(rec.kind, rec.id)}
    if rec.error:
        data["error"] = rec.error
    return {"type": f"{rec.kind}.{rec.status}", "timestamp": rec.updated_at, "data": data}


def deliver(job_id: str) -> dict:
    """RQ job: POST the signed completion message, retrying with doubling delays."""
    settings = get_settings()
    records = JobRecords(current_job().connection)
    rec = records.get(job_id)
    if rec is None or not rec.callback_url:
        return {"delivered": False, "why": "no job or no callback"}
    body = json.dumps(payload(rec), separators=(",", ":")).encode()
    msg_id = f"msg_{job_id}_{rec.status}"
    delay, attempts = settings.webhook_backoff_s, []
    for attempt in range(1, settings.webhook_attempts + 1):
        status = _attempt(rec.callback_url, settings, msg_id, body)
        attempts.append(status)
        records.set_fields(job_id, webhook=WebhookDelivery(attempts=attempts, delivered=status == "2xx"))
        if status == "2xx":
            return {"delivered": True, "attempts": attempt}
        if attempt < settings.webhook_attempts:
            time.sleep(delay)
            delay *= 2
    log.warning(
        "webhook of job %s to %s not delivered after %d attempts: %s", job_id, rec.callback_url, len(attempts), attempts
    )
    return {"delivered": False, "attempts": attempts}


def _attempt(url: str, settings: Settings, msg_id: str, body: bytes) -> str:
    try:
        check_callback_url(url, settings.allow_private_callbacks)
    except CallbackRefused as exc:
        return f"refused: {exc}"
    ts = int(time.time())
    headers = {
        "content-type": "application/json",
        "webhook-id": msg_id,
        "webhook-timestamp": str(ts),
        "webhook-signature": sign(settings.webhook_secret, msg_id, ts, body),
    }
    try:
        resp = httpx.post(
            url, content=body, headers=headers, timeout=settings.webhook_timeout_s, follow_redirects=False
        )
    except httpx.HTTPError as exc:
        return f"error: {type(exc).__name__}"
    return "2xx" if 200 <= resp.status_code < 300 else str(resp.status_code)
