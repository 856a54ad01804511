"""scantalk.stream: chunks in, frames out, equal to the offline windowed result; bad input."""

from __future__ import annotations

import io
import os
import time

import numpy as np
import pytest

from scantalk.errors import AudioError
from scantalk.pipeline import animate, prepare_face
from scantalk.stream import FaceStream, pcm_chunks
from tests.support.audio import voiced_tone


@pytest.fixture(scope="module")
def prepared(face):  # noqa: F811
    return prepare_face(face)


@pytest.mark.parametrize("seconds", [0.5, 2.3, 3.05, 4.0])
@pytest.mark.parametrize("chunk", [160, 1601, 7777])
@pytest.mark.parametrize(("blend", "context_s"), [("output", 0.0), ("latent", 0.5)])
def test_stream_equals_offline_windows(prepared, tiny_model_dir, seconds, chunk, blend, context_s):  # noqa: F811
    """Any chunking gives the offline result of the same window settings (to 1e-5)."""
    wave = voiced_tone(seconds)
    offline = animate(prepared, (wave, 16000), model=tiny_model_dir, window_s=1.0, overlap_s=0.4, context_s=context_s,
                      blend=blend)
    st = FaceStream(prepared, tiny_model_dir, window_s=1.0, lookahead_s=0.4, context_s=context_s, blend=blend)
    pieces = [st.feed(wave[i : i + chunk]) for i in range(0, wave.shape[0], chunk)]
    pieces.append(st.close())
    got = np.concatenate(pieces)
    assert got.shape == offline.vertices.shape
    np.testing.assert_allclose(got, offline.vertices, rtol=0, atol=1e-5)
    np.testing.assert_allclose(st.vertices(), got, rtol=0, atol=0)
    assert len(st.stats.frame_out_time) == got.shape[0]


def test_latent_windows_wait_one_frame_past_the_window(prepared, tiny_model_dir):  # noqa: F811
    """With a context and latent blending, window k is computed one frame after its audio is in; every
    final frame is decoded once (the decoder sees each frame once)."""
    st = FaceStream(prepared, tiny_model_dir, window_s=0.75, lookahead_s=0.5, context_s=1.0, blend="latent")
    calls = []
    decode = st.model.decode
    st.model.decode = lambda g, latent, ops: calls.append(latent.shape[0]) or decode(g, latent, ops)
    wave = voiced_tone(3.0)
    first = None
    for i in range(0, wave.shape[0], 160):  # 10 ms chunks
        if st.feed(wave[i : i + 160]).shape[0] and first is None:
            first = (i + 160) / 16000.0
            assert st.vertices().shape[0] == st.hop == 22 - 15  # the first hop
    st.close()
    assert first is not None and first <= 0.75 + 1 / 30 + 0.011
    assert sum(calls) == st.vertices().shape[0] == 90


def test_frames_leave_before_the_end(prepared, tiny_model_dir):  # noqa: F811
    """Frames are emitted while audio still arrives: each has at most window + margin of audio pending."""
    st = FaceStream(prepared, tiny_model_dir, window_s=1.0, lookahead_s=0.4, context_s=0.0, blend="output")
    wave = voiced_tone(5.0)
    emitted_after = []
    for i in range(0, wave.shape[0], 1600):
        out = st.feed(wave[i : i + 1600])
        if out.shape[0]:
            emitted_after.append((i + 1600) / 16000.0)
    st.close()
    assert emitted_after and emitted_after[0] <= 1.0 + 0.6 + 0.11  # hop 0.6 s + merge margin 0.53 s
    assert len(emitted_after) >= 6


def test_stereo_and_other_rates_are_converted(prepared, tiny_model_dir):  # noqa: F811
    wave = voiced_tone(2.0, sr=44100, channels=2)
    st = FaceStream(prepared, tiny_model_dir, sample_rate=44100, channels=2)
    for i in range(0, wave.shape[0], 4410):
        st.feed(wave[i : i + 4410])
    st.close()
    assert st.vertices().shape == (60, prepared.user_mesh.num_vertices, 3)
    assert np.isfinite(st.vertices()).all()


def test_declared_channels_mismatch_is_a_clear_error(prepared, tiny_model_dir):  # noqa: F811
    st = FaceStream(prepared, tiny_model_dir, channels=1)
    with pytest.raises(AudioError, match="2 channels arrived; the stream was declared with 1"):
        st.feed(np.zeros((100, 2), np.float32))
    st2 = FaceStream(prepared, tiny_model_dir, channels=2)
    with pytest.raises(AudioError, match="mono chunk"):
        st2.feed(np.zeros(100, np.float32))


def test_empty_and_closed_streams(prepared, tiny_model_dir):  # noqa: F811
    st = FaceStream(prepared, tiny_model_dir)
    with pytest.raises(AudioError, match="before any audio"):
        st.close()
    st = FaceStream(prepared, tiny_model_dir)
    st.feed(np.zeros(100, np.float32))
    with pytest.raises(AudioError, match="too short"):
        st.close()
    with pytest.raises(AudioError, match="closed"):
        st.feed(np.zeros(100, np.float32))


def test_pcm_reader_stall_truncation_and_format():
    pcm = (np.arange(-800, 800, dtype=np.int16)).tobytes()
    chunks = list(pcm_chunks(io.BytesIO(pcm), channels=2, chunk_s=0.01))
    got = np.concatenate(chunks)
    assert got.shape == (800, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got.reshape(-1), np.arange(-800, 800) / 32768.0)
    with pytest.raises(AudioError, match="middle of a sample frame"):
        list(pcm_chunks(io.BytesIO(pcm + b"\x01"), channels=2))
    r, w = os.pipe()  # a writer that never writes nor closes: a stall, not a hang
    try:
        t0 = time.perf_counter()
        with open(r, "rb", buffering=0) as fh, pytest.raises(AudioError, match="stalled"):
            list(pcm_chunks(fh, stall_timeout_s=0.3))
        assert time.perf_counter() - t0 < 5
    finally:
        os.close(w)


def test_pcm_stream_into_face_stream(prepared, tiny_model_dir):  # noqa: F811
    """stdin-style raw PCM feeding a stream gives the same animation as the float audio."""
    wave = voiced_tone(1.5)
    pcm = np.clip(np.round(wave * 32767), -32768, 32767).astype("<i2")
    st = FaceStream(prepared, tiny_model_dir)
    for c in pcm_chunks(io.BytesIO(pcm.tobytes()), chunk_s=0.05):
        st.feed(c)
    st.close()
    ref = animate(prepared, (pcm.astype(np.float32) / 32768.0, 16000), model=tiny_model_dir, window_s=0.75,
                  overlap_s=0.5, context_s=1.0, blend="latent", encoder_window_s=2.0)  # the stream's defaults
    np.testing.assert_allclose(st.vertices(), ref.vertices, atol=1e-5)
