"""The app for ``uvicorn service.app:app``, configured from ``DPC_*`` environment variables (see settings.py).

Building the app reads only the settings and the API keys; the models load when the server starts (lifespan).
"""

from __future__ import annotations

from service.main import create_app

__all__ = ["app"]

app = create_app()
