"""``python -m service --model-dir artifacts/ --host 127.0.0.1 --port 8000 --workers 1``: uvicorn underneath.

The options are passed to every worker as ``DPC_*`` environment variables (see service/settings.py), so
``uvicorn service.app:app`` with the same variables serves the same way.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from service.settings import ENV_PREFIX

__all__ = ["KEEP_ALIVE_S", "LOG_CONFIG", "build_parser", "main"]

LOG_CONFIG: dict[str, object] = {
    "version": 1,
    "disable_existing_loggers": False,
    "formatters": {"json": {"()": "service.logs.JsonFormatter"}},
    "handlers": {"stderr": {"class": "logging.StreamHandler", "formatter": "json", "stream": "ext://sys.stderr"}},
    "loggers": {
        "uvicorn": {"handlers": ["stderr"], "level": "INFO", "propagate": False},
        "uvicorn.access": {"handlers": [], "level": "WARNING", "propagate": False},
    },
}
"""uvicorn's own logs as JSON lines too; its access log is off (the service writes one with the request id)."""

KEEP_ALIVE_S = 75
"""Idle keep-alive connections are closed after this many seconds. It must exceed the idle timeout of the clients'
connection pools (httpx: 5 s, the same as uvicorn's default, so a pooled connection could be closed by the server
just as a client reused it, failing that request) and of proxies in front (nginx: 75 s). Give
``--timeout-keep-alive`` the same when running ``uvicorn service.app:app`` directly."""


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    parser = argparse.ArgumentParser(prog="python -m service", description=(
        "Serve every *.onnx policy of a directory over HTTP (v1 API, Open Inference Protocol v2, /metrics)."))
    parser.add_argument("--model-dir", type=Path, default=None,
                        help="directory of *.onnx policies, each served under its file stem (default: "
                             f"${ENV_PREFIX}MODEL_DIR or artifacts)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes, each loads every model (default 1)")
    parser.add_argument("--api-keys-file", type=Path, default=None,
                        help=f"JSON file of API keys (default: ${ENV_PREFIX}API_KEYS_FILE; none: the service is open)")
    parser.add_argument("--log-level", default=None, help=f"DEBUG, INFO, WARNING... (default ${ENV_PREFIX}LOG_LEVEL "
                                                          "or INFO)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv``, export the settings to the environment and run uvicorn until it stops."""
    args = build_parser().parse_args(argv)
    if args.workers < 1:
        build_parser().error(f"--workers must be >= 1, got {args.workers}")
    for option, value in (("MODEL_DIR", args.model_dir), ("API_KEYS_FILE", args.api_keys_file),
                          ("LOG_LEVEL", args.log_level)):
        if value is not None:
            os.environ[ENV_PREFIX + option] = str(value)
    import uvicorn  # here, so that --help stays fast

    uvicorn.run("service.app:app", host=args.host, port=args.port, workers=args.workers, log_config=LOG_CONFIG,
                access_log=False, timeout_keep_alive=KEEP_ALIVE_S)
    return 0


if __name__ == "__main__":
    sys.exit(main())
