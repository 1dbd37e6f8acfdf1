"""API keys: 401 without a valid key, 403 for a model the key may not use, admin-only reload, open mode."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.auth import KeysFileError, KeyStore, parse_keys
from service.errors import NotAuthenticated
from service.main import create_app
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import random_request, write_policy_onnx

KEYS = {"keys": [
    {"name": "house-a", "key": "key-for-house-a", "models": ["a"]},
    {"name": "both", "sha256": hashlib.sha256(b"key-for-both").hexdigest(), "models": ["a", "b"]},
    {"name": "ops", "key": "key-for-operators", "models": ["*"], "admin": True},
]}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    root = tmp_path_factory.mktemp("auth")
    write_policy_onnx(root / "models" / "a.onnx", ny=2, nu=1, nd=1)
    write_policy_onnx(root / "models" / "b.onnx", ny=2, nu=1, nd=1, seed=1)
    (root / "keys.json").write_text(json.dumps(KEYS))
    with serve_in_process(create_app(Settings(model_dir=root / "models", api_keys_file=root / "keys.json"))) as c:
        yield c


def _control(client: httpx.Client, model: str, key: str | None) -> httpx.Response:
    headers = {"X-API-Key": key} if key is not None else {}
    return client.post("/v1/control", json=random_request(ny=2, nu=1, nd=1, model=model), headers=headers)


def test_missing_or_unknown_key_is_a_401(client: httpx.Client) -> None:
    missing, unknown = _control(client, "a", None), _control(client, "a", "key-for-nobody")
    assert (missing.status_code, missing.json()["detail"]) == (401, "missing X-API-Key header")
    assert (unknown.status_code, unknown.json()["detail"]) == (401, "unknown X-API-Key")
    assert missing.headers["www-authenticate"] == "X-API-Key"


def test_a_key_uses_only_its_models(client: httpx.Client) -> None:
    assert _control(client, "a", "key-for-house-a").status_code == 200
    refused = _control(client, "b", "key-for-house-a")
    assert refused.status_code == 403
    assert refused.json()["detail"] == "API key 'house-a' may not use model 'b'; it may use ['a']"
    assert _control(client, "b", "key-for-both").status_code == 200  # configured by its sha256
    assert _control(client, "b", "key-for-operators").status_code == 200  # "*"


def test_batch_is_refused_when_one_item_is_not_allowed(client: httpx.Client) -> None:
    items = [random_request(ny=2, nu=1, nd=1, model="a"), random_request(ny=2, nu=1, nd=1, model="b")]
    response = client.post("/v1/control/batch", json={"requests": items}, headers={"X-API-Key": "key-for-house-a"})
    assert response.status_code == 403


def test_model_listing_and_metadata_follow_the_key(client: httpx.Client) -> None:
    listed = client.get("/v1/models", headers={"X-API-Key": "key-for-house-a"}).json()["models"]
    assert [m["name"] for m in listed] == ["a"]
    assert client.get("/v1/models/b", headers={"X-API-Key": "key-for-house-a"}).status_code == 403
    assert client.get("/v1/models/b", headers={"X-API-Key": "key-for-both"}).json()["name"] == "b"
    assert client.get("/v2/models/b", headers={"X-API-Key": "key-for-house-a"}).json() == {
        "error": "API key 'house-a' may not use model 'b'; it may use ['a']"}


def test_only_an_admin_key_reloads(client: httpx.Client) -> None:
    refused = client.post("/v1/models/a/reload", headers={"X-API-Key": "key-for-both"})
    assert refused.status_code == 403
    assert refused.json()["detail"] == "API key 'both' is not an admin key; reloading needs one"
    assert client.post("/v1/models/a/reload").status_code == 401
    assert client.post("/v1/models/a/reload", headers={"X-API-Key": "key-for-operators"}).status_code == 200


def test_health_and_metrics_need_no_key(client: httpx.Client) -> None:
    for path in ("/healthz", "/readyz", "/metrics", "/v2/health/live", "/v2/health/ready"):
        assert client.get(path).status_code == 200, path


def test_keys_from_the_environment_text(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_policy_onnx(tmp_path / "a.onnx", ny=2, nu=1, nd=1)
    monkeypatch.setenv("DPC_API_KEYS", json.dumps({"keys": [{"key": "env-key-123", "models": ["a"]}]}))
    monkeypatch.setenv("DPC_MODEL_DIR", str(tmp_path))
    with serve_in_process(create_app()) as client:
        assert _control(client, "a", "env-key-123").status_code == 200
        assert _control(client, "a", None).status_code == 401


def test_unnamed_keys_of_a_file_and_the_environment_do_not_clash(tmp_path: Path) -> None:
    (tmp_path / "keys.json").write_text(json.dumps({"keys": [{"key": "file-key-123", "models": ["a"]}]}))
    store = KeyStore.from_sources(keys_file=tmp_path / "keys.json",
                                  keys_text=json.dumps({"keys": [{"key": "env-key-123", "models": ["a"]}]}))
    names = [key.name for key in store.keys]
    assert names == [f"api_keys_file {tmp_path / 'keys.json'}: key 0", "DPC_API_KEYS: key 0"]
    assert store.authenticate("env-key-123").name == "DPC_API_KEYS: key 0"


def test_open_mode_warns_and_lets_everyone_in(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    write_policy_onnx(tmp_path / "a.onnx", ny=2, nu=1, nd=1)
    with caplog.at_level("WARNING"), serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        assert _control(client, "a", None).status_code == 200
        assert client.post("/v1/models/a/reload").status_code == 200
    assert any("the service is OPEN" in r.getMessage() and r.levelname == "WARNING" for r in caplog.records)


def test_authentication_compares_with_every_key() -> None:
    store = KeyStore(parse_keys(json.dumps(KEYS), source="test"))
    assert store.authenticate("key-for-house-a").name == "house-a"
    assert store.authenticate("key-for-both").models == frozenset({"a", "b"})
    assert store.authenticate("key-for-operators").admin is True
    with pytest.raises(NotAuthenticated, match="unknown X-API-Key"):
        store.authenticate("key-for-house-")  # a prefix is not the key


BAD_KEYS = [
    ("not-json", "{", "test: not JSON (Expecting property name"),
    ("no-keys-list", '{"key": "x"}', 'test: expected an object {"keys": [...]}'),
    ("short-key", '{"keys": [{"key": "abc", "models": ["a"]}]}', "test: keys[0].key: expected a string of at least 8"),
    ("both-forms", '{"keys": [{"key": "abcdefgh", "sha256": "00", "models": ["a"]}]}',
     "test: keys[0]: expected exactly one of 'key' or 'sha256'"),
    ("bad-hash", '{"keys": [{"sha256": "zz", "models": ["a"]}]}', "test: keys[0].sha256: expected 64 hex digits"),
    ("no-models", '{"keys": [{"key": "abcdefgh", "models": []}]}', "test: keys[0].models: expected a non-empty list"),
    ("admin-string", '{"keys": [{"key": "abcdefgh", "models": ["*"], "admin": "yes"}]}',
     "test: keys[0].admin: expected true or false, got 'yes'"),
    ("unknown-field", '{"keys": [{"key": "abcdefgh", "models": ["*"], "role": "x"}]}',
     "test: keys[0]: unknown fields ['role']"),
    ("non-ascii-key", '{"keys": [{"key": "schl\u00fcssel-123", "models": ["*"]}]}',
     "test: keys[0].key: expected a string of at least 8 printable ASCII characters"),
    ("empty-list", '{"keys": []}', "test: expected at least one key, got an empty list (to run the service open"),
    ("keys-twice", '{"keys": [{"key": "abcdefgh", "models": ["*"]}], "keys": []}',
     "test: member 'keys' given twice in one object"),
    ("key-twice-in-entry", '{"keys": [{"key": "abcdefgh", "key": "ijklmnop", "models": ["*"]}]}',
     "test: member 'key' given twice in one object"),
    ("trailing-space", '{"keys": [{"key": "abcdefgh ", "models": ["*"]}]}',
     "test: keys[0].key: expected no space at its start or end"),
    ("leading-space", '{"keys": [{"key": " abcdefgh", "models": ["*"]}]}',
     "test: keys[0].key: expected no space at its start or end"),
]


@pytest.mark.parametrize(("text", "message"), [c[1:] for c in BAD_KEYS], ids=[c[0] for c in BAD_KEYS])
def test_bad_keys_text_is_refused_naming_the_entry(text: str, message: str) -> None:
    with pytest.raises(KeysFileError) as error:
        parse_keys(text, source="test")
    assert str(error.value).startswith(message)


@pytest.mark.parametrize("text", ["", "  \n"], ids=["empty", "blank"])
def test_keys_text_set_but_empty_is_refused_not_open(text: str) -> None:
    with pytest.raises(KeysFileError, match=r"DPC_API_KEYS: set but empty; expected the keys as JSON text"):
        KeyStore.from_sources(keys_file=None, keys_text=text)
    assert KeyStore.from_sources(keys_file=None, keys_text=None).open  # unset: open, with the warning


def test_duplicate_names_and_unreadable_file_are_refused(tmp_path: Path) -> None:
    twice = json.dumps({"keys": [{"name": "x", "key": "abcdefgh", "models": ["*"]},
                                 {"name": "x", "key": "ijklmnop", "models": ["*"]}]})
    with pytest.raises(KeysFileError, match=r"key names must be unique, got \['x', 'x'\]"):
        KeyStore.from_sources(keys_file=None, keys_text=twice)
    same = json.dumps({"keys": [{"name": "reader", "key": "abcdefgh", "models": ["a"]},
                                {"name": "ops", "key": "abcdefgh", "models": ["*"], "admin": True}]})
    with pytest.raises(KeysFileError, match=r"keys 'reader' and 'ops' are the same key; expected each key once"):
        KeyStore.from_sources(keys_file=None, keys_text=same)
    with pytest.raises(KeysFileError, match="api_keys_file .*missing.json: cannot read it"):
        create_app(Settings(model_dir=tmp_path, api_keys_file=tmp_path / "missing.json"))
