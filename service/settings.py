"""Service configuration: environment variables with the prefix ``DPC_`` (or keyword arguments), built in
``create_app()``, never at import time.

    DPC_MODEL_DIR=artifacts DPC_API_KEYS_FILE=keys.json uvicorn service.app:app
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.schemas import FALLBACK_NAMES, FallbackName

__all__ = ["ENV_PREFIX", "Settings"]

ENV_PREFIX = "DPC_"


class Settings(BaseSettings):
    """Everything the service can be configured with; each field is also read from ``DPC_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, frozen=True, protected_namespaces=())

    model_dir: Path = Field(default=Path("artifacts"), description="Directory whose *.onnx files are served, "
                            "each named by its file stem (not recursive).")
    api_keys_file: Path | None = Field(default=None, description="JSON file of API keys (see service/auth.py).")
    api_keys: str | None = Field(default=None, description="API keys as JSON text, same form as the file; "
                                 "used together with the file.")
    max_body_bytes: int = Field(default=1 << 20, ge=1024, description="Largest request body accepted, bytes (413 "
                                "above).")
    max_batch: int = Field(default=1024, ge=1, description="Most requests in one /v1/control/batch call.")
    fallback: FallbackName = Field(default="midpoint", description="Safe trajectory answered when the network's "
                                   f"output is not finite: one of {list(FALLBACK_NAMES)} of the input bounds.")
    intra_op_threads: int = Field(default=1, ge=1, description="onnxruntime intra-op threads per model.")
    log_level: str = Field(default="INFO", description="Python logging level of the JSON logs.")
    access_log: bool = Field(default=True, description="Log one JSON line per request.")

    @field_validator("log_level")
    @classmethod
    def _known_level(cls, value: str) -> str:
        levels = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
        if value.upper() not in levels:
            raise ValueError(f"log_level must be one of {list(levels)}, got {value!r}")
        return value.upper()
