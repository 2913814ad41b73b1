"""Service settings, read from the environment with the prefix ``MEGCAL_``."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from urllib.parse import urlsplit

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


# A lease lasts at least this many heartbeats.
LEASE_PER_HEARTBEAT = 3


def _split(urls: str) -> list[str]:
    return [u.strip() for u in urls.split(",") if u.strip()]


class Settings(BaseSettings):
    """Everything the API and the workers are configured by.

    Durations are in seconds, sizes in bytes.
    """

    model_config = SettingsConfigDict(env_prefix="MEGCAL_", frozen=True)

    data_dir: Path = Path("./megcal-data")
    database_url: str | None = Field(
        default=None, description="SQLAlchemy URL; SQLite in the data directory when unset."
    )
    workers: int = Field(default=1, ge=0, description="Local worker processes `megcal serve` starts.")
    max_upload_bytes: int = Field(default=4 * 2**30, gt=0)
    lease_seconds: float = Field(default=60.0, gt=0, description="How long a claimed job stays claimed without a heartbeat.")
    heartbeat_seconds: float = Field(
        default=10.0, gt=0, description=f"How often a running job's lease is renewed; at most 1/{LEASE_PER_HEARTBEAT} of the lease."
    )
    max_attempts: int = Field(default=3, ge=1, description="Claims of one job before it is failed for good.")
    poll_seconds: float = Field(
        default=0.1, gt=0, description="How often an idle worker looks for a job (a read; it claims when there is one)."
    )
    solver_max_jobs: int = Field(default=50, ge=1, description="Jobs a worker's solver process serves before it is replaced.")
    solver_max_rss_mb: int = Field(
        default=2048, ge=64, description="A solver process resident in more than this (MiB) after a job is replaced."
    )
    solver_segfault_session: str | None = Field(
        default=None, description="Tests only: the solver crashes with SIGSEGV on this session's jobs."
    )
    page_size: int = Field(default=50, ge=1, le=1000)
    failed_auth_audit_seconds: float = Field(
        default=10.0, ge=0, description="At most one audit record of failed authentication per client address per this."
    )
    access_log: bool = False
    fif_parse_seconds: float = Field(
        default=10.0, gt=0, description="Wall-clock limit of reading one uploaded FIF file, plus its size at 8 MiB/s."
    )
    fif_parse_bytes: int = Field(
        default=2 * 2**30, ge=256 * 2**20, description="Address space (RLIMIT_AS) of the child that reads an uploaded FIF file."
    )
    max_body_bytes: int = Field(
        default=16 * 2**20, gt=0, description="The largest body of any route that is not an upload, whatever its Content-Type."
    )
    render_processes: int = Field(
        default=2, ge=1, le=16, description="Processes that draw the reports' figures, so that a report's four are drawn at once."
    )
    diff_z_threshold: float = Field(
        default=5.0, gt=0, allow_inf_nan=False, description="A change between two versions counts as a move above this many sd."
    )
    diff_position_floor: float = Field(
        default=1e-4, ge=0, allow_inf_nan=False, description="The smallest displacement (m) that counts as a move, however significant."
    )
    diff_normal_floor: float = Field(
        default=3e-3, ge=0, allow_inf_nan=False, description="The smallest rotation of a normal (rad) that counts as a move."
    )
    diff_gain_floor: float = Field(
        default=1e-3, ge=0, allow_inf_nan=False, description="The smallest relative gain change that counts as a move."
    )
    notify_urls: str = Field(
        default="", description="Webhooks (comma-separated http(s) URLs) POSTed a JSON notification of each event: "
        "a version needs review, a job failed, a version moved sensors against the active one; none when empty."
    )
    notify_attempts: int = Field(default=5, ge=1, le=20, description="Tries of one notification to one webhook before it is dropped (logged).")
    notify_backoff_seconds: float = Field(
        default=2.0, gt=0, allow_inf_nan=False, description="The pause before a notification's first retry; it doubles with each one."
    )
    notify_timeout_seconds: float = Field(default=5.0, gt=0, allow_inf_nan=False, description="The time one webhook request may take.")
    forwarded_allow_ips: str = Field(
        default="", description="Proxies (comma-separated addresses) whose X-Forwarded-* headers are trusted; none when empty."
    )

    @model_validator(mode="after")
    def _heartbeat_inside_the_lease(self) -> Settings:
        # A lease must survive a few late or failed heartbeats (a loaded host,
        # a database restart) before another worker may take a live job.
        if self.heartbeat_seconds * LEASE_PER_HEARTBEAT > self.lease_seconds:
            raise ValueError(
                f"MEGCAL_HEARTBEAT_SECONDS ({self.heartbeat_seconds}) must be at most MEGCAL_LEASE_SECONDS / "
                f"{LEASE_PER_HEARTBEAT} ({self.lease_seconds / LEASE_PER_HEARTBEAT:g}), so that a few missed "
                "heartbeats do not lose a live worker its job"
            )
        return self

    @field_validator("notify_urls")
    @classmethod
    def _webhooks_are_http(cls, value: str) -> str:
        wrong = [u for u in _split(value) if urlsplit(u).scheme not in ("http", "https") or not urlsplit(u).netloc]
        if wrong:
            raise ValueError(f"MEGCAL_NOTIFY_URLS holds {', '.join(map(repr, wrong))}: each must be an http:// or https:// URL")
        return value

    @cached_property
    def notify_targets(self) -> tuple[str, ...]:
        """The webhooks of MEGCAL_NOTIFY_URLS, in order."""
        return tuple(_split(self.notify_urls))

    @cached_property
    def sqlalchemy_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'megcal.db').resolve()}"
