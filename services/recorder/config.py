"""Settings of ``t2h record`` (table ``[record]``)."""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, field_validator

from t2h.schemas import keys
from t2h.services.runtime.config import Frozen, ServiceSettings


class RecordConfig(Frozen):
    out: str = Field("", description="output MCAP file; empty = recordings/<UTC date-time>.mcap")
    keys: list[str] = Field(default_factory=lambda: ["**"], description="key patterns below t2h/<robot>/ to record "
                            "(e.g. [\"tactile/**\", \"haptics/**\"]); liveliness is recorded unless 'liveliness' is off")
    liveliness: bool = Field(True, description="record the services' liveliness tokens (who was alive when)")
    duration_s: float = Field(0.0, ge=0, description="stop after this long [simulated s]; 0 = until SIGINT/SIGTERM")
    overwrite: bool = Field(False, description="replace an existing file")
    compression: Literal["zstd", "lz4", "none"] = Field("zstd", description="chunk compression")
    chunk_size_kb: int = Field(4096, ge=64, le=65536, description="chunk size before compression [KiB]")
    chunk_max_age_s: float = Field(1.0, gt=0, le=60, description="close a chunk at least this often: what a crash "
                                   "can lose at most [wall s]")
    queue_mb: int = Field(256, ge=8, le=8192, description="bound of the receive queue; beyond it samples are dropped "
                          "and counted [MiB]")
    stop_drain_s: float = Field(1.0, ge=0, le=600, description="on SIGINT/SIGTERM, write what is still queued for at "
                                "most this long, then finalise (the rest is counted as dropped) [wall s]")
    progress_interval_s: float = Field(1.0, gt=0, description="progress line period on stderr [wall s]")
    services_config: str = Field("", description="TOML file the services were started with (their effective "
                                 "configuration goes into the file's metadata); empty = record.config's own --config")
    service_overrides: list[str] = Field(default_factory=list, description="--set overrides the services were "
                                         "started with (haptics.alpha=500, ...), for the metadata")

    @field_validator("keys")
    @classmethod
    def _keys(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("at least one key pattern (** = everything)")
        for p in v:
            keys.below("robot", p)  # raises on a bad pattern
        return v


class RecordSettings(ServiceSettings):
    section: ClassVar[str] = "record"
    record: RecordConfig = Field(default_factory=RecordConfig)
