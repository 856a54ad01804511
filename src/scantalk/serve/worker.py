"""What runs inside one worker process: load the model once, then run tasks from a pipe.

Messages to the server (tuples over the worker's own pipe, so a worker killed mid-write can
corrupt only its own channel): ``("ready", pid)``, ``("progress", task_id, fraction, stage)``,
``("done", task_id, payload)``, ``("failed", task_id, message)``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import traceback
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from scantalk.data.audio import load_audio
from scantalk.errors import AudioError, ScanTalkError
from scantalk.export import read_npz
from scantalk.serve.uploads import check_duration, read_input_mesh, relabel

log = logging.getLogger(__name__)


def worker_main(conn: Connection, model_spec: str | None, threads: int) -> None:
    """The worker process's entry point (started with the ``spawn`` method)."""
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    import torch

    from scantalk.nn.checkpoint import load_model

    torch.set_num_threads(max(1, threads))
    if model_spec is None:
        from scantalk.assets import default_model_path

        model_spec = str(default_model_path())
    model = load_model(model_spec).eval()
    conn.send(("ready", os.getpid()))
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        task_id = task["task_id"]

        def progress(fraction: float, stage: str, _id: str = task_id) -> None:
            conn.send(("progress", _id, float(fraction), stage))

        labels = task.get("labels", {})
        try:
            if task["kind"] == "animate":
                payload = run_animate(task, model, progress)
            else:
                payload = run_export(task)
            conn.send(("done", task_id, payload))
        except ScanTalkError as exc:
            conn.send(("failed", task_id, relabel(str(exc), labels)))
        except Exception as exc:  # noqa: BLE001 - a bug must fail the job, not the worker
            log.error("task %s: %s", task_id, traceback.format_exc())
            conn.send(("failed", task_id, f"internal error ({type(exc).__name__}); see the server log"))


def _synthesise(text: str, voice: str | None) -> tuple[Any, int]:
    from scantalk.data.tts import Voice, synthesize

    speech = synthesize(text, Voice(voice or "en-us"), sample_rate=16_000)
    return speech.audio, int(speech.sample_rate)


def run_animate(task: dict[str, Any], model: Any, progress: Any) -> dict[str, Any]:
    """Animate the job's mesh from its audio or text and write the requested formats."""
    import soundfile as sf

    from scantalk.pipeline import animate

    folder = Path(task["folder"])
    opts = task["options"]
    progress(0.02, "reading")
    mesh = read_input_mesh(folder / task["mesh"])
    if task.get("audio"):
        audio: Any = str(folder / task["audio"])
    else:
        progress(0.05, "synthesising speech")
        wave, rate = _synthesise(task["text"], task.get("voice"))
        check_duration(wave.shape[0] / rate, "text", task["max_audio_s"])
        audio = (wave, rate)
    progress(0.1, "animating")
    anim = animate(
        mesh, audio, model=model, fps=opts["fps"], units=opts["units"], up=opts["up"],
        forward=opts["forward"], max_vertices=task["max_vertices"],
        progress=lambda done, total: progress(0.1 + 0.7 * done / max(total, 1), "animating"),
    )
    if anim.audio is None:
        raise AudioError("the pipeline returned no audio")
    wav = folder / "audio.wav"
    sf.write(str(wav), anim.audio, anim.sample_rate, subtype="PCM_16", format="WAV")
    (folder / "report.json").write_text(json.dumps(anim.report, default=str))
    files = {"wav": wav.name}
    formats = opts["formats"]
    for i, fmt in enumerate(formats):
        progress(0.8 + 0.2 * i / len(formats), f"exporting {fmt}")
        files[fmt] = _save(anim, folder, fmt).name
    progress(1.0, "done")
    return {"report": json.loads(json.dumps(anim.report, default=str)), "files": files}


def _save(anim: Any, folder: Path, fmt: str) -> Path:
    # npz keeps the waveform itself; the other formats reference the job's audio.wav.
    wav = folder / "audio.wav"
    rec = dataclasses.replace(anim, audio_path=None if fmt == "npz" else str(wav))
    if fmt != "npz":
        rec = dataclasses.replace(rec, audio=None)
    out = folder / f"result.{fmt}"
    rec.save(out, overwrite=True)
    return out


def run_export(task: dict[str, Any]) -> dict[str, Any]:
    """Export a finished job's ``result.npz`` to one more format (on first download)."""
    folder = Path(task["folder"])
    saved = read_npz(folder / "result.npz")
    report = json.loads((folder / "report.json").read_text())
    anim = dataclasses.replace(saved, audio=load_audio(folder / "audio.wav"), sample_rate=16_000,
                               audio_path=None, report=report)
    fmt = task["format"]
    return {"files": {fmt: _save(anim, folder, fmt).name}}
