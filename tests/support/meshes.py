"""Meshes the tests generate themselves (no third-party files): spheres, grids, faces, strips, writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def icosphere(subdivisions: int = 2, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed, consistently outward-oriented sphere mesh, made without any library."""
    t = (1.0 + 5 ** 0.5) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )
    verts = list(v / np.linalg.norm(v, axis=1, keepdims=True))
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = (verts[a] + verts[b]) / 2.0
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = np.array(new, dtype=np.int64)
    return np.array(verts) * radius, faces


def grid_mesh(n: int = 10, size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """An open, flat (n x n vertices) square in the z=0 plane, normals +z."""
    xs = np.linspace(0.0, size, n)
    gx, gy = np.meshgrid(xs, xs, indexing="xy")
    v = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int64)
    return v, f


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop unreferenced vertices, keeping order."""
    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    new = np.cumsum(used) - 1
    return vertices[used], new[faces]


def face_with_mouth(scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A head-sized open 'face mask' in the VOCA frame (y up, looking +z): the front part of an
    ellipsoid (0.16 x 0.22 x 0.2 m), with a mouth-shaped hole in the lower front.

    Returns vertices (V, 3) (metres x ``scale``) and outward-oriented faces (F, 3).
    """
    v, f = icosphere(4, 1.0)
    v = v * np.array([0.08, 0.11, 0.10])
    c = v[f].mean(axis=1)
    keep = c[:, 2] > -0.02  # the front: open at the back
    mouth = (np.abs(c[:, 0]) < 0.025) & (np.abs(c[:, 1] + 0.04) < 0.006) & (c[:, 2] > 0)
    v, f = compact(v, f[keep & ~mouth])
    return v * scale, f


def two_spheres() -> tuple[np.ndarray, np.ndarray]:
    """A 642-vertex sphere (radius 0.1) and a 42-vertex 'eyeball' (radius 0.01) beside it,
    both closed and outward: a clean two-component mesh."""
    v1, f1 = icosphere(3, 0.1)
    v2, f2 = icosphere(1, 0.01)
    v2 = v2 + np.array([0.03, 0.02, 0.12])
    return np.concatenate([v1, v2]), np.concatenate([f1, f2 + len(v1)])


def strip_mesh(num_vertices: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A connected triangle mesh with exactly ``num_vertices`` vertices (rows of 50 + a partial row), metres."""
    cols = 50
    idx = np.arange(num_vertices)
    r, c = idx // cols, idx % cols
    rng = np.random.default_rng(seed)
    v = np.stack([c * 0.004 - 0.1, r * 0.004 - 0.1, 0.01 * np.sin(c / 7.0)], 1) + rng.normal(0, 1e-4, (num_vertices, 3))
    faces = []
    rows = (num_vertices + cols - 1) // cols
    for row in range(rows - 1):
        for col in range(cols - 1):
            a, b = row * cols + col, row * cols + col + 1
            d, e = a + cols, b + cols
            if e < num_vertices:
                faces += [[a, b, e], [a, e, d]]
            elif d < num_vertices:
                faces += [[a, b, d]]
    return v, np.asarray(faces, dtype=np.int64)


def write_obj(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def write_ply(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in v] + [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text(head + "\n".join(body) + "\n")


def synthetic_face(with_mouth: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A VOCA-frame face-like height field (nose bump, lip bumps) with an optional mouth slit; lips indices."""
    n = 61
    xs = np.linspace(-0.08, 0.08, n)
    ys = np.linspace(-0.1, 0.08, n)
    gx, gy = np.meshgrid(xs, ys)
    z = 0.03 * np.exp(-(gx**2 + (gy + 0.0) ** 2) / (2 * 0.012**2))  # nose at y = 0
    z += 0.012 * np.exp(-(gx**2 / (2 * 0.02**2) + (gy + 0.035) ** 2 / (2 * 0.005**2)))  # upper lip
    z += 0.012 * np.exp(-(gx**2 / (2 * 0.02**2) + (gy + 0.055) ** 2 / (2 * 0.005**2)))  # lower lip
    z += 0.02 * np.exp(-(gx**2 / (2 * 0.01**2) + (gy + 0.09) ** 2 / (2 * 0.008**2))) * 0.3  # chin
    v = np.stack([gx.ravel(), gy.ravel(), z.ravel()], 1)
    _, f = grid_mesh(n)
    if with_mouth:
        slit = (np.abs(v[:, 0]) < 0.022) & (np.abs(v[:, 1] + 0.045) < 0.002)
        f = f[~np.any(slit[f], axis=1)]
    truth = np.flatnonzero((np.abs(v[:, 0]) < 0.03) & (v[:, 1] > -0.065) & (v[:, 1] < -0.025))
    return v, f, truth
