"""MP4 export read back with PyAV (its own bundled ffmpeg): streams, duration, frames, motion."""

from __future__ import annotations

import av
import numpy as np
import pytest
import soundfile as sf

from scantalk.errors import ExportError
from scantalk.export import write_animation
from tests.support.animations import make_animation
from tests.support.meshes import icosphere

FPS = 10


def opening_mouth(frames: int = 16, still: int = 6):
    """A sphere still for ``still`` frames, then its lower front opens and closes."""
    v, f = icosphere(3, 0.1)
    mouth = (v[:, 1] < -0.04) & (v[:, 2] > 0.04)
    amount = np.zeros(frames)
    amount[still:] = np.abs(np.sin(np.arange(frames - still) * 0.9)) + 0.3
    verts = np.repeat(v[None], frames, 0)
    verts[:, mouth, 1] -= 0.02 * amount[:, None]
    return verts.astype(np.float32), f


def probe(path):
    with av.open(str(path)) as c:
        kinds = sorted(s.type for s in c.streams)
        vs = c.streams.video[0]
        info = {"kinds": kinds, "duration": c.duration / 1e6, "width": vs.width,
                "height": vs.height, "codec": vs.codec_context.name,
                "pix_fmt": vs.codec_context.pix_fmt, "rate": float(vs.average_rate)}
        if c.streams.audio:
            a = c.streams.audio[0]
            info["audio_codec"] = a.codec_context.name
            info["audio_duration"] = float(a.duration * a.time_base)
        frames = [fr.to_ndarray(format="rgb24") for fr in c.decode(video=0)]
    return info, frames


@pytest.fixture(scope="module")
def wav(tmp_path_factory):
    path = tmp_path_factory.mktemp("audio") / "speech.wav"
    sr = 16000
    t = np.arange(int(2.5 * sr)) / sr  # longer than the 1.6 s animation
    sf.write(path, (0.2 * np.sin(2 * np.pi * 220 * t)).astype(np.float32), sr)
    return path


def test_mp4_with_audio(tmp_path, wav):
    v, f = opening_mouth()
    res = write_animation(tmp_path / "a.mp4", make_animation(v, f, FPS, audio_path=wav), size=96)
    info, frames = probe(tmp_path / "a.mp4")
    assert info["kinds"] == ["audio", "video"]
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p"
    assert info["audio_codec"] == "aac"
    assert (info["width"], info["height"]) == (96, 96)
    assert info["rate"] == pytest.approx(FPS)
    assert len(frames) == 16
    assert info["duration"] == pytest.approx(16 / FPS, abs=0.1)
    assert info["audio_duration"] == pytest.approx(16 / FPS, abs=0.1)  # cut to the video
    # still frames are (nearly) identical; frames with an open mouth differ from them
    still = np.abs(frames[3].astype(int) - frames[0]).mean()
    moving = np.abs(frames[10].astype(int) - frames[0]).mean()
    assert still < 0.3 and moving > 5 * still + 0.3
    assert res.info["ms_per_frame_render"] > 0


def test_short_audio_is_padded_to_the_video(tmp_path):
    v, f = opening_mouth(20)
    wave = (0.1 * np.sin(np.arange(8000) / 3)).astype(np.float32)  # 0.5 s at 16 kHz
    write_animation(tmp_path / "a.mp4", make_animation(v, f, FPS, audio=(wave, 16000)), size=64)
    info, frames = probe(tmp_path / "a.mp4")
    assert len(frames) == 20 and info["duration"] == pytest.approx(2.0, abs=0.1)
    assert "audio" in info["kinds"]


def test_side_view_and_no_audio(tmp_path):
    v, f = opening_mouth(4, still=1)
    res = write_animation(tmp_path / "a.mp4", make_animation(v, f, 25), size=(64, 48), side_view=True)
    info, frames = probe(tmp_path / "a.mp4")
    assert info["kinds"] == ["video"] and (info["width"], info["height"]) == (128, 48)
    assert len(frames) == 4 and any("silent" in n for n in res.notes)


def test_progress_callback_and_odd_sizes(tmp_path):
    v, f = opening_mouth(3, still=1)
    seen = []
    write_animation(tmp_path / "a.mp4", make_animation(v, f, 30), size=(63, 45),
                    progress=lambda i, n: seen.append((i, n)))
    assert seen == [(1, 3), (2, 3), (3, 3)]
    info, _ = probe(tmp_path / "a.mp4")
    assert (info["width"], info["height"]) == (64, 46)  # even for yuv420p


def test_ffmpeg_failure_leaves_no_file(tmp_path):
    v, f = opening_mouth(3, still=1)
    bad = tmp_path / "bad.wav"
    bad.write_bytes(b"this is not audio at all" * 10)
    with pytest.raises(ExportError, match="ffmpeg failed"):
        write_animation(tmp_path / "a.mp4", make_animation(v, f, 30, audio_path=bad), size=32)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.wav"]


def test_video_needs_faces(tmp_path):
    v, _ = opening_mouth(2, still=1)
    with pytest.raises(ExportError, match="needs triangle faces"):
        write_animation(tmp_path / "a.mp4", make_animation(v, None, 30))
