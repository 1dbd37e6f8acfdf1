"""Compressed request bodies: ``Content-Encoding: gzip`` or ``deflate`` decoded as the route reads them.

:class:`RequestDecodingMiddleware` wraps the ASGI ``receive`` of a request whose body is compressed, so that every
route reads the decoded body (the binary tensor extension's ``Inference-Header-Content-Length`` then refers to
it, as the protocol says). It decodes incrementally: each ``receive`` hands on at most :data:`CHUNK_BYTES` of
decoded data (``zlib.decompressobj`` with ``max_length``), and as soon as the decoded body (or the body as sent)
is over the limit it raises :class:`~service.errors.PayloadTooLarge`, so that a compression bomb (1 KiB that
expands to 1 GiB) costs one chunk of memory and stops at the limit. The errors are raised inside the route's
read of the body, so they answer in the route's error shape (``{"detail"}`` or, on /v2, ``{"error"}``):

* 413: more than the limit, as sent or once decoded;
* 415: a Content-Encoding other than gzip, deflate (the zlib format, or raw deflate as some clients send it) or
  identity, or several encodings;
* 400: data that is not valid for its encoding, or ends before the end of its stream.

The answers are compressed by Starlette's ``GZipMiddleware`` when the client sends ``Accept-Encoding: gzip``.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.body import scope_header
from service.errors import BadRequest, PayloadTooLarge, UnsupportedEncoding

__all__ = ["CHUNK_BYTES", "ENCODINGS", "RequestDecodingMiddleware"]

CHUNK_BYTES = 64 * 1024
"""Most decoded bytes handed on by one ``receive``."""


def _gzip() -> zlib._Decompress:
    return zlib.decompressobj(wbits=31)


def _deflate(first: bytes) -> zlib._Decompress:
    """HTTP's deflate is the zlib format (RFC 1950); some clients send raw deflate (RFC 1951): the first two bytes
    tell which (a zlib header is a multiple of 31 with compression method 8)."""
    zlib_header = len(first) >= 2 and first[0] & 0x0F == 8 and (first[0] << 8 | first[1]) % 31 == 0
    return zlib.decompressobj(wbits=15 if zlib_header else -15)


ENCODINGS: dict[str, Callable[[bytes], zlib._Decompress]] = {
    "gzip": lambda first: _gzip(),
    "x-gzip": lambda first: _gzip(),
    "deflate": _deflate,
}
"""Content-Encodings decoded, each to its decompressor (given the first bytes of the body); identity passes."""


class _DecodingReceive:
    """A ``receive`` that hands on the decoded body of the wrapped one, at most ``CHUNK_BYTES`` at a time."""

    def __init__(self, receive: Receive, encoding: str, *, limit: int) -> None:
        self.receive = receive
        self.encoding = encoding
        self.limit = limit
        self.decoder: zlib._Decompress | None = None  # made from the first bytes (deflate's two forms)
        self.pending = b""  # bytes as sent not yet decoded (zlib's unconsumed tail)
        self.more_body = True  # whether the wrapped receive has more of the body
        self.sent = 0  # bytes received as sent
        self.decoded = 0  # bytes handed on

    async def __call__(self) -> Message:
        while True:
            decoder = self.decoder
            if decoder is not None and (self.pending or not self.more_body):
                chunk = self._decode(decoder)
                finished = not (self.more_body or self.pending)
                if chunk:
                    ended = finished and self.decoder is decoder and decoder.eof
                    return {"type": "http.request", "body": chunk, "more_body": not ended}
                if finished:
                    if not decoder.eof:
                        raise BadRequest(f"body: the {self.encoding} data ends before the end of its stream "
                                         f"(Content-Encoding: {self.encoding}); expected a complete stream")
                    return {"type": "http.request", "body": b"", "more_body": False}
                if self.pending:
                    continue  # a next gzip member
            elif not self.more_body:  # an empty body (a decoder is made once there is a byte)
                return {"type": "http.request", "body": b"", "more_body": False}
            message = await self.receive()
            if message["type"] != "http.request":  # a disconnect: the route's read says so
                return message
            data = message.get("body", b"")
            self.more_body = message.get("more_body", False)
            self.sent += len(data)
            if self.sent > self.limit:
                raise PayloadTooLarge(f"body: expected at most {self.limit} bytes, got more")
            self.pending += data
            if self.decoder is None and self.pending and (len(self.pending) >= 2 or not self.more_body):
                self.decoder = ENCODINGS[self.encoding](self.pending)  # deflate's form shows in two bytes

    def _decode(self, decoder: zlib._Decompress) -> bytes:
        """At most ``CHUNK_BYTES`` decoded from the pending input (also what zlib still holds once it has all)."""
        try:
            chunk = decoder.decompress(self.pending, CHUNK_BYTES)
        except zlib.error as error:
            raise BadRequest(f"body: not valid {self.encoding} data (Content-Encoding: {self.encoding}): "
                             f"{error}") from None
        self.pending = decoder.unconsumed_tail
        if decoder.eof and decoder.unused_data:
            if self.encoding == "deflate":
                raise BadRequest(f"body: {len(decoder.unused_data)} bytes after the end of the deflate stream "
                                 "(Content-Encoding: deflate); expected one stream")
            self.pending = decoder.unused_data  # gzip allows several members, one after the other (RFC 1952)
            self.decoder = _gzip()
        self.decoded += len(chunk)
        if self.decoded > self.limit:
            raise PayloadTooLarge(f"body: expected at most {self.limit} bytes once decoded (Content-Encoding: "
                                  f"{self.encoding}), got more")
        return chunk


class RequestDecodingMiddleware:
    """Decodes ``Content-Encoding: gzip``/``deflate`` request bodies as the route reads them, at most
    ``max_body_bytes`` as sent and once decoded."""

    def __init__(self, app: ASGIApp, *, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        encoding = scope_header(scope, b"content-encoding") if scope["type"] == "http" else None
        if encoding is None or encoding.strip().lower() in ("", "identity"):
            await self.app(scope, receive, send)
            return
        name = encoding.strip().lower()
        if name not in ENCODINGS:
            await self.app(scope, _refuse(encoding), send)
            return
        await self.app(scope, _DecodingReceive(receive, name, limit=self.max_body_bytes), send)


def _refuse(encoding: str) -> Receive:
    async def receive() -> Message:
        raise UnsupportedEncoding(f"Content-Encoding: expected one of {['identity', *ENCODINGS]}, got "
                                  f"{encoding!r}")
    return receive
