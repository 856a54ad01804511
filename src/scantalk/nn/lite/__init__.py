"""The default model's inference in numpy and scipy: no torch import, so a warm start is seconds shorter.

The torch implementation (:mod:`scantalk.nn.scantalk` and friends) is the reference: training,
GPUs and every architecture. This engine runs the subset the embedded default model uses (Whisper
tiny.en from the conversion cache, BiLSTM, DiffusionNet encoder and decoder) on the CPU, tested
against the torch path to float32 rounding (``tests/nn/test_lite.py``). :func:`load_lite_model`
says (None) when it does not apply; :mod:`scantalk.pipeline` then uses torch.
"""

from scantalk.nn.lite.diffusion_net import LiteDiffusionNet, LiteOperators
from scantalk.nn.lite.model import LiteScanTalk, load_lite_model, predict_displacements

__all__ = ["LiteDiffusionNet", "LiteOperators", "LiteScanTalk", "load_lite_model", "predict_displacements"]
