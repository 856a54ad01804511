"""The options and limits of one `scantalk serve` instance."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

#: Mesh formats the server accepts (the extension of the uploaded file name).
MESH_EXTENSIONS = (".obj", ".ply", ".off", ".stl", ".glb")
#: Audio formats the server accepts.
AUDIO_EXTENSIONS = (".wav", ".flac", ".ogg", ".mp3")
#: Result formats a job can produce (``GET /api/jobs/{id}/result.{fmt}``).
RESULT_FORMATS = ("npz", "glb", "usd", "pc2", "mp4")
#: The environment variable that sets the access token when ``--token`` is not given.
TOKEN_ENV = "SCANTALK_SERVE_TOKEN"


def default_data_dir() -> Path:
    """Where job folders go by default: a private folder under the system temp directory."""
    return Path(tempfile.gettempdir()) / f"scantalk-serve-{os.getuid() if hasattr(os, 'getuid') else 0}"


@dataclass
class ServeSettings:
    """What one server accepts and how it runs.

    Attributes:
        host, port: where uvicorn listens (127.0.0.1 by default: loopback only).
        workers: worker processes, each with the model loaded once (capped at the CPU count).
        queue_size: jobs that may wait for a worker; one more is refused with 429.
        max_upload_bytes: the largest request body (all files together), in bytes.
        max_vertices: the largest mesh (vertices), as ``scantalk animate --max-vertices``.
        max_audio_s: the longest speech, in seconds (uploaded or synthesised).
        max_text_chars: the longest ``text``.
        ttl_s: finished jobs and their folders are removed this many seconds after they end.
        token: when set, every request needs it (``Authorization: Bearer``, ``?token=`` or cookie).
        data_dir: the parent of the per-job folders.
        model: checkpoint directory or ``.pth.tar`` for the workers (None: the embedded model).
        threads_per_worker: torch threads in each worker.
    """

    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = 1
    queue_size: int = 16
    max_upload_bytes: int = 100 * 1024 * 1024
    max_vertices: int = 250_000
    max_audio_s: float = 120.0
    max_text_chars: int = 2000
    ttl_s: float = 3600.0
    token: str | None = None
    data_dir: Path = field(default_factory=default_data_dir)
    model: str | None = None
    threads_per_worker: int = 1

    def __post_init__(self) -> None:
        self.data_dir = Path(self.data_dir)
        self.workers = max(0, min(int(self.workers), os.cpu_count() or 1))
        if self.token is None:
            self.token = os.environ.get(TOKEN_ENV) or None

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"
