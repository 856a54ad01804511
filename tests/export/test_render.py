"""The numpy software rasteriser: coverage, depth order, barycentrics, watertight edges."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.errors import ExportError
from scantalk.export.render import Renderer, rasterize, vertex_normals
from tests.support.meshes import grid_mesh, icosphere


def test_sphere_covers_the_expected_disc():
    v, f = icosphere(4, 0.1)
    r = Renderer(f, v, size=(128, 128), fill=0.8)
    img = r.render(v)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    bg = img[0, 0]
    covered = np.any(img != bg, axis=-1).mean()
    assert covered == pytest.approx(np.pi * 0.4**2, rel=0.03)
    # lit from the upper left: upper-left of the disc brighter than lower-right
    assert img[40, 40].astype(int).sum() > img[88, 88].astype(int).sum()


def test_nearer_triangle_wins_and_barycentrics_sum_to_one():
    xy = np.array([[10, 10], [90, 10], [10, 90], [20, 20], [100, 20], [20, 100]], np.float32)
    depth = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5], np.float32)  # triangle 1 is nearer
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    pixels, tri, b = rasterize(xy, depth, faces, 128, 128)
    owner = np.full(128 * 128, -1)
    owner[pixels] = tri
    assert owner[30 * 128 + 30] == 1 and owner[12 * 128 + 12] == 0 and owner[5 * 128 + 5] == -1
    np.testing.assert_allclose(b.sum(0), 1.0, atol=1e-5)
    # swap depths: triangle 0 in front
    pixels, tri, _ = rasterize(xy, depth[::-1].copy(), faces, 128, 128)
    owner[:] = -1
    owner[pixels] = tri
    assert owner[30 * 128 + 30] == 0


def test_right_triangle_area_and_barycentric_values():
    xy = np.array([[0, 0], [64, 0], [0, 64]], np.float32)
    pixels, tri, b = rasterize(xy, np.zeros(3, np.float32), np.array([[0, 1, 2]]), 64, 64)
    assert abs(pixels.size - 64 * 64 / 2) <= 64 + 1
    y, x = np.divmod(pixels, 64)
    np.testing.assert_allclose(b[1], (x + 0.5) / 64, atol=1e-4)  # weight of the (64, 0) corner
    np.testing.assert_allclose(b[2], (y + 0.5) / 64, atol=1e-4)


def test_shared_edges_are_watertight():
    v, f = grid_mesh(23, 1.0)
    rng = np.random.default_rng(0)
    v[:, :2] += rng.uniform(-0.01, 0.01, size=(v.shape[0], 2))  # irregular edges
    xy = (v[:, :2] * 100 + 14).astype(np.float32)
    pixels, _, _ = rasterize(xy, np.zeros(len(v), np.float32), f, 128, 128)
    mask = np.zeros(128 * 128, bool)
    mask[pixels] = True
    inner = mask.reshape(128, 128)[20:108, 20:108]
    assert inner.all()


def test_mouth_motion_changes_only_the_mouth_pixels():
    v, f = icosphere(3, 0.1)
    moved = v.copy()
    mouth = (v[:, 1] < -0.05) & (v[:, 2] > 0.05)
    moved[mouth, 1] -= 0.01
    r = Renderer(f, v, size=(96, 96))
    a, b = r.render(v), r.render(moved)
    diff = np.any(a != b, axis=-1)
    ys, _ = np.nonzero(diff)
    assert diff.sum() > 20 and ys.min() > 48  # only the lower half changes


def test_side_view_and_axes():
    v, f = icosphere(2, 0.1)
    r = Renderer(f, v, size=(64, 48), side_view=True)
    assert r.render(v).shape == (48, 128, 3)
    with pytest.raises(ExportError, match="parallel"):
        Renderer(f, v, forward=(0, 1, 0), up=(0, 2, 0))
    with pytest.raises(ExportError, match="size"):
        Renderer(f, v, size=(4, 4))
    with pytest.raises(ExportError, match="shading"):
        Renderer(f, v, shading="toon")


def test_gouraud_and_phong_agree_roughly():
    v, f = icosphere(3, 0.1)
    p = Renderer(f, v, size=(64, 64)).render(v).astype(int)
    g = Renderer(f, v, size=(64, 64), shading="gouraud").render(v).astype(int)
    assert np.abs(p - g).mean() < 6


def test_vertex_normals_point_outwards():
    v, f = icosphere(2, 1.0)
    n = vertex_normals(v, f)
    assert (np.einsum("ij,ij->i", n, v) > 0.98).all()


def test_threaded_rendering_keeps_frame_order():
    from scantalk.export.video import _rendered

    v, f = icosphere(2, 0.1)
    frames = np.stack([v + np.array([0.0, 0.004 * i, 0.0]) for i in range(9)]).astype(np.float32)
    r = Renderer(f, frames[0], size=(48, 48))
    serial = list(_rendered(r, frames, 1))
    threaded = list(_rendered(r, frames, 3))
    assert len(threaded) == 9
    for a, b in zip(serial, threaded):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(serial[0], serial[8])
