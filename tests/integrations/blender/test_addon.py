"""The Blender add-on in headless bpy: installed from the zip `scantalk blender-addon` writes,
enabled, and run on a face object; vertices checked against `scantalk animate`'s npz.

The face object is the procedural head (`scantalk head`) in Blender's axes (z up, looking -y)
under a non-trivial object transform (moved, rotated, scaled): its WORLD-space vertices equal
those of ``head_blender.ply`` (the same head, z up), so the add-on's result in world space must
equal ``scantalk animate head_blender.ply --up +z --forward -y``'s npz.

Tolerances: MESH_CACHE (PC2, float32, through the object transform) 2e-5 m; SHAPE_KEYS the
glTF writer's PCA bound (3e-4 x the bounding-box diagonal) + 2e-5 m.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from scantalk.cli import main as cli_main
from scantalk.cli.blender_addon import ADDON_MODULE, write_addon_zip
from scantalk.data.tts import espeak_available, synthesize
from scantalk.export import read_npz

pytestmark = [pytest.mark.blender, pytest.mark.slow,
              pytest.mark.skipif(not espeak_available(), reason="needs espeak-ng (--text)")]

FPS = 25.0
TEXT = "Put the map back."
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The head (PLY), a wav, the add-on zip and the CLI's reference npz for text and for wav."""
    import soundfile as sf

    from scantalk.geometry.io import read_mesh, write_mesh
    from scantalk.geometry.mesh import Mesh

    root = tmp_path_factory.mktemp("addon")
    head = root / "head.ply"
    assert cli_main(["head", str(head), "--resolution", "1200"]) == 0
    y_up = read_mesh(head)
    head_blender = root / "head_blender.ply"
    write_mesh(head_blender, Mesh(y_up.vertices @ Y_UP_TO_Z_UP.T, y_up.faces))
    wav = root / "speech.wav"
    utt = synthesize("Who knew? Bob did.")
    sf.write(str(wav), utt.audio, utt.sample_rate)
    for name, src in (("text", ["--text", TEXT]), ("wav", [str(wav)])):
        argv = ["animate", str(head_blender), *src, "-o", str(root / f"ref_{name}.npz"), "--fps", str(FPS),
                "--up=+z", "--forward=-y", "-q"]
        assert cli_main(argv) == 0
    zip_path = write_addon_zip(root / "scantalk_blender.zip")
    return {"root": root, "head": head, "head_blender": head_blender, "wav": wav, "zip": zip_path,
            "ref_text": read_npz(root / "ref_text.npz"), "ref_wav": read_npz(root / "ref_wav.npz")}


@pytest.fixture
def addon(bpy, files):
    """Blender with the add-on installed from the zip and enabled."""
    assert bpy.ops.preferences.addon_install(filepath=str(files["zip"]), overwrite=True) == {"FINISHED"}
    assert bpy.ops.preferences.addon_enable(module=ADDON_MODULE) == {"FINISHED"}
    assert hasattr(bpy.ops.scantalk, "animate") and ADDON_MODULE in bpy.context.preferences.addons
    yield bpy
    bpy.ops.preferences.addon_disable(module=ADDON_MODULE)


def _face_object(bpy, files, *, quads: bool = False, path=None):
    """The head (or the mesh file ``path``, already in Blender axes) under a moved / rotated /
    scaled object transform; active."""
    from mathutils import Euler, Matrix, Vector

    from scantalk.geometry.io import read_mesh

    mesh = read_mesh(path or files["head_blender"])
    world = mesh.vertices
    m = Matrix.LocRotScale(Vector((0.3, -0.2, 0.1)), Euler((0.0, 0.2, 0.5)), Vector((1.5, 1.5, 1.5)))
    inv = np.array(m.inverted(), dtype=np.float64)
    local = world @ inv[:3, :3].T + inv[:3, 3]
    me = bpy.data.meshes.new("face")
    me.from_pydata(local.tolist(), [], mesh.faces.tolist())
    obj = bpy.data.objects.new("face", me)
    bpy.context.scene.collection.objects.link(obj)
    obj.matrix_world = m
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    if quads:
        import bmesh

        bm = bmesh.new()
        bm.from_mesh(me)
        bmesh.ops.join_triangles(bm, faces=bm.faces, angle_face_threshold=0.5, angle_shape_threshold=0.5)
        bm.to_mesh(me)
        bm.free()
    return obj


def _world(obj, frame):
    from scantalk.integrations.blender.meshdata import evaluated_world_vertices

    return evaluated_world_vertices(obj, frame)


def _check_scene(bpy, frames):
    scene = bpy.context.scene
    assert scene.render.fps / scene.render.fps_base == pytest.approx(FPS)
    assert (scene.frame_start, scene.frame_end) == (1, frames)
    strips = list(scene.sequence_editor.strips)
    assert len(strips) == 1 and strips[0].type == "SOUND" and strips[0].frame_start == 1


def _diag(v):
    return float(np.linalg.norm(v.max(0) - v.min(0)))


def test_text_as_shape_keys_matches_cli(addon, files):
    bpy = addon
    ref = files["ref_text"]
    obj = _face_object(bpy, files)
    assert bpy.ops.scantalk.animate(text=TEXT, fps=FPS, apply_as="SHAPE_KEYS") == {"FINISHED"}
    t = ref.vertices.shape[0]
    _check_scene(bpy, t)
    keys = [k.name for k in obj.data.shape_keys.key_blocks]
    assert keys[0] == "Basis" and keys[1] == "scantalk_offset" and keys[2].startswith("scantalk_pca_")
    tol = 3e-4 * _diag(ref.vertices[0]) + 2e-5
    for f in (0, t // 2, t - 1):
        err = np.linalg.norm(_world(obj, f + 1) - ref.vertices[f], axis=1).max()
        assert err <= tol, f"frame {f}: {err:.3g} m > {tol:.3g} m"
    assert len(obj.data.vertices) == ref.vertices.shape[1]  # vertex order and count kept


def test_wav_as_mesh_cache_matches_cli(addon, files):
    bpy = addon
    ref = files["ref_wav"]
    obj = _face_object(bpy, files)
    assert bpy.ops.scantalk.animate(audio_path=str(files["wav"]), fps=FPS,
                                    apply_as="MESH_CACHE") == {"FINISHED"}
    t = ref.vertices.shape[0]
    _check_scene(bpy, t)
    assert obj.modifiers[0].type == "MESH_CACHE" and obj.data.shape_keys is None
    for f in (0, t // 2, t - 1):
        np.testing.assert_allclose(_world(obj, f + 1), ref.vertices[f], atol=2e-5)


def test_rig_keyframes_the_users_own_shape_keys(addon, files):
    """apply_as='RIG': the object's ARKit-named shape keys (the procedural ARKit rig) are keyed."""
    from scantalk.data.synthetic.arkit import ArkitRig
    from scantalk.geometry.io import read_mesh

    bpy = addon
    obj = _face_object(bpy, files)
    rig = ArkitRig.procedural(read_mesh(files["head"]))
    m = np.array(obj.matrix_world, dtype=np.float64)
    to_local = np.linalg.inv(m)[:3, :3]
    obj.shape_key_add(name="Basis", from_mix=False)
    for name, delta in zip(rig.names, rig.deltas):
        kb = obj.shape_key_add(name=name, from_mix=False)
        co = np.empty(len(obj.data.vertices) * 3, np.float32)
        kb.data.foreach_get("co", co)
        kb.data.foreach_set("co", (co.reshape(-1, 3) + (delta @ Y_UP_TO_Z_UP.T) @ to_local.T)
                            .astype(np.float32).ravel())
    assert bpy.ops.scantalk.animate(audio_path=str(files["wav"]), fps=FPS, apply_as="RIG") == {"FINISHED"}
    keys = obj.data.shape_keys
    assert [k.name for k in keys.key_blocks] == ["Basis", *rig.names]  # nothing added, nothing lost
    t = files["ref_wav"].vertices.shape[0]
    curves = {fc.data_path: fc for fc in keys.animation_data.action.fcurves}
    values = np.array([[curves[f'key_blocks["{n}"].value'].evaluate(f) for n in rig.names]
                       for f in range(1, t + 1)])
    assert values.min() >= 0.0 and values.max() <= 1.0
    jaw = values[:, rig.names.index("jawOpen")]
    assert jaw.max() > 0.05 and jaw.std() > 0.01, "jawOpen should move with the speech"


def test_ngons_and_existing_shape_keys_are_kept(addon, files):
    bpy = addon
    obj = _face_object(bpy, files, quads=True)
    polys = len(obj.data.polygons)
    assert any(len(p.vertices) == 4 for p in obj.data.polygons)
    obj.shape_key_add(name="Basis", from_mix=False)
    smile = obj.shape_key_add(name="Smile", from_mix=False)
    smile.data[0].co.z += 0.01
    before = np.array([d.co[:] for d in smile.data])
    assert bpy.ops.scantalk.animate(text=TEXT, fps=FPS) == {"FINISHED"}
    names = [k.name for k in obj.data.shape_keys.key_blocks]
    assert names[:2] == ["Basis", "Smile"] and any(n.startswith("scantalk_pca_") for n in names)
    np.testing.assert_array_equal(np.array([d.co[:] for d in obj.data.shape_keys.key_blocks["Smile"].data]),
                                  before)
    assert len(obj.data.polygons) == polys  # the user's faces, not the triangulation
    # a second run replaces our keys, never theirs
    # ... and starts from the user's face, not from the frame of the first animation the scene shows
    bpy.context.scene.frame_set(12)
    assert bpy.ops.scantalk.animate(text=TEXT, fps=FPS) == {"FINISHED"}
    assert [k.name for k in obj.data.shape_keys.key_blocks] == names


def test_refusals_leave_the_object_untouched(addon, files):
    bpy = addon
    with pytest.raises(RuntimeError, match="no active object"):
        bpy.ops.scantalk.animate(text=TEXT)
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.view_layer.objects.active = cam
    with pytest.raises(RuntimeError, match="not a mesh"):
        bpy.ops.scantalk.animate(text=TEXT)
    obj = _face_object(bpy, files)
    with pytest.raises(RuntimeError, match="audio file or a text"):
        bpy.ops.scantalk.animate()
    sub = obj.modifiers.new("subsurf", "SUBSURF")
    with pytest.raises(RuntimeError, match="change the vertex count"):
        bpy.ops.scantalk.animate(text=TEXT)
    obj.modifiers.remove(sub)
    bpy.ops.object.mode_set(mode="EDIT")
    with pytest.raises(RuntimeError, match="edit mode"):
        bpy.ops.scantalk.animate(text=TEXT)
    bpy.ops.object.mode_set(mode="OBJECT")
    with pytest.raises(RuntimeError, match="no shape keys"):
        bpy.ops.scantalk.animate(text=TEXT, apply_as="RIG")
    with pytest.raises(RuntimeError, match="not saved"):
        bpy.ops.scantalk.animate(audio_path="//speech.wav")
    # a failing run (missing audio file): reported in Blender, the object untouched
    with pytest.raises(RuntimeError, match="scantalk: .*no_such.wav"):
        bpy.ops.scantalk.animate(audio_path=str(files["root"] / "no_such.wav"))
    assert obj.data.shape_keys is None and len(obj.modifiers) == 0
    se = bpy.context.scene.sequence_editor
    assert se is None or len(se.strips) == 0


def test_linked_library_object_is_refused(addon, files, tmp_path):
    bpy = addon
    _face_object(bpy, files)
    lib = tmp_path / "lib.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(lib))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_enable(module=ADDON_MODULE)
    with bpy.data.libraries.load(str(lib), link=True) as (_, dst):
        dst.objects = ["face"]
    obj = dst.objects[0]
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    with pytest.raises(RuntimeError, match="linked from a library"):
        bpy.ops.scantalk.animate(text=TEXT)


def test_subprocess_runner_in_the_users_install(addon, files):
    """No scantalk in Blender: the add-on runs the install's Python (here: this interpreter)."""
    bpy = addon
    prefs = bpy.context.preferences.addons[ADDON_MODULE].preferences
    prefs.runner, prefs.python_path = "SUBPROCESS", sys.executable
    ref = files["ref_wav"]
    obj = _face_object(bpy, files)
    assert bpy.ops.scantalk.animate(audio_path=str(files["wav"]), fps=FPS,
                                    apply_as="MESH_CACHE") == {"FINISHED"}
    t = ref.vertices.shape[0]
    np.testing.assert_allclose(_world(obj, t), ref.vertices[t - 1], atol=2e-5)
    prefs.python_path = str(files["root"] / "no_python")
    with pytest.raises(RuntimeError, match="scantalk is not installed"):
        bpy.ops.scantalk.animate(audio_path=str(files["wav"]))


@pytest.mark.shared
@pytest.mark.parametrize("relative, source, apply_as", [
    ("data/meshes/flame/FLAME_sample.ply", "text", "SHAPE_KEYS"),
    ("data/meshes/scans/head_scan_47k.obj", "wav", "MESH_CACHE"),
])
def test_real_faces_match_cli(addon, files, shared_file, tmp_path, relative, source, apply_as):
    """FLAME_sample from text and the raw 47k head scan (holes, debris, unreferenced vertices)
    from a wav, against `scantalk animate`'s npz of the same mesh in Blender axes."""
    from scantalk.geometry.io import read_mesh, write_mesh
    from scantalk.geometry.mesh import Mesh

    bpy = addon
    mesh = read_mesh(shared_file(relative))
    blender_ply = tmp_path / "face_blender.ply"
    write_mesh(blender_ply, Mesh(mesh.vertices @ Y_UP_TO_Z_UP.T, mesh.faces))
    audio = ["--text", TEXT] if source == "text" else [str(files["wav"])]
    assert cli_main(["animate", str(blender_ply), *audio, "-o", str(tmp_path / "ref.npz"), "--fps", str(FPS),
                     "--up=+z", "--forward=-y", "-q"]) == 0
    ref = read_npz(tmp_path / "ref.npz")
    obj = _face_object(bpy, files, path=blender_ply)
    kwargs = {"text": TEXT} if source == "text" else {"audio_path": str(files["wav"])}
    assert bpy.ops.scantalk.animate(fps=FPS, apply_as=apply_as, **kwargs) == {"FINISHED"}
    t = ref.vertices.shape[0]
    _check_scene(bpy, t)
    tol = (3e-4 * _diag(ref.vertices[0]) if apply_as == "SHAPE_KEYS" else 0.0) + 2e-5
    for f in (0, t // 2, t - 1):
        err = np.linalg.norm(_world(obj, f + 1) - ref.vertices[f], axis=1).max()
        assert err <= tol, f"frame {f}: {err:.3g} m > {tol:.3g} m"
