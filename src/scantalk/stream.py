"""Streaming: speech arrives in chunks, animation frames leave with a bounded latency.

The model's temporal module is a BiLSTM (it looks at the future), so a stream runs the same
overlapping, cross-faded windows as long offline audio (:func:`scantalk.nn.windows.window_plan`):
windows of ``window_s`` seconds, each sharing ``lookahead_s`` seconds with the next, each window's
audio encoder also seeing ``context_s`` seconds of the past. Window k (frames ``[k*H, k*H + W)``,
H = W - O) is computed as soon as the audio is known to be long enough that window k is neither the
last window nor merged with it (``(k + 1) * H + merge_threshold`` frames: with a context, one frame
past the window), and then frames ``[k*H, (k+1)*H)`` are final: every frame has seen at least
``lookahead_s`` of future audio, and the output equals the offline windowed result with the same
settings (``scantalk.animate(..., window_s=W, overlap_s=O, encoder_window_s=E, context_s=C,
blend=B)``; tested to 1e-5). With ``blend="latent"`` (the default) the windows' audio latents are
cross-faded and each final frame is decoded once, so the hop can be short without decoding any frame
twice. The audio encoder runs on a short padded window (``encoder_window_s``; Whisper's own is 30 s).
:meth:`FaceStream.close` computes the last window(s) and flushes the remaining frames.

Latency (audio in -> frame out) of frame t is the wait for its window's audio plus that window's
compute: with a context, between ``O + 1 frame`` and ``H + O + 1 frame`` of audio, plus compute
(without one, ``O + 4 frames`` to ``H + merge_threshold``). The defaults (0.75 s windows, 0.5 s
look-ahead: a 7-frame hop at 30 fps) wait at most one hop + 1 frame beyond the look-ahead.

Input: :meth:`FaceStream.feed` takes float chunks at the declared ``sample_rate`` and ``channels``
((n,) for mono or (n, channels)); other rates are resampled (soxr, streaming); a chunk whose
channel count differs from the declared one is an AudioError. :func:`pcm_chunks` reads raw PCM
(s16le or f32le) from a binary stream with a stall timeout (an AudioError, never a hang);
:func:`file_chunks` reads a file paced in real time (with each chunk's due time on the real-time clock); :func:`microphone_chunks` records with
``sounddevice`` when it is installed.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from scantalk.constants import (
    SAMPLE_RATE,
    STREAM_BLEND,
    STREAM_CONTEXT_S,
    STREAM_ENCODER_WINDOW_S,
    STREAM_LOOKAHEAD_S,
    STREAM_WINDOW_S,
    WINDOW_BLENDS,
)
from scantalk.errors import AudioError, ConfigError
from scantalk.frames import num_frames
from scantalk.nn.inference import (
    blend_weights,
    decode_latent,
    encode_latent,
    encoder_window,
    merge_threshold,
    rest_offset,
    window_frames,
    window_samples,
)
from scantalk.nn.windows import context_frames, minus_rest
from scantalk.pipeline import PreparedFace, prepare_face, resolve_model
from scantalk.runtime import apply_threads

__all__ = ["FaceStream", "StreamStats", "file_chunks", "microphone_chunks", "pcm_chunks"]



@dataclass
class StreamStats:
    """Timing of a stream: per emitted frame, when its audio arrived and when it left (perf_counter s)."""

    frame_audio_time: list[float] = field(default_factory=list)
    frame_out_time: list[float] = field(default_factory=list)
    windows: int = 0
    compute_s: float = 0.0

    def latencies(self) -> np.ndarray:
        """(T,) seconds from the arrival of a frame's audio to the frame's output."""
        return np.asarray(self.frame_out_time) - np.asarray(self.frame_audio_time)


class FaceStream:
    """Animate a face from audio that arrives in chunks.

    Args:
        mesh: a path, a Mesh or a :class:`~scantalk.pipeline.PreparedFace`.
        model: a loaded model, a checkpoint path, or None for the embedded default.
        fps: output frame rate.
        window_s, lookahead_s: the window and its overlap with the next (seconds); every frame sees
            at least ``lookahead_s`` of future audio; shorter than the window (the hop is the rest).
        encoder_window_s: the audio encoder's padded window (seconds; see
            :func:`scantalk.nn.windows.encoder_window`); None = its full window (Whisper: 30 s).
        context_s: seconds of past audio each window's audio encoder also sees (not decoded again).
        blend: "latent" (cross-fade the audio latents; each frame is decoded once, so a small hop costs
            no extra decoding) or "output" (cross-fade the decoded windows); see
            :data:`scantalk.constants.WINDOW_BLENDS`.
        sample_rate, channels: what :meth:`feed` receives.
        device, threads: torch device and threads (None = :mod:`scantalk.runtime`'s choice).
        on_frames: called as ``on_frames(first_index, vertices (k, V, 3))`` when frames are final.
        keep: keep every emitted frame and the audio (:meth:`vertices`, :meth:`audio`); False bounds
            memory for endless input.
        **prepare: :func:`scantalk.pipeline.prepare_face` arguments (units, up, forward, ...).
    """

    def __init__(
        self,
        mesh: Any,
        model: Any = None,
        *,
        fps: float = 30.0,
        window_s: float = STREAM_WINDOW_S,
        lookahead_s: float = STREAM_LOOKAHEAD_S,
        encoder_window_s: float | None = STREAM_ENCODER_WINDOW_S,
        context_s: float = STREAM_CONTEXT_S,
        blend: str = STREAM_BLEND,
        sample_rate: int = SAMPLE_RATE,
        channels: int = 1,
        device: str = "cpu",
        threads: int | None = None,
        on_frames: Callable[[int, np.ndarray], None] | None = None,
        keep: bool = True,
        **prepare: Any,
    ) -> None:
        import torch

        if fps <= 0 or not np.isfinite(fps):
            raise ConfigError(f"fps must be a positive number, got {fps}")
        if not (isinstance(sample_rate, int) and sample_rate > 0):
            raise ConfigError(f"sample_rate must be a positive integer (Hz), got {sample_rate!r}")
        if not (isinstance(channels, int) and channels >= 1):
            raise ConfigError(f"channels must be a positive integer, got {channels!r}")
        if blend not in WINDOW_BLENDS:
            raise ConfigError(f"blend must be one of {WINDOW_BLENDS}, got {blend!r}")
        self.plan = apply_threads(threads)
        self.fps = float(fps)
        self.window_s, self.lookahead_s = float(window_s), float(lookahead_s)
        self.encoder_window_s = encoder_window_s
        self.win, self.ovl = window_frames(self.fps, self.window_s, self.lookahead_s)
        self.hop = self.win - self.ovl
        self.context_s, self.blend = float(context_s), blend
        self.context = context_frames(self.fps, self.context_s)
        self.threshold = merge_threshold(self.win, self.ovl, self.context)
        self.sample_rate, self.channels, self.device = sample_rate, channels, device
        self.on_frames = on_frames
        self.face = mesh if isinstance(mesh, PreparedFace) else prepare_face(mesh, fps=fps, **prepare)
        self.model = resolve_model(model, device)
        self.tops = self.model.prepare_operators(self.face.model_operators(self.model))
        with torch.inference_mode():
            tmpl = torch.as_tensor(self.face.model_vertices, dtype=torch.float32, device=device)
            self.geometry = self.model.encode_mesh(tmpl, self.tops)
            rest = rest_offset(self.model, self.geometry, self.tops)
        # (n, h) latents -> (n, V, 3) model-frame displacements minus the rest (as the offline path)
        self._decode = minus_rest(lambda z: decode_latent(self.model, self.geometry, self.tops, z, self.device), rest)
        self._resampler = None
        if sample_rate != SAMPLE_RATE:
            import soxr

            self._resampler = soxr.ResampleStream(sample_rate, SAMPLE_RATE, 1, dtype="float32")
        self._audio = np.zeros(0, dtype=np.float32)  # 16 kHz mono samples from _sample_base on
        self._sample_base = 0  # samples before this are no longer needed (their windows are done)
        # weighted sums of the pending frames: audio latents (blend "latent") or displacements
        width = (self.model.config.latent,) if blend == "latent" else (self.face.model_vertices.shape[0], 3)
        self._num = np.zeros((0, *width), dtype=np.float32)
        self._den = np.zeros(0, dtype=np.float32)
        self._base = 0  # index of the first pending frame
        self._next_window = 0  # index k of the next window to compute
        self._closed = False
        self._t_first: float | None = None  # when the first sample arrived
        self._arrivals: list[tuple[int, float]] = []  # (samples received so far, time)
        self.stats = StreamStats()
        self.keep = keep
        self.frames: list[np.ndarray] = []  # every emitted (k, V, 3) block, in order (when keep)
        self._kept_audio: list[np.ndarray] = []  # every 16 kHz sample (when keep)

    # -- input ---------------------------------------------------------------------------------

    def _mono(self, chunk: Any) -> np.ndarray:
        a = np.asarray(chunk)
        if a.dtype.kind not in "fiu":
            raise AudioError(f"audio chunks must be numbers, got dtype {a.dtype}")
        if a.dtype.kind in "iu":  # integer PCM
            a = a.astype(np.float32) / float(np.iinfo(a.dtype).max + 1)
        a = a.astype(np.float32, copy=False)
        if a.ndim == 1:
            if self.channels != 1:
                raise AudioError(
                    f"a mono chunk arrived but the stream was declared with {self.channels} channels; "
                    "pass (n, channels) arrays or declare channels=1"
                )
        elif a.ndim == 2:
            if a.shape[1] != self.channels:
                raise AudioError(f"a chunk with {a.shape[1]} channels arrived; the stream was declared with {self.channels}")
            a = a.mean(axis=1)
        else:
            raise AudioError(f"audio chunks must be (n,) or (n, channels), got shape {a.shape}")
        if not np.isfinite(a).all():
            raise AudioError("the audio chunk contains NaN or infinite samples")
        if self._resampler is not None:
            a = self._resampler.resample_chunk(a)
        return a

    def feed(self, chunk: Any, *, arrival_time: float | None = None) -> np.ndarray:
        """Add audio; returns the frames that became final ((k, V, 3) float32 in the mesh's frame).

        ``arrival_time`` (perf_counter seconds) is when the chunk's LAST sample arrived (default:
        now); it only feeds the latency statistics.
        """
        if self._closed:
            raise AudioError("the stream is closed")
        now = time.perf_counter() if arrival_time is None else float(arrival_time)
        a = self._mono(chunk)
        if self._t_first is None:
            self._t_first = now
        self._audio = np.concatenate([self._audio, a])
        if self.keep:
            self._kept_audio.append(a)
        self._arrivals.append((self._num_samples(), now))
        return self._run(final=False)

    def close(self) -> np.ndarray:
        """End of audio: compute the last window(s) and return the remaining frames."""
        if self._closed:
            return np.zeros((0, self.face.template.shape[0], 3), dtype=np.float32)
        if self._resampler is not None:
            tail = self._resampler.resample_chunk(np.zeros(0, np.float32), last=True)
            self._audio = np.concatenate([self._audio, tail])
            if self.keep:
                self._kept_audio.append(tail)
        self._closed = True
        if self._num_samples() == 0:
            raise AudioError("the stream ended before any audio arrived")
        return self._run(final=True)

    # -- windows -------------------------------------------------------------------------------

    def _num_samples(self) -> int:
        return self._sample_base + self._audio.shape[0]

    def _known_frames(self) -> int:
        """Frames the audio so far gives (the rule of :func:`scantalk.frames.num_frames`; it can only grow)."""
        return int(round(self._num_samples() / SAMPLE_RATE * self.fps))

    def _run(self, final: bool) -> np.ndarray:
        import torch

        out = []
        with torch.inference_mode():
            if not final:
                known = self._known_frames()
                while (self._next_window + 1) * self.hop + self.threshold <= known:
                    k = self._next_window
                    out.append(self._window(k * self.hop, k * self.hop + self.win, last=False))
            else:
                total = num_frames(self._num_samples(), self.fps)
                a = self._next_window * self.hop
                # what window_plan does from here: full windows, the last one ends at `total`, and a
                # too-short last window is merged into the one before it
                while a < total:
                    b = min(a + self.win, total)
                    if b < total and total - (a + self.hop) < self.threshold:
                        b = total  # the next window would be merged into this one
                    out.append(self._window(a, b, last=b == total))
                    a += self.hop
                    if b == total:
                        break
        if not out:
            return np.zeros((0, self.face.template.shape[0], 3), dtype=np.float32)
        return np.concatenate(out)

    def _window(self, a: int, b: int, last: bool) -> np.ndarray:
        t0 = time.perf_counter()
        a0 = max(a - self.context, 0)
        s0, s1 = window_samples(a0, b, self.fps, self._num_samples())
        base = self._sample_base
        with encoder_window(self.model, self.encoder_window_s):
            values = encode_latent(self.model, self._audio[s0 - base : s1 - base], b - a0, self.device)[a - a0:]
            if self.blend == "output":
                values = self._decode(values)
        ramp_in = self.ovl if a > 0 else 0
        ramp_out = 0 if last else self.ovl
        w = blend_weights(b - a, ramp_in, ramp_out)
        # pending frames are [base, base + len(den)); extend to b
        need = b - self._base
        if need > self._den.shape[0]:
            extra = need - self._den.shape[0]
            self._num = np.concatenate([self._num, np.zeros((extra,) + self._num.shape[1:], np.float32)])
            self._den = np.concatenate([self._den, np.zeros(extra, np.float32)])
        i0 = a - self._base
        self._num[i0 : i0 + (b - a)] += values * w.reshape(-1, *([1] * (values.ndim - 1)))
        self._den[i0 : i0 + (b - a)] += w
        self._next_window += 1
        done = b if last else a + self.hop  # frames before this receive no more windows
        k = done - self._base
        ready = self._num[:k] / self._den[:k].reshape(-1, *([1] * (self._num.ndim - 1)))
        self._num, self._den = self._num[k:], self._den[k:]
        if self.blend == "latent":  # final latents: decode these frames, once
            ready = self._decode(ready)
        first = self._base
        self._base = done
        vertices = self.face.to_user(ready)
        t1 = time.perf_counter()
        self.stats.windows += 1
        self.stats.compute_s += t1 - t0
        for t in range(first, done):
            self.stats.frame_audio_time.append(self._audio_arrival(t))
            self.stats.frame_out_time.append(t1)
        if self.keep:
            self.frames.append(vertices)
        # the next window starts at frame `done`, its audio `context` frames earlier: older audio is not needed
        drop = window_samples(max(done - self.context, 0), done, self.fps, self._num_samples())[0] - self._sample_base
        if drop > 0:
            self._audio = self._audio[drop:]
            self._sample_base += drop
            self._arrivals = [x for x in self._arrivals if x[0] > self._sample_base] or self._arrivals[-1:]
        if self.on_frames is not None:
            self.on_frames(first, vertices)
        return vertices

    def _audio_arrival(self, frame: int) -> float:
        """When the audio of frame ``frame`` (its centre sample) had arrived."""
        need = min(int(round((frame + 0.5) / self.fps * SAMPLE_RATE)), self._num_samples())
        for count, when in self._arrivals:
            if count >= need:
                return when
        return self._arrivals[-1][1] if self._arrivals else time.perf_counter()

    def audio(self) -> np.ndarray:
        """(N,) float32 every 16 kHz mono sample received (when ``keep``)."""
        return np.concatenate(self._kept_audio) if self._kept_audio else np.zeros(0, np.float32)

    def vertices(self) -> np.ndarray:
        """(T, V, 3) every frame emitted so far."""
        if not self.frames:
            return np.zeros((0, self.face.template.shape[0], 3), dtype=np.float32)
        return np.concatenate(self.frames)



# -- sources ----------------------------------------------------------------------------------

_PCM_DTYPES = {"s16le": np.dtype("<i2"), "f32le": np.dtype("<f4")}


def pcm_chunks(stream: BinaryIO, *, channels: int = 1, dtype: str = "s16le", chunk_s: float = 0.1,
               sample_rate: int = SAMPLE_RATE, stall_timeout_s: float = 5.0) -> Iterator[np.ndarray]:
    """Raw interleaved PCM from a binary stream (e.g. stdin) as (n, channels) float32 chunks.

    Raw PCM has no header: the declared rate, channels and sample format are trusted. A read that
    waits longer than ``stall_timeout_s`` raises AudioError (the stream stalled); input ending in
    the middle of a sample frame raises AudioError; end of input ends the iteration.
    """
    if dtype not in _PCM_DTYPES:
        raise ConfigError(f"PCM format must be one of {sorted(_PCM_DTYPES)}, got {dtype!r}")
    dt = _PCM_DTYPES[dtype]
    frame_bytes = dt.itemsize * channels
    want = max(1, int(chunk_s * sample_rate)) * frame_bytes
    q: queue.Queue[bytes | BaseException | None] = queue.Queue(maxsize=64)

    def reader() -> None:
        try:
            read = getattr(stream, "read1", stream.read)
            while True:
                data = read(want)
                if not data:
                    break
                q.put(data)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            q.put(exc)
        q.put(None)

    threading.Thread(target=reader, daemon=True, name="scantalk-pcm").start()
    pending = b""
    while True:
        try:
            item = q.get(timeout=stall_timeout_s)
        except queue.Empty:
            raise AudioError(f"the audio stream stalled: no data for {stall_timeout_s:g} s") from None
        if isinstance(item, BaseException):
            raise AudioError(f"reading the audio stream failed: {item}")
        if item is None:
            if pending:
                raise AudioError(
                    f"the audio stream ended in the middle of a sample frame ({len(pending)} stray bytes; "
                    f"{channels} channel(s) of {dtype} are {frame_bytes} bytes per frame)"
                )
            return
        pending += item
        usable = len(pending) - len(pending) % frame_bytes
        if usable:
            a = np.frombuffer(pending[:usable], dtype=dt).reshape(-1, channels)
            pending = pending[usable:]
            yield (a.astype(np.float32) / 32768.0) if dt.kind == "i" else a.astype(np.float32)


def file_chunks(path: str | Path, *, chunk_s: float = 0.1,
                realtime: bool = True) -> tuple[int, int, Iterator[tuple[np.ndarray, float]]]:
    """(sample_rate, channels, chunks) of an audio file; each chunk is ((n, channels) float32, arrival).

    ``arrival`` is the perf_counter time at which the chunk's last sample is due on the real-time
    clock that starts with the first chunk: with ``realtime`` the reader waits for it, and a consumer
    that falls behind still measures its latency against the clock, not against its own reads.
    """
    import soundfile as sf

    try:
        info = sf.info(str(path))
    except Exception as exc:  # noqa: BLE001 - soundfile raises several types
        raise AudioError(f"{path}: cannot read audio ({exc})") from None
    sr, ch = int(info.samplerate), int(info.channels)

    def gen() -> Iterator[tuple[np.ndarray, float]]:
        start = time.perf_counter()
        done = 0
        for block in sf.blocks(str(path), blocksize=max(1, int(chunk_s * sr)), dtype="float32", always_2d=True):
            done += block.shape[0]
            due = start + done / sr
            if realtime:
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            yield block, (due if realtime else time.perf_counter())

    return sr, ch, gen()


def microphone_chunks(*, sample_rate: int = SAMPLE_RATE, channels: int = 1, chunk_s: float = 0.1,
                      stall_timeout_s: float = 5.0, stop: threading.Event | None = None) -> Iterator[np.ndarray]:
    """(n, channels) float32 chunks from the default microphone (needs ``sounddevice``) until ``stop`` is set."""
    try:
        import sounddevice as sd
    except (ImportError, OSError) as exc:
        raise ConfigError(f"microphone input needs the sounddevice package and PortAudio ({exc}): "
                          "pip install 'scantalk[stream]'") from None
    q: queue.Queue[np.ndarray] = queue.Queue()
    stop = stop or threading.Event()
    with sd.InputStream(samplerate=sample_rate, channels=channels, dtype="float32",
                        blocksize=max(1, int(chunk_s * sample_rate)), callback=lambda d, *_: q.put(d.copy())):
        while not stop.is_set():
            try:
                yield q.get(timeout=stall_timeout_s)
            except queue.Empty:
                raise AudioError(f"the microphone delivered no audio for {stall_timeout_s:g} s") from None
