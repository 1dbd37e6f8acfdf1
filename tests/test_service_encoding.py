"""Compressed request bodies (Content-Encoding gzip / deflate) on /v1 and /v2, and gzip answers."""

from __future__ import annotations

import gzip
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import anyio
import httpx
import orjson
import pytest

from service.encoding import CHUNK_BYTES, RequestDecodingMiddleware
from service.errors import BadRequest, PayloadTooLarge
from service.main import create_app
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import binary_infer_body, random_request, write_policy_onnx

NY, NU, ND, P, N = 3, 2, 2, 6, 10
LIMIT = 64 * 1024


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    model_dir = tmp_path_factory.mktemp("encoding")
    write_policy_onnx(model_dir / "policy.onnx", ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, model_version="7")
    with serve_in_process(create_app(Settings(model_dir=model_dir, max_body_bytes=LIMIT))) as served:
        yield served


def _raw_deflate(data: bytes) -> bytes:
    encoder = zlib.compressobj(6, zlib.DEFLATED, -15)
    return encoder.compress(data) + encoder.flush()


def _two_members(data: bytes) -> bytes:
    half = len(data) // 2
    return gzip.compress(data[:half]) + gzip.compress(data[half:])


ENCODERS: dict[str, tuple[str, Callable[[bytes], bytes]]] = {
    "gzip": ("gzip", gzip.compress),
    "x-gzip": ("x-gzip", gzip.compress),
    "gzip-two-members": ("gzip", _two_members),
    "deflate-zlib": ("deflate", zlib.compress),
    "deflate-raw": ("deflate", _raw_deflate),
    "upper-case-name": ("GZIP", gzip.compress),
}


def _request() -> dict:
    return random_request(ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, seed=3)


@pytest.mark.parametrize("kind", list(ENCODERS), ids=list(ENCODERS))
def test_a_compressed_control_body_answers_as_the_plain_one(client: httpx.Client, kind: str) -> None:
    encoding, encode = ENCODERS[kind]
    body = orjson.dumps(_request())
    plain = client.post("/v1/control", content=body).json()
    packed = client.post("/v1/control", content=encode(body), headers={"Content-Encoding": encoding})
    assert packed.status_code == 200, packed.text
    assert packed.json()["controls"] == plain["controls"]


@pytest.mark.parametrize("kind", ["gzip", "deflate-zlib", "deflate-raw"])
def test_a_compressed_binary_infer_body_reads_its_header_length_on_the_decoded_body(client: httpx.Client,
                                                                                     kind: str) -> None:
    encoding, encode = ENCODERS[kind]
    content, headers = binary_infer_body([_request(), _request()])
    plain = client.post("/v2/models/policy/infer", content=content, headers=headers)
    packed = client.post("/v2/models/policy/infer", content=encode(content),
                         headers={**headers, "Content-Encoding": encoding})
    assert packed.status_code == 200, packed.text
    answers = []
    for answer in (packed, plain):
        size = int(answer.headers["Inference-Header-Content-Length"])
        answers.append((orjson.loads(answer.content[:size])["outputs"], answer.content[size:]))
    assert answers[0] == answers[1] and len(answers[0][1]) == 2 * N * NU * 4


BAD_BODIES = [
    ("not-gzip", "gzip", lambda body: b"plain text, not gzip", 400,
     "body: not valid gzip data (Content-Encoding: gzip): Error -3 while decompressing data: incorrect header check"),
    ("truncated", "gzip", lambda body: gzip.compress(body)[:-12], 400,
     "body: the gzip data ends before the end of its stream (Content-Encoding: gzip); expected a complete stream"),
    ("after-the-end", "deflate", lambda body: zlib.compress(body) + b"tail", 400,
     "body: 4 bytes after the end of the deflate stream (Content-Encoding: deflate); expected one stream"),
    ("brotli", "br", lambda body: body, 415,
     "Content-Encoding: expected one of ['identity', 'gzip', 'x-gzip', 'deflate'], got 'br'"),
    ("over-the-limit-once-decoded", "gzip", lambda body: gzip.compress(body + b" " * LIMIT), 413,
     f"body: expected at most {LIMIT} bytes once decoded (Content-Encoding: gzip), got more"),
]


@pytest.mark.parametrize(("encoding", "edit", "status", "message"), [c[1:] for c in BAD_BODIES],
                         ids=[c[0] for c in BAD_BODIES])
@pytest.mark.parametrize("route", ["/v1/control", "/v2/models/policy/infer"])
def test_a_bad_compressed_body_names_the_encoding(client: httpx.Client, route: str, encoding: str, edit,
                                                  status: int, message: str) -> None:
    response = client.post(route, content=edit(orjson.dumps(_request())), headers={"Content-Encoding": encoding})
    key = "error" if route.startswith("/v2") else "detail"
    assert (response.status_code, response.json()) == (status, {key: message})


def test_identity_and_an_empty_encoding_pass_the_body_as_it_is(client: httpx.Client) -> None:
    body = orjson.dumps(_request())
    for encoding in ("identity", ""):
        assert client.post("/v1/control", content=body, headers={"Content-Encoding": encoding}).status_code == 200


def test_answers_are_gzip_compressed_from_4_kib_when_the_client_asks(client: httpx.Client) -> None:
    requests = {"requests": [_request() for _ in range(20)]}
    for accept, expected in (("gzip", "gzip"), ("identity", None)):
        batch = client.post("/v1/control/batch", json=requests, headers={"Accept-Encoding": accept})
        assert batch.status_code == 200 and batch.headers.get("content-encoding") == expected
        assert len(batch.json()["responses"]) == 20
    one = client.post("/v1/control", json=_request(), headers={"Accept-Encoding": "gzip"})
    assert one.status_code == 200 and "content-encoding" not in one.headers and len(one.content) < 4096
    docs = client.get("/static-offline-docs/swagger-ui-bundle.js", headers={"Accept-Encoding": "gzip"})
    assert docs.headers["content-encoding"] == "gzip" and b"SwaggerUIBundle" in docs.content


async def _read_through(middleware_limit: int, pieces: list[bytes], encoding: str) -> bytes:
    """The body a route reads through :class:`RequestDecodingMiddleware` when the client's bytes come in
    ``pieces`` (one ASGI message each); checks that no message hands on more than ``CHUNK_BYTES``."""
    read: list[bytes] = []

    async def app(scope, receive, send) -> None:
        while True:
            message = await receive()
            assert len(message["body"]) <= CHUNK_BYTES
            read.append(message["body"])
            if not message["more_body"]:
                return

    messages = iter([{"type": "http.request", "body": piece, "more_body": i < len(pieces) - 1}
                     for i, piece in enumerate(pieces)])

    async def receive() -> dict:
        return next(messages)

    scope = {"type": "http", "headers": [(b"content-encoding", encoding.encode())]}
    await RequestDecodingMiddleware(app, max_body_bytes=middleware_limit)(scope, receive, None)
    return b"".join(read)


@pytest.mark.parametrize("piece", [1, 7, 4096, 1 << 20], ids=lambda n: f"{n}-byte-pieces")
def test_the_decoder_gives_the_body_whatever_the_pieces(piece: int) -> None:
    data = bytes(range(256)) * 2000 + b"\0" * 300_000  # 812 kB: several decoded chunks
    for encoding, encode in (("gzip", _two_members), ("deflate", zlib.compress), ("deflate", _raw_deflate)):
        sent = encode(data)
        pieces = [sent[i:i + piece] for i in range(0, len(sent), piece)]
        assert anyio.run(_read_through, 1 << 20, pieces, encoding) == data


def test_the_decoder_stops_at_the_limit_as_sent_and_once_decoded() -> None:
    with pytest.raises(PayloadTooLarge, match="once decoded"):
        anyio.run(_read_through, 100_000, [gzip.compress(bytes(200_000))], "gzip")
    incompressible = Path(__file__).read_bytes() * 5
    packed = zlib.compress(incompressible, 0)  # stored blocks: a little longer than the data
    with pytest.raises(PayloadTooLarge, match=f"body: expected at most {len(incompressible)} bytes, got more"):
        anyio.run(_read_through, len(incompressible), [packed], "deflate")
    with pytest.raises(BadRequest, match="ends before the end of its stream"):
        anyio.run(_read_through, 1 << 20, [gzip.compress(b"{}")[:5]], "gzip")
