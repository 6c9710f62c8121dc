"""Settings of the HTTP service, passed to :func:`api.app.create_app`.

Only ``cli/`` and ``service/`` read environment variables (DESIGN.md, Layers): they build a
:class:`Settings` and hand it over; nothing here reads the environment. Invalid values raise pydantic's
``ValidationError`` naming the field and the bound.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

from pydantic import BaseModel, ConfigDict, Field, model_validator

KiB: Final = 1024
MiB: Final = 1024 * KiB
GiB: Final = 1024 * MiB


class Settings(BaseModel):
    """Where the service keeps its data, where it listens, and the limits it enforces."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    data_dir: Path = Field(description="SQLite database, frame files, sample logs, snapshots and exports")
    host: str = Field("127.0.0.1", min_length=1, description="address to bind (loopback by default)")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0: any free port)")
    max_body_bytes: int = Field(
        64 * MiB, ge=1 * KiB, description="request body limit of every route but uploads (413 over it)"
    )
    max_upload_bytes: int = Field(8 * GiB, ge=1 * KiB, description="request body limit of POST /v1/uploads")
    max_image_pixels: int = Field(
        40_000_000,
        ge=1,
        le=2**30,
        description="largest decoded image (width x height); also OPENCV_IO_MAX_IMAGE_PIXELS of the workers",
    )
    rate_limit_per_s: float = Field(100.0, gt=0.0, description="sustained requests per second per API key")
    rate_limit_burst: int = Field(
        400, ge=1, description="requests a key may send at once (token bucket size)"
    )
    max_live_sessions: int | None = Field(
        None, ge=1, description="sessions with a running worker (None: the number of cores)"
    )
    worker_nice: int = Field(
        10,
        ge=0,
        le=19,
        description="niceness added to each SLAM worker process over the API's (0: same CPU priority); "
        "keeps acknowledgements fast while workers use every core",
    )
    worker_background: bool = Field(
        True,
        description="run the SLAM workers as background work (Linux): a CPU scheduling group of their own "
        "(a new session's autogroup, at worker_nice) and the SCHED_IDLE class, so that API threads take a "
        "CPU first",
    )
    batch_worker_nice: int = Field(
        0,
        ge=0,
        le=19,
        description="niceness added to the worker of a batch upload's session (an upload is one job its "
        "client waits for; live sessions' workers use worker_nice)",
    )
    warm_spare_workers: int = Field(
        1,
        ge=0,
        le=64,
        description="worker processes kept spawned ahead, pipeline imported, so that a new session or upload "
        "starts in a ready process (0: spawn one per session)",
    )
    idle_evict_s: float = Field(
        300.0, gt=0.0, description="a live session idle this long is snapshotted and evicted"
    )
    imu_wait_s: float = Field(
        0.5,
        ge=0.0,
        le=60.0,
        description="a frame of a session that fuses the IMU waits this long [s] after it was acknowledged "
        "for IMU samples covering its timestamp, then is tracked with the IMU stored by then (its pose "
        "event says imu_covered: false)",
    )
    # Archive bounds of uploads (io.sequence_source.ArchiveLimits; the defaults are its defaults).
    max_archive_member_bytes: int = Field(512 * MiB, ge=1, description="one archive member, uncompressed")
    max_archive_total_bytes: int = Field(
        16 * GiB, ge=1, description="all members of an archive, uncompressed"
    )
    max_archive_members: int = Field(200_000, ge=1, description="regular files in an archive")
    max_archive_compression_ratio: float = Field(
        100.0, ge=1.0, description="uncompressed / compressed size of an archive (zip bombs)"
    )

    @model_validator(mode="after")
    def _limits(self) -> Settings:
        if self.max_upload_bytes < self.max_body_bytes:
            raise ValueError(
                f"max_upload_bytes ({self.max_upload_bytes}) must be at least max_body_bytes ({self.max_body_bytes})"
            )
        return self
