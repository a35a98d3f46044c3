"""``GET /scans/{id}`` (``POST /scans`` is a submission: :mod:`service.routes.submissions`)."""

from __future__ import annotations

from fastapi import APIRouter

from service import models
from service.deps import OwnedScan, SettingsDep, StoreDep
from service.problems import responses
from service.views import status_response

router = APIRouter(prefix="/scans")


@router.get("/{scan_id}", response_model=models.ScanStatus, responses=responses(401, 404, 503))
async def scan(rec: OwnedScan, store: StoreDep, settings: SettingsDep):
    return await status_response(rec, store, settings.poll_after_s)
