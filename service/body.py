"""The request body as bytes, read within the size limit, and a header read straight from the ASGI scope."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from starlette.requests import ClientDisconnect, Request

from service.errors import ClientDisconnected, PayloadTooLarge

__all__ = ["read_body", "scope_header"]


def scope_header(scope: Mapping[str, Any], name: bytes) -> str | None:
    """The first value of the header ``name`` (lower case, as ASGI servers give the names) in an ASGI scope, as
    ``request.headers.get`` finds it, without building the ``Headers`` object."""
    for key, value in scope["headers"]:
        if key == name:
            return value.decode("latin-1")
    return None


async def read_body(request: Request, *, limit: int) -> bytes:
    """The request body; raises :class:`PayloadTooLarge` as soon as it is over ``limit`` bytes and
    :class:`ClientDisconnected` if the client goes away before the end."""
    declared = scope_header(request.scope, b"content-length")
    if declared is not None and declared.isascii() and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"body: expected at most {limit} bytes, got {int(declared)}")
    chunks: list[bytes] = []
    size = 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise PayloadTooLarge(f"body: expected at most {limit} bytes, got more")
            chunks.append(chunk)
    except ClientDisconnect:
        raise ClientDisconnected(f"body: the client closed the connection after {size} bytes") from None
    return b"".join(chunks)
