"""The DiffusionNet the model runs: :mod:`~scantalk.nn.diffusion_net.reference`'s network (same parameters,
same function) batched over frames, with fused kernels.

Batching: a batch (B, V, C) shares ONE set of operators (ScanTalk runs all T frames of a sequence
on one neutral mesh). Inside the network the batch is folded into the channels, i.e. activations
are kept as (V, b, C) so that every block does one dense (k, V) x (V, b*C) GEMM, one
(V, k) x (k, b*C) GEMM and ONE sparse-times-dense product with the stacked gradient operator
[grad_x; grad_y] (2V, V) for the whole chunk. Frames are processed in chunks of ``frame_chunk``
(default 16) so that the working set stays in cache; the cost per frame is constant in T and
linear in V. No operator is ever densified.

Two code paths compute the same function: an autograd-friendly one (training, traces) and an
inference one (no autograd) that writes into reused buffers (:class:`Workspace`) and runs the
per-vertex part over vertex tiles that stay in the L2 cache. :meth:`DiffusionNet.forward_broadcast`
runs the decoder on concat(geometry[v], audio[t]) without building that input.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint as _activation_checkpoint

from scantalk.errors import ConfigError, MeshError, OperatorError
from scantalk.nn.diffusion_net import reference
from scantalk.nn.diffusion_net.operators import StackedGradient, TorchOperators
from scantalk.nn.diffusion_net.reference import heat_coefficients
from scantalk.runtime import current_plan, frame_spans

__all__ = ["DiffusionNet", "DiffusionNetBlock", "Workspace"]


class Workspace:
    """Reusable scratch buffers for the inference path (one per forward call).

    ``get(name, shape)`` returns a contiguous tensor of that shape, a view of a flat buffer that grows
    as needed, so that chunks and tiles reuse memory instead of allocating (and page-faulting) anew.
    """

    def __init__(self, device: torch.device, dtype: torch.dtype) -> None:
        self.device, self.dtype = device, dtype
        self._bufs: dict[str, torch.Tensor] = {}
        self._views: dict[str, dict[tuple[int, ...], torch.Tensor]] = {}  # per buffer: shape -> view

    def get(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        views = self._views.get(name)
        if views is not None:
            view = views.get(shape)
            if view is not None:  # the hot path: called ~20 times per vertex tile
                return view
        n = math.prod(shape)
        buf = self._bufs.get(name)
        if buf is None or buf.numel() < n:
            buf = torch.empty(n, device=self.device, dtype=self.dtype)
            self._bufs[name] = buf
            self._views[name] = {}  # views of the old buffer are no longer handed out
        view = buf[:n].view(shape)
        self._views.setdefault(name, {})[shape] = view
        return view


def _complex_weights(gf: reference.SpatialGradientFeatures) -> tuple[torch.Tensor, torch.Tensor]:
    """(wx, wy), each (C, 2C), with [Re | Im] = gx @ wx + gy @ wy (the two products of the reference in one)."""
    w_re_t, w_im_t = gf.A_re.weight.t(), gf.A_im.weight.t()
    return torch.cat([w_re_t, w_im_t], 1), torch.cat([-w_im_t, w_re_t], 1)


def _gradient_features(gx: torch.Tensor, gy: torch.Tensor, weights: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """:class:`~reference.SpatialGradientFeatures` on (N, C) with two GEMMs and no concatenated input."""
    c = gx.shape[1]
    wx, wy = weights
    both = torch.addmm(torch.mm(gx, wx), gy, wy)
    s = gx * both[:, :c]
    s.addcmul_(gy, both[:, c:])
    return s.tanh_()


#: heat coefficients exp(-lambda t) below this are dropped by the inference path (see significant_modes)
MODE_TOLERANCE = 1e-7


def significant_modes(coefs: torch.Tensor, tol: float = MODE_TOLERANCE) -> int:
    """How many leading eigenmodes the diffusion of the inference path keeps: up to the last whose
    heat coefficient exp(-lambda_k t_c) exceeds ``tol`` for some channel c.

    A dropped mode adds less than ``tol`` times its spectral component, below float32 rounding
    (about 6e-8 relative, and a 5k-vertex projection accumulates more), so the result is the
    untruncated one to rounding; blocks that learned long diffusion times keep far fewer than k
    modes (on the default model, about half in two of the four decoder blocks).
    """
    keep = torch.nonzero((coefs > tol).any(dim=1))
    return int(keep.max()) + 1 if keep.numel() else 1


def _tanh_of_half_(s: torch.Tensor) -> torch.Tensor:
    """tanh(s / 2) in place, as 2 sigmoid(s) - 1: the same function (absolute error ~1e-7), but
    torch's CPU sigmoid is about 3x faster than its tanh (measured: 137 vs 472 us per 131k floats)."""
    return s.sigmoid_().mul_(2.0).sub_(1.0)


class DiffusionNetBlock(reference.DiffusionNetBlock):
    """The reference block (same parameters) on (V, b, C) activations: b frames folded into the columns.

    Two code paths compute the same function: an autograd-friendly one (training, traces) and an
    inference one (no autograd) that writes into reused buffers and runs the per-vertex part
    (gradient features + MLP) over vertex tiles of about ``row_tile`` rows, so that its working set
    stays in the L2 cache.
    """

    row_tile = 4096

    # -- per-vertex part -------------------------------------------------------------------------

    def _pointwise(self, x: torch.Tensor, x_dif: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor,
                   cw: tuple[torch.Tensor, torch.Tensor],
                   h_init: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(x + MLP(concat[x, x_dif, gf]), gf) for (N, C) inputs, without materialising the concatenation.

        ``h_init`` (N, H1), if given, replaces ``x @ W1[:, :C]^T + b1`` (precomputed by the caller).
        """
        c = self.width
        gf = _gradient_features(gx, gy, cw)
        children = list(self.mlp.children())
        layers = [m for m in children if isinstance(m, nn.Linear)]
        drops = [m for m in children if isinstance(m, nn.Dropout)]  # one before each Linear but the first
        w = layers[0].weight
        if h_init is None:
            h = torch.addmm(layers[0].bias, x, w[:, :c].t())
        else:
            h = h_init
        h.addmm_(x_dif, w[:, c:2 * c].t())
        h.addmm_(gf, w[:, 2 * c:].t())
        if len(layers) == 1:
            return h.add_(x), gf
        for i, lin in enumerate(layers[1:]):
            h = h.relu_()
            if drops:
                h = drops[i](h)
            if i == len(layers) - 2:
                return torch.addmm(x, h, lin.weight.t()).add_(lin.bias), gf
            h = torch.addmm(lin.bias, h, lin.weight.t())
        raise AssertionError("unreachable")

    # -- inference fast path (no autograd): reused buffers, vertex tiles that stay in cache ---------

    def _infer_weights(self) -> dict[str, Any]:
        lins = [m for m in self.mlp.children() if isinstance(m, nn.Linear)]
        c = self.width
        w1 = lins[0].weight
        wx, wy = _complex_weights(self.gradient_features)
        return {
            # doubled (exact in floating point): tanh(s) = 2 sigmoid(2 s) - 1, see _tanh_into
            "wx2": wx * 2.0, "wy2": wy * 2.0,
            "w1": (w1[:, :c].t(), w1[:, c:2 * c].t(), w1[:, 2 * c:].t(), lins[0].bias),
            "rest": [(m.weight.t(), m.bias) for m in lins[1:]],
        }

    def _pointwise_infer(self, x: torch.Tensor, x_dif: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor,
                         out: torch.Tensor, ws: Workspace, wts: dict[str, Any],
                         h_init: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """out (N, C) = x + MLP(concat[x, x_dif, gf]) for (N, C) tiles, with no allocation."""
        n, c = x.shape
        both = ws.get("bre_bim", (n, 2 * c))  # 2 [Re | Im] of the rotated gradients, two GEMMs
        torch.mm(gx, wts["wx2"], out=both)
        both.addmm_(gy, wts["wy2"])
        gf = ws.get("gf", (n, c))
        torch.mul(gx, both[:, :c], out=gf)
        gf = _tanh_of_half_(gf.addcmul_(gy, both[:, c:]))
        w1a_t, w1b_t, w1c_t, b1 = wts["w1"]
        h = ws.get("h0", (n, w1a_t.shape[1]))
        if h_init is None:
            torch.mm(x, w1a_t, out=h)
            h.add_(b1)
        else:  # h_init = (per-vertex part (nv, H) incl. bias, per-frame part (b, H))
            hv, hf = h_init
            torch.add(hv[:, None, :], hf[None, :, :], out=h.view(hv.shape[0], hf.shape[0], -1))
        h.addmm_(x_dif, w1b_t)
        h.addmm_(gf, w1c_t)
        rest = wts["rest"]
        if not rest:
            return out.copy_(h).add_(x)
        for i, (w_t, bias) in enumerate(rest):
            h.relu_()
            if i == len(rest) - 1:
                torch.mm(h, w_t, out=out)
                return out.add_(bias).add_(x)
            h2 = ws.get(f"h{i + 1}", (n, w_t.shape[1]))
            torch.mm(h, w_t, out=h2)
            h = h2.add_(bias)
        raise AssertionError("unreachable")

    def _tile_step(self, b: int) -> int:
        return max(1, self.row_tile // max(1, b))

    def forward_infer(self, x: torch.Tensor, ops: TorchOperators, ws: Workspace, out: torch.Tensor) -> torch.Tensor:
        """Inference version of :meth:`forward`: x (V, b, C) -> out (V, b, C) (a caller's buffer)."""
        v, b, c = x.shape
        coefs = heat_coefficients(ops.evals, self.diffusion.times())
        k = significant_modes(coefs)
        spec = ws.get("spec", (k, b * c))
        torch.mm(ops.evecs_t_mass[:k], x.view(v, b * c), out=spec)
        spec.view(k, b, c).mul_(coefs[:k, None, :])
        xd = ws.get("xd", (v, b * c))
        torch.mm(ops.evecs[:, :k], spec, out=xd)
        xd3 = xd.view(v, b, c)
        wts = self._infer_weights()
        step = self._tile_step(b)
        tiled_grad = ops.supports_tiled_gradient
        if not tiled_grad:
            g = ops.stacked_gradient_into(xd, ws.get("g", (2 * v, b * c)))
            gx3, gy3 = g[:v].view(v, b, c), g[v:].view(v, b, c)
        for s in range(0, v, step):
            e = min(v, s + step)
            n = (e - s) * b
            if tiled_grad:  # the gradient rows of this tile only: stays in cache, no (2V, b*C) buffer
                gt = ops.tile_gradient_into(s, e, xd, ws.get("g_tile", (2 * (e - s), b * c)))
                gx_t, gy_t = gt[: e - s].view(n, c), gt[e - s:].view(n, c)
            else:
                gx_t, gy_t = gx3[s:e].view(n, c), gy3[s:e].view(n, c)
            self._pointwise_infer(x[s:e].view(n, c), xd3[s:e].view(n, c), gx_t, gy_t, out[s:e].view(n, c), ws, wts)
        return out

    def forward_separable_infer(self, hv: torch.Tensor, hf: torch.Tensor, pre: dict[str, Any], ws: Workspace,
                                out: torch.Tensor) -> torch.Tensor:
        """Inference version of :meth:`forward_separable`; everything per vertex tile, nothing (V, b, C) but out."""
        v, c = hv.shape
        b = hf.shape[0]
        wts = self._infer_weights()
        hfw = pre["w1a"](hf)  # (b, H1)
        step = self._tile_step(b)
        hf3 = hf[None, :, :]
        for s in range(0, v, step):
            e = min(v, s + step)
            nv, n = e - s, (e - s) * b
            x_t = ws.get("sep_x", (nv, b, c))
            torch.add(hv[s:e, None, :], hf3, out=x_t)
            xd_t = ws.get("sep_xd", (nv, b, c))
            torch.addcmul(pre["xd"][s:e, None, :], pre["d"][s:e, None, :], hf3, out=xd_t)
            gx_t = ws.get("sep_gx", (nv, b, c))
            torch.addcmul(pre["gxv"][s:e, None, :], pre["gxd"][s:e, None, :], hf3, out=gx_t)
            gy_t = ws.get("sep_gy", (nv, b, c))
            torch.addcmul(pre["gyv"][s:e, None, :], pre["gyd"][s:e, None, :], hf3, out=gy_t)
            self._pointwise_infer(x_t.view(n, c), xd_t.view(n, c), gx_t.view(n, c), gy_t.view(n, c),
                                  out[s:e].view(n, c), ws, wts, h_init=(pre["h1v"][s:e], hfw))
        return out

    # -- autograd path ---------------------------------------------------------------------------

    def forward(self, x: torch.Tensor, ops: TorchOperators, trace: dict[str, list[torch.Tensor]] | None = None,
                prefix: str = "") -> torch.Tensor:
        """x (V, b, C) -> (V, b, C)."""
        v, b, c = x.shape
        x_dif = self.diffusion(x, ops)
        g = StackedGradient.apply(x_dif.reshape(v, b * c), ops).view(2, v, b, c)  # one sparse product
        return self._finish(x, x_dif, g[0], g[1], None, trace, prefix)

    def forward_separable(self, hv: torch.Tensor, hf: torch.Tensor, ops: TorchOperators,
                          pre: dict[str, Any], trace: dict[str, list[torch.Tensor]] | None = None,
                          prefix: str = "") -> torch.Tensor:
        """The block on x[v, j] = hv[v] + hf[j] (hv (V, C), hf (b, C)), exploiting linearity.

        diffuse(hv + hf) = diffuse(hv) + D * hf with D = diffuse(1) (V, C) per channel, and the
        gradients likewise, so no spectral GEMM or sparse product runs per frame. ``pre`` holds the
        per-call constants from :meth:`separable_constants`.
        """
        x = hv[:, None, :] + hf[None, :, :]
        x_dif = torch.addcmul(pre["xd"][:, None, :], pre["d"][:, None, :], hf[None, :, :])
        gx = torch.addcmul(pre["gxv"][:, None, :], pre["gxd"][:, None, :], hf[None, :, :])
        gy = torch.addcmul(pre["gyv"][:, None, :], pre["gyd"][:, None, :], hf[None, :, :])
        h_init = pre["h1v"][:, None, :] + pre["w1a"](hf)[None, :, :]
        return self._finish(x, x_dif, gx, gy, h_init, trace, prefix)

    def separable_constants(self, hv: torch.Tensor, ops: TorchOperators) -> dict[str, Any]:
        """Per-call constants of :meth:`forward_separable` (independent of the frames)."""
        v, c = hv.shape
        ones = torch.ones(v, 1, device=hv.device, dtype=hv.dtype)
        coefs = heat_coefficients(ops.evals, self.diffusion.times())  # (k, C)
        spec_v = (ops.evecs_t_mass @ hv) * coefs
        spec_1 = (ops.evecs_t_mass @ ones) * coefs  # (k, C)
        both = ops.evecs @ torch.cat([spec_v, spec_1], 1)  # (V, 2C): [diffuse(hv) | D]
        g = StackedGradient.apply(both, ops)  # (2V, 2C)
        first = [m for m in self.mlp.children() if isinstance(m, nn.Linear)][0]
        w1a = first.weight[:, :c]
        return {
            "xd": both[:, :c], "d": both[:, c:],
            "gxv": g[:v, :c], "gxd": g[:v, c:], "gyv": g[v:, :c], "gyd": g[v:, c:],
            "h1v": torch.addmm(first.bias, hv, w1a.t()),
            "w1a": lambda f: f @ w1a.t(),
        }

    def _finish(self, x: torch.Tensor, x_dif: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor,
                h_init: torch.Tensor | None, trace: dict[str, list[torch.Tensor]] | None, prefix: str) -> torch.Tensor:
        """Per-vertex part on (V, b, C) tensors (autograd-friendly)."""
        v, b, c = x.shape
        n = v * b
        cw = _complex_weights(self.gradient_features)
        out, gf = self._pointwise(x.reshape(n, c), x_dif.reshape(n, c), gx.reshape(n, c), gy.reshape(n, c), cw,
                                  None if h_init is None else h_init.reshape(n, -1))
        out = out.view(v, b, c)
        if trace is not None:
            trace.setdefault(prefix + "x_diffuse", []).append(x_dif.detach().clone())
            trace.setdefault(prefix + "x_grad", []).append(torch.stack([gx, gy], -1).detach())
            trace.setdefault(prefix + "grad_features", []).append(gf.detach().view(v, b, c).clone())
            trace.setdefault(prefix + "out", []).append(out.detach())
        return out


class DiffusionNet(reference.DiffusionNet):
    """DiffusionNet (spectral diffusion, gradient features with rotations, outputs at vertices), batched.

    Args:
        c_in: input channels; c_out: output channels.
        width: block width C; n_block: number of blocks; mlp_hidden: hidden sizes of each block's MLP.
        dropout: dropout (p = 0.5) inside the MLPs, as in the reference.
        frame_chunk: how many batch elements (frames) are folded into the channels at once.
        checkpoint_chunks: recompute each chunk in backward (activation checkpointing) so that
            training keeps the activations of one chunk only.
    """

    block_type = DiffusionNetBlock

    def __init__(
        self,
        c_in: int,
        c_out: int,
        width: int = 32,
        n_block: int = 4,
        mlp_hidden: Sequence[int] = (32, 32),
        dropout: bool = False,
        *,
        frame_chunk: int = 16,
        checkpoint_chunks: bool = False,
    ) -> None:
        if min(c_in, c_out, width, n_block) < 1 or any(h < 1 for h in mlp_hidden):
            raise ConfigError(
                f"DiffusionNet sizes must be positive: c_in={c_in} c_out={c_out} width={width} "
                f"n_block={n_block} mlp_hidden={tuple(mlp_hidden)}"
            )
        if frame_chunk < 1:
            raise ConfigError(f"frame_chunk must be >= 1, got {frame_chunk}")
        super().__init__(c_in, c_out, width, n_block, mlp_hidden, dropout)
        self.frame_chunk = int(frame_chunk)
        self.checkpoint_chunks = bool(checkpoint_chunks)
        #: frame workers of the inference path (None = the applied thread plan's, see _frame_workers)
        self.infer_workers: int | None = None

    # -- checks ----------------------------------------------------------------------------------

    def _check_ops(self, ops: TorchOperators, v: int, ref: torch.Tensor) -> None:
        if not isinstance(ops, TorchOperators):
            raise OperatorError(f"expected TorchOperators, got {type(ops).__name__} (use TorchOperators.from_surface)")
        if ops.num_vertices != v:
            raise MeshError(f"the input has {v} vertices but the operators were computed for {ops.num_vertices}")
        if ops.dtype != ref.dtype or ops.device != ref.device:
            raise OperatorError(
                f"operators are {ops.dtype} on {ops.device} but the input is {ref.dtype} on {ref.device}: "
                "use ops.to(device, dtype)"
            )

    # -- core ------------------------------------------------------------------------------------

    def _fast_path(self, trace: Any) -> bool:
        """Whether the allocation-free inference path applies (no autograd, no trace, no active dropout)."""
        if torch.is_grad_enabled() or trace is not None:
            return False
        return not (self.training and any(isinstance(m, nn.Dropout) for m in self.modules()))

    def _chunk(self, first: Any, ops: TorchOperators, trace: dict[str, list[torch.Tensor]] | None) -> torch.Tensor:
        """``first(trace)`` -> activations after block 0 (V, b, W); remaining blocks + last_lin -> (b, V, C_out)."""
        h = first(trace)
        for i, block in enumerate(self.blocks[1:], start=1):
            h = block(h, ops, trace, f"block{i}_")
        return self.last_lin(h).transpose(0, 1)

    def _frame_workers(self, ops: TorchOperators) -> int:
        """Frame workers of the inference path: ``infer_workers`` if set, else the applied thread plan's
        (:func:`scantalk.runtime.current_plan`); 1 off the CPU (a GPU runs one stream of kernels)."""
        if ops.device.type != "cpu":
            return 1
        n = self.infer_workers if self.infer_workers is not None else current_plan().frame_workers
        return max(1, int(n))

    def _chunk_infer(self, first_infer: Any, b: int, ops: TorchOperators, ws: Workspace) -> torch.Tensor:
        shape = (ops.num_vertices, b, self.width)
        h = first_infer(ws, ws.get("act0", shape))
        for i, block in enumerate(self.blocks[1:], start=1):
            h = block.forward_infer(h, ops, ws, ws.get(f"act{i % 2}", shape))
        return self.last_lin(h).transpose(0, 1)

    def _run_chunks(self, first_for: Any, first_infer_for: Any, batch: int, ops: TorchOperators,
                    trace: dict[str, list[torch.Tensor]] | None, frame_chunk: int | None) -> torch.Tensor:
        chunk = int(frame_chunk or self.frame_chunk)
        if chunk < 1:
            raise ConfigError(f"frame_chunk must be >= 1, got {chunk}")
        outs = []
        if self._fast_path(trace):
            workers = min(self._frame_workers(ops), batch)
            spans = frame_spans(batch, chunk, workers)
            if workers > 1:
                return torch.cat(_parallel_chunks(self, first_infer_for, spans, ops, workers), 0)
            ws = Workspace(ops.device, ops.dtype)
            for s, e in spans:
                outs.append(self._chunk_infer(first_infer_for(s, e), e - s, ops, ws))
        else:
            use_ckpt = self.checkpoint_chunks and torch.is_grad_enabled() and trace is None
            for s in range(0, batch, chunk):
                e = min(batch, s + chunk)
                if use_ckpt:
                    outs.append(_activation_checkpoint(
                        lambda s_=s, e_=e: self._chunk(first_for(s_, e_), ops, None), use_reentrant=False))
                else:
                    outs.append(self._chunk(first_for(s, e), ops, trace))
        return outs[0] if len(outs) == 1 else torch.cat(outs, 0)

    def forward(
        self,
        x: torch.Tensor,
        ops: TorchOperators,
        *,
        frame_chunk: int | None = None,
        trace: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Per-vertex features x (B, V, C_in) or (V, C_in) -> (B, V, C_out) (or (V, C_out)).

        ``trace``, if a dict is given, receives the intermediates ``first_lin_out``,
        ``block{i}_x_diffuse``, ``block{i}_x_grad`` (..., 2: gx, gy), ``block{i}_grad_features`` and
        ``block{i}_out``, each (B, V, ...), for debugging and parity tests.
        """
        squeeze = x.dim() == 2
        if squeeze:
            x = x.unsqueeze(0)
        if x.dim() != 3 or x.shape[-1] != self.c_in:
            raise ConfigError(f"DiffusionNet expects input (B, V, {self.c_in}), got {tuple(x.shape)}")
        self._check_ops(ops, x.shape[1], x)
        lists: dict[str, list[torch.Tensor]] | None = {} if trace is not None else None
        block0 = self.blocks[0]

        def first_for(s: int, e: int) -> Any:
            def first(tr: dict[str, list[torch.Tensor]] | None) -> torch.Tensor:
                h = self.first_lin(x[s:e].transpose(0, 1))  # (V, b, W)
                if tr is not None:
                    tr.setdefault("first_lin_out", []).append(h.detach())
                return block0(h, ops, tr, "block0_")
            return first

        def first_infer_for(s: int, e: int) -> Any:
            def first(ws: Workspace, out: torch.Tensor) -> torch.Tensor:
                h = self.first_lin(x[s:e].transpose(0, 1))  # (V, b, W)
                return block0.forward_infer(h, ops, ws, out)
            return first

        y = self._run_chunks(first_for, first_infer_for, x.shape[0], ops, lists, frame_chunk)
        if trace is not None and lists is not None:
            trace.update(_collect(lists))
        return y[0] if squeeze else y

    def forward_broadcast(
        self,
        per_vertex: torch.Tensor,
        per_frame: torch.Tensor,
        ops: TorchOperators,
        *,
        frame_chunk: int | None = None,
        trace: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """The network on X[b, v] = concat(per_vertex[v], per_frame[b]) without building X.

        Args:
            per_vertex: (V, Cv) features shared by all frames (ScanTalk: the geometry descriptor).
            per_frame: (B, Cf) features shared by all vertices (ScanTalk: the audio latent); Cv + Cf = C_in.
        Returns:
            (B, V, C_out), equal to ``forward(concat(...))`` up to float rounding: first_lin is split by
            input columns, and block 0 uses the linearity of diffusion and gradients in its input
            (hv[v] + hf[b]) so that it needs no per-frame GEMM with the eigenbasis nor sparse product.
        """
        if per_vertex.dim() != 2 or per_frame.dim() != 2 or per_vertex.shape[1] + per_frame.shape[1] != self.c_in:
            raise ConfigError(
                f"forward_broadcast expects (V, Cv) and (B, Cf) with Cv + Cf = {self.c_in}, got "
                f"{tuple(per_vertex.shape)} and {tuple(per_frame.shape)}"
            )
        self._check_ops(ops, per_vertex.shape[0], per_vertex)
        cv = per_vertex.shape[1]
        w = self.first_lin.weight
        hv = F.linear(per_vertex, w[:, :cv], self.first_lin.bias)  # (V, W)
        hf = F.linear(per_frame, w[:, cv:])  # (B, W)
        block0 = self.blocks[0]
        pre = block0.separable_constants(hv, ops)
        lists: dict[str, list[torch.Tensor]] | None = {} if trace is not None else None

        def first_for(s: int, e: int) -> Any:
            def first(tr: dict[str, list[torch.Tensor]] | None) -> torch.Tensor:
                if tr is not None:
                    tr.setdefault("first_lin_out", []).append((hv[:, None, :] + hf[None, s:e, :]).detach())
                return block0.forward_separable(hv, hf[s:e], ops, pre, tr, "block0_")
            return first

        def first_infer_for(s: int, e: int) -> Any:
            def first(ws: Workspace, out: torch.Tensor) -> torch.Tensor:
                return block0.forward_separable_infer(hv, hf[s:e], pre, ws, out)
            return first

        y = self._run_chunks(first_for, first_infer_for, per_frame.shape[0], ops, lists, frame_chunk)
        if trace is not None and lists is not None:
            trace.update(_collect(lists))
        return y

    def flops_per_item(self, num_vertices: int, nnz_grad: int, k_eig: int) -> int:
        """Floating-point operations (2 per multiply-add) of one batch element (frame) through the network.

        Counts the GEMMs and sparse products of the plain per-frame evaluation (:meth:`forward`):
        the eigenbasis projection and reconstruction, grad_x and grad_y, A_re/A_im, the MLPs, first
        and last linear. Element-wise work (exp, tanh, ReLU, additions) is not counted.

        Args:
            num_vertices: V; nnz_grad: non-zeros of grad_x (= of grad_y); k_eig: k.
        """
        v, c = num_vertices, self.width
        sizes = [3 * c, *self.mlp_hidden, c]
        per_block = (
            2 * v * k_eig * c * 2  # projection + reconstruction GEMMs
            + 2 * nnz_grad * c * 2  # grad_x, grad_y sparse products
            + 4 * v * c * c * 2  # A_re, A_im on gx, gy
            + sum(a * b for a, b in zip(sizes[:-1], sizes[1:])) * v * 2
        )
        return int(self.n_block * per_block + v * (self.c_in * c + c * self.c_out) * 2)


def _parallel_chunks(net: DiffusionNet, first_infer_for: Any, spans: list[tuple[int, int]], ops: TorchOperators,
                     workers: int) -> list[torch.Tensor]:
    """The inference path's frame chunks on ``workers`` Python threads, each with its own workspace.

    Chunks are independent (frames share only the operators and weights, read-only), so the result is
    the serial one exactly. torch runs ONE intra-op thread meanwhile: the workers are the parallelism,
    and one OpenMP pool shared by concurrent callers would spin-wait at its barriers (see
    :mod:`scantalk.runtime`). Each worker takes the next chunk when it is done with one, so a core that
    another process slows down just decodes fewer chunks.
    """
    local = threading.local()

    def run(span: tuple[int, int]) -> torch.Tensor:
        ws = getattr(local, "ws", None)
        if ws is None:
            ws = local.ws = Workspace(ops.device, ops.dtype)
        with torch.inference_mode():  # grad mode is per thread
            return net._chunk_infer(first_infer_for(*span), span[1] - span[0], ops, ws)

    intra = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="scantalk-frames") as pool:
            return list(pool.map(run, spans))
    finally:
        torch.set_num_threads(intra)


def _collect(lists: dict[str, list[torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Chunked trace lists of (V, b, ...) tensors -> (B, V, ...) tensors."""
    return {key: torch.cat([p.transpose(0, 1) for p in parts], 0) for key, parts in lists.items()}
