"""Conventions shared by every layer (no imports, so any module may use them)."""

#: Audio is decoded and fed to the speech encoders as mono float32 at this rate (Hz).
SAMPLE_RATE = 16_000
#: The speech encoders' receptive field: 25 ms at 16 kHz, the shortest audio that gives a frame.
MIN_SAMPLES = 400
#: The default output frame rate (frames per second) of ``scantalk animate``.
DEFAULT_FPS = 30.0
#: Inference engines of ``scantalk.animate`` (``scantalk.pipeline.numpy_engine`` says which runs).
ENGINES = ("auto", "torch", "numpy")
#: How overlapping audio windows are cross-faded (``scantalk.nn.windows.run_windows``).
WINDOW_BLENDS = ("latent", "output")
#: Stream windows (``scantalk stream``, :class:`scantalk.stream.FaceStream`): 0.75 s windows with
#: 0.5 s of look-ahead (a 7-frame hop at 30 fps), each with 1 s of past audio for the encoder, cross-faded in
#: the latent space (each frame is decoded once), the audio encoder on a 2 s padded window (it holds
#: a window and its context; with Whisper's own 30 s most of each window's compute is padding).
STREAM_WINDOW_S = 0.75
STREAM_LOOKAHEAD_S = 0.5
STREAM_CONTEXT_S = 1.0
STREAM_BLEND = "latent"
STREAM_ENCODER_WINDOW_S = 2.0
#: the 52 ARKit blendshape names, in Apple's documented order
ARKIT_NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose",
    "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)
