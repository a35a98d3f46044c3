"""Service settings, read from ``PROSE_*`` environment variables (pydantic-settings).

Every field is documented in docs/service.md. Nested dicts (``stage_timeouts_s``) are JSON.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from jobs.queues import QUEUES
from prose.config import (
    ConfigError,
    PipelineConfig,
    VLMConfig,
    build_config,
    check_client_options,
    check_request_bounds,
    compose_options,
    deep_merge,
    validate,
)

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
    access_log: Literal["all", "no-polls", "off"] = Field(
        "no-polls",
        description="The API's access log (one line per request, uvicorn's): 'all'; 'no-polls': every request but "
        "the polls answered 200 (GET /jobs/{id}, /scans/{id}; counted in /metrics all the same), which at 100 "
        "clients polling once a second are 100 lines a second and 0.1-0.2 ms of a poll's 0.5-0.7 ms of CPU; 'off'.",
    )
    default_options: dict = Field(
        default_factory=dict,
        description="JSON configuration of the deployment, merged under every submission's options: the fields "
        "only the deployment sets (limits, weights, devices, the VLM server) and defaults for the stage "
        "parameters, which a submission's options override; may name a \"preset\" (a submission's preset "
        "replaces it).",
    )
    vlm_endpoints: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description='JSON, name -> partial vlm section ({"base_url": ..., "api_key_env": ..., "model": ...}): the VLM '
        "endpoints a submission may choose by name (options.vlm.endpoint); 'default', when not listed, is the "
        "vlm section of PROSE_DEFAULT_OPTIONS.",
    )
    metrics_keys: str = Field(
        "",
        description="Comma-separated SHA-256 hex digests of the keys GET /metrics accepts (X-API-Key or Authorization: "
        "Bearer); empty: the API keys (none set: open).",
    )
    cpu_threads: int = Field(
        1,
        ge=0,
        description="OpenMP threads (OMP_NUM_THREADS, unless the environment sets it) of every worker's stages "
        "(Open3D, torch on the CPU); 0: the libraries' default (one per core). One thread: the CPU stages' work "
        "items are small and Open3D's extra threads spin-wait (one worker on 2 cores: 19.4 pairs/min with the "
        "default, 23.0 with one thread; docs/service.md).",
    )
    embedded_workers: str = Field(
        ",".join(QUEUES),
        description="`prose serve` without PROSE_REDIS_URL: queues of the one local worker it starts ('' = none).",
    )

    @field_validator("vlm_endpoints")
    @classmethod
    def _endpoints_are_vlm_sections(cls, value: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        for name, entry in value.items():
            if "endpoint" in entry:
                raise ValueError(
                    f"PROSE_VLM_ENDPOINTS[{name!r}]: an endpoint sets base_url, model, ...; not 'endpoint'"
                )
            try:
                validate(VLMConfig, entry, f"PROSE_VLM_ENDPOINTS[{name!r}]")
            except ConfigError as exc:
                raise ValueError(str(exc)) from None
        return value

    @model_validator(mode="after")
    def _default_options_build(self) -> Settings:
        try:
            build_config(self.job_options({}))
        except ConfigError as exc:
            raise ValueError(f"PROSE_DEFAULT_OPTIONS: {exc}") from None
        return self

    @property
    def api_key_hashes(self) -> frozenset[str]:
        return _digests(self.api_keys)

    @property
    def metrics_key_hashes(self) -> frozenset[str]:
        """The keys of GET /metrics: PROSE_METRICS_KEYS, else the API keys."""
        return _digests(self.metrics_keys) or self.api_key_hashes

    @property
    def vlm_endpoint_names(self) -> list[str]:
        return sorted({"default", *self.vlm_endpoints})

    def resolve_endpoint(self, options: dict) -> dict:
        """``options`` with the vlm settings of its ``vlm.endpoint`` (default: 'default') taken
        from this deployment's PROSE_VLM_ENDPOINTS; ConfigError listing the known names."""
        vlm = options.get("vlm", {})
        if not isinstance(vlm, dict):
            return options  # not a section: validation refuses it
        name = vlm.get("endpoint", "default")
        if not isinstance(name, str) or name not in self.vlm_endpoint_names:
            raise ConfigError(
                f"vlm.endpoint = {name!r} is not a VLM endpoint of this deployment; known: "
                f"{', '.join(self.vlm_endpoint_names)}"
            )
        entry = self.vlm_endpoints.get(name)
        return options if entry is None else deep_merge(options, {"vlm": entry})

    def job_options(self, request: dict) -> dict:
        """The options of a job from a request's: a deployment-only field refused, the presets
        expanded, the deployment's options under the request's, the VLM endpoint resolved, the
        result validated and the request's bounds checked (ConfigError naming the field)."""
        check_client_options(request)
        options = self.resolve_endpoint(compose_options(self.default_options, request))
        build_config(options)  # the model's own bounds first: its message names what is invalid
        check_request_bounds(request)
        return options

    def deployment_config(self) -> PipelineConfig:
        """The configuration of a request with no options (what workers check their models with)."""
        return build_config(self.job_options({}))

    def stage_timeout(self, stage: str) -> int:
        return int({**DEFAULT_STAGE_TIMEOUTS_S, **self.stage_timeouts_s}.get(stage, 600))


def _digests(text: str) -> frozenset[str]:
    return frozenset(h.strip().lower() for h in text.split(",") if h.strip())


def get_settings() -> Settings:
    return Settings()
