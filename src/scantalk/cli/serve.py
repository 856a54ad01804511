"""`scantalk serve`: the HTTP API and the web studio (FastAPI + uvicorn; the ``serve`` extra)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from scantalk.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "serve",
        help="run the HTTP API and the web studio",
        description=(
            "Serve the animation pipeline over HTTP: POST /api/jobs (mesh + audio or text), GET "
            "/api/jobs/ID (state, progress, report), /api/jobs/ID/result.{npz,glb,usd,pc2,mp4}, "
            "/api/jobs/ID/events (server-sent events); the studio at / and the OpenAPI schema at /docs. "
            "Worker processes load the model once; the queue is bounded (429 when full)."
        ),
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (capped at the CPU count; default 1)")
    p.add_argument("--queue", type=int, default=16, help="jobs that may wait for a worker (default 16)")
    p.add_argument("--max-upload-mb", type=float, default=100.0, help="largest request body in MB (default 100)")
    p.add_argument("--max-vertices", type=int, default=250_000, help="refuse larger meshes (default 250000)")
    p.add_argument("--max-audio-seconds", type=float, default=120.0, help="longest speech in s (default 120)")
    p.add_argument("--ttl", type=float, default=3600.0, help="seconds a finished job's files are kept (default 3600)")
    p.add_argument("--token", default=None,
                   help="require this token on every request (default: $SCANTALK_SERVE_TOKEN, or none)")
    p.add_argument("--model", default=None, help="checkpoint directory or .pth.tar (default: the embedded model)")
    p.add_argument("--data-dir", type=Path, default=None, help="where job folders go (default: a temp folder)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker (default 1)")
    return p


def _require_serve_extra() -> None:
    try:
        import fastapi  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError:
        raise ConfigError("scantalk serve needs the serve extra: pip install 'scantalk[serve]'") from None


def run(args: argparse.Namespace) -> int:
    _require_serve_extra()
    import uvicorn

    from scantalk.serve import ServeSettings, create_app

    if args.workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {args.workers}")
    if args.queue < 0:
        raise ConfigError(f"--queue must be at least 0, got {args.queue}")
    kwargs = {}
    if args.data_dir is not None:
        kwargs["data_dir"] = args.data_dir
    settings = ServeSettings(
        host=args.host, port=args.port, workers=args.workers, queue_size=args.queue,
        max_upload_bytes=int(args.max_upload_mb * 1024 * 1024), max_vertices=args.max_vertices,
        max_audio_s=args.max_audio_seconds, ttl_s=args.ttl, token=args.token, model=args.model,
        threads_per_worker=args.threads, **kwargs,
    )
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: binding {args.host}: the API is reachable from other machines"
              + ("" if settings.token else " and has no token (use --token)"), file=sys.stderr)
    if settings.workers < args.workers:
        print(f"note: --workers {args.workers} capped at the {os.cpu_count()} CPU cores", file=sys.stderr)
    shown = "localhost" if args.host in ("127.0.0.1", "::1") else args.host
    suffix = "/?token=TOKEN" if settings.token else "/"
    print(f"scantalk serve: studio at http://{shown}:{args.port}{suffix}, API docs at "
          f"http://{shown}:{args.port}/docs ({settings.workers} worker(s), loading the model)", file=sys.stderr)
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="warning")
    return 0
