"""Structured logs: one JSON object per line on stderr, carrying the request id of the request being served.

    {"ts": "2026-12-13T09:40:01.123Z", "level": "INFO", "logger": "service.access", "msg": "request",
     "request_id": "5f0c...", "method": "POST", "route": "/v1/control", "status": 200, "duration_ms": 0.41}

The request id is the ``X-Request-ID`` header when the caller sends one (up to 128 printable characters), or a
new one; it is echoed in the response header of the same name.
"""

from __future__ import annotations

import contextvars
import logging
import sys
import time
import uuid

import orjson

__all__ = ["JsonFormatter", "configure_logging", "new_request_id", "request_id_var", "valid_request_id"]

request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)

_RESERVED = set(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {"message", "asctime", "taskName",
                                                                              "color_message"}  # uvicorn's ANSI copy


def new_request_id() -> str:
    """A fresh request id: 32 hex digits."""
    return uuid.uuid4().hex


def valid_request_id(value: str | None) -> bool:
    """Whether a caller's request id may be used as is: 1 to 128 printable ASCII characters."""
    return bool(value) and len(value) <= 128 and value.isascii() and value.isprintable()  # type: ignore[union-attr]


class JsonFormatter(logging.Formatter):
    """Formats a record as one JSON line: time, level, logger, message, request id, and the record's extras."""

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, object] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        request_id = request_id_var.get()
        if request_id is not None:
            entry["request_id"] = request_id
        for key, value in record.__dict__.items():
            if key not in _RESERVED and not key.startswith("_"):
                entry[key] = value
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return orjson.dumps(entry, default=str).decode()


def configure_logging(level: str = "INFO") -> None:
    """Send the ``service`` loggers' records to stderr as JSON lines, at ``level``; idempotent."""
    logger = logging.getLogger("service")
    logger.setLevel(level)
    for handler in logger.handlers:
        if getattr(handler, "_dpc_json", False):
            return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    handler._dpc_json = True  # type: ignore[attr-defined]
    logger.addHandler(handler)
