"""The FastAPI application: the job API, the studio page and the viewer.

Routes (OpenAPI schema at ``/docs``): ``POST /api/inspect``, ``POST /api/jobs``,
``GET /api/jobs/{id}``, ``GET /api/jobs/{id}/events`` (server-sent events),
``GET /api/jobs/{id}/result.{fmt}``, ``GET /api/jobs/{id}/audio.wav``, ``DELETE /api/jobs/{id}``,
``GET /api/health``; the studio at ``/``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import shutil
import threading
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Annotated, Any

from fastapi import FastAPI, File, Form, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from scantalk import __version__
from scantalk.errors import ConfigError, MeshError, ScanTalkError
from scantalk.geometry.align import estimate_alignment
from scantalk.geometry.inspect import format_report, inspect_mesh
from scantalk.serve.jobs import FINAL_STATES, Job, JobStore, is_job_id
from scantalk.serve.limits import BodyLimitMiddleware, TokenMiddleware
from scantalk.serve.pool import QueueFull, WorkerPool
from scantalk.serve.settings import RESULT_FORMATS, ServeSettings
from scantalk.serve.uploads import (
    audio_extension,
    check_audio,
    check_mesh_size,
    display_name,
    error_body,
    mesh_extension,
    parse_options,
    read_input_mesh,
    relabel,
)

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).parent / "static"
_MEDIA_TYPES = {"npz": "application/octet-stream", "glb": "model/gltf-binary",
                "usd": "application/octet-stream", "pc2": "application/octet-stream",
                "mp4": "video/mp4", "wav": "audio/wav"}
#: How long a download waits for an on-demand export (s).
EXPORT_WAIT_S = 300.0


class ApiError(Exception):
    """A refused request: HTTP status and the one-line message."""

    def __init__(self, status: int, message: str, kind: str = "Error") -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.kind = kind


def _refuse(exc: ScanTalkError, labels: dict[str, str], status: int = 422) -> ApiError:
    body = error_body(exc, labels)
    return ApiError(status, body["error"], body["kind"])


def _save_upload(upload: UploadFile, dest: Path) -> None:
    upload.file.seek(0)
    with open(dest, "wb") as fh:
        shutil.copyfileobj(upload.file, fh, length=1024 * 1024)


class Service:
    """The server's state: settings, job store, worker pool, on-demand exports."""

    def __init__(self, settings: ServeSettings) -> None:
        self.settings = settings
        self.store = JobStore(settings.jobs_dir, settings.ttl_s)
        self.pool: WorkerPool | None = None
        self._exports: dict[str, dict[str, Any]] = {}
        self._exports_lock = threading.Lock()
        self._stop = threading.Event()
        self._cleaner = threading.Thread(target=self._clean_loop, name="scantalk-ttl", daemon=True)

    def start(self) -> None:
        s = self.settings
        self.pool = WorkerPool(s.workers, model=s.model, threads=s.threads_per_worker,
                               queue_size=s.queue_size, on_event=self.on_event)
        self._cleaner.start()

    def stop(self) -> None:
        self._stop.set()
        if self.pool is not None:
            self.pool.close()
        self.store.clear()

    def _clean_loop(self) -> None:
        period = max(1.0, min(60.0, self.settings.ttl_s / 4))
        while not self._stop.wait(period):
            self.store.expire()

    # ------------------------------------------------------------- pool events
    def on_event(self, kind: str, task_id: str, *args: Any) -> None:
        if ":" in task_id:
            self._export_event(kind, task_id, *args)
            return
        if kind == "started":
            self.store.update(task_id, state="running", stage="starting", progress=0.01)
        elif kind == "progress":
            self.store.update(task_id, progress=args[0], stage=args[1])
        elif kind == "done":
            payload = args[0]
            report = payload["report"]
            self.store.update(task_id, state="done", stage="done", progress=1.0, report=report,
                              files=payload["files"], warnings=list(report.get("warnings", [])))
        elif kind == "failed":
            self.store.update(task_id, state="failed", stage="failed", error=str(args[0]))

    def _export_event(self, kind: str, task_id: str, *args: Any) -> None:
        with self._exports_lock:
            waiter = self._exports.get(task_id)
        if waiter is None or kind not in ("done", "failed"):
            return
        job_id = task_id.split(":", 1)[0]
        if kind == "done":
            job = self.store.get(job_id)
            if job is not None:
                self.store.update(job_id, files={**job.files, **args[0]["files"]})
        else:
            waiter["error"] = str(args[0])
        waiter["event"].set()

    def export(self, job: Job, fmt: str) -> None:
        """Produce ``result.<fmt>`` of a finished job in a worker and wait for it."""
        task_id = f"{job.id}:export:{fmt}"
        with self._exports_lock:
            waiter = self._exports.get(task_id)
            owner = waiter is None
            if owner:
                waiter = {"event": threading.Event(), "error": None}
                self._exports[task_id] = waiter
        try:
            if owner:
                assert self.pool is not None
                try:
                    self.pool.submit({"task_id": task_id, "kind": "export", "folder": str(job.folder),
                                      "format": fmt, "labels": {}}, urgent=True)
                except RuntimeError as exc:
                    raise ApiError(503, f"cannot export {fmt}: {exc}") from None
            if not waiter["event"].wait(EXPORT_WAIT_S):
                raise ApiError(503, f"the {fmt} export is taking longer than {EXPORT_WAIT_S:.0f} s; try again")
            if waiter["error"]:
                raise ApiError(500, f"the {fmt} export failed: {waiter['error']}")
        finally:
            if owner:
                with self._exports_lock:
                    self._exports.pop(task_id, None)


def _job_or_404(service: Service, job_id: str) -> Job:
    job = service.store.get(job_id)
    if job is None:
        raise ApiError(404, f"no job {job_id[:40]!r} (unknown, deleted or expired)")
    return job


def create_app(settings: ServeSettings) -> FastAPI:
    """The API and the studio for ``settings`` (the worker pool starts with the app's lifespan)."""
    service = Service(settings)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service.start()
        try:
            yield
        finally:
            service.stop()

    app = FastAPI(title="scantalk", version=__version__, lifespan=lifespan,
                  description="Speech-driven 3D face animation on any mesh: submit a mesh and speech, "
                              "follow the job, download the animation.")
    app.state.service = service

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse({"error": exc.message, "kind": exc.kind}, status_code=exc.status)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse({"error": str(exc.detail), "kind": "HTTPError"}, status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors()[:3]:
            where = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body", "query", "path"))
            parts.append(f"{where or 'request'}: {str(err.get('msg', 'invalid'))[:120]}")
        return JSONResponse({"error": "; ".join(parts) or "invalid request", "kind": "ConfigError"},
                            status_code=422)

    @app.exception_handler(Exception)
    async def _internal_error(_: Request, exc: Exception) -> JSONResponse:
        log.exception("internal error")
        return JSONResponse({"error": f"internal error ({type(exc).__name__}); see the server log",
                             "kind": "InternalError"}, status_code=500)

    # ---------------------------------------------------------------- pages
    @app.get("/", include_in_schema=False)
    def studio() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/api/health", summary="Server status: workers, queue, job counts")
    def health() -> dict[str, Any]:
        pool = service.pool.status() if service.pool else {}
        return {"ok": not pool.get("broken"), "version": __version__, "pool": pool,
                "jobs": service.store.counts(),
                "limits": {"max_upload_bytes": settings.max_upload_bytes, "max_vertices": settings.max_vertices,
                           "max_audio_s": settings.max_audio_s, "max_text_chars": settings.max_text_chars,
                           "ttl_s": settings.ttl_s},
                "formats": list(RESULT_FORMATS)}

    # ---------------------------------------------------------------- inspect
    @app.post("/api/inspect", summary="Inspect a mesh: counts, defects, units, repair plan, alignment")
    def inspect(mesh: Annotated[UploadFile, File(description="OBJ, PLY, OFF, STL or GLB")]) -> dict[str, Any]:
        label = display_name(mesh.filename, "mesh")
        job_id, folder = service.store.new_folder()
        labels = {str(folder): job_id}
        try:
            ext = mesh_extension(mesh.filename, label)
            path = folder / f"mesh{ext}"
            labels[str(path)] = label
            _save_upload(mesh, path)
            m = read_input_mesh(path)
            check_mesh_size(m, label, settings.max_vertices)
            info = inspect_mesh(m)
            info["file"] = label
            alignment: dict[str, Any] = {}
            if not m.is_point_cloud:
                est = estimate_alignment(m.vertices, m.faces, pose_cache=True)
                alignment = est.to_dict()
                info["warnings"] = list(info.get("warnings", [])) + list(est.warnings)
            text = format_report(info)
        except ScanTalkError as exc:
            raise _refuse(exc, labels) from None
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        out = json.loads(relabel(json.dumps(info, default=str), {str(path): label}))
        return {"report": out, "alignment": alignment, "text": relabel(text, labels, one_line=False)}

    # ---------------------------------------------------------------- jobs
    @app.post("/api/jobs", status_code=202, summary="Submit a mesh and speech (audio file or text)")
    def submit(
        mesh: Annotated[UploadFile, File(description="face mesh: OBJ, PLY, OFF, STL or GLB")],
        audio: Annotated[UploadFile | None, File(description="speech: wav, flac, ogg or mp3")] = None,
        text: Annotated[str | None, Form(description="text to synthesise instead of audio")] = None,
        voice: Annotated[str | None, Form(pattern=r"^[A-Za-z0-9_+\-]{1,24}$")] = None,
        fps: Annotated[float, Form(description="frames per second")] = 30.0,
        units: Annotated[str | None, Form(description="m, cm or mm (default: guessed)")] = None,
        up: Annotated[str | None, Form(description="the mesh's up axis, e.g. +z")] = None,
        forward: Annotated[str | None, Form(description="the axis the face looks along, e.g. -y")] = None,
        formats: Annotated[str, Form(description="comma list of npz, glb, usd, pc2, mp4")] = "npz,glb",
    ) -> dict[str, Any]:
        if audio is not None and not audio.filename and audio.size == 0:
            audio = None  # an empty file field from a browser form
        text = text if text is None or text.strip() else None if audio is not None else text
        mesh_label = display_name(mesh.filename, "mesh")
        audio_label = display_name(audio.filename if audio else None, "audio")
        job_id, folder = service.store.new_folder()
        labels = {str(folder): job_id}
        try:
            if audio is None and text is None:
                raise ConfigError("give an audio file or text to synthesise")
            if audio is not None and text is not None:
                raise ConfigError("give either an audio file or text, not both")
            options = parse_options(fps, units, up, forward, formats, text, settings.max_text_chars)
            mesh_name = f"mesh{mesh_extension(mesh.filename, mesh_label)}"
            labels[str(folder / mesh_name)] = mesh_label
            audio_name = None
            if audio is not None:
                audio_name = f"audio_in{audio_extension(audio.filename, audio_label)}"
                labels[str(folder / audio_name)] = audio_label
            _save_upload(mesh, folder / mesh_name)
            m = read_input_mesh(folder / mesh_name)
            check_mesh_size(m, mesh_label, settings.max_vertices)
            if m.is_point_cloud:
                raise MeshError(f"{mesh_label}: is a point cloud (no faces); scantalk animates surfaces")
            seconds = None
            if audio is not None and audio_name is not None:
                _save_upload(audio, folder / audio_name)
                seconds = check_audio(folder / audio_name, audio_label, settings.max_audio_s)
        except ScanTalkError as exc:
            shutil.rmtree(folder, ignore_errors=True)
            raise _refuse(exc, labels) from None
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        job = Job(id=job_id, folder=folder, spec={}, inspect={
            "mesh": mesh_label, "vertices": m.num_vertices, "faces": m.num_faces,
            "audio": audio_label if audio is not None else None, "audio_s": seconds, "text": text,
        })
        task = {"task_id": job_id, "kind": "animate", "folder": str(folder), "mesh": mesh_name,
                "audio": audio_name, "text": text, "voice": voice, "options": options,
                "max_vertices": settings.max_vertices, "max_audio_s": settings.max_audio_s,
                "labels": labels}
        job.spec = {k: v for k, v in task.items() if k not in ("folder", "labels")}
        service.store.add(job)
        assert service.pool is not None
        try:
            service.pool.submit(task)
        except QueueFull as exc:
            service.store.remove(job_id)
            raise ApiError(429, str(exc), "QueueFull") from None
        except RuntimeError as exc:
            service.store.remove(job_id)
            raise ApiError(503, str(exc), "Unavailable") from None
        return {"id": job_id, "state": job.state, "url": f"/api/jobs/{job_id}",
                "events": f"/api/jobs/{job_id}/events"}

    @app.get("/api/jobs/{job_id}", summary="A job's state, progress, report, warnings and error")
    def get_job(job_id: str) -> dict[str, Any]:
        return _job_or_404(service, job_id).public()

    @app.delete("/api/jobs/{job_id}", summary="Cancel a job and delete its files")
    def delete_job(job_id: str) -> dict[str, Any]:
        job = _job_or_404(service, job_id)
        if service.pool is not None:
            service.pool.cancel(job.id)
        service.store.remove(job.id)
        return {"id": job.id, "deleted": True}

    @app.get("/api/jobs/{job_id}/events", summary="Server-sent events: one 'job' event per change")
    async def events(job_id: str, request: Request) -> StreamingResponse:
        _job_or_404(service, job_id)

        async def stream() -> AsyncIterator[str]:
            last = -1
            beat = time.monotonic()
            while True:
                job = service.store.get(job_id)
                if job is None:
                    yield "event: gone\ndata: {}\n\n"
                    return
                if job.version != last:
                    last = job.version
                    yield f"event: job\ndata: {json.dumps(job.public(), default=str)}\n\n"
                    if job.state in FINAL_STATES:
                        return
                elif time.monotonic() - beat > 10:
                    beat = time.monotonic()
                    yield ": keep-alive\n\n"
                if await request.is_disconnected():
                    return
                await asyncio.sleep(0.2)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache"})

    @app.get("/api/jobs/{job_id}/result.{fmt}", summary="Download a result (npz, glb, usd, pc2, mp4)")
    def result(job_id: str, fmt: str) -> FileResponse:
        job = _job_or_404(service, job_id)
        if fmt not in RESULT_FORMATS:
            raise ApiError(404, f"unknown result format {fmt[:20]!r}; supported: {', '.join(RESULT_FORMATS)}")
        if job.state != "done":
            raise ApiError(409, f"the job is {job.state}" + (f": {job.error}" if job.error else "")
                           + "; results are ready when it is done")
        if fmt not in job.files:
            service.export(job, fmt)
            job = _job_or_404(service, job_id)
        return FileResponse(job.folder / job.files[fmt], media_type=_MEDIA_TYPES[fmt],
                            filename=f"scantalk-{job.id[:8]}.{fmt}")

    @app.get("/api/jobs/{job_id}/audio.wav", summary="The job's speech (16 kHz WAV)")
    def audio_file(job_id: str) -> FileResponse:
        job = _job_or_404(service, job_id)
        if "wav" not in job.files:
            raise ApiError(409, f"the job is {job.state}; its audio is ready when it is done")
        return FileResponse(job.folder / job.files["wav"], media_type="audio/wav")

    @app.get("/view", include_in_schema=False)
    def view_redirect() -> RedirectResponse:
        return RedirectResponse("/")

    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_upload_bytes)
    app.add_middleware(TokenMiddleware, token=settings.token)
    return app


def add_finished_job(app: FastAPI, folder: Path, files: dict[str, str], report: dict[str, Any]) -> str:
    """Register a finished result (``scantalk view``) and return its job id."""
    service: Service = app.state.service
    job_id, job_folder = service.store.new_folder()
    for name in files.values():
        shutil.copy2(folder / name, job_folder / name)
    job = Job(id=job_id, folder=job_folder, spec={}, state="done", stage="done", progress=1.0,
              report=report, files=dict(files), finished=None)
    service.store.add(job)
    return job_id


__all__ = ["create_app", "add_finished_job", "is_job_id"]
