"""DiffusionNet inference in numpy: the function of :mod:`scantalk.nn.diffusion_net.fused`'s
inference path (the same float32 operations, in the same order where it matters), without torch.

Operators: :class:`LiteOperators` holds the float32 eigenbasis, the mass-weighted projection
(computed in float64 first, as the torch path does) and the stacked gradient ``[grad_x; grad_y]``
as one scipy CSR matrix (2V, V), so every block does one sparse-times-dense product.

Layout: a chunk of b frames is kept as (V, b, C), frames folded into the GEMM columns as in the
torch path. The decoder's frame chunks run on Python threads (numpy releases the GIL in its
kernels), each with BLAS limited to one thread, as :mod:`scantalk.runtime` explains.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from scantalk.errors import CheckpointError, MeshError
from scantalk.runtime import frame_spans

__all__ = ["LiteDiffusionNet", "LiteOperators", "heat_coefficients", "significant_modes"]

#: as :data:`scantalk.nn.diffusion_net.reference.DIFFUSION_TIME_MIN` / ``HEAT_COEF_CUTOFF``
DIFFUSION_TIME_MIN = 1e-8
HEAT_COEF_CUTOFF = 1e-20
#: as :data:`scantalk.nn.diffusion_net.fused.MODE_TOLERANCE`
MODE_TOLERANCE = 1e-7
#: rows of the per-vertex part per tile (stays in the L2 cache), as the torch path's ``row_tile``
ROW_TILE = 4096


@dataclass(frozen=True)
class LiteOperators:
    """Float32 operators of one mesh for the numpy engine.

    Attributes:
        evals: (k,) eigenvalues; evecs: (V, k) eigenvectors; evecs_t_mass: (k, V) = (evecs * mass).T;
        grad: (2V, V) CSR [grad_x; grad_y] (tangent-plane gradients, per unit length).
    """

    evals: np.ndarray
    evecs: np.ndarray
    evecs_t_mass: np.ndarray
    grad: sp.csr_matrix

    @classmethod
    def from_surface(cls, ops: Any, k_eig: int) -> LiteOperators:
        """From a :class:`~scantalk.geometry.operators.SurfaceOperators` (float64), keeping ``k_eig`` pairs."""
        mass = np.asarray(ops.mass, dtype=np.float64)
        evecs = np.asarray(ops.evecs, dtype=np.float64)
        k = min(int(k_eig), evecs.shape[1])
        evecs = evecs[:, :k]
        grad = sp.vstack([sp.csr_matrix(ops.grad_x), sp.csr_matrix(ops.grad_y)], format="csr").astype(np.float32)
        grad.sort_indices()
        return cls(
            evals=np.asarray(ops.evals, dtype=np.float64)[:k].astype(np.float32),
            evecs=np.ascontiguousarray(evecs, dtype=np.float32),
            evecs_t_mass=np.ascontiguousarray((evecs * mass[:, None]).T, dtype=np.float32),
            grad=grad,
        )

    @property
    def num_vertices(self) -> int:
        return int(self.evecs.shape[0])

    @property
    def k_eig(self) -> int:
        return int(self.evecs.shape[1])


def heat_coefficients(evals: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(k, C) float32 exp(-evals[j] * times[c]), flushed to 0 below 1e-20 (no denormals)."""
    c = np.exp(-(evals[:, None] * times[None, :]).astype(np.float32))
    c[c < HEAT_COEF_CUTOFF] = 0.0
    return c


def significant_modes(coefs: np.ndarray, tol: float = MODE_TOLERANCE) -> int:
    """Leading modes kept: up to the last whose coefficient exceeds ``tol`` in some channel (>= 1)."""
    keep = np.flatnonzero((coefs > tol).any(axis=1))
    return int(keep[-1]) + 1 if keep.size else 1


class _Workspace:
    """Scratch buffers reused across the tiles of one thread (no allocation, no page faults per tile)."""

    def __init__(self) -> None:
        self._bufs: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, int]) -> np.ndarray:
        n = shape[0] * shape[1]
        buf = self._bufs.get(name)
        if buf is None or buf.size < n:
            buf = self._bufs[name] = np.empty(n, dtype=np.float32)
        return buf[:n].reshape(shape)


_LOCAL = threading.local()


def _workspace() -> _Workspace:
    """This thread's workspace."""
    ws = getattr(_LOCAL, "ws", None)
    if ws is None:
        ws = _LOCAL.ws = _Workspace()
    return ws


class _Block:
    """One residual block's weights, pre-arranged for the forward pass."""

    def __init__(self, w: Mapping[str, np.ndarray], prefix: str, width: int) -> None:
        c = width
        t = np.asarray(w[f"{prefix}diffusion.diffusion_time"], dtype=np.float32)
        self.times = np.maximum(t, np.float32(DIFFUSION_TIME_MIN))
        a_re = w[f"{prefix}gradient_features.A_re.weight"].T
        a_im = w[f"{prefix}gradient_features.A_im.weight"].T
        # [Re | Im] = gx @ wx + gy @ wy (re = A_re gx - A_im gy, im = A_re gy + A_im gx)
        self.wx = np.ascontiguousarray(np.concatenate([a_re, a_im], 1), dtype=np.float32)
        self.wy = np.ascontiguousarray(np.concatenate([-a_im, a_re], 1), dtype=np.float32)
        layers = []
        i = 0
        while f"{prefix}mlp.miniMLP_mlp_layer_{i:03d}.weight" in w:
            layers.append((np.ascontiguousarray(w[f"{prefix}mlp.miniMLP_mlp_layer_{i:03d}.weight"].T, dtype=np.float32),
                           np.asarray(w[f"{prefix}mlp.miniMLP_mlp_layer_{i:03d}.bias"], dtype=np.float32)))
            i += 1
        if not layers or layers[0][0].shape[0] != 3 * c:
            raise CheckpointError(f"{prefix}mlp: expected a first layer of {3 * c} inputs")
        w1, b1 = layers[0]
        self.w1 = (w1[:c], w1[c:2 * c], w1[2 * c:])  # rows for x, diffused x, gradient features
        self.b1 = b1
        self.rest = layers[1:]
        self.width = c

    def diffuse(self, x2d: np.ndarray, ops: LiteOperators, c: int) -> np.ndarray:
        """(V, b*C) -> diffused (V, b*C): evecs (coefs * (evecs^T mass x)), negligible modes dropped."""
        coefs = heat_coefficients(ops.evals, self.times)
        k = significant_modes(coefs)
        spec = ops.evecs_t_mass[:k] @ x2d
        spec.reshape(k, -1, c)[...] *= coefs[:k, None, :]
        return ops.evecs[:, :k] @ spec

    def pointwise(self, x: np.ndarray, xd: np.ndarray, gx: np.ndarray, gy: np.ndarray, out: np.ndarray,
                  ws: _Workspace, h_init: np.ndarray | None = None) -> np.ndarray:
        """out (N, C) = x + MLP([x, xd, tanh(gx * Re + gy * Im)]) for (N, C) rows, in reused buffers
        (``h_init`` replaces x @ W1a + b1)."""
        n, c = x.shape
        both = ws.get("both", (n, 2 * c))
        np.matmul(gx, self.wx, out=both)
        tmp = ws.get("both2", (n, 2 * c))
        np.matmul(gy, self.wy, out=tmp)
        both += tmp
        gf = ws.get("gf", (n, c))
        np.multiply(gx, both[:, :c], out=gf)
        np.multiply(gy, both[:, c:], out=tmp[:, :c])
        gf += tmp[:, :c]
        np.tanh(gf, out=gf)
        hidden = self.b1.shape[0]
        h = ws.get("h0", (n, hidden))
        acc = ws.get("acc0", (n, hidden))
        if h_init is None:
            np.matmul(x, self.w1[0], out=h)
            h += self.b1
        else:
            h[...] = h_init
        np.matmul(xd, self.w1[1], out=acc)
        h += acc
        np.matmul(gf, self.w1[2], out=acc)
        h += acc
        for i, (w, b) in enumerate(self.rest):
            np.maximum(h, 0.0, out=h)
            nxt = out if i == len(self.rest) - 1 else ws.get(f"h{i + 1}", (n, w.shape[1]))
            np.matmul(h, w, out=nxt)
            nxt += b
            h = nxt
        if not self.rest:
            out[...] = h
        out += x
        return out

    def forward(self, x: np.ndarray, ops: LiteOperators) -> np.ndarray:
        """(V, b, C) -> (V, b, C)."""
        v, b, c = x.shape
        xd = self.diffuse(x.reshape(v, b * c), ops, c)
        g = ops.grad @ xd  # (2V, b*C)
        rows = v * b
        xf, xdf = x.reshape(rows, c), xd.reshape(rows, c)
        gxf, gyf = g[:v].reshape(rows, c), g[v:].reshape(rows, c)
        out = np.empty((rows, c), dtype=np.float32)
        ws = _workspace()
        step = max(b, ROW_TILE // max(1, b) * b)  # whole vertices per tile
        for s in range(0, rows, step):
            e = min(rows, s + step)
            self.pointwise(xf[s:e], xdf[s:e], gxf[s:e], gyf[s:e], out[s:e], ws)
        return out.reshape(v, b, c)


class LiteDiffusionNet:
    """first_lin -> residual blocks -> last_lin from a state dict (the reference's key names).

    Args:
        weights: the model's float32 arrays; prefix: ``"encoder."`` or ``"decoder."``; n_block: blocks.
    """

    def __init__(self, weights: Mapping[str, np.ndarray], prefix: str, n_block: int) -> None:
        try:
            self.first_w = np.ascontiguousarray(weights[f"{prefix}first_lin.weight"].T, dtype=np.float32)
            self.first_b = np.asarray(weights[f"{prefix}first_lin.bias"], dtype=np.float32)
            self.last_w = np.ascontiguousarray(weights[f"{prefix}last_lin.weight"].T, dtype=np.float32)
            self.last_b = np.asarray(weights[f"{prefix}last_lin.bias"], dtype=np.float32)
            self.width = int(self.first_w.shape[1])
            self.blocks = [_Block(weights, f"{prefix}block_{i}.", self.width) for i in range(n_block)]
        except KeyError as exc:
            raise CheckpointError(f"the checkpoint has no {exc.args[0]} (not a ScanTalk DiffusionNet)") from None
        self.c_in = int(self.first_w.shape[0])

    def _check(self, v: int, ops: LiteOperators) -> None:
        if ops.num_vertices != v:
            raise MeshError(f"the input has {v} vertices but the operators were computed for {ops.num_vertices}")

    def forward(self, x: np.ndarray, ops: LiteOperators) -> np.ndarray:
        """Per-vertex features (V, C_in) -> (V, C_out) (one frame: the mesh encoder)."""
        self._check(x.shape[0], ops)
        h = (np.asarray(x, dtype=np.float32) @ self.first_w + self.first_b)[:, None, :]
        for block in self.blocks:
            h = block.forward(h, ops)
        return h[:, 0, :] @ self.last_w + self.last_b

    def forward_broadcast(self, per_vertex: np.ndarray, per_frame: np.ndarray, ops: LiteOperators, *,
                          frame_chunk: int = 16, workers: int = 1) -> np.ndarray:
        """The network on X[b, v] = concat(per_vertex[v], per_frame[b]) -> (B, V, C_out).

        Block 0 uses the linearity of diffusion and gradients in its input (hv[v] + hf[b]), so it
        runs no per-frame spectral product; frame chunks run on ``workers`` threads.
        """
        v, cv = per_vertex.shape
        self._check(v, ops)
        c = self.width
        hv = per_vertex.astype(np.float32) @ self.first_w[:cv] + self.first_b  # (V, C)
        hf = per_frame.astype(np.float32) @ self.first_w[cv:]  # (B, C)
        b0 = self.blocks[0]
        # [diffuse(hv) | D = diffuse(1)]: two "frames" of C channels through the same coefficients
        both = b0.diffuse(np.concatenate([hv, np.ones((v, c), np.float32)], 1), ops, c)
        g = ops.grad @ both
        pre = {"xd": both[:, :c], "d": both[:, c:], "gxv": g[:v, :c], "gxd": g[:v, c:], "gyv": g[v:, :c],
               "gyd": g[v:, c:], "h1v": hv @ b0.w1[0] + b0.b1}
        total = per_frame.shape[0]

        def chunk(span: tuple[int, int]) -> np.ndarray:
            s, e = span
            f = hf[s:e][None]  # (1, b, C)
            b = e - s
            h1f = (hf[s:e] @ b0.w1[0])[None]  # (1, b, H)
            out = np.empty((v, b, c), dtype=np.float32)
            ws = _workspace()
            tile = max(1, ROW_TILE // b)  # vertices per tile: block 0's inputs exist one tile at a time
            for v0 in range(0, v, tile):
                v1 = min(v, v0 + tile)
                rows = (v1 - v0) * b
                x = (hv[v0:v1, None, :] + f).reshape(rows, c)
                xd = (pre["xd"][v0:v1, None, :] + pre["d"][v0:v1, None, :] * f).reshape(rows, c)
                gx = (pre["gxv"][v0:v1, None, :] + pre["gxd"][v0:v1, None, :] * f).reshape(rows, c)
                gy = (pre["gyv"][v0:v1, None, :] + pre["gyd"][v0:v1, None, :] * f).reshape(rows, c)
                h1 = (pre["h1v"][v0:v1, None, :] + h1f).reshape(rows, -1)
                b0.pointwise(x, xd, gx, gy, out[v0:v1].reshape(rows, c), ws, h1)
            h = out
            for block in self.blocks[1:]:
                h = block.forward(h, ops)
            return (h.reshape(v * b, c) @ self.last_w + self.last_b).reshape(v, b, -1).transpose(1, 0, 2)

        workers = max(1, min(int(workers), total))
        spans = frame_spans(total, frame_chunk, workers)
        if workers == 1:
            return np.concatenate([chunk(span) for span in spans], 0)
        return np.concatenate(_parallel(chunk, spans, workers), 0)


_BLAS_LOCK = threading.Lock()


def _parallel(fn: Any, spans: list[tuple[int, int]], workers: int) -> list[np.ndarray]:
    """``fn`` over the spans on ``workers`` threads with BLAS at one thread each (restored after)."""
    from threadpoolctl import threadpool_limits

    with _BLAS_LOCK, threadpool_limits(limits=1, user_api="blas"), \
            ThreadPoolExecutor(max_workers=workers, thread_name_prefix="scantalk-lite") as pool:
        return list(pool.map(fn, spans))
