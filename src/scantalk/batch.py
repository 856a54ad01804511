"""Batch animation: one mesh, many audio files, the model and the mesh's operators loaded once.

    scantalk animate face.ply --batch clips/ -o out/          # every audio file in clips/
    scantalk animate face.ply --batch list.txt -o out/        # one audio path per line

Each clip is written to ``OUT/<clip stem>.<format>``. A clip that fails (unreadable audio, an
existing output without ``overwrite``) is reported and skipped; the others still run.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scantalk.errors import ConfigError, ScanTalkError
from scantalk.pipeline import PreparedFace, animate, prepare_face, resolve_model
from scantalk.runtime import apply_threads

__all__ = ["AUDIO_SUFFIXES", "BatchResult", "animate_batch", "audio_files"]

log = logging.getLogger(__name__)

#: Audio file extensions a batch folder is searched for.
AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".mp3")


@dataclass
class BatchResult:
    """What a batch did: written files, failures (clip -> one-line error) and seconds."""

    written: list[Path] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    audio_s: float = 0.0
    wall_s: float = 0.0
    setup_s: float = 0.0


def audio_files(source: str | Path) -> list[Path]:
    """The audio files of a batch: every audio file in a folder (sorted), or the paths listed one
    per line in a text file (relative paths are relative to the list; ``#`` starts a comment)."""
    src = Path(source)
    if src.is_dir():
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in AUDIO_SUFFIXES and p.is_file())
        if not files:
            raise ConfigError(f"{src}: no audio files ({', '.join(AUDIO_SUFFIXES)}) in this folder")
        return files
    if not src.is_file():
        raise ConfigError(f"{src}: no such folder or list file")
    try:
        lines = src.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{src}: cannot read the list of audio files ({exc})") from None
    files = []
    for line in lines:
        line = line.split("#", 1)[0].strip()
        if line:
            p = Path(line)
            files.append(p if p.is_absolute() else src.parent / p)
    if not files:
        raise ConfigError(f"{src}: the list names no audio files")
    return files


def animate_batch(
    mesh: Any,
    audios: Sequence[str | Path],
    out_dir: str | Path,
    *,
    format: str = "npz",
    overwrite: bool = False,
    model: Any = None,
    device: str = "cpu",
    threads: int | None = None,
    save_options: dict[str, Any] | None = None,
    on_done: Callable[[Path, Any], None] | None = None,
    **options: Any,
) -> BatchResult:
    """Animate ``mesh`` with every clip in ``audios``, writing ``out_dir/<stem>.<format>``.

    Args:
        mesh: a path, a Mesh or a :class:`PreparedFace` (read, repaired and aligned once).
        audios: audio file paths.
        out_dir: an existing folder.
        format: output format (an extension: npz, pc2, glb, mp4, ...).
        model: a loaded model, a checkpoint path, or None for the embedded default (loaded once).
        save_options: exporter options (``Animation.save`` keywords).
        on_done: called as ``on_done(path, animation)`` after each clip.
        **options: :func:`scantalk.animate` options (fps, window_s, alignment arguments, ...).
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    if not out.is_dir():
        raise ConfigError(f"{out}: the batch output folder does not exist")
    plan = apply_threads(threads)
    align_keys = ("scale", "units", "up", "forward", "transform", "auto_orient", "landmarks", "repair",
                  "max_vertices")
    face = mesh if isinstance(mesh, PreparedFace) else prepare_face(
        mesh, fps=options.get("fps", 30.0), **{k: options.pop(k) for k in align_keys if k in options})
    for k in align_keys:
        options.pop(k, None)
    loaded = resolve_model(model, device)
    face.model_operators(loaded)
    result = BatchResult(setup_s=time.perf_counter() - t0)
    for audio in audios:
        path = Path(audio)
        dest = out / f"{path.stem}.{format.lstrip('.')}"
        try:
            if dest.exists() and not overwrite:
                raise ConfigError(f"{dest}: already exists; pass --overwrite to replace it")
            anim = animate(face, path, model=loaded, device=device, threads=plan, **options)
            anim.save(dest, format=format.lstrip("."), overwrite=overwrite, **(save_options or {}))
        except ScanTalkError as exc:
            result.failed[str(path)] = str(exc)
            log.error("%s: %s", path, exc)
            continue
        result.written.append(dest)
        result.audio_s += anim.duration_s
        if on_done is not None:
            on_done(dest, anim)
    result.wall_s = time.perf_counter() - t0
    return result
