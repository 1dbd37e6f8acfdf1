"""``python -m service --model-dir artifacts/ --host 127.0.0.1 --port 8000 --workers 1``: uvicorn underneath.

The options are passed to every worker as ``DPC_*`` environment variables (see service/settings.py), so
``uvicorn service.app:app`` with the same variables serves the same way.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from service.settings import ENV_PREFIX

__all__ = ["KEEP_ALIVE_S", "LOG_CONFIG", "build_parser", "main", "settings_problem"]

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


def _unset_if_empty(kind: type) -> Callable[[str], Any]:
    """An argparse type: ``kind(text)``, or None for an empty value (the image's CMD passes ``--port "$DPC_PORT"``,
    so an empty variable reaches the option; None then means its default, never ``''``, every interface)."""
    def convert(text: str) -> Any:
        return None if text == "" else kind(text)
    convert.__name__ = kind.__name__  # argparse names the type in its message: "invalid int value: 'x'"
    return convert


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    parser = argparse.ArgumentParser(prog="python -m service", description=(
        "Serve every *.onnx policy of a directory over HTTP (v1 API, Open Inference Protocol v2, /metrics)."))
    parser.add_argument("--model-dir", type=Path, default=None,
                        help="directory of *.onnx policies, each served under its file stem (default: "
                             f"${ENV_PREFIX}MODEL_DIR or artifacts)")
    parser.add_argument("--host", type=_unset_if_empty(str), default=None,
                        help=f"address to bind (default ${ENV_PREFIX}HOST or 127.0.0.1)")
    parser.add_argument("--port", type=_unset_if_empty(int), default=None,
                        help=f"TCP port (default ${ENV_PREFIX}PORT or 8000)")
    parser.add_argument("--workers", type=_unset_if_empty(int), default=None,
                        help=f"worker processes, each loads every model (default ${ENV_PREFIX}WORKERS or 1)")
    parser.add_argument("--api-keys-file", type=Path, default=None,
                        help=f"JSON file of API keys (default: ${ENV_PREFIX}API_KEYS_FILE; none: the service is open)")
    parser.add_argument("--log-level", default=None, help=f"DEBUG, INFO, WARNING... (default ${ENV_PREFIX}LOG_LEVEL "
                                                          "or INFO)")
    return parser


def settings_problem() -> str | None:
    """What is wrong with the ``DPC_*`` settings and the API keys they point to, or None: checked once here, before
    uvicorn starts workers that would each fail at start-up and be restarted without end."""
    from pydantic import ValidationError

    from service.auth import KeysFileError, KeyStore
    from service.settings import Settings

    try:
        settings = Settings()
    except ValidationError as error:
        problems = []
        for e in error.errors():
            got = f" (got {e.get('input')!r})" if repr(e.get("input")) not in e["msg"] else ""
            problems.append(f"{ENV_PREFIX}{str(e['loc'][0]).upper()}: {e['msg']}{got}")
        return "; ".join(problems)
    try:
        KeyStore.from_sources(keys_file=settings.api_keys_file, keys_text=settings.api_keys)
    except (KeysFileError, OSError) as error:
        return str(error)
    return None


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv``, export the settings to the environment, check them and run uvicorn until it stops; returns
    2 with a one-line message for bad settings."""
    parser = build_parser()
    args = parser.parse_args(argv)
    for option, fallback, kind in (("host", "127.0.0.1", str), ("port", "8000", int), ("workers", "1", int)):
        if getattr(args, option) is None:  # as the image's CMD reads them
            variable = f"{ENV_PREFIX}{option.upper()}"
            text = os.environ.get(variable) or fallback  # empty is unset: never '' (every interface) for host
            try:
                setattr(args, option, kind(text))
            except ValueError:
                parser.error(f"{variable}: expected an integer, got {text!r}")
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if not 1 <= args.port <= 65535:
        parser.error(f"--port must be a TCP port from 1 to 65535, got {args.port}")
    for option, value in (("MODEL_DIR", args.model_dir), ("API_KEYS_FILE", args.api_keys_file),
                          ("LOG_LEVEL", args.log_level)):
        if value is not None:
            os.environ[ENV_PREFIX + option] = str(value)
    problem = settings_problem()
    if problem is not None:
        print(f"{parser.prog}: error: {problem}", file=sys.stderr)
        return 2
    import uvicorn  # here, so that --help stays fast

    uvicorn.run("service.app:app", host=args.host, port=args.port, workers=args.workers, log_config=LOG_CONFIG,
                access_log=False, timeout_keep_alive=KEEP_ALIVE_S)
    return 0


if __name__ == "__main__":
    sys.exit(main())
