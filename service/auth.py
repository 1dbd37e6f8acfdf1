"""API keys: who may call which model, and who may reload.

Keys come from ``DPC_API_KEYS_FILE`` (a JSON file) and/or ``DPC_API_KEYS`` (the same JSON as text)::

    {"keys": [
        {"name": "bms-house-1", "key": "s3cret-1", "models": ["policy"]},
        {"name": "ops", "key": "s3cret-admin", "models": ["*"], "admin": true}
    ]}

``models`` lists the model names the key may use (``"*"``: all); ``admin`` keys may also reload models. A key
may be given as ``"sha256": "<hex of the key's SHA-256>"`` instead of ``"key"``, so the file need not hold it.
Callers send the key in the ``X-API-Key`` header. The key is hashed and compared with every configured hash in
constant time (``hmac.compare_digest``, no early exit). With neither source set, the service runs open (every
caller is an admin) and logs a warning saying so; a source that is set is refused if it holds no key, names a
JSON member twice or has a key starting or ending with a space (HTTP strips those from the header).
"""

from __future__ import annotations

import hashlib
import hmac
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.errors import Forbidden, NotAuthenticated

__all__ = ["API_KEY_HEADER", "ApiKey", "Caller", "KeyStore", "KeysFileError", "parse_keys"]

API_KEY_HEADER = "X-API-Key"


class KeysFileError(ValueError):
    """The API keys file or text is not of the documented form; the message names the entry and field."""


@dataclass(frozen=True)
class ApiKey:
    """One configured key."""

    name: str
    """Who holds it (for the logs)."""
    sha256: bytes
    """SHA-256 digest of the key."""
    models: frozenset[str]
    """Model names it may use; ``"*"`` means all."""
    admin: bool = False
    """Whether it may reload models."""


@dataclass(frozen=True)
class Caller:
    """Who is calling, once the key was checked."""

    name: str
    """The key's name, or ``"anonymous"`` when the service runs open."""
    models: frozenset[str]
    """Model names it may use; ``"*"`` means all."""
    admin: bool
    """Whether it may reload models."""

    def require_model(self, model: str) -> None:
        """Raise :class:`Forbidden` unless this caller may use ``model``."""
        if "*" not in self.models and model not in self.models:
            raise Forbidden(f"API key {self.name!r} may not use model {model!r}; it may use {sorted(self.models)}")

    def require_admin(self) -> None:
        """Raise :class:`Forbidden` unless this caller holds an admin key."""
        if not self.admin:
            raise Forbidden(f"API key {self.name!r} is not an admin key; reloading needs one")


OPEN_CALLER = Caller(name="anonymous", models=frozenset({"*"}), admin=True)


def _parse_entry(index: int, entry: Any, source: str) -> ApiKey:
    where = f"{source}: keys[{index}]"
    if not isinstance(entry, dict):
        raise KeysFileError(f"{where}: expected an object, got {type(entry).__name__}")
    unknown = set(entry) - {"name", "key", "sha256", "models", "admin"}
    if unknown:
        raise KeysFileError(f"{where}: unknown fields {sorted(unknown)}; expected name, key or sha256, models, admin")
    name = entry.get("name", f"{source}: key {index}")  # unique across sources, so that two files' keys never clash
    if not isinstance(name, str) or not name:
        raise KeysFileError(f"{where}.name: expected a non-empty string, got {name!r}")
    if ("key" in entry) == ("sha256" in entry):
        raise KeysFileError(f"{where}: expected exactly one of 'key' or 'sha256'")
    if "key" in entry:
        key = entry["key"]
        if not isinstance(key, str) or len(key) < 8 or not (key.isascii() and key.isprintable()):
            raise KeysFileError(f"{where}.key: expected a string of at least 8 printable ASCII characters (an HTTP "
                                f"header carries no other)")
        if key != key.strip():
            raise KeysFileError(f"{where}.key: expected no space at its start or end (HTTP strips them from the "
                                f"header, so the key could never match)")
        digest = hashlib.sha256(key.encode()).digest()
    else:
        try:
            digest = bytes.fromhex(entry["sha256"])
        except (TypeError, ValueError):
            digest = b""
        if len(digest) != 32:
            raise KeysFileError(f"{where}.sha256: expected 64 hex digits")
    models = entry.get("models")
    if not isinstance(models, list) or not models or not all(isinstance(m, str) and m for m in models):
        raise KeysFileError(f"{where}.models: expected a non-empty list of model names or '*', got {models!r}")
    admin = entry.get("admin", False)
    if not isinstance(admin, bool):
        raise KeysFileError(f"{where}.admin: expected true or false, got {admin!r}")
    return ApiKey(name=name, sha256=digest, models=frozenset(models), admin=admin)


def parse_keys(text: str, *, source: str) -> list[ApiKey]:
    """Keys from the documented JSON; raises :class:`KeysFileError` naming ``source`` and the bad entry."""
    try:
        data = json.loads(text, object_pairs_hook=_unique_members)
    except json.JSONDecodeError as error:
        raise KeysFileError(f"{source}: not JSON ({error.msg} at line {error.lineno})") from None
    except _DuplicateMember as error:
        raise KeysFileError(f"{source}: member {error.args[0]!r} given twice in one object; expected it once (JSON "
                            f"readers keep either one)") from None
    if not isinstance(data, dict) or not isinstance(data.get("keys"), list):
        raise KeysFileError(f'{source}: expected an object {{"keys": [...]}}')
    if not data["keys"]:  # configured yet empty: running open would turn authentication off unannounced
        raise KeysFileError(f"{source}: expected at least one key, got an empty list (to run the service open, "
                            f"configure no keys at all)")
    return [_parse_entry(i, entry, source) for i, entry in enumerate(data["keys"])]


class _DuplicateMember(Exception):
    """A JSON object of the keys text names one member twice."""


def _unique_members(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    members: dict[str, Any] = {}
    for name, value in pairs:
        if name in members:
            raise _DuplicateMember(name)
        members[name] = value
    return members


class KeyStore:
    """The configured keys; :meth:`authenticate` turns a header value into a :class:`Caller`."""

    def __init__(self, keys: Iterable[ApiKey] = ()) -> None:
        self.keys: tuple[ApiKey, ...] = tuple(keys)
        names = [key.name for key in self.keys]
        if len(set(names)) != len(names):
            raise KeysFileError(f"key names must be unique, got {names}")
        holders: dict[bytes, str] = {}
        for key in self.keys:
            if key.sha256 in holders:  # one key, two rights: which applies would depend on the order
                raise KeysFileError(f"keys {holders[key.sha256]!r} and {key.name!r} are the same key; expected each "
                                    f"key once")
            holders[key.sha256] = key.name

    @classmethod
    def from_sources(cls, *, keys_file: Path | None, keys_text: str | None) -> KeyStore:
        """Keys of the file and the text together."""
        keys: list[ApiKey] = []
        if keys_file is not None:
            try:
                text = Path(keys_file).read_text()
            except OSError as error:
                raise KeysFileError(f"api_keys_file {keys_file}: cannot read it ({error.strerror})") from None
            keys += parse_keys(text, source=f"api_keys_file {keys_file}")
        if keys_text is not None:
            if not keys_text.strip():  # e.g. an optional secret that exists but is empty: refused, not open
                raise KeysFileError("DPC_API_KEYS: set but empty; expected the keys as JSON text (leave it unset to "
                                    "run the service open)")
            keys += parse_keys(keys_text, source="DPC_API_KEYS")
        return cls(keys)

    @property
    def open(self) -> bool:
        """True when no key is configured: every caller is let in as an admin."""
        return not self.keys

    def authenticate(self, presented: str | None) -> Caller:
        """The caller holding ``presented``; raises :class:`NotAuthenticated` for a missing or unknown key."""
        if self.open:
            return OPEN_CALLER
        if not presented:
            raise NotAuthenticated(f"missing {API_KEY_HEADER} header")
        digest = hashlib.sha256(presented.encode()).digest()
        found: ApiKey | None = None
        for key in self.keys:  # no early exit: the time does not depend on which key matched
            if hmac.compare_digest(digest, key.sha256):
                found = key
        if found is None:
            raise NotAuthenticated(f"unknown {API_KEY_HEADER}")
        return Caller(name=found.name, models=found.models, admin=found.admin)
