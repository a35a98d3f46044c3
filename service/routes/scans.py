"""``GET /scans/{id}`` (``POST /scans`` is a submission: :mod:`service.routes.submissions`)."""

from __future__ import annotations

from fastapi import APIRouter

from service import models
from service.deps import Owner, RecordsDep, SettingsDep, StoreDep
from service.problems import responses
from service.views import poll_response

router = APIRouter(prefix="/scans")


@router.get("/{scan_id}", response_model=models.ScanStatus, responses=responses(401, 404, 503))
async def scan(scan_id: str, owner: Owner, records: RecordsDep, store: StoreDep, settings: SettingsDep):
    return await poll_response(records, store, scan_id, owner, "scan", settings.poll_after_s)
