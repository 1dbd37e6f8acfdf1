"""The models being served: every ``*.onnx`` of the model directory, by file stem, swapped atomically on reload.

Readers take a reference to an :class:`~service.policy.OnnxPolicy` and keep it for the whole request; a reload
builds and probes the new policy first, then replaces the dictionary entry in one assignment. A request in flight
finishes on the policy it started with, so no request is ever dropped by a reload.
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

from service.errors import InvalidInput, ModelLoadError, ModelNotFound, NoModelLoaded
from service.policy import OnnxPolicy

__all__ = ["ModelRegistry"]

logger = logging.getLogger("service.registry")


class ModelRegistry:
    """Loaded policies by name, from one directory."""

    def __init__(self, model_dir: Path, *, intra_op_threads: int = 1, fallback: str = "midpoint") -> None:
        self.model_dir = Path(model_dir)
        self.intra_op_threads = intra_op_threads
        self.fallback = fallback
        self._models: dict[str, OnnxPolicy] = {}
        self._reload_lock = threading.Lock()
        self.load_errors: dict[str, str] = {}
        """Per file stem, why its file was not loaded at start-up; ``"*"``: why the directory could not be read."""

    def _load_file(self, path: Path) -> OnnxPolicy:
        return OnnxPolicy.load(path, name=path.stem, intra_op_threads=self.intra_op_threads, fallback=self.fallback)

    def load_all(self) -> None:
        """Load every ``*.onnx`` of the directory; a file that does not load is logged and skipped."""
        try:
            with os.scandir(self.model_dir):  # glob() would hide an unreadable directory: it just finds nothing
                pass
        except OSError as error:
            reason = f"model directory {self.model_dir} cannot be read: {error.strerror}"
            self.load_errors["*"] = reason
            logger.error("model directory cannot be read", extra={"model_dir": str(self.model_dir), "error": reason})
            return
        for path in sorted(self.model_dir.glob("*.onnx")):
            try:
                self._models[path.stem] = self._load_file(path)
            except ModelLoadError as error:
                self.load_errors[path.stem] = str(error)
                logger.error("model not loaded", extra={"model": path.stem, "error": str(error)})
            else:
                logger.info("model loaded", extra={"model": path.stem, "sha256": self._models[path.stem].sha256})
        if not self._models:
            logger.warning("no model loaded: control routes answer 503", extra={"model_dir": str(self.model_dir)})

    def names(self) -> list[str]:
        """Names of the loaded models, sorted."""
        return sorted(self._models)

    def all(self) -> list[OnnxPolicy]:
        """The loaded policies, sorted by name."""
        models = dict(self._models)
        return [models[name] for name in sorted(models)]

    def get(self, name: str | None, *, visible: frozenset[str] = frozenset({"*"}), field: str = "model") -> OnnxPolicy:
        """The policy called ``name``; None picks the only one loaded.

        Raises :class:`NoModelLoaded` (none loaded), :class:`ModelNotFound` (unknown name) or :class:`InvalidInput`
        (None with several loaded: the field is required then);
        its message names ``field`` (where the name came from, e.g. ``requests[3].model``) and lists only the models
        in ``visible`` (the caller's model names, ``"*"``: all), so that a key does not learn the names of other
        buildings' models.
        """
        models = self._models
        if name is None:
            if len(models) == 1:
                return next(iter(models.values()))
        else:
            policy = models.get(name)
            if policy is not None:
                return policy
        if not models:
            raise NoModelLoaded("no model is loaded; see GET /readyz and the service log")
        listed = sorted(n for n in models if "*" in visible or n in visible)
        if name is None:
            raise InvalidInput(f"{field}: required when several models are loaded, expected one of {listed}")
        raise ModelNotFound(f"{field} {name!r} is not loaded; expected one of {listed}")

    def reload(self, name: str) -> tuple[OnnxPolicy, OnnxPolicy | None]:
        """Load ``<model_dir>/<name>.onnx`` again, check and probe it, then swap it in; returns (new, old).

        A file that fails its checks raises :class:`ModelLoadError` and the old policy keeps serving; a missing
        file raises :class:`ModelNotFound`.
        """
        path = self.model_dir / f"{name}.onnx"
        if path.stem != name or path.parent != self.model_dir:
            raise ModelNotFound(f"model name {name!r} is not a plain file stem")
        try:
            found = path.is_file()
        except OSError as error:  # e.g. a name too long for the file system: no such model either
            raise ModelNotFound(f"model {name!r}: no file {path} ({error.strerror})") from None
        if not found:
            raise ModelNotFound(f"model {name!r}: no file {path}")
        with self._reload_lock:
            policy = self._load_file(path)
            old = self._models.get(name)
            models = dict(self._models)
            models[name] = policy
            self._models = models  # one assignment: readers see the old or the new dict, never a partial one
            self.load_errors.pop(name, None)
            self.load_errors.pop("*", None)  # the directory is readable now
        logger.info("model reloaded", extra={"model": name, "sha256": policy.sha256,
                                             "previous_sha256": old.sha256 if old else None})
        return policy, old
