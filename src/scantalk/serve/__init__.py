"""`scantalk serve` / `scantalk view`: an HTTP API and a web studio over the animation pipeline.

Layout (each module small and single-purpose):

- :mod:`scantalk.serve.settings`: the server's limits and options (:class:`ServeSettings`).
- :mod:`scantalk.serve.limits`: ASGI middleware that refuses oversize bodies early and checks the token.
- :mod:`scantalk.serve.uploads`: request files -> server-side names in a per-job folder, input checks
  that give the CLI's one-line messages.
- :mod:`scantalk.serve.jobs`: the job records and their store (TTL cleanup of job folders).
- :mod:`scantalk.serve.pool`: worker processes that load the model once; a bounded queue; a
  worker killed mid-job fails that job and is replaced.
- :mod:`scantalk.serve.worker`: what runs inside a worker process.
- :mod:`scantalk.serve.app`: the FastAPI application (routes, error handlers, the studio page).

fastapi and uvicorn come with the ``serve`` extra (``pip install scantalk[serve]``).
"""

from __future__ import annotations

from scantalk.serve.settings import ServeSettings

__all__ = ["ServeSettings", "create_app"]


def create_app(settings: ServeSettings):  # noqa: ANN201 - fastapi is an optional import
    """The FastAPI application for ``settings`` (imports fastapi lazily)."""
    from scantalk.serve.app import create_app as _create

    return _create(settings)
