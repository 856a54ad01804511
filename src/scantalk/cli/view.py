"""`scantalk view anim.npz|anim.glb`: open the studio's viewer on a saved animation."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import webbrowser
from pathlib import Path

from scantalk.errors import ConfigError, ExportError


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "view",
        help="play a saved animation (.npz or .glb) in the browser",
        description=(
            "Start a local server with the studio's 3D viewer on a saved animation (.npz, or a .glb "
            "written by scantalk) with its audio, and open it in the browser."
        ),
    )
    p.add_argument("animation", type=Path, help="animation file: .npz or .glb")
    p.add_argument("--audio", type=Path, default=None, help="audio to play (default: the one the file names)")
    p.add_argument("--port", type=int, default=8001, help="port on 127.0.0.1 (default 8001)")
    p.add_argument("--no-browser", action="store_true", help="print the address instead of opening a browser")
    return p


def _audio_for(path: Path, given: Path | None) -> Path | None:
    """The audio next to a saved result: ``--audio``, the npz's ``audio_path``, or the glb's extras."""
    if given is not None:
        return given
    if path.suffix.lower() == ".npz":
        from scantalk.export import read_npz

        named = read_npz(path).audio_path
        return Path(named) if named else None
    import pygltflib

    try:
        gltf = pygltflib.GLTF2().load(str(path))
    except Exception as exc:  # noqa: BLE001 - pygltflib raises various errors
        raise ExportError(f"{path}: not a readable glTF file ({exc})") from None
    extras = gltf.extras if gltf is not None and isinstance(gltf.extras, dict) else {}
    audio_info = extras.get("scantalk", {}).get("audio", {}) if isinstance(extras.get("scantalk"), dict) else {}
    uri = audio_info.get("uri") if isinstance(audio_info, dict) else None
    return (path.parent / uri) if isinstance(uri, str) and "://" not in uri else None


def prepare_view(path: Path, audio: Path | None, folder: Path) -> dict[str, str]:
    """Write ``result.glb`` (+ ``result.npz``) and ``audio.wav`` for the viewer into ``folder``."""
    import soundfile as sf

    from scantalk.animation import Animation
    from scantalk.data.audio import load_audio
    from scantalk.export import read_gltf_animation, read_npz, write_animation

    ext = path.suffix.lower()
    if ext not in (".npz", ".glb"):
        raise ConfigError(f"{path}: scantalk view opens .npz or .glb files, not {ext or '(no extension)'}")
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    files: dict[str, str] = {}
    wave = None
    sound = _audio_for(path, audio)
    if sound is not None and sound.is_file():
        wave = load_audio(sound)
        sf.write(str(folder / "audio.wav"), wave, 16_000, subtype="PCM_16")
        files["wav"] = "audio.wav"
    if ext == ".npz":
        saved = read_npz(path)
        if wave is None and saved.audio is not None:
            from scantalk.data.audio import load_audio_array

            wave = load_audio_array(saved.audio, saved.sample_rate)
            sf.write(str(folder / "audio.wav"), wave, 16_000, subtype="PCM_16")
            files["wav"] = "audio.wav"
        write_animation(folder / "result.glb", Animation(saved.vertices, saved.faces, saved.fps))
        files["npz"] = "result.npz"
        (folder / "result.npz").write_bytes(path.read_bytes())
    else:
        read_gltf_animation(path)  # a readable morph-target animation, or a one-line error
        (folder / "result.glb").write_bytes(path.read_bytes())
    files["glb"] = "result.glb"
    return files


def run(args: argparse.Namespace) -> int:
    from scantalk.cli.serve import _require_serve_extra

    _require_serve_extra()
    import uvicorn

    from scantalk.serve import ServeSettings, create_app
    from scantalk.serve.app import add_finished_job

    with tempfile.TemporaryDirectory(prefix="scantalk-view-") as tmp:
        folder = Path(tmp) / "input"
        folder.mkdir()
        files = prepare_view(args.animation, args.audio, folder)
        settings = ServeSettings(port=args.port, workers=0, data_dir=Path(tmp) / "server", ttl_s=1e9)
        app = create_app(settings)
        report = {"input": {"animation": args.animation.name}}
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=args.port, log_level="warning"))
        holder: dict[str, str] = {}

        def register() -> None:
            holder["id"] = add_finished_job(app, folder, files, report)

        register()
        url = f"http://localhost:{args.port}/?job={holder['id']}"
        print(f"scantalk view: {args.animation} at {url} (Ctrl-C to stop)", file=sys.stderr)
        print(json.dumps({"url": url}), flush=True)
        if not args.no_browser:
            threading.Timer(1.0, webbrowser.open, args=(url,)).start()
        server.run()
    return 0
