"""Conventions shared by every layer (no imports, so any module may use them)."""

#: Audio is decoded and fed to the speech encoders as mono float32 at this rate (Hz).
SAMPLE_RATE = 16_000
#: The speech encoders' receptive field: 25 ms at 16 kHz, the shortest audio that gives a frame.
MIN_SAMPLES = 400
#: The default output frame rate (frames per second) of ``scantalk animate``.
DEFAULT_FPS = 30.0
