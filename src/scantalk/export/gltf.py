"""glTF 2.0 (``.gltf`` with an embedded base64 buffer, or binary ``.glb``) with morph-target animation.

A per-frame vertex cache is stored compactly as a PCA basis: the base mesh is the mean shape
(offset so that weights are non-negative), each of the K morph targets is one principal displacement field (``POSITION`` deltas), and the
animation drives the K mesh weights per frame (``LINEAR`` sampler, times ``t / fps`` seconds).
K is the smallest number of components whose reconstruction error (max over frames and
vertices of the Euclidean vertex error, after float32 storage) is within ``max_error``, capped
at ``max_targets``. Targets are scaled and the base offset so every weight lies in [0, 1] (the
range Blender's importer keeps without clamping shape-key sliders); the mesh's default
weights are frame 0's, so viewers that ignore animations show the first frame.

glTF 2.0 core has no audio: the audio file is **referenced** (a relative URI) in the root
``extras["scantalk"]["audio"]``, next to fps, frame count and the PCA error; it is not embedded.
"""

from __future__ import annotations

import base64
import logging
import os
from dataclasses import dataclass
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.animation import Animation
from scantalk.errors import ExportError
from scantalk.export._common import (
    ExportResult,
    atomic_file,
    check_destination,
    relative_reference,
    write_wav,
)
from scantalk.export.render import vertex_normals

log = logging.getLogger(__name__)

_FLOAT = 5126
_UINT = 5125
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
AUDIO_NOTE = ("glTF 2.0 core cannot embed audio; the audio file is referenced by a relative URI "
              "in extras.scantalk.audio (play it alongside the animation)")


@dataclass(frozen=True)
class PCABasis:
    """A PCA compression of a vertex animation.

    Attributes:
        base: (V, 3) float32 shape where every weight is 0 (the mean shape moved by each
            component's lowest weight).
        targets: (K, V, 3) float32 displacement fields (scaled so every weight lies in [0, 1]).
        weights: (T, K) float32 per-frame weights in [0, 1].
        max_error: max over frames/vertices of |reconstruction - input| (input units).
        rms_error: root-mean-square vertex error (input units).
    """

    base: np.ndarray
    targets: np.ndarray
    weights: np.ndarray
    max_error: float
    rms_error: float

    def reconstruct(self) -> np.ndarray:
        """(T, V, 3) float32 = base + weights @ targets."""
        k, v = self.targets.shape[0], self.base.shape[0]
        flat = self.weights.astype(np.float64) @ self.targets.reshape(k, v * 3).astype(np.float64)
        return (self.base.reshape(1, -1) + flat).reshape(-1, v, 3).astype(np.float32)


def _orthonormal_columns(a: np.ndarray) -> np.ndarray:
    """An orthonormal basis (M, r) of the column space of tall ``a`` (M, k), r <= k.

    Eigen-decomposition of the small k x k Gram matrix, applied twice (as CholeskyQR2), drops
    numerically null directions, so rank-deficient inputs are fine.
    """
    for _ in range(2):
        evals, evecs = np.linalg.eigh(a.T @ a)
        keep = evals > max(float(evals[-1]), 0.0) * 1e-10
        if not keep.any():
            return a[:, :0]
        a = (a @ evecs[:, keep]) / np.sqrt(evals[keep])
    return a


def _principal_axes(d: np.ndarray, cap: int) -> np.ndarray:
    """Up to ``cap`` leading principal axes (rows, about unit norm) of centred data d (T, M)."""
    t, m = d.shape
    if cap == 0 or t < 2:
        return np.zeros((0, m), d.dtype)
    if t <= 600 or m <= 600:
        if t <= m:  # eigen-decomposition of the small T x T Gram matrix
            evals, evecs = np.linalg.eigh(d @ d.T)
            evals, evecs = evals[::-1], evecs[:, ::-1]
            keep = evals > max(float(evals[0]), 0.0) * 1e-12
            keep[cap:] = False
            s = np.sqrt(evals[keep])
            return (evecs[:, keep].T @ d) / s[:, None]
        _, s, vt = np.linalg.svd(d, full_matrices=False)
        return vt[: cap][s[:cap] > (s[0] if s.size else 0.0) * 1e-6]
    # long sequences: randomized range finder with power iterations (Halko et al. 2011)
    rng = np.random.default_rng(0)
    d = d.astype(np.float64)
    q = _orthonormal_columns(d @ rng.standard_normal((m, cap + 10)))
    for _ in range(2):
        q = _orthonormal_columns(d.T @ q)
        q = _orthonormal_columns(d @ q)
    _, s, vt = np.linalg.svd(q.T @ d, full_matrices=False)
    return vt[:cap][s[:cap] > (s[0] if s.size else 0.0) * 1e-6]


def _max_vertex_error(residual: np.ndarray, t: int, v: int) -> tuple[float, float]:
    r = residual.reshape(t, v, 3)
    r2 = r[..., 0] * r[..., 0] + r[..., 1] * r[..., 1] + r[..., 2] * r[..., 2]
    return float(np.sqrt(r2.max())), float(np.sqrt(r2.mean(dtype=np.float64)))


def pca_basis(vertices: np.ndarray, *, max_error: float, max_targets: int = 64) -> PCABasis:
    """Fit the smallest PCA morph basis of ``vertices`` (T, V, 3) within ``max_error``.

    The reported error is the max over frames and vertices of the Euclidean distance between
    the input and the reconstruction from the float32 data actually stored.

    Args:
        vertices: (T, V, 3) positions.
        max_error: bound on the per-vertex Euclidean error (same units as ``vertices``).
        max_targets: most targets allowed (the bound may then not be met; see ``max_error``).
    """
    t, v, _ = vertices.shape
    x = vertices.reshape(t, v * 3)
    base = x.mean(axis=0, dtype=np.float64)
    d = (x - base).astype(np.float32)  # displacements are small: float32 is plenty
    axes = _principal_axes(d, max(int(max_targets), 0)).astype(np.float32)
    coords = d @ axes.T  # (T, K_max)

    def err(k: int) -> float:  # projection error with k components
        res = d - coords[:, :k] @ axes[:k] if k else d
        return _max_vertex_error(res, t, v)[0]

    lo, hi = 0, axes.shape[0]
    if err(hi) <= max_error:
        while lo < hi:  # smallest k within the bound (the error is non-increasing in k)
            mid = (lo + hi) // 2
            if err(mid) <= max_error:
                hi = mid
            else:
                lo = mid + 1
    k = hi
    w = coords[:, :k].astype(np.float64)
    # Map each component's weight range [lo, hi] onto [0, 1] (the offset moves into the base):
    # Blender's glTF importer sets shape-key sliders from the default weights only and clamps
    # animated values to [slider_min, 1], so negative weights would be cut off there.
    lo_w = w.min(axis=0) if k else np.zeros(0)
    span = (w.max(axis=0) - lo_w) if k else np.zeros(0)
    span[span == 0] = 1.0
    targets = (axes[:k] * span[:, None]).astype(np.float32)
    weights = ((w - lo_w) / span).astype(np.float32)
    base32 = (base + lo_w @ axes[:k].astype(np.float64)).astype(np.float32)
    # error of what is stored (float32 base, targets, weights), in frame chunks to bound memory
    emax, sq = 0.0, 0.0
    for lo_t in range(0, t, 64):
        hi_t = min(t, lo_t + 64)
        rec = base32.astype(np.float64) + weights[lo_t:hi_t].astype(np.float64) @ targets
        e_max, e_rms = _max_vertex_error(rec - x[lo_t:hi_t], hi_t - lo_t, v)
        emax = max(emax, e_max)
        sq += e_rms**2 * (hi_t - lo_t)
    erms = float(np.sqrt(sq / t))
    return PCABasis(base32.reshape(v, 3), targets.reshape(k, v, 3), weights.reshape(t, k),
                    emax, erms)


def default_max_error(vertices: np.ndarray, relative_error: float) -> float:
    """``relative_error`` x the bounding-box diagonal of frame 0 (input units)."""
    f0 = vertices[0].astype(np.float64)
    diag = float(np.linalg.norm(f0.max(0) - f0.min(0)))
    return relative_error * diag if diag > 0 else 1e-9



def save_gltf(gltf: Any, data: bytes, path: Path, *, binary: bool) -> None:
    """Write a pygltflib document whose one buffer is ``data``: a .glb with the binary chunk, or a
    .gltf with the buffer embedded as a base64 data URI."""
    import pygltflib as g

    if binary:
        gltf.buffers = [g.Buffer(byteLength=len(data))]
        gltf.set_binary_blob(data)
        gltf.save_binary(str(path))
    else:
        uri = "data:application/octet-stream;base64," + base64.b64encode(data).decode("ascii")
        gltf.buffers = [g.Buffer(byteLength=len(data), uri=uri)]
        gltf.save_json(str(path))

def write_gltf(
    path: str | os.PathLike[str],
    anim: Animation,
    *,
    binary: bool | None = None,
    overwrite: bool = False,
    max_error: float | None = None,
    relative_error: float = 3e-4,
    max_targets: int = 64,
    normals: bool = True,
    name: str = "face",
) -> ExportResult:
    """Write a glTF 2.0 / GLB file with a PCA morph-target animation.

    Args:
        path: ``.gltf`` (JSON, buffer embedded as base64) or ``.glb`` (binary).
        anim: the animation (vertices (T, V, 3) in the caller's units, faces, fps, audio).
        binary: force GLB (True) or JSON (False); default from the extension.
        overwrite: replace existing outputs.
        max_error: error bound in the input units (e.g. 1e-4 for 0.1 mm in metres); default
            ``relative_error`` x frame 0's bounding-box diagonal (3e-4 x ~0.3 m ~ 0.1 mm for a
            FLAME head).
        relative_error: see ``max_error``.
        max_targets: cap on the number of morph targets K.
        normals: store smooth vertex normals of the base mesh.
        name: node and mesh name.
    """
    import pygltflib as g

    dest = Path(path)
    anim = anim.validated(dest)
    if binary is None:
        binary = dest.suffix.lower() == ".glb"
    if int(max_targets) < 0:
        raise ExportError(f"{dest}: max_targets must be >= 0")
    bound = float(max_error) if max_error is not None else default_max_error(anim.vertices,
                                                                             relative_error)
    if not bound > 0:
        raise ExportError(f"{dest}: max_error must be > 0")
    pca = pca_basis(anim.vertices, max_error=bound, max_targets=int(max_targets))
    k = pca.targets.shape[0]
    notes: list[str] = []
    if pca.max_error > bound:
        msg = (f"PCA error bound not reached with max_targets={max_targets}: max error "
               f"{pca.max_error:.3g} > {bound:.3g} (raise max_targets)")
        log.warning("%s: %s", dest, msg)
        notes.append(msg)

    blob = bytearray()
    views: list[g.BufferView] = []
    accessors: list[g.Accessor] = []

    def add(arr: np.ndarray, ctype: int, atype: str, target: int | None,
            minmax: bool = False) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data),
                                  target=target))
        blob.extend(data)
        acc = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=int(arr.shape[0]),
                         type=atype)
        if minmax:
            a2 = arr.reshape(arr.shape[0], -1)
            acc.min = a2.min(axis=0).astype(float).tolist()
            acc.max = a2.max(axis=0).astype(float).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    attrs = g.Attributes(POSITION=add(pca.base.astype("<f4"), _FLOAT, g.VEC3, _ARRAY_BUFFER, True))
    if normals and anim.faces is not None:
        n = vertex_normals(pca.base, anim.faces).astype("<f4")
        attrs.NORMAL = add(n, _FLOAT, g.VEC3, _ARRAY_BUFFER)
    indices = None
    if anim.faces is not None:
        indices = add(anim.faces.reshape(-1).astype("<u4"), _UINT, g.SCALAR, _ELEMENT_ARRAY_BUFFER,
                      True)
    targets = [g.Attributes(POSITION=add(pca.targets[i].astype("<f4"), _FLOAT, g.VEC3,
                                         _ARRAY_BUFFER, True)) for i in range(k)]
    target_names = [f"pca_{i:03d}" for i in range(k)]
    prim = g.Primitive(attributes=attrs, indices=indices,
                       mode=g.TRIANGLES if anim.faces is not None else g.POINTS,
                       targets=targets or None)
    mesh = g.Mesh(name=name, primitives=[prim])
    if k:
        mesh.weights = pca.weights[0].astype(float).tolist()
        mesh.extras = {"targetNames": target_names}

    animations = []
    if k:
        times = (np.arange(anim.num_frames, dtype=np.float64) / anim.fps).astype("<f4")
        t_acc = add(times, _FLOAT, g.SCALAR, None, True)
        w_acc = add(pca.weights.reshape(-1).astype("<f4"), _FLOAT, g.SCALAR, None)
        animations.append(g.Animation(
            name="speech",
            samplers=[g.AnimationSampler(input=t_acc, output=w_acc, interpolation="LINEAR")],
            channels=[g.AnimationChannel(sampler=0,
                                         target=g.AnimationChannelTarget(node=0, path="weights"))],
        ))

    audio_ref: str | None = None
    sidecar: Path | None = None
    if anim.audio_path:
        audio_ref = relative_reference(anim.audio_path, dest)
    elif anim.audio is not None:
        sidecar = dest.with_suffix(".wav")
        audio_ref = sidecar.name
    info = {"targets": k, "max_error": pca.max_error, "rms_error": pca.rms_error,
            "error_bound": bound, "frames": anim.num_frames, "fps": anim.fps}
    extras = {"scantalk": {**info, "duration_s": anim.duration_s,
                           "basis": "pca: base = mean shape, targets = principal displacements"}}
    if audio_ref is not None:
        extras["scantalk"]["audio"] = {"uri": audio_ref, "note": AUDIO_NOTE}
        notes.append(AUDIO_NOTE)

    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="scantalk"),
        scene=0,
        scenes=[g.Scene(nodes=[0])],
        nodes=[g.Node(name=name, mesh=0)],
        meshes=[mesh],
        accessors=accessors,
        bufferViews=views,
        animations=animations,
        extras=extras,
    )
    data = bytes(blob)
    files = [dest]
    check_destination(dest, overwrite)
    if sidecar is not None:
        with atomic_file(sidecar, overwrite=overwrite) as tmp_wav:
            write_wav(tmp_wav, anim)
        files.append(sidecar)
    with atomic_file(dest, overwrite=overwrite) as tmp:
        save_gltf(gltf, data, tmp, binary=binary)
    return ExportResult(dest, "glb" if binary else "gltf", files, notes=notes, info=info)


_COMPONENT_DTYPES = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_TYPE_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def open_gltf(path: str | os.PathLike[str]) -> tuple[Any, Callable[[int], np.ndarray]]:
    """Load a glTF / GLB file: ``(gltf, accessor)`` where ``accessor(i)`` returns accessor ``i``
    as an array ((N,) for scalars, (N, width) otherwise, in the stored dtype).

    Raises:
        ExportError: no such file, unreadable, no mesh or buffer.
    """
    import pygltflib as g

    p = Path(path)
    if not p.is_file():
        raise ExportError(f"{p}: no such file")
    try:
        gltf = g.GLTF2().load(str(p))
    except Exception as exc:  # noqa: BLE001 - pygltflib raises various errors
        raise ExportError(f"{p}: not a readable glTF file ({exc})") from exc
    if gltf is None or not gltf.meshes or not gltf.buffers:
        raise ExportError(f"{p}: no mesh or buffer")
    uri = gltf.buffers[0].uri
    if uri is None:
        blob = gltf.binary_blob()
    elif uri.startswith("data:"):
        blob = base64.b64decode(uri.split(",", 1)[1])
    else:
        blob = (p.parent / uri).read_bytes()

    def view_rows(view_index: int, offset: int, count: int, dt: np.dtype, width: int) -> np.ndarray:
        view = gltf.bufferViews[view_index]
        start = (view.byteOffset or 0) + (offset or 0)
        stride = view.byteStride or dt.itemsize * width
        raw = np.frombuffer(blob, np.uint8, count=stride * (count - 1) + dt.itemsize * width,
                            offset=start)
        rows = np.lib.stride_tricks.as_strided(raw, (count, dt.itemsize * width), (stride, 1))
        return np.ascontiguousarray(rows).view(dt).reshape(count, width)

    def acc(i: int) -> np.ndarray:
        a = gltf.accessors[i]
        dt = np.dtype(_COMPONENT_DTYPES[a.componentType])
        width = _TYPE_WIDTH[a.type]
        if a.bufferView is None:
            out = np.zeros((a.count, width), dt)
        else:
            out = view_rows(a.bufferView, a.byteOffset, a.count, dt, width)
        if a.sparse is not None:  # e.g. Blender's exporter writes sparse morph targets
            sp_ = a.sparse
            idx = view_rows(sp_.indices.bufferView, sp_.indices.byteOffset, sp_.count,
                            np.dtype(_COMPONENT_DTYPES[sp_.indices.componentType]), 1)[:, 0]
            vals = view_rows(sp_.values.bufferView, sp_.values.byteOffset, sp_.count, dt, width)
            out = out.copy()
            out[idx.astype(np.int64)] = vals
        return out if width > 1 else out[:, 0]

    return gltf, acc


def read_gltf_animation(path: str | os.PathLike[str]
                        ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Read the morph-target animation of the first mesh of a glTF / GLB file.

    Returns:
        (vertices (T, V, 3) float32 at the key times of the first ``weights`` channel (or the
        rest pose, T = 1), faces (F, 3) int64 or None, times (T,) float32 seconds).

    Raises:
        ExportError: unreadable file, no mesh or buffer.
    """
    p = Path(path)
    gltf, acc = open_gltf(p)
    prim = gltf.meshes[0].primitives[0]
    base = acc(prim.attributes.POSITION).astype(np.float64)
    faces = acc(prim.indices).reshape(-1, 3).astype(np.int64) if prim.indices is not None else None
    tgts = [t["POSITION"] if isinstance(t, dict) else t.POSITION for t in (prim.targets or [])]
    channel = next((c for an in gltf.animations or [] for c in an.channels
                    if c.target.path == "weights"), None)
    if channel is None or not tgts:
        w0 = np.asarray(gltf.meshes[0].weights or [0.0] * len(tgts), np.float64)
        rest = base + (np.einsum("k,kvc->vc", w0, np.stack([acc(t) for t in tgts]))
                       if tgts else 0.0)
        return rest[None].astype(np.float32), faces, np.zeros(1, np.float32)
    anim = next(an for an in gltf.animations if channel in an.channels)
    sampler = anim.samplers[channel.sampler]
    times = acc(sampler.input)
    weights = acc(sampler.output).astype(np.float64)
    if sampler.interpolation == "CUBICSPLINE":
        weights = weights.reshape(times.size, 3, len(tgts))[:, 1]
    weights = weights.reshape(times.size, len(tgts))
    targets = np.stack([acc(t) for t in tgts]).astype(np.float64)
    verts = base[None] + np.einsum("tk,kvc->tvc", weights, targets)
    return verts.astype(np.float32), faces, times.astype(np.float32)
