"""Settings: one typed class read from HEATSKIN_* environment variables."""

from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from worker.limits import Limits
from worker.storage import S3_SCHEME, parse_s3_url

PROJECT_ROOT = Path(__file__).resolve().parents[1]


class Settings(BaseSettings, Limits):
    """Every operational knob, with its unit in the name. Built explicitly: no global instance.

    The caps of one job (max_vertices, max_resolution, ...) are `Limits`' fields, inherited, so
    each is defined once and set like any other knob (HEATSKIN_MAX_VERTICES).
    """

    model_config = SettingsConfigDict(env_prefix="HEATSKIN_", extra="ignore", frozen=False)

    redis_url: str | None = Field(None, description="Redis to use; none starts a private one (embedded mode).")
    data_dir: Path = Field(Path("heatskin-data"), description="Uploads, results and the embedded Redis live here.")
    storage_url: str | None = Field(
        None, description="Where uploads and results live: s3://bucket/prefix or a folder; none: DATA_DIR/blobs."
    )
    max_upload_mb: int = Field(64, ge=1, le=2048, description="Largest request body accepted, in MiB.")
    result_ttl_hours: float = Field(24, gt=0, le=24 * 90, description="How long results are kept.")
    require_api_key: bool = Field(False, description="Single jobs need an X-API-Key too (batches always do).")
    api_key_hashes: list[str] = Field(default_factory=list, description="SHA-256 hex digests of accepted keys.")
    rate_limit_per_minute: int = Field(60, ge=1, description="Job submissions per key (or IP) per minute.")
    job_timeout_s: int = Field(600, ge=10, description="Job time limit at resolution 128; scales with resolution^3.")
    web_vendor_dir: Path = Field(
        PROJECT_ROOT / "node_modules" / "three", description="three.js from npm, served to the page (no CDN)."
    )
    docs_vendor_dir: Path = Field(
        PROJECT_ROOT / "node_modules" / "swagger-ui-dist",
        description="Swagger UI from npm, served to /docs (no CDN).",
    )
    cleanup_interval_s: float = Field(10, gt=0, description="How often expired results and dead jobs are swept.")
    redis_socket_timeout_s: float = Field(
        2.0, gt=0, le=60, description="The API's longest wait for one Redis reply; then it answers 503."
    )
    redis_connect_timeout_s: float = Field(2.0, gt=0, le=60, description="The longest wait to connect to Redis.")
    redis_retry_after_s: int = Field(5, ge=1, description="Retry-After of a 503 answered while Redis is away.")
    header_timeout_s: float = Field(
        10.0, gt=0, le=300, description="A connection whose request headers take longer is closed."
    )
    body_stall_timeout_s: float = Field(
        10.0, gt=0, le=300, description="A request body that sends nothing for this long is refused with 408."
    )
    worker_heartbeat_ttl_s: int = Field(
        30, ge=16, le=3600, description="A worker that has not heartbeaten for this long is counted dead."
    )
    supervise_interval_s: float = Field(
        0.5, gt=0, le=60, description="How often `heatskin serve` checks its Redis and workers and restarts the dead."
    )

    @field_validator("data_dir", mode="before")
    @classmethod
    def _named_data_dir(cls, value: object) -> object:
        if isinstance(value, str) and not value.strip():
            raise ValueError("HEATSKIN_DATA_DIR is empty: name a folder, or unset it for ./heatskin-data")
        return value

    @field_validator("storage_url")
    @classmethod
    def _storage_url(cls, value: str | None) -> str | None:
        if value is not None and value.startswith(S3_SCHEME):
            parse_s3_url(value)
        return value or None

    @field_validator("api_key_hashes")
    @classmethod
    def _hex_digests(cls, value: list[str]) -> list[str]:
        for digest in value:
            if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest.lower()):
                raise ValueError("api_key_hashes must be SHA-256 hex digests (64 hex characters), not keys")
        return [d.lower() for d in value]

    @property
    def limits(self) -> Limits:
        """The caps one job may reach, as the engine checks them."""
        return Limits(**self.model_dump(include=set(Limits.model_fields)))

    @property
    def store_url(self) -> str:
        """The blob store's URL or folder, as open_store takes it (and each job receives it)."""
        return self.storage_url or str(self.data_dir / "blobs")

    @property
    def max_upload_bytes(self) -> int:
        return self.max_upload_mb * 2**20

    @property
    def result_ttl_s(self) -> int:
        return int(self.result_ttl_hours * 3600)

    def timeout_for(self, resolution: int) -> int:
        """Job timeout in seconds for a resolution."""
        return int(self.job_timeout_s * max(1.0, (resolution / 128) ** 3))
