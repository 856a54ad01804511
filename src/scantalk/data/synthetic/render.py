"""A tiny headless CPU rasteriser (numpy z-buffer, Lambert shading) and a PNG writer, for looking at frames.

Not a production renderer (see ``scantalk.export`` for video): orthographic views of a mesh in the
VOCA frame, ``front`` (looking along -z) or ``side`` (from +x), Lambert shading with a key light above
the camera, written to 8-bit PNG with zlib + struct (no imaging library needed).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from scantalk.atomic import atomic_write_bytes
from scantalk.errors import ExportError, MeshError

_VIEWS = {
    # rotation taking VOCA coordinates to camera coordinates (x right, y up, z toward the viewer)
    "front": np.eye(3),
    "side": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),  # camera on +x, looking at -x
    "three-quarter": np.array([[np.cos(0.6), 0.0, -np.sin(0.6)], [0.0, 1.0, 0.0], [np.sin(0.6), 0.0, np.cos(0.6)]]),
}


def render(vertices: np.ndarray, faces: np.ndarray, *, view: str = "front", size: int = 256,
           center: np.ndarray | None = None, extent: float | None = None,
           color: tuple[float, float, float] = (0.82, 0.72, 0.66)) -> np.ndarray:
    """Rasterise a triangle mesh.

    Args:
        vertices: (V, 3) positions (any unit; VOCA frame orientation).
        faces: (F, 3) int vertex indices.
        view: ``"front"``, ``"side"`` or ``"three-quarter"``.
        size: image height and width in pixels.
        center: (3,) point at the image centre (default: the bounding-box centre).
        extent: the half-size of the visible square in mesh units (default: fits the mesh).
        color: base RGB in [0, 1].

    Returns:
        (size, size, 3) uint8 RGB image (white background); both faces of each triangle are lit.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"render: need (V,3) vertices and (F,3) faces, got {v.shape} and {f.shape}")
    if view not in _VIEWS:
        raise ExportError(f"render: view must be one of {sorted(_VIEWS)}, got {view!r}")
    if center is None:
        center = 0.5 * (v.min(0) + v.max(0))
    cam = (v - np.asarray(center)) @ _VIEWS[view].T
    if extent is None:
        extent = float(np.max(np.abs(cam[:, :2]))) * 1.05 + 1e-12
    px = (cam[:, 0] / extent * 0.5 + 0.5) * (size - 1)
    py = (0.5 - cam[:, 1] / extent * 0.5) * (size - 1)
    depth = cam[:, 2]
    tri_n = np.cross(cam[f[:, 1]] - cam[f[:, 0]], cam[f[:, 2]] - cam[f[:, 0]])
    norm = np.linalg.norm(tri_n, axis=1)
    ok = norm > 0
    f, tri_n, norm = f[ok], tri_n[ok], norm[ok]
    n = tri_n / norm[:, None]
    n = np.where(n[:, 2:3] < 0, -n, n)  # light both sides: face every normal toward the viewer
    light = np.array([0.35, 0.5, 1.0]) / np.linalg.norm([0.35, 0.5, 1.0])  # upper left of the camera
    shade = 0.75 * np.clip(n @ light, 0.0, 1.0) + 0.25 * n[:, 2]
    x0, y0 = px[f], py[f]  # (F, 3)
    xmin = np.clip(np.floor(x0.min(1)), 0, size - 1).astype(np.int64)
    xmax = np.clip(np.ceil(x0.max(1)), 0, size - 1).astype(np.int64)
    ymin = np.clip(np.floor(y0.min(1)), 0, size - 1).astype(np.int64)
    ymax = np.clip(np.ceil(y0.max(1)), 0, size - 1).astype(np.int64)
    w = xmax - xmin + 1
    h = ymax - ymin + 1
    counts = w * h
    tri = np.repeat(np.arange(len(f)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    qx = xmin[tri] + local % w[tri]
    qy = ymin[tri] + local // w[tri]
    ax, ay = x0[tri, 0], y0[tri, 0]
    bx, by = x0[tri, 1], y0[tri, 1]
    cx, cy = x0[tri, 2], y0[tri, 2]
    den = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    l0 = ((by - cy) * (qx - cx) + (cx - bx) * (qy - cy)) / den
    l1 = ((cy - ay) * (qx - cx) + (ax - cx) * (qy - cy)) / den
    l2 = 1.0 - l0 - l1
    inside = (l0 >= -1e-6) & (l1 >= -1e-6) & (l2 >= -1e-6)
    tri, qx, qy = tri[inside], qx[inside], qy[inside]
    zd = (l0[inside] * depth[f[tri, 0]] + l1[inside] * depth[f[tri, 1]] + l2[inside] * depth[f[tri, 2]])
    pix = qy * size + qx
    order = np.lexsort((-zd, pix))  # per pixel, the nearest (largest z) first
    pix_s = pix[order]
    first = np.ones(len(pix_s), bool)
    first[1:] = pix_s[1:] != pix_s[:-1]
    winners = order[first]
    img = np.ones((size * size, 3))
    lum = 0.15 + 0.85 * shade[tri[winners]]
    img[pix[winners]] = lum[:, None] * np.asarray(color)[None, :]
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(size, size, 3)


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write an (H, W, 3) or (H, W) uint8 image as PNG (atomically)."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise ExportError(f"write_png {path}: need a uint8 (H,W) or (H,W,3) image, got {img.dtype} {img.shape}")
    if img.ndim == 2:
        img = img[:, :, None]
    h, w, c = img.shape
    color_type = {1: 0, 3: 2, 4: 6}.get(c)
    if color_type is None:
        raise ExportError(f"write_png {path}: need 1, 3 or 4 channels, got {c}")
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, png)


def contact_sheet(images: list[list[np.ndarray]], pad: int = 4) -> np.ndarray:
    """Tile rows of equally sized (H, W, 3) uint8 images into one image, white padding between."""
    if not images or not images[0]:
        raise ExportError("contact_sheet: no images")
    h, w = images[0][0].shape[:2]
    rows, cols = len(images), max(len(r) for r in images)
    out = np.full((rows * h + (rows + 1) * pad, cols * w + (cols + 1) * pad, 3), 255, np.uint8)
    for i, row in enumerate(images):
        for j, im in enumerate(row):
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            out[y:y + h, x:x + w] = im
    return out
