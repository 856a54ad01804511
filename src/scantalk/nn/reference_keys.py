"""Key mapping between the published ScanTalk checkpoints and :class:`scantalk.nn.scantalk.ScanTalk`.

The authors' state dict (``ckpt['autoencoder_state_dict']`` of ``scantalk_mse.pth.tar``) uses:

* ``audio_encoder.*``: an old transformers HuBERT whose positional convolution uses the legacy
  ``torch.nn.utils.weight_norm`` (``...pos_conv_embed.conv.weight_g`` (1, 1, K) and ``weight_v``
  (H, H/groups, K)); modern transformers names them ``...parametrizations.weight.original0`` and
  ``original1`` (same shapes, same meaning). Everything else under ``audio_encoder.`` has exactly the
  names of ``transformers.HubertModel``, which our hubert encoder is.
* ``encoder.*``, ``decoder.*`` (DiffusionNet), ``audio_embedding.*``, ``lstm.*``: identical to ours.

:func:`infer_reference_config` rebuilds the architecture from the tensor shapes alone, so a
published checkpoint loads without the Hugging Face hub (it contains all HuBERT weights).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import torch

from scantalk.errors import CheckpointError

__all__ = [
    "OLD_TO_NEW_SUFFIX",
    "infer_reference_config",
    "is_reference_state_dict",
    "ours_to_reference",
    "reference_to_ours",
]

#: legacy weight-norm suffixes -> torch.nn.utils.parametrizations names
OLD_TO_NEW_SUFFIX = {
    ".weight_g": ".parametrizations.weight.original0",
    ".weight_v": ".parametrizations.weight.original1",
}
_NEW_TO_OLD_SUFFIX = {v: k for k, v in OLD_TO_NEW_SUFFIX.items()}
_POS_CONV = "audio_encoder.encoder.pos_conv_embed.conv"


def _rename(key: str, table: Mapping[str, str]) -> str:
    if key.startswith("audio_encoder."):
        for old, new in table.items():
            if key.endswith(old):
                return key[: -len(old)] + new
    return key


def reference_to_ours(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename a published ScanTalk state dict to our names (order kept; tensors not copied)."""
    out: dict[str, torch.Tensor] = {}
    for k, v in state_dict.items():
        nk = _rename(k, OLD_TO_NEW_SUFFIX)
        if nk in out:
            raise CheckpointError(f"checkpoint holds both {k!r} and the equivalent {nk!r}")
        out[nk] = v
    return out


def ours_to_reference(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Our state dict -> the published naming (legacy weight-norm keys), e.g. to export for the authors' code."""
    return {_rename(k, _NEW_TO_OLD_SUFFIX): v for k, v in state_dict.items()}


def is_reference_state_dict(state_dict: Mapping[str, Any]) -> bool:
    """Whether the keys look like a ScanTalk state dict (either naming)."""
    keys = set(state_dict)
    return {"encoder.first_lin.weight", "decoder.last_lin.weight", "audio_embedding.weight"} <= keys


def _shape(sd: Mapping[str, torch.Tensor], key: str) -> tuple[int, ...]:
    try:
        return tuple(sd[key].shape)
    except KeyError:
        raise CheckpointError(f"checkpoint has no {key!r}: not a ScanTalk state dict") from None


def _count(sd: Mapping[str, Any], pattern: str) -> int:
    rx = re.compile(pattern)
    idx = {int(m.group(1)) for k in sd if (m := rx.match(k))}
    if idx and idx != set(range(len(idx))):
        raise CheckpointError(f"checkpoint layers matching {pattern!r} are not numbered 0..{len(idx) - 1}: {sorted(idx)}")
    return len(idx)


def _hubert_config(sd: Mapping[str, torch.Tensor], num_attention_heads: int | None) -> dict[str, Any]:
    """transformers HubertConfig overrides read off the ``audio_encoder.*`` shapes."""
    p = "audio_encoder."
    n_conv = _count(sd, r"audio_encoder\.feature_extractor\.conv_layers\.(\d+)\.conv\.weight$")
    if n_conv == 0:
        raise CheckpointError("checkpoint has no HuBERT feature extractor (audio_encoder.feature_extractor.*)")
    conv_dim, conv_kernel = [], []
    for i in range(n_conv):
        o, _, k = _shape(sd, f"{p}feature_extractor.conv_layers.{i}.conv.weight")
        conv_dim.append(int(o))
        conv_kernel.append(int(k))
    hidden, cnn_out = _shape(sd, f"{p}feature_projection.projection.weight")
    layers = _count(sd, r"audio_encoder\.encoder\.layers\.(\d+)\.attention\.q_proj\.weight$")
    inter = _shape(sd, f"{p}encoder.layers.0.feed_forward.intermediate_dense.weight")[0] if layers else 4 * hidden
    pos_v = None
    for suffix in (".weight_v", ".parametrizations.weight.original1"):
        if f"{_POS_CONV}{suffix}" in sd:
            pos_v = _shape(sd, f"{_POS_CONV}{suffix}")
    if pos_v is None:
        raise CheckpointError(f"checkpoint has no positional convolution ({_POS_CONV}.weight_v)")
    groups = hidden // pos_v[1]
    layer_norm_everywhere = f"{p}feature_extractor.conv_layers.1.layer_norm.weight" in sd
    default_kernels = (10, 3, 3, 3, 3, 2, 2)
    if tuple(conv_kernel) != default_kernels:
        raise CheckpointError(
            f"HuBERT CNN kernels {tuple(conv_kernel)} differ from the standard {default_kernels}: the strides "
            "cannot be read off the weights; build the model from an explicit config instead"
        )
    heads = num_attention_heads if num_attention_heads is not None else max(1, hidden // 64)
    if hidden % heads:
        raise CheckpointError(f"hidden size {hidden} is not divisible by {heads} attention heads")
    cfg: dict[str, Any] = {
        "hidden_size": int(hidden),
        "num_hidden_layers": int(layers),
        "num_attention_heads": int(heads),
        "intermediate_size": int(inter),
        "conv_dim": conv_dim,
        "conv_kernel": conv_kernel,
        "conv_stride": [5, 2, 2, 2, 2, 2, 2],
        "conv_bias": f"{p}feature_extractor.conv_layers.0.conv.bias" in sd,
        "feat_extract_norm": "layer" if layer_norm_everywhere else "group",
        # the large HuBERT checkpoints (layer-norm CNN) are pre-LN transformers
        "do_stable_layer_norm": bool(layer_norm_everywhere),
        "num_conv_pos_embeddings": int(pos_v[2]),
        "num_conv_pos_embedding_groups": int(groups),
    }
    if cnn_out != conv_dim[-1]:
        raise CheckpointError(f"feature projection input {cnn_out} != last CNN width {conv_dim[-1]}")
    return cfg


def infer_reference_config(state_dict: Mapping[str, torch.Tensor], *, num_attention_heads: int | None = None) -> Any:
    """The :class:`ScanTalkConfig` of a ScanTalk state dict (either naming), from its shapes.

    HuBERT's attention-head count is not visible in the weights: it defaults to hidden/64 (12 for
    hubert-base, 16 for large), override with ``num_attention_heads``.

    Raises:
        CheckpointError: the state dict is not a ScanTalk one or its shapes are inconsistent.
    """
    from scantalk.nn.audio import AudioEncoderConfig
    from scantalk.nn.scantalk import ScanTalkConfig

    sd = state_dict
    width, c_in = _shape(sd, "encoder.first_lin.weight")
    latent = _shape(sd, "encoder.last_lin.weight")[0]
    c_out = _shape(sd, "decoder.last_lin.weight")[0]
    n_block = _count(sd, r"encoder\.block_(\d+)\.diffusion\.diffusion_time$")
    n_mlp = _count(sd, r"encoder\.block_0\.mlp\.miniMLP_mlp_layer_(\d+)\.weight$")
    mlp_hidden = tuple(_shape(sd, f"encoder.block_0.mlp.miniMLP_mlp_layer_{i:03d}.weight")[0] for i in range(n_mlp - 1))
    dec_in = _shape(sd, "decoder.first_lin.weight")[1]
    if dec_in != 2 * latent:
        raise CheckpointError(f"decoder input {dec_in} != 2 x latent {latent}: not a ScanTalk checkpoint")
    if "lstm.weight_ih_l0" in sd:
        temporal, layers = "lstm", _count(sd, r"lstm\.weight_ih_l(\d+)$")
    elif "temporal.weight_ih_l0" in sd:
        temporal, layers = "gru", _count(sd, r"temporal\.weight_ih_l(\d+)$")
    elif any(k.startswith("temporal.encoder.layers.") for k in sd):
        temporal, layers = "transformer", _count(sd, r"temporal\.encoder\.layers\.(\d+)\.self_attn\.in_proj_weight$")
    else:
        temporal, layers = "none", 3
    hf = _hubert_config(sd, num_attention_heads)
    audio_kw: dict[str, Any] = {"kind": "hubert", "pretrained": None, "hf_config": hf}
    if "audio_encoder.masked_spec_embed" not in sd:
        audio_kw["mask_time_prob"] = 0.0
    emb_in = _shape(sd, "audio_embedding.weight")[1]
    if emb_in != hf["hidden_size"]:
        raise CheckpointError(f"audio_embedding input {emb_in} != HuBERT hidden size {hf['hidden_size']}")
    return ScanTalkConfig(
        in_channels=int(c_in), out_channels=int(c_out), latent=int(latent), width=int(width), n_block=n_block,
        mlp_hidden=mlp_hidden, audio=AudioEncoderConfig(**audio_kw), temporal=temporal, temporal_layers=layers,
        # The published checkpoints were trained on the reference's cotangent operators in metres:
        # "auto" would pick the robust Laplacian on defective meshes and change their output.
        operator_method="cotan", eps_mode="reference",
    )
