"""Headless CPU software renderer (numpy only): z-buffered triangles with Phong shading.

The rasteriser is a vectorised scanline converter: each triangle's clipped pixel bounding box
is split into rows with ``np.repeat``; on every row the exact covered span comes from the three
barycentric edge-function half-planes (evaluated in bounding-box-local float32 coordinates),
and a second ``np.repeat`` emits only the covered pixels. Depth is resolved per pixel with
``np.minimum.at`` on a float32 z-buffer. No Python loop over triangles or pixels. Normals are
interpolated with the barycentric weights and lit per pixel (Lambert diffuse + Blinn-Phong
specular, two-sided; back faces are darkened so the inside of an open mouth reads as such).

Projection is orthographic with a camera fixed from the first frame's bounding box, so the
head does not "breathe" in the video. The front view looks at the face along ``-forward``;
the optional side view looks from the face's left (+right-axis side), at the same scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from scantalk.errors import ExportError

_ARANGE = np.arange(1 << 16, dtype=np.int32)


def _arange(n: int) -> np.ndarray:
    """``np.arange(n, dtype=int32)`` from a cached, growing buffer (read-only view)."""
    global _ARANGE
    if n > _ARANGE.size:
        _ARANGE = np.arange(max(n, 2 * _ARANGE.size), dtype=np.int32)
        _ARANGE.flags.writeable = False
    return _ARANGE[:n]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray,
                   incidence: sp.csr_matrix | None = None) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) int triangles.
        incidence: optional precomputed (V, F) vertex-face incidence (see :func:`incidence_matrix`).

    Returns:
        (V, 3) float32 unit normals (zero vectors for isolated vertices).
    """
    v = np.asarray(vertices, dtype=np.float32)
    tri = v[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    m = incidence if incidence is not None else incidence_matrix(faces, v.shape[0])
    n = np.asarray(m @ fn, dtype=np.float32)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0)


def incidence_matrix(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """(V, F) sparse matrix with a 1 where vertex v is a corner of face f."""
    f = np.asarray(faces, dtype=np.int64)
    rows = f.reshape(-1)
    cols = np.repeat(np.arange(f.shape[0]), 3)
    return sp.csr_matrix((np.ones(rows.size, np.float32), (rows, cols)),
                         shape=(num_vertices, f.shape[0]))


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    n = np.linalg.norm(x)
    if n == 0:
        raise ExportError("camera axes must be non-zero vectors")
    return x / n


def view_rotation(forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 3) world -> camera rotation (rows: screen right, screen up, towards the viewer).

    Args:
        forward: the direction the face looks (the camera sits on this side, looking back).
        up: the face's up direction (orthogonalised against ``forward``).
    """
    z = _unit(forward)
    y = np.asarray(up, dtype=np.float64) - np.dot(up, z) * z
    if np.linalg.norm(y) < 1e-8:
        raise ExportError("the up and forward axes of the video camera must not be parallel")
    y = _unit(y)
    x = np.cross(y, z)
    return np.stack([x, y, z])


@dataclass(frozen=True)
class View:
    """An orthographic view.

    Attributes:
        rotation: (3, 3) world -> camera rows (right, up, towards viewer).
        center: (3,) world point at the image centre.
        scale: pixels per world unit.
        width, height: image size in pixels.
    """

    rotation: np.ndarray
    center: np.ndarray
    scale: float
    width: int
    height: int

    def project(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) world -> ((V, 2) pixel x, y with y down; (V,) depth, smaller = nearer)."""
        c = (np.asarray(vertices, np.float32) - self.center.astype(np.float32)) @ \
            self.rotation.T.astype(np.float32)
        xy = np.empty((c.shape[0], 2), np.float32)
        xy[:, 0] = self.width * 0.5 + self.scale * c[:, 0]
        xy[:, 1] = self.height * 0.5 - self.scale * c[:, 1]
        return xy, -c[:, 2]


def rasterize(xy: np.ndarray, depth: np.ndarray, faces: np.ndarray, width: int,
              height: int, faces_t: np.ndarray | None = None,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Z-buffer rasterisation of triangles (pixel centres at integer + 0.5), vectorised scanlines.

    Every triangle's bounding box is split into rows (``np.repeat`` over triangles); on each
    row the exact covered span is the intersection of the three barycentric half-planes, so
    only covered pixels are generated (a second ``np.repeat`` over rows). Depth is resolved
    with ``np.minimum.at`` on a float32 depth buffer.

    Args:
        xy: (V, 2) float32 pixel coordinates (x right, y down).
        depth: (V,) float32 depth, smaller = nearer.
        faces: (F, 3) int triangles.
        width, height: image size.
        faces_t: optional precomputed ``faces.T`` (3, F) contiguous (saves a copy per call).

    Returns:
        ``pixels`` (P,) int64 flat indices (y * width + x) of covered pixels, ``tri`` (P,) int64
        winning triangle, ``b`` (3, P) float32 barycentric weights of its corners (clipped to
        [0, 1]). Image size is limited to 2**31 pixels (int32 pixel indices).
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((3, 0), np.float32))
    ft = faces_t if faces_t is not None else np.ascontiguousarray(np.asarray(faces).T)
    # (3, F) corner-major layout: every per-triangle op runs on contiguous rows
    tx = np.ascontiguousarray(xy[:, 0]).take(ft)
    ty = np.ascontiguousarray(xy[:, 1]).take(ft)
    x0, x1, x2 = tx
    y0, y1, y2 = ty
    xmin = np.ceil(np.minimum(np.minimum(x0, x1), x2) - 0.5)
    xmax = np.floor(np.maximum(np.maximum(x0, x1), x2) - 0.5)
    ymin = np.ceil(np.minimum(np.minimum(y0, y1), y2) - 0.5)
    ymax = np.floor(np.maximum(np.maximum(y0, y1), y2) - 0.5)
    np.maximum(xmin, 0, out=xmin)
    np.minimum(xmax, width - 1, out=xmax)
    np.maximum(ymin, 0, out=ymin)
    np.minimum(ymax, height - 1, out=ymax)
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    sel = np.flatnonzero((xmax >= xmin) & (ymax >= ymin) & (np.abs(area) > 1e-12))
    if sel.size == 0:
        return empty
    xmin = xmin[sel].astype(np.int32)
    ymin = ymin[sel].astype(np.int32)
    w = xmax[sel].astype(np.int32) - xmin + 1
    h = ymax[sel].astype(np.int32) - ymin + 1
    # bounding-box-local coordinates keep float32 precise
    ox = xmin.astype(np.float32) + 0.5
    oy = ymin.astype(np.float32) + 0.5
    X = tx[:, sel] - ox
    Y = ty[:, sel] - oy
    inv = 1.0 / area[sel]
    z = np.ascontiguousarray(depth).take(ft[:, sel])
    # b0 = a0*dx + c0*dy + d0 (edge v1->v2), b1 = a1*dx + c1*dy + d1 (edge v2->v0)
    a0 = (Y[1] - Y[2]) * inv
    c0 = (X[2] - X[1]) * inv
    d0 = (X[1] * Y[2] - X[2] * Y[1]) * inv
    a1 = (Y[2] - Y[0]) * inv
    c1 = (X[0] - X[2]) * inv
    d1 = (X[2] * Y[0] - X[0] * Y[2]) * inv
    z02 = z[0] - z[2]
    z12 = z[1] - z[2]
    az = a0 * z02 + a1 * z12
    cz = c0 * z02 + c1 * z12
    dz = d0 * z02 + d1 * z12 + z[2]
    hs = h.astype(np.int64)
    ws = w.astype(np.float32)
    tri_f = np.stack([a0, c0, d0, a1, c1, d1, az, cz, dz, ws - 1]).astype(np.float32)
    tri_start = np.cumsum(hs) - hs
    # --- rows: one per (triangle, pixel row of its box); gathers beat np.repeat of 2-D blocks
    row_tri = np.repeat(np.arange(sel.size, dtype=np.int32), hs)
    rf = tri_f.take(row_tri, axis=1)
    dyi = np.arange(row_tri.size, dtype=np.int64) - tri_start[row_tri]
    dy = dyi.astype(np.float32)
    ra0, ra1 = rf[0], rf[3]
    re0 = rf[1] * dy + rf[2]
    re1 = rf[4] * dy + rf[5]
    ra2 = -ra0 - ra1
    re2 = 1.0 - re0 - re1
    eps = np.float32(1e-5)
    lo = np.zeros_like(dy)
    hi = rf[9].copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        for a, e in ((ra0, re0), (ra1, re1), (ra2, re2)):
            bound = (-eps - e) / a  # b = a*dx + e >= -eps
            np.maximum(lo, np.where(a > 0, bound, -np.inf), out=lo)
            np.minimum(hi, np.where(a < 0, bound, np.inf), out=hi)
            hi[(a == 0) & (e < -eps)] = -1.0
    lo = np.ceil(lo)
    hi = np.floor(hi)
    cnt = np.maximum(hi - lo + 1, 0).astype(np.int64)
    n = int(cnt.sum())
    if n == 0:
        return empty
    # --- pixels: one per covered (row, x)
    base = np.stack([xmin.astype(np.int64) + ymin.astype(np.int64) * width, sel])
    rbase = base.take(row_tri, axis=1)
    rowpix = rbase[0] + dyi * width + lo.astype(np.int64)
    pstart = (np.cumsum(cnt) - cnt).astype(np.int32)
    pix_row = np.repeat(_arange(cnt.size), cnt)
    pz = np.stack([rf[6], rf[6] * lo + rf[7] * dy + rf[8]]).take(pix_row, axis=1)
    k = _arange(n) - pstart.take(pix_row)
    kf = k.astype(np.float32)
    zc = pz[0] * kf + pz[1]
    pix = (rowpix.astype(np.int32) - pstart).take(pix_row) + _arange(n)
    # depth test: nearest depth per pixel, then one candidate at that depth per pixel (ties
    # happen only on shared edges, where either triangle is a correct answer)
    zbuf = np.full(width * height, np.inf, dtype=np.float32)
    np.minimum.at(zbuf, pix, zc)
    front = np.flatnonzero(zc == zbuf.take(pix))
    owner = np.empty(width * height, dtype=np.int32)
    owner[pix.take(front)] = front
    pixels = np.flatnonzero(zbuf != np.inf)
    win = owner.take(pixels)
    kw = kf[win]
    wrow = pix_row[win]
    bw0 = ra0[wrow] * kw + (re0 + ra0 * lo)[wrow]
    bw1 = ra1[wrow] * kw + (re1 + ra1 * lo)[wrow]
    b = np.stack([bw0, bw1, 1.0 - bw0 - bw1])
    np.clip(b, 0.0, 1.0, out=b)
    return pixels, rbase[1, wrow], b


@dataclass
class Renderer:
    """Renders frames of one mesh animation (fixed camera, fixed topology).

    Args:
        faces: (F, 3) triangles.
        first_frame: (V, 3) positions that fix the camera (bounding box of frame 0).
        size: (width, height) of each view in pixels (made even for H.264).
        side_view: render a side (profile) view right of the front view.
        forward, up: the face's forward (looking) and up directions in the input frame
            (defaults: +z and +y, the VOCA / FLAME frame).
        color: RGB in [0, 1] of the surface; background: RGB in [0, 1].
        fill: fraction of the view the first frame's largest extent fills.
        shading: ``"phong"`` (per-pixel normals, Blinn-Phong) or ``"gouraud"`` (per-vertex
            lighting interpolated; a little faster).
    """

    faces: np.ndarray
    first_frame: np.ndarray
    size: tuple[int, int] = (512, 512)
    side_view: bool = False
    forward: tuple[float, float, float] = (0.0, 0.0, 1.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    color: tuple[float, float, float] = (0.78, 0.72, 0.68)
    background: tuple[float, float, float] = (0.16, 0.17, 0.19)
    fill: float = 0.85
    shading: str = "phong"
    focus: tuple[tuple[float, float, float], float] | None = None  # (centre, radius): frame only these

    def __post_init__(self) -> None:
        w, h = int(self.size[0]), int(self.size[1])
        if w < 16 or h < 16 or w > 8192 or h > 8192:
            raise ExportError(f"video size must be within 16..8192 pixels, got {w}x{h}")
        self.width, self.height = w + (w % 2), h + (h % 2)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        if self.shading not in ("phong", "gouraud"):
            raise ExportError(f"shading must be 'phong' or 'gouraud', got {self.shading!r}")
        self._faces_t = np.ascontiguousarray(self.faces.T)  # (3, F) intp: take() needs no cast
        v0 = np.asarray(self.first_frame, dtype=np.float64)
        self._incidence = incidence_matrix(self.faces, v0.shape[0])
        front = view_rotation(np.asarray(self.forward, float), np.asarray(self.up, float))
        side = view_rotation(front[0], front[1])  # camera on the face's screen-right axis
        rots = [front, side] if self.side_view else [front]
        used = np.unique(self.faces)
        pts = v0[used] if used.size else v0
        if self.focus is not None:
            near = np.linalg.norm(pts - np.asarray(self.focus[0], float), axis=1) <= float(self.focus[1])
            pts = pts[near] if near.sum() >= 3 else pts
        lo, hi = pts.min(0), pts.max(0)
        center = (lo + hi) / 2
        extent = 0.0
        for r in rots:
            c = (pts - center) @ r.T
            extent = max(extent, float((c[:, 0].max() - c[:, 0].min()) / self.width),
                         float((c[:, 1].max() - c[:, 1].min()) / self.height))
        scale = self.fill / extent if extent > 0 else 1.0
        self.views = [View(r, center, scale, self.width, self.height) for r in rots]
        light = np.array([-0.35, 0.45, 1.0])
        self._light = (light / np.linalg.norm(light)).astype(np.float32)
        half = self._light + np.array([0, 0, 1], np.float32)
        self._half = (half / np.linalg.norm(half)).astype(np.float32)
        self._color = np.asarray(self.color, np.float32)
        bg = (np.asarray(self.background, np.float32) * 255 + 0.5).astype(np.uint8)
        self._bg_image = np.empty((self.height * self.width, 3), np.uint8)
        self._bg_image[:] = bg

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """(height, width, 3) of a rendered frame (all views side by side)."""
        return self.height, self.width * len(self.views), 3

    def render_view(self, vertices: np.ndarray, normals: np.ndarray, view: View) -> np.ndarray:
        """(H, W, 3) uint8 image of one view. ``vertices``/``normals`` (V, 3)."""
        xy, depth = view.project(vertices)
        pixels, tri, b = rasterize(xy, depth, self.faces, view.width, view.height,
                                   self._faces_t)
        img = self._bg_image.copy()
        if pixels.size:
            corners = self._faces_t.take(tri, axis=1)  # (3, P)
            ncam = np.ascontiguousarray((normals @ view.rotation.T.astype(np.float32)).T)  # (3, V)
            if self.shading == "phong":  # per-pixel normals
                n = [c.take(corners[0]) * b[0] + c.take(corners[1]) * b[1]
                     + c.take(corners[2]) * b[2] for c in ncam]
                inv = 1.0 / np.sqrt(np.maximum(n[0] * n[0] + n[1] * n[1] + n[2] * n[2], 1e-24))
                nz = n[2] * inv
                facing = nz >= 0
                sign = np.where(facing, inv, -inv)
                ndl = (n[0] * self._light[0] + n[1] * self._light[1] + n[2] * self._light[2]) * sign
                ndh = (n[0] * self._half[0] + n[1] * self._half[1] + n[2] * self._half[2]) * sign
                diff = np.clip(ndl, 0.0, 1.0)
                spec = np.clip(ndh, 0.0, 1.0)
            else:  # gouraud: light the vertices, interpolate the intensities
                nz = ncam[2]
                sign = np.where(nz >= 0, 1.0, -1.0).astype(np.float32)
                dl = np.clip((self._light @ ncam) * sign, 0.0, 1.0)
                dh = np.clip((self._half @ ncam) * sign, 0.0, 1.0)
                diff = (dl.take(corners[0]) * b[0] + dl.take(corners[1]) * b[1]
                        + dl.take(corners[2]) * b[2])
                spec = (dh.take(corners[0]) * b[0] + dh.take(corners[1]) * b[1]
                        + dh.take(corners[2]) * b[2])
                facing = self._front_facing(xy, tri)
            for _ in range(5):  # spec ** 32
                spec = spec * spec
            shade = np.float32(0.18) + np.float32(0.78) * diff
            shade = np.where(facing, shade, shade * np.float32(0.45))
            spec = np.where(facing, np.float32(0.25) * spec, 0.0)
            rgb = shade[:, None] * self._color + spec[:, None]
            np.clip(rgb, 0.0, 1.0, out=rgb)
            img[pixels] = (rgb * np.float32(255.0) + np.float32(0.5)).astype(np.uint8)
        return img.reshape(view.height, view.width, 3)

    def _front_facing(self, xy: np.ndarray, tri: np.ndarray) -> np.ndarray:
        # screen y points down: a counter-clockwise (front-facing) triangle has negative area
        p = xy[self.faces[tri]]
        area = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
        return area <= 0

    def render(self, vertices: np.ndarray) -> np.ndarray:
        """Render one frame: (V, 3) positions -> (H, W * views, 3) uint8 RGB."""
        v = np.asarray(vertices, np.float32)
        normals = vertex_normals(v, self.faces, self._incidence)
        imgs = [self.render_view(v, normals, view) for view in self.views]
        return imgs[0] if len(imgs) == 1 else np.concatenate(imgs, axis=1)
