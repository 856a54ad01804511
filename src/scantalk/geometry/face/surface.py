"""Surface samples, normals and plane sections used by the face heuristics (numpy only)."""

from __future__ import annotations

import numpy as np

__all__ = ["face_normals", "plane_section", "sample_surface", "vertex_normals"]


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((F, 3) unit normals, (F,) areas) of the triangles."""
    tri = vertices[faces]
    c = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(c, axis=1)
    return c / np.maximum(2.0 * area, 1e-300)[:, None], area


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals (zero for unreferenced vertices)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices, dtype=np.float64)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0)


def sample_surface(vertices: np.ndarray, faces: np.ndarray | None, count: int,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """``count`` points spread uniformly by area over the surface, with their face normals.

    A point cloud (``faces`` None) gives a random subset of its points and no normals.
    Deterministic for a given ``seed``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    rng = np.random.default_rng(seed)
    if faces is None or len(faces) == 0:
        idx = rng.choice(len(v), size=min(count, len(v)), replace=False)
        return v[idx], None
    f = np.asarray(faces, dtype=np.int64)
    normals, area = face_normals(v, f)
    total = area.sum()
    if not total > 0:
        idx = rng.choice(len(v), size=min(count, len(v)), replace=False)
        return v[idx], None
    pick = rng.choice(len(f), size=count, p=area / total)
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    a, b, c = (v[f[pick, k]] for k in range(3))
    pts = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
    return pts, normals[pick]


def plane_section(vertices: np.ndarray, faces: np.ndarray, normal: np.ndarray, offset: float,
                  spacing: float) -> np.ndarray:
    """Points along the intersection of the surface with the plane ``x . normal = offset``.

    Every triangle the plane cuts gives a segment, sampled every ``spacing`` (at least its two
    ends). Returns (N, 3) points (empty when the plane misses the surface).
    """
    d = vertices @ normal - offset
    df = d[faces]
    sign = df > 0
    cut = sign.any(axis=1) & ~sign.all(axis=1)
    if not cut.any():
        return np.zeros((0, 3))
    f = faces[cut]
    dd = df[cut]
    ends = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        crosses = (dd[:, i] > 0) != (dd[:, j] > 0)
        t = dd[:, i] / np.where(crosses, dd[:, i] - dd[:, j], 1.0)
        p = vertices[f[:, i]] + t[:, None] * (vertices[f[:, j]] - vertices[f[:, i]])
        ends.append(np.where(crosses[:, None], p, np.nan))
    e = np.stack(ends, 1)  # (S, 3 edges, 3): two of the three edges cross
    ok = ~np.isnan(e[..., 0])
    order = np.argsort(~ok, axis=1, kind="stable")[:, :2]
    seg = np.take_along_axis(e, order[..., None], axis=1)  # (S, 2, 3)
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    n = np.clip(np.ceil(length / max(spacing, 1e-300)).astype(np.int64), 1, 64)
    rep = np.repeat(np.arange(len(seg)), n + 1)
    # positions along each segment: k / n for k = 0..n
    start = np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)
    k = np.arange(rep.size) - start
    t = k / n[rep]
    return seg[rep, 0] + t[:, None] * (seg[rep, 1] - seg[rep, 0])
