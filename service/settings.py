"""Every setting of the service, in one typed place (environment variables with the MGCN_ prefix)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

BUNDLED_MODELS = Path(__file__).parent / "models"


def usable_cores() -> int:
    """Cores this process may run on: a container's cpuset counts, where the OS can say so."""
    if hasattr(os, "sched_getaffinity"):  # Linux; not macOS or Windows
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MGCN_", extra="ignore")

    host: str = Field("127.0.0.1", description="bind address; 0.0.0.0 only inside a container")
    port: int = Field(8000, ge=1, le=65535)
    models_dir: Path = Field(BUNDLED_MODELS, description="folder of *.onnx models with their cards")
    threads: int = Field(1, ge=1, description="onnxruntime intra-op threads per batch; cores for the paper preset's "
                                                 "single-stream latency")
    allow_spinning: bool = Field(False, description="onnxruntime thread spinning: lower latency, busier cores")
    workers: int = Field(1, ge=1, description="worker processes on the port; more than one needs a shared "
                                               "session store")
    inference_lanes: int = Field(0, ge=0, description="batches of one model in flight at once per worker; 0: the "
                                                      "usable cores (cpuset included) / (workers x threads), at least "
                                                      "1, so the workers do not oversubscribe the cores")
    max_batch: int = Field(32, ge=1, le=1024, description="most windows in one onnxruntime call")
    max_queue: int = Field(256, ge=1, description="queued windows per model beyond which requests are shed")
    session_store: str = Field("memory", description="where HTTP sessions live: 'memory' (this process) or "
                                                     "'redis://host:port/db' (shared by workers and replicas)")
    session_ttl_s: float = Field(300.0, gt=0, description="idle sessions are evicted after this")
    max_sessions: int = Field(1000, ge=1)
    max_body_bytes: int = Field(1_000_000, ge=1024, description="largest HTTP body or websocket message")
    max_frames_per_message: int = Field(250, ge=10, description="most poses in one session append")
    max_batch_windows: int = Field(256, ge=1, description="most windows in one /v1/predict/batch")
    ws_compression: bool = Field(False, description="websocket permessage-deflate: CPU on every message, and "
                                                    "float poses barely compress")
    ws_max_messages_per_s: float = Field(200.0, gt=0, description="per-connection websocket message rate")
    ws_implementation: Literal["websockets-sansio", "websockets"] = Field(
        "websockets-sansio", description="uvicorn's websocket protocol: the websockets library's sans-I/O core, or "
                                         "its older asyncio implementation")
    api_key: SecretStr | None = Field(None, description="when set (and not empty), required on every route but "
                                                        "health checks")
    log_level: str = Field("info", pattern="^(debug|info|warning|error)$")
    shutdown_timeout_s: float = Field(10.0, gt=0, description="grace for in-flight work on SIGTERM")
    drain_s: float = Field(0.0, ge=0, le=300, description="on SIGTERM, keep serving this long with /readyz "
                                                          "answering 503 'draining' before the port closes, so a "
                                                          "balancer's health checks take the replica out of "
                                                          "rotation first (2 s is HAProxy's detection time in "
                                                          "deploy/haproxy.cfg: a check a second, down after two)")

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_is_unset(cls, value: object) -> object:
        """`MGCN_API_KEY=` (as compose files pass an unset variable) means no key, not a key nobody can send."""
        return None if value == "" else value

    @field_validator("session_store")
    @classmethod
    def _memory_or_redis(cls, value: str) -> str:
        if value != "memory" and not value.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError("MGCN_SESSION_STORE is 'memory' or a Redis URL, e.g. redis://127.0.0.1:6379/0")
        return value

    @model_validator(mode="after")
    def _default_lanes(self) -> Settings:
        if self.inference_lanes == 0:
            self.inference_lanes = max(1, usable_cores() // (self.workers * self.threads))
        return self
