"""Job records and their store: state, progress, report, result files, TTL cleanup.

A job folder holds only server-chosen names (``mesh.obj``, ``audio.wav``, ``result.glb`` ...);
nothing a client sends becomes part of a path. Job ids are 32 lowercase hex digits.
"""

from __future__ import annotations

import re
import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: The states of a job, in order; ``done``, ``failed`` and ``cancelled`` are final.
STATES = ("queued", "running", "done", "failed", "cancelled")
FINAL_STATES = frozenset({"done", "failed", "cancelled"})
_JOB_ID = re.compile(r"^[0-9a-f]{32}$")


def is_job_id(text: str) -> bool:
    """True for a well-formed job id (the only form a request may use to name a job)."""
    return bool(_JOB_ID.match(text))


@dataclass
class Job:
    """One animation request and what became of it.

    Attributes:
        id: 32 hex digits.
        folder: the job's private folder.
        spec: what the worker runs (server-side file names, options), JSON-serialisable.
        state: one of :data:`STATES`.
        progress: 0..1.
        stage: a word for the current step (``queued``, ``animating``, ``exporting`` ...).
        report: the pipeline's report (repair, alignment, warnings, timings) once known.
        inspect: the input mesh's inspect summary, taken when the job was accepted.
        warnings: one-line warnings for the user.
        error: the one-line error of a failed job.
        files: result format -> file name inside ``folder``.
        created, finished: UNIX times (s).
        version: increases on every change (server-sent events send a message per change).
    """

    id: str
    folder: Path
    spec: dict[str, Any]
    state: str = "queued"
    progress: float = 0.0
    stage: str = "queued"
    report: dict[str, Any] = field(default_factory=dict)
    inspect: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    error: str | None = None
    files: dict[str, str] = field(default_factory=dict)
    created: float = field(default_factory=time.time)
    finished: float | None = None
    version: int = 0

    def public(self) -> dict[str, Any]:
        """The JSON a client sees (no server paths)."""
        return {
            "id": self.id,
            "state": self.state,
            "progress": round(float(self.progress), 4),
            "stage": self.stage,
            "inspect": self.inspect,
            "report": self.report,
            "warnings": list(self.warnings),
            "error": self.error,
            "formats": sorted(f for f in self.files if f != "wav"),
            "results": {f: f"/api/jobs/{self.id}/result.{f}" for f in sorted(self.files) if f != "wav"},
            "audio": f"/api/jobs/{self.id}/audio.wav" if "wav" in self.files else None,
            "created": self.created,
            "finished": self.finished,
        }


class JobStore:
    """Thread-safe map of job id -> :class:`Job`, with per-job folders under ``root``."""

    def __init__(self, root: Path, ttl_s: float) -> None:
        self.root = Path(root)
        self.ttl_s = float(ttl_s)
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self.changed = threading.Condition(self._lock)
        self.root.mkdir(parents=True, exist_ok=True, mode=0o700)

    def new_folder(self) -> tuple[str, Path]:
        """A fresh job id and its (created, empty) folder."""
        job_id = uuid.uuid4().hex
        folder = self.root / job_id
        folder.mkdir(mode=0o700)
        return job_id, folder

    def add(self, job: Job) -> None:
        with self._lock:
            self._jobs[job.id] = job
            self.changed.notify_all()

    def get(self, job_id: str) -> Job | None:
        if not is_job_id(job_id):
            return None
        with self._lock:
            return self._jobs.get(job_id)

    def update(self, job_id: str, **changes: Any) -> Job | None:
        """Change fields of a job (ignored once it is final, except ``files``)."""
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                return None
            if job.state in FINAL_STATES and set(changes) - {"files"}:
                return job
            for key, value in changes.items():
                setattr(job, key, value)
            if job.state in FINAL_STATES and job.finished is None:
                job.finished = time.time()
            job.version += 1
            self.changed.notify_all()
            return job

    def remove(self, job_id: str) -> Job | None:
        """Forget a job and delete its folder."""
        with self._lock:
            job = self._jobs.pop(job_id, None)
            self.changed.notify_all()
        if job is not None:
            shutil.rmtree(job.folder, ignore_errors=True)
        return job

    def counts(self) -> dict[str, int]:
        with self._lock:
            out = dict.fromkeys(STATES, 0)
            for job in self._jobs.values():
                out[job.state] += 1
            return out

    def expire(self, now: float | None = None) -> list[str]:
        """Remove final jobs older than the TTL; also folders no job owns (a previous run's)."""
        now = time.time() if now is None else now
        with self._lock:
            old = [j.id for j in self._jobs.values()
                   if j.finished is not None and now - j.finished > self.ttl_s]
            known = set(self._jobs)
        for job_id in old:
            self.remove(job_id)
        for folder in self.root.iterdir():
            if folder.name not in known and is_job_id(folder.name):
                try:
                    if now - folder.stat().st_mtime > self.ttl_s:
                        shutil.rmtree(folder, ignore_errors=True)
                except OSError:
                    pass
        return old

    def clear(self) -> None:
        """Remove every job and folder (server shutdown)."""
        with self._lock:
            ids = list(self._jobs)
        for job_id in ids:
            self.remove(job_id)
