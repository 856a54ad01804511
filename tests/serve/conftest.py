"""Fixtures of the serve tests: inputs the project makes itself, a tiny fast model, real servers."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("fastapi", reason="needs the serve extra (pip install 'scantalk[serve]')")
pytest.importorskip("uvicorn", reason="needs the serve extra")

from tests.serve.helpers import load_bench  # noqa: E402

UPLOAD_LIMIT_MB = 4


@pytest.fixture(scope="session")
def bench():
    return load_bench()


@pytest.fixture(scope="session")
def inputs(tmp_path_factory, bench) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("serve-inputs")
    return {
        "dir": d,
        "small": bench.write_head(d / "small.ply", resolution=800),
        "head": bench.write_head(d / "head.ply"),
        "tone": bench.write_tone(d / "tone.wav", seconds=1.0),
        "short": bench.write_tone(d / "short.wav", seconds=1.0),
        "long": bench.write_tone(d / "long.wav", seconds=60.0),
        "tiny": bench.tiny_model(d / "tiny"),
    }


@pytest.fixture(scope="module")
def tiny_server(bench, inputs, tmp_path_factory):
    """`scantalk serve --workers 2` with the tiny model and a 4 MB upload limit, on 127.0.0.1."""
    with bench.Server("--workers", "2", "--queue", "6", "--model", str(inputs["tiny"]),
                      "--max-upload-mb", str(UPLOAD_LIMIT_MB),
                      data_dir=tmp_path_factory.mktemp("tiny-server")) as srv:
        yield srv


@pytest.fixture(scope="session")
def speech_wav(inputs) -> Path:
    """About 2 s of espeak-ng speech as a WAV file."""
    import soundfile as sf

    from scantalk.data.tts import synthesize

    utt = synthesize("Put the big map back on the table.")
    path = inputs["dir"] / "speech.wav"
    sf.write(str(path), utt.audio, 16_000, subtype="PCM_16")
    return path


@pytest.fixture(scope="session")
def real_server(bench, tmp_path_factory):
    """`scantalk serve` with the embedded default model (one worker), shared by the slow tests."""
    with bench.Server("--workers", "1", "--token", "t0ken",
                      data_dir=tmp_path_factory.mktemp("real-server")) as srv:
        yield srv
