"""The service's exceptions, one small tree, each mapped to one HTTP status.

    ServiceError                    500  base; never raised itself
    ├── BadRequest                  400  the body is not JSON, not a JSON object, not valid data of its
    │                                    Content-Encoding, or names another model than the route (v2)
    ├── InvalidInput                422  a field has the wrong type, shape, a non-finite value, or lower > upper
    ├── PayloadTooLarge             413  the body, as sent or once decoded, is over the configured limit (1 MiB
    │                                    by default)
    ├── UnsupportedEncoding         415  a Content-Encoding other than gzip, deflate or identity
    ├── NotAuthenticated            401  no X-API-Key, or an unknown one
    ├── Forbidden                   403  the key may not use this model (or is not an admin key)
    ├── ModelNotFound               404  no model of that name is loaded (or no such file, on reload)
    ├── NoModelLoaded               503  the service has no model to answer with
    ├── ModelLoadError              422  a model file is unusable: bad metadata, graph or probe (reload is refused)
    └── ClientDisconnected          499  the client closed the connection before its body was read (nginx's code:
                                         no answer reaches it; counted and logged as the client's doing, not a 500)

Every message names the field or the model and gives the expected and the actual value. The app answers
``{"detail": message}`` (v1, health) or ``{"error": message}`` (v2). Anything else that escapes a route is a bug:
it is logged with its traceback and answered with the fixed detail ``"internal error"``.
"""

from __future__ import annotations

__all__ = [
    "BadRequest",
    "ClientDisconnected",
    "Forbidden",
    "InvalidInput",
    "ModelLoadError",
    "ModelNotFound",
    "NoModelLoaded",
    "NotAuthenticated",
    "PayloadTooLarge",
    "ServiceError",
    "UnsupportedEncoding",
]


class ServiceError(Exception):
    """Base of the service's errors; ``status_code`` is the HTTP status it is answered with."""

    status_code: int = 500


class BadRequest(ServiceError):
    """The body is not valid JSON, not a JSON object, not valid data of its Content-Encoding, or names another
    model (or version) than its route."""

    status_code = 400


class InvalidInput(ServiceError):
    """A field is missing, of the wrong type or shape, not finite, or a lower bound exceeds its upper bound."""

    status_code = 422


class PayloadTooLarge(ServiceError):
    """The request body, as sent or once decoded, is over the configured limit."""

    status_code = 413


class UnsupportedEncoding(ServiceError):
    """The request body's Content-Encoding is not one the service decodes."""

    status_code = 415


class NotAuthenticated(ServiceError):
    """No API key, or an unknown one."""

    status_code = 401


class Forbidden(ServiceError):
    """The API key may not use this model, or the route needs an admin key."""

    status_code = 403


class ModelNotFound(ServiceError):
    """No loaded model (or model file, on reload) has that name."""

    status_code = 404


class NoModelLoaded(ServiceError):
    """No model is loaded, so no control can be computed."""

    status_code = 503


class ModelLoadError(ServiceError):
    """A model file cannot be served: unreadable, metadata incomplete, graph off the contract, or probe not finite."""

    status_code = 422


class ClientDisconnected(ServiceError):
    """The client closed the connection before its body was read; the answer reaches nobody."""

    status_code = 499
