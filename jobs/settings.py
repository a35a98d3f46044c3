"""Service settings, read from ``PROSE_*`` environment variables (pydantic-settings).

Every field is documented in README.md ("Service"). Nested dicts (``stage_timeouts_s``) are JSON.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from jobs.queues import QUEUES
from prose.config import deep_merge

#: Wall-clock limit of each stage job, seconds (RQ job_timeout); overridable per stage.
DEFAULT_STAGE_TIMEOUTS_S = {
    "decode": 600,
    "geometry": 1800,
    "listing": 1800,
    "segmentation": 1800,
    "fusion": 900,
    "correspondence": 1800,
    "registration": 900,
    "finalize": 300,
    "webhook": 120,
}


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PROSE_", extra="ignore", frozen=True)

    redis_url: str | None = Field(
        None, description="Redis URL; unset: `prose serve` starts an embedded redis-server under the store."
    )
    store_dir: Path = Field(
        Path("prose-store"),
        description="Local artifact store (uploads, stage artifacts, job files, embedded Redis data).",
    )
    api_keys: str = Field(
        "",
        description="Comma-separated SHA-256 hex digests of the accepted API keys (X-API-Key); empty: no auth, "
        "loopback bind only.",
    )
    max_upload_bytes: int = Field(
        2 << 30, gt=0, description="Largest request body of POST /register and /scans, enforced while streaming."
    )
    rate_limit_per_minute: int = Field(
        120, ge=0, description="POST /register and /scans per API key (or client address) per minute; 0 disables."
    )
    allow_private_callbacks: bool = Field(
        False, description="Allow callback_url hosts on loopback / private / link-local ranges."
    )
    webhook_secret: str = Field(
        "", description="Standard Webhooks secret ('whsec_' + base64, or raw text); empty: callbacks are refused."
    )
    webhook_attempts: int = Field(5, ge=1, description="Webhook delivery attempts (first + retries).")
    webhook_backoff_s: float = Field(2.0, ge=0, description="First retry delay of a webhook; doubles per attempt.")
    webhook_timeout_s: float = Field(10.0, gt=0, description="Timeout of one webhook delivery.")
    stage_retries: int = Field(
        2, ge=0, description="Retries of a stage whose worker died mid-stage (stage errors are not retried)."
    )
    stage_timeouts_s: dict[str, int] = Field(
        default_factory=dict, description="Per-stage RQ timeouts, seconds, merged onto the defaults."
    )
    retention: Literal["delete", "keep"] = Field(
        "delete",
        description="'delete': DELETE /jobs/{id} and the expiry of a record remove the job's uploads and files and "
        "the stage artifacts no other job or scan uses (jobs.retention); 'keep' keeps everything.",
    )
    job_ttl_s: int = Field(7 * 24 * 3600, gt=0, description="How long finished job records stay in Redis.")
    poll_after_s: int = Field(1, ge=1, description="Retry-After sent while a job is not finished.")
    default_options: dict = Field(
        default_factory=dict,
        description="JSON configuration merged under every submission's options (the deployment's VLM server: "
        '{"vlm": {"base_url": ...}}); the client\'s options win.',
    )
    embedded_workers: str = Field(
        ",".join(QUEUES),
        description="`prose serve` without PROSE_REDIS_URL: queues of the one local worker it starts ('' = none).",
    )

    @property
    def api_key_hashes(self) -> frozenset[str]:
        return frozenset(h.strip().lower() for h in self.api_keys.split(",") if h.strip())

    def with_default_options(self, options: dict) -> dict:
        """``options`` deep-merged onto ``default_options`` (the submission's values win)."""
        return deep_merge(self.default_options, options)

    def stage_timeout(self, stage: str) -> int:
        return int({**DEFAULT_STAGE_TIMEOUTS_S, **self.stage_timeouts_s}.get(stage, 600))


def get_settings() -> Settings:
    return Settings()
