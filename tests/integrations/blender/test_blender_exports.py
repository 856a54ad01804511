"""Every export format opened with Blender's OWN importers (headless bpy), compared with the npz.

Blender is z-up; importers that follow the y-up convention of the format (glTF always; OBJ and
USD from their defaults / the stage's upAxis) convert (x, y, z) -> (x, -z, y), either in the mesh
data (glTF, OBJ) or as an object rotation (USD): we compare WORLD-space evaluated vertices with
the npz under that conversion. Vertex order is kept by every importer here (checked, not assumed:
the comparison is index by index).

Tolerances (metres, on a ~0.2 m head):
  PC2, MDD, PLY (binary), USD: float32 storage, 1e-6;  OBJ: 9 significant digits, 1e-6;
  glTF/GLB: the writer's PCA bound (``info['error_bound']``, 3e-4 x the bounding-box diagonal)
  plus float32 slack.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from scantalk.animation import Animation
from scantalk.data.synthetic.head import procedural_head
from scantalk.export import read_gltf_animation, read_npz, write_animation

pytestmark = pytest.mark.blender

FPS = 25.0
T = 12
FRAMES = (0, 5, T - 1)  # our frame indices checked in Blender
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
EXACT = 1e-6


@pytest.fixture(scope="module")
def animation(tmp_path_factory):
    """A small talking-like animation of the procedural head, saved as the reference npz."""
    head = procedural_head(resolution=600)
    t = np.arange(T, dtype=np.float64)[:, None, None] / FPS
    v0 = head.vertices[None]
    # smooth, frame-varying motion of every vertex (jaw-like drop + a sideways wave), metres
    disp = 0.004 * np.sin(2 * np.pi * 3 * t) * np.array([0.2, -1.0, 0.3]) * (v0[..., 1:2] < 0)
    disp = disp + 0.002 * np.sin(2 * np.pi * 2 * t + 20 * v0[..., 0:1])
    verts = (v0 + disp).astype(np.float32)
    root = tmp_path_factory.mktemp("blender_exports")
    write_animation(root / "ref.npz", Animation.checked(verts, head.faces, FPS))
    ref = read_npz(root / "ref.npz")
    return root, ref


def _mesh_objects(bpy):
    return [o for o in bpy.data.objects if o.type == "MESH"]


def _world(bpy, obj, blender_frame):
    from scantalk.integrations.blender.meshdata import evaluated_world_vertices

    return evaluated_world_vertices(obj, blender_frame)


def _mesh_cache_object(bpy, ref, path, cache_format):
    """A mesh with the npz's faces and frame-0 vertices, deformed by a Mesh Cache modifier."""
    mesh = bpy.data.meshes.new("face")
    mesh.from_pydata(ref.vertices[0].tolist(), [], ref.faces.tolist())
    obj = bpy.data.objects.new("face", mesh)
    bpy.context.scene.collection.objects.link(obj)
    mod = obj.modifiers.new("cache", "MESH_CACHE")
    mod.cache_format = cache_format
    mod.filepath = str(path)
    return obj, mod


def test_pc2_through_mesh_cache_modifier(bpy, animation):
    root, ref = animation
    path = write_animation(root / "a.pc2", ref, overwrite=True).path
    obj, mod = _mesh_cache_object(bpy, ref, path, "PC2")
    mod.frame_start = 1.0  # scene frame 1 plays the cache's first sample
    for f in FRAMES:
        got = _world(bpy, obj, f + 1)
        np.testing.assert_allclose(got, ref.vertices[f], atol=EXACT)
    # past the last sample the modifier holds the last frame: the cache has exactly T frames
    np.testing.assert_allclose(_world(bpy, obj, T + 5), ref.vertices[T - 1], atol=EXACT)


@pytest.mark.parametrize("scene_fps", [int(FPS), 2 * int(FPS)])
def test_mdd_through_mesh_cache_modifier_in_seconds(bpy, animation, scene_fps):
    """MDD stores per-frame times: read in TIME mode they must land on the right scene frames at
    any scene fps (at twice our fps, scene frame 2f + 1 shows our frame f)."""
    root, ref = animation
    path = write_animation(root / "a.mdd", ref, overwrite=True).path
    bpy.context.scene.render.fps = scene_fps
    obj, mod = _mesh_cache_object(bpy, ref, path, "MDD")
    mod.time_mode = "TIME"
    mod.frame_start = 1.0 / scene_fps  # in TIME mode the offset is in seconds: frame 1 = t 0
    step = scene_fps // int(FPS)
    for f in FRAMES:
        np.testing.assert_allclose(_world(bpy, obj, step * f + 1), ref.vertices[f], atol=EXACT)
    np.testing.assert_allclose(_world(bpy, obj, step * T + 5), ref.vertices[T - 1], atol=EXACT)


@pytest.mark.parametrize("ext", [".glb", ".gltf"])
def test_gltf_through_blender_importer(bpy, animation, ext):
    root, ref = animation
    res = write_animation(root / f"a{ext}", ref, overwrite=True)
    tol = res.info["error_bound"] + 1e-6
    bpy.context.scene.render.fps = int(FPS)  # the importer maps seconds to frames at this fps
    assert bpy.ops.import_scene.gltf(filepath=str(res.path)) == {"FINISHED"}
    (obj,) = _mesh_objects(bpy)
    assert len(obj.data.vertices) == ref.vertices.shape[1]
    keys = obj.data.shape_keys
    assert keys is not None and len(keys.key_blocks) - 1 == res.info["targets"]
    action = keys.animation_data.action
    start, end = (int(round(x)) for x in action.frame_range)
    # one key per frame; the importer puts time 0 s on frame 0 (seconds x the scene fps)
    assert (start, end) == (0, T - 1)
    for f in FRAMES:
        got = _world(bpy, obj, f)
        err = np.linalg.norm(got - ref.vertices[f] @ Y_UP_TO_Z_UP.T, axis=1).max()
        assert err <= tol, f"frame {f}: {err:.3g} m > {tol:.3g} m"


def test_usd_through_blender_importer(bpy, animation):
    root, ref = animation
    path = write_animation(root / "a.usdc", ref, overwrite=True).path
    assert bpy.ops.wm.usd_import(filepath=str(path)) == {"FINISHED"}
    (obj,) = _mesh_objects(bpy)
    scene = bpy.context.scene
    # the importer sets the frame range from the stage (time codes 0..T-1 = frames 0..T-1)
    assert (scene.frame_start, scene.frame_end) == (0, T - 1)
    assert len(obj.data.vertices) == ref.vertices.shape[1]
    for f in FRAMES:
        got = _world(bpy, obj, f)
        np.testing.assert_allclose(got, ref.vertices[f] @ Y_UP_TO_Z_UP.T, atol=EXACT)
    from pxr import (
        Usd,  # fps is stage metadata, which Blender's importer does not apply
    )

    assert Usd.Stage.Open(str(path)).GetTimeCodesPerSecond() == FPS


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_mesh_sequence_through_blender_importers(bpy, animation, fmt):
    root, ref = animation
    res = write_animation(root / f"seq_{fmt}", ref, format=fmt,
                          overwrite=True)
    meta = json.loads((res.path / "sequence.json").read_text())
    frames = sorted(res.path.glob(f"*.{fmt}"))
    assert len(frames) == T and float(meta["fps"]) == FPS
    for f in FRAMES:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        if fmt == "obj":  # default axes: file y-up -> Blender z-up
            assert bpy.ops.wm.obj_import(filepath=str(frames[f])) == {"FINISHED"}
            expected = ref.vertices[f] @ Y_UP_TO_Z_UP.T
        else:  # the PLY importer's defaults keep the file's axes
            assert bpy.ops.wm.ply_import(filepath=str(frames[f])) == {"FINISHED"}
            expected = ref.vertices[f]
        (obj,) = _mesh_objects(bpy)
        assert len(obj.data.polygons) == ref.faces.shape[0]
        np.testing.assert_allclose(_world(bpy, obj, 1), expected, atol=EXACT)


def test_gltf_exported_by_blender_reads_back(bpy, animation):
    """Import our GLB, export it again with Blender's glTF exporter, re-read with our reader."""
    root, ref = animation
    res = write_animation(root / "in.glb", ref, overwrite=True)
    tol = res.info["error_bound"] + 1e-5
    bpy.context.scene.render.fps = int(FPS)
    bpy.ops.import_scene.gltf(filepath=str(res.path))
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 0, T - 1  # the imported keys
    out = root / "from_blender.glb"
    assert bpy.ops.export_scene.gltf(filepath=str(out), export_format="GLB",
                                     export_animations=True, export_morph=True,
                                     export_normals=False, export_apply=False) == {"FINISHED"}
    verts, _, times = read_gltf_animation(out)
    assert verts.shape[1] == ref.vertices.shape[1], "Blender's exporter split or merged vertices"
    frames = np.rint(times * FPS).astype(int)
    assert frames[0] == 0 and frames[-1] == T - 1
    idx = np.searchsorted(frames, list(FRAMES))
    err = np.linalg.norm(verts[idx] - ref.vertices[list(FRAMES)], axis=2).max()
    assert err <= tol, f"{err:.3g} m > {tol:.3g} m"
