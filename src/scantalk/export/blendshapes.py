"""Drive a user's rig: per-frame blendshape weights that reproduce a vertex animation.

A rig is a neutral mesh plus K shapes (ARKit's 52, Blender shape keys, glTF morph targets),
stored as deltas ``shape - neutral``. :func:`solve_blendshapes` finds weights ``w`` (T, K) in
[0, 1] minimising, over all frames at once,

    sum_t || B w_t - d_t ||^2  +  smoothness * s * sum_t || w_t - w_{t-1} ||^2  +  ridge * s * ||w||^2

where ``d_t`` are the animation's displacements from the neutral, ``B`` the (3V, K) delta
matrix and ``s = trace(B^T B) / K`` makes the two weights independent of the rig's size. The
data term is reduced to K x K per frame with a thin QR of ``B`` (exact), so the whole bounded
problem is one sparse, block-tridiagonal (T K) x (T K) quadratic program, solved by Bertsekas'
projected Newton method (a few sparse factorisations; :func:`scipy.optimize.lsq_linear` as a fallback);
no loop over frames.

Outputs (:func:`write_blendshape_weights`):

* ``.csv`` in the layout of ARKit face capture as recorded by Live Link Face: ``Timecode``
  (``HH:MM:SS:FF.mmm`` at the animation's fps), ``BlendShapeCount`` (52) and the 52 ARKit
  names in ARKit order, capitalised as Live Link Face writes them (``EyeBlinkLeft``, ...); shapes
  the rig lacks are 0. Only for ARKit-named rigs;
* ``.json`` for any rig: ``{"fps", "names", "times", "weights"}``.

Rigs are read from glTF / GLB (:func:`read_gltf_rig`: the first mesh's base positions and named
morph targets, ``mesh.extras.targetNames`` as Blender writes them) and written with
:func:`write_gltf_rig`.
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.animation import Animation
from scantalk.constants import ARKIT_NAMES
from scantalk.errors import ExportError
from scantalk.export._common import ExportResult, atomic_file

_ARKIT_INDEX = {n.lower(): i for i, n in enumerate(ARKIT_NAMES)}


def arkit_index(name: str) -> int | None:
    """Position of ``name`` in :data:`ARKIT_NAMES` (case-insensitive, ``_L``/``_R`` not mapped)."""
    return _ARKIT_INDEX.get(name.lower())


@dataclass(frozen=True)
class BlendshapeRig:
    """A neutral mesh and K named shapes.

    Attributes:
        names: K shape names.
        neutral: (V, 3) float64 neutral positions (the rig's units; metres for glTF).
        deltas: (K, V, 3) float64 ``shape - neutral``.
        faces: (F, 3) int64 triangles of the neutral, or None.
        source: where the rig was read from (messages).
    """

    names: tuple[str, ...]
    neutral: np.ndarray
    deltas: np.ndarray
    faces: np.ndarray | None = None
    source: str = "<rig>"

    def __post_init__(self) -> None:
        d = np.asarray(self.deltas, dtype=np.float64)
        n = np.asarray(self.neutral, dtype=np.float64)
        if n.ndim != 2 or n.shape[1] != 3:
            raise ExportError(f"{self.source}: rig neutral must be (V, 3), got {n.shape}")
        if d.ndim != 3 or d.shape[1:] != n.shape or d.shape[0] != len(self.names):
            raise ExportError(f"{self.source}: rig deltas must be (K={len(self.names)}, {n.shape[0]}, 3), "
                              f"got {d.shape}")
        if d.shape[0] == 0:
            raise ExportError(f"{self.source}: the rig has no shapes (morph targets / shape keys)")
        if len(set(self.names)) != len(self.names):
            raise ExportError(f"{self.source}: duplicate shape names in the rig")
        if not (np.isfinite(d).all() and np.isfinite(n).all()):
            raise ExportError(f"{self.source}: the rig has NaN or inf positions")
        object.__setattr__(self, "deltas", d)
        object.__setattr__(self, "neutral", n)

    @property
    def is_arkit(self) -> bool:
        """True when every shape has an ARKit name (case-insensitive)."""
        return all(arkit_index(n) is not None for n in self.names)

    def synthesize(self, weights: np.ndarray) -> np.ndarray:
        """(T, K) weights -> (T, V, 3) float32 positions ``neutral + sum_k w_k delta_k``."""
        w = np.asarray(weights, dtype=np.float64)
        k, v = self.deltas.shape[:2]
        flat = w @ self.deltas.reshape(k, v * 3)
        return (self.neutral.reshape(1, -1) + flat).reshape(-1, v, 3).astype(np.float32)


@dataclass
class BlendshapeSolve:
    """Weights that reproduce an animation with a rig.

    Attributes:
        names: K shape names (the rig's order).
        weights: (T, K) float32 in [0, 1].
        fps: frames per second.
        rms_error: RMS vertex error of the re-synthesised animation (rig units).
        motion_rms: RMS vertex displacement of the animation from the neutral (rig units).
        info: solver details (iterations, status, smoothness, ridge).
    """

    names: tuple[str, ...]
    weights: np.ndarray
    fps: float
    rms_error: float
    motion_rms: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def relative_error(self) -> float:
        """``rms_error / motion_rms`` (0 when the animation does not move)."""
        return self.rms_error / self.motion_rms if self.motion_rms > 0 else 0.0


def solve_blendshapes(
    vertices: np.ndarray,
    rig: BlendshapeRig,
    fps: float = 30.0,
    *,
    smoothness: float = 0.02,
    ridge: float = 1e-4,
    vertex_weights: np.ndarray | None = None,
) -> BlendshapeSolve:
    """Per-frame bounded weights (0..1, temporally smoothed) reproducing ``vertices`` with ``rig``.

    Args:
        vertices: (T, V, 3) positions in the rig's vertex order and units.
        rig: the neutral and shapes.
        fps: frames per second of the animation (kept in the result).
        smoothness: weight of the first-difference penalty on the weights, relative to the
            rig's mean squared shape size (0 = independent frames).
        ridge: small penalty on the weights' size (makes redundant shapes well-posed).
        vertex_weights: (V,) non-negative importance per vertex (e.g. 1 on the mouth region).

    Raises:
        ExportError: vertex counts differ, or non-finite input.
    """
    import scipy.sparse as sp
    from scipy.optimize import lsq_linear

    anim = Animation.checked(vertices, None, fps, name=rig.source)
    t, v = anim.num_frames, anim.num_vertices
    k = len(rig.names)
    if v != rig.neutral.shape[0]:
        raise ExportError(f"{rig.source}: the rig has {rig.neutral.shape[0]} vertices, the animation {v}")
    disp = anim.vertices.astype(np.float64) - rig.neutral[None]
    b_mat = rig.deltas.reshape(k, v * 3).T  # (3V, K)
    d_mat = disp.reshape(t, v * 3).T  # (3V, T)
    if vertex_weights is not None:
        vw = np.asarray(vertex_weights, dtype=np.float64)
        if vw.shape != (v,) or not np.isfinite(vw).all() or (vw < 0).any():
            raise ExportError(f"{rig.source}: vertex_weights must be (V,) finite and >= 0")
        sw = np.repeat(np.sqrt(vw), 3)[:, None]
        b_mat, d_mat = b_mat * sw, d_mat * sw
    q, r = np.linalg.qr(b_mat)  # B = Q R: ||B w - d||^2 = ||R w - Q^T d||^2 + const
    rhs = (q.T @ d_mat).T  # (T, K)
    gram = r.T @ r
    scale = float(np.trace(gram)) / k or 1.0
    # the normal equations H w = g of the whole sequence: H is block-tridiagonal (T blocks of K)
    h = sp.kron(sp.identity(t), sp.csr_matrix(gram)) + ridge * scale * sp.identity(t * k)
    if smoothness > 0 and t > 1:
        diff = sp.diags([-np.ones(t - 1), np.ones(t - 1)], [0, 1], shape=(t - 1, t))
        h = h + smoothness * scale * sp.kron(diff.T @ diff, sp.identity(k))
    h = sp.csc_matrix(h)
    g = (rhs @ r).reshape(-1)  # R^T (Q^T d_t) per frame
    x, iterations, converged = _box_qp(h, g)
    if not converged:  # fall back on the general bounded least-squares solver
        a = sp.vstack([sp.kron(sp.identity(t), sp.csr_matrix(r))]
                      + ([np.sqrt(smoothness * scale) * sp.kron(diff, sp.identity(k))]
                         if smoothness > 0 and t > 1 else [])
                      + ([np.sqrt(ridge * scale) * sp.identity(t * k)] if ridge > 0 else []), format="csr")
        b_vec = np.concatenate([rhs.reshape(-1), np.zeros(a.shape[0] - t * k)])
        res = lsq_linear(a, b_vec, bounds=(0.0, 1.0), method="trf", lsmr_tol="auto", max_iter=200)
        x, iterations = res.x, iterations + int(res.nit)
    w = np.clip(x.reshape(t, k), 0.0, 1.0)
    recon = rig.synthesize(w).astype(np.float64)
    err = recon - anim.vertices
    rms = float(np.sqrt(np.mean(np.sum(err * err, axis=2))))
    motion = float(np.sqrt(np.mean(np.sum(disp * disp, axis=2))))
    info = {"projected_newton_converged": converged, "iterations": iterations, "smoothness": smoothness,
            "ridge": ridge, "shapes": k, "frames": t}
    return BlendshapeSolve(tuple(rig.names), w.astype(np.float32), float(anim.fps), rms, motion, info)


def _box_qp(h: Any, g: np.ndarray, max_iter: int = 100) -> tuple[np.ndarray, int, bool]:
    """Minimise ``f(x) = 0.5 x^T H x - g^T x`` over ``0 <= x <= 1`` (H sparse SPD).

    Bertsekas' projected Newton method (1982): Newton steps on the variables not held at a bound,
    scaled gradient steps on the others, an Armijo search along the projection arc; each
    iteration is one sparse factorisation. Returns ``(x, iterations, converged)``; converged
    means the projected gradient vanished (1e-9 relative to ``g``).
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    diag = np.maximum(h.diagonal(), 1e-300)
    x = np.clip(g / diag, 0.0, 1.0)

    def f(z: np.ndarray) -> float:
        return float(0.5 * z @ (h @ z) - g @ z)

    tol = 1e-9 * max(float(np.abs(g).max()), 1e-300)
    fx = f(x)
    for it in range(1, max_iter + 1):
        grad = h @ x - g
        pg = x - np.clip(x - grad, 0.0, 1.0)  # projected gradient
        if float(np.abs(pg).max()) <= tol:
            return x, it, True
        eps = min(1e-3, float(np.linalg.norm(pg)))
        held = ((x <= eps) & (grad > 0)) | ((x >= 1.0 - eps) & (grad < 0))
        free = ~held
        d = -grad / diag
        if free.any():
            d[free] = splu(sp.csc_matrix(h[free][:, free])).solve(-grad[free])
        alpha = 1.0
        while True:
            x_new = np.clip(x + alpha * d, 0.0, 1.0)
            f_new = f(x_new)
            decrease = float(grad[free] @ (x[free] - x_new[free]) + grad[held] @ (x[held] - x_new[held]))
            if f_new <= fx - 1e-4 * decrease or alpha < 1e-10:
                break
            alpha *= 0.5
        if alpha < 1e-10:
            return x, it, False
        x, fx = x_new, f_new
    return x, max_iter, False


def mouth_vertex_weights(neutral: np.ndarray, faces: np.ndarray | None, *, outside: float = 0.1
                         ) -> np.ndarray | None:
    """Per-vertex solve weights: 1 on the lip region, ``outside`` elsewhere, or None (uniform) when
    no lip region is found. ``neutral`` must be in the model frame (y up, face looking +z; glTF's
    convention). Fitting the mouth first matters for lip sync: the rig's shapes rarely span a
    model's motion everywhere (see the README's measured errors)."""
    from scantalk.errors import MeshError
    from scantalk.geometry.regions import lip_and_upper_regions

    try:
        lip, _ = lip_and_upper_regions(np.asarray(neutral, np.float64), faces)
    except MeshError:
        return None
    w = np.full(np.asarray(neutral).shape[0], float(outside))
    w[lip] = 1.0
    return w


def region_error(reconstruction: np.ndarray, target: np.ndarray, neutral: np.ndarray,
                 indices: np.ndarray) -> dict[str, float]:
    """RMS error of ``reconstruction`` vs ``target`` (T, V, 3) on ``indices``, and the motion's RMS
    there (``target - neutral``); ``relative`` = error / motion."""
    idx = np.asarray(indices, dtype=np.int64)
    e = np.asarray(reconstruction, np.float64)[:, idx] - np.asarray(target, np.float64)[:, idx]
    m = np.asarray(target, np.float64)[:, idx] - np.asarray(neutral, np.float64)[None, idx]
    err = float(np.sqrt(np.mean(np.sum(e * e, axis=2))))
    mot = float(np.sqrt(np.mean(np.sum(m * m, axis=2))))
    return {"rms_error": err, "motion_rms": mot, "relative": err / mot if mot > 0 else 0.0}


def _timecode(frame: int, fps: float) -> str:
    """Live Link Face style ``HH:MM:SS:FF.mmm`` for ``frame`` at ``fps`` (FF = frame in the second)."""
    seconds = frame / fps
    whole = int(np.floor(seconds + 1e-9))
    ff = (seconds - whole) * fps
    h, rem = divmod(whole, 3600)
    m, s = divmod(rem, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{int(ff):02d}.{int(round((ff - int(ff)) * 1000)) % 1000:03d}"


def _live_link_name(name: str) -> str:
    return name[0].upper() + name[1:]


def write_blendshape_weights(path: str | os.PathLike[str], solve: BlendshapeSolve, *,
                             overwrite: bool = False) -> ExportResult:
    """Write weights as ``.csv`` (ARKit / Live Link Face layout; ARKit-named rigs only) or ``.json``.

    Raises:
        ExportError: another extension, a CSV for a rig that is not ARKit-named, or an existing
            output without ``overwrite``.
    """
    dest = Path(path)
    suffix = dest.suffix.lower()
    w = np.asarray(solve.weights, dtype=np.float64)
    if suffix == ".csv":
        cols = [arkit_index(n) for n in solve.names]
        missing = [n for n, c in zip(solve.names, cols) if c is None]
        if missing:
            raise ExportError(f"{dest}: the ARKit CSV layout needs ARKit-named shapes; not ARKit: "
                              f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''} "
                              "(write .json instead)")
        full = np.zeros((w.shape[0], len(ARKIT_NAMES)))
        full[:, cols] = w
        buf = io.StringIO()
        out = csv.writer(buf, lineterminator="\n")
        out.writerow(["Timecode", "BlendShapeCount", *(_live_link_name(n) for n in ARKIT_NAMES)])
        for i in range(full.shape[0]):
            out.writerow([_timecode(i, solve.fps), len(ARKIT_NAMES), *(f"{x:.6f}" for x in full[i])])
        data = buf.getvalue().encode("utf-8")
    elif suffix == ".json":
        doc = {"fps": solve.fps, "names": list(solve.names),
               "times": (np.arange(w.shape[0]) / solve.fps).round(6).tolist(),
               "weights": np.round(w, 6).tolist(),
               "rms_error": solve.rms_error, "motion_rms": solve.motion_rms}
        data = json.dumps(doc).encode("utf-8")
    else:
        raise ExportError(f"{dest}: blendshape weights are written as .csv (ARKit) or .json")
    with atomic_file(dest, overwrite=overwrite) as tmp:
        tmp.write_bytes(data)
    return ExportResult(dest, suffix[1:], [dest], info={"shapes": len(solve.names),
                                                        "frames": int(w.shape[0])})


def read_blendshape_weights(path: str | os.PathLike[str], fps: float | None = None
                            ) -> tuple[tuple[str, ...], np.ndarray, float]:
    """Read weights written by :func:`write_blendshape_weights`: ``(names, (T, K) weights, fps)``.

    A CSV does not store its fps: pass ``fps`` (default 30). CSV names come back in ARKit's
    camel case (``eyeBlinkLeft``).

    Raises:
        ExportError: unreadable or not in one of the two layouts.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ExportError(f"{p}: cannot read ({exc})") from exc
    if p.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
            return tuple(doc["names"]), np.asarray(doc["weights"], np.float32), float(doc["fps"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ExportError(f"{p}: not a blendshape-weights JSON ({exc})") from exc
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or rows[0][:2] != ["Timecode", "BlendShapeCount"]:
        raise ExportError(f"{p}: not an ARKit / Live Link Face CSV (header {rows[:1]})")
    names = tuple(n[0].lower() + n[1:] for n in rows[0][2:2 + len(ARKIT_NAMES)])
    try:
        w = np.asarray([[float(x) for x in r[2:2 + len(names)]] for r in rows[1:]], np.float32)
    except ValueError as exc:
        raise ExportError(f"{p}: non-numeric weight ({exc})") from exc
    return names, w.reshape(-1, len(names)), float(fps or 30.0)


def read_gltf_rig(path: str | os.PathLike[str]) -> BlendshapeRig:
    """The first mesh of a glTF / GLB with morph targets, as a rig (mesh-local units, metres).

    All primitives of the mesh are concatenated (their vertices in order). Names come from
    ``mesh.extras.targetNames`` (Blender, most DCC exporters) or default to ``target_<i>``.

    Raises:
        ExportError: unreadable file, no mesh with morph targets, primitives with different
            target counts.
    """
    from scantalk.export.gltf import open_gltf

    p = Path(path)
    gltf, acc = open_gltf(p)
    mesh = next((m for m in gltf.meshes if any(pr.targets for pr in m.primitives)), None)
    if mesh is None:
        raise ExportError(f"{p}: no mesh with morph targets (shape keys) to solve for")
    counts = {len(pr.targets or []) for pr in mesh.primitives}
    if len(counts) != 1:
        raise ExportError(f"{p}: mesh {mesh.name!r} has primitives with different morph-target counts")
    k = counts.pop()
    neutral, deltas, faces, offset = [], [], [], 0
    for pr in mesh.primitives:
        base = acc(pr.attributes.POSITION).astype(np.float64)
        tg = [t["POSITION"] if isinstance(t, dict) else t.POSITION for t in pr.targets]
        deltas.append(np.stack([acc(i).astype(np.float64) if i is not None else np.zeros_like(base)
                                for i in tg]))
        if pr.indices is not None and (pr.mode in (None, 4)):
            faces.append(acc(pr.indices).reshape(-1, 3).astype(np.int64) + offset)
        neutral.append(base)
        offset += base.shape[0]
    extras = mesh.extras if isinstance(mesh.extras, dict) else {}
    names = extras.get("targetNames") or [f"target_{i}" for i in range(k)]
    if len(names) != k:
        raise ExportError(f"{p}: {len(names)} targetNames for {k} morph targets")
    return BlendshapeRig(tuple(str(n) for n in names), np.concatenate(neutral),
                         np.concatenate(deltas, axis=1), np.concatenate(faces) if faces else None,
                         str(p))


def write_gltf_rig(path: str | os.PathLike[str], rig: BlendshapeRig, *,
                   overwrite: bool = False) -> ExportResult:
    """Write a rig as a GLB / glTF: the neutral mesh with one named morph target per shape
    (weights 0, no animation), readable by :func:`read_gltf_rig`, Blender and game engines."""
    import pygltflib as g

    from scantalk.export.gltf import save_gltf

    dest = Path(path)
    if dest.suffix.lower() not in (".glb", ".gltf"):
        raise ExportError(f"{dest}: a glTF rig must end with .glb or .gltf")
    blob = bytearray()
    views: list[Any] = []
    accessors: list[Any] = []

    def add(arr: np.ndarray, ctype: int, atype: str, minmax: bool) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data)))
        blob.extend(data)
        a = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=int(arr.shape[0]),
                       type=atype)
        if minmax:
            a.min = arr.reshape(arr.shape[0], -1).min(0).astype(float).tolist()
            a.max = arr.reshape(arr.shape[0], -1).max(0).astype(float).tolist()
        accessors.append(a)
        return len(accessors) - 1

    f32 = lambda a: np.asarray(a, "<f4")
    attrs = g.Attributes(POSITION=add(f32(rig.neutral), g.FLOAT, g.VEC3, True))
    indices = None
    if rig.faces is not None:
        indices = add(np.asarray(rig.faces, "<u4").reshape(-1), g.UNSIGNED_INT, g.SCALAR, False)
    targets = [g.Attributes(POSITION=add(f32(d), g.FLOAT, g.VEC3, True)) for d in rig.deltas]
    prim = g.Primitive(attributes=attrs, indices=indices, targets=targets,
                       mode=g.TRIANGLES if rig.faces is not None else g.POINTS)
    mesh = g.Mesh(name="rig", primitives=[prim], weights=[0.0] * len(rig.names),
                  extras={"targetNames": list(rig.names)})
    gltf = g.GLTF2(asset=g.Asset(version="2.0", generator="scantalk"), scene=0,
                   scenes=[g.Scene(nodes=[0])], nodes=[g.Node(name="rig", mesh=0)], meshes=[mesh],
                   accessors=accessors, bufferViews=views)
    data = bytes(blob)
    with atomic_file(dest, overwrite=overwrite) as tmp:
        save_gltf(gltf, data, tmp, binary=dest.suffix.lower() == ".glb")
    return ExportResult(dest, dest.suffix[1:].lower(), [dest], info={"shapes": len(rig.names)})
