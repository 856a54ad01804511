"""Building job requests from a Blender object and applying results to it (bpy side).

Checks (:func:`refusal`): a mesh object, not in edit mode, not linked library data, and no
modifier that changes the vertex count. Results keep the object's own vertex order and
transform: the pipeline's displacements (world space) come back in the object's local space and
are added to the mesh's own vertices. Nothing is changed on the object before a job succeeds.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import bpy
import numpy as np

from .meshdata import evaluated_mesh, local_vertices, scene_unit_scale

#: prefix of every shape key and modifier the add-on creates (re-runs replace only these)
PREFIX = "scantalk"


def refusal(context: bpy.types.Context, obj: bpy.types.Object | None, apply_as: str) -> str | None:
    """Why the operator cannot run on ``obj`` (one line), or None."""
    if obj is None:
        return "no active object: select a face mesh"
    if obj.type != "MESH":
        return f"'{obj.name}' is a {obj.type.lower()}, not a mesh: select a face mesh"
    if obj.mode == "EDIT":
        return f"'{obj.name}' is in edit mode: switch to object mode first"
    if obj.library is not None or obj.data.library is not None or obj.override_library is not None:
        return f"'{obj.name}' is linked from a library (read-only): make it local first"
    dg = context.evaluated_depsgraph_get()
    ev_verts, _ = evaluated_mesh(obj, dg)
    if ev_verts.shape[0] != len(obj.data.vertices):
        mods = ", ".join(m.name for m in obj.modifiers if m.show_viewport) or "modifiers"
        return (f"'{obj.name}': its modifiers ({mods}) change the vertex count "
                f"({len(obj.data.vertices)} -> {ev_verts.shape[0]}): apply or disable them")
    if len(obj.data.vertices) < 20:
        return f"'{obj.name}' has only {len(obj.data.vertices)} vertices: not a face mesh"
    if apply_as == "RIG":
        keys = obj.data.shape_keys
        if keys is None or len([k for k in keys.key_blocks[1:] if not k.name.startswith(PREFIX)]) == 0:
            return f"'{obj.name}' has no shape keys of its own to drive (apply_as='RIG' needs a rig)"
    return None


def output_dir(obj: bpy.types.Object) -> tuple[Path, bool]:
    """Where the add-on writes files for ``obj``: ``//scantalk/`` next to a saved .blend
    (relative paths stored), else a temporary folder (absolute paths; second value False)."""
    if bpy.data.filepath:
        return Path(bpy.path.abspath("//scantalk")), True
    return Path(tempfile.gettempdir()) / "scantalk_blender", False


def safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "face"


def rig_shape_keys(obj: bpy.types.Object) -> tuple[list[str], np.ndarray]:
    """The object's own shape keys (not ours, not the basis): names and (K, V, 3) local deltas
    from the basis."""
    keys = obj.data.shape_keys
    basis = local_co(keys.key_blocks[0])
    names, deltas = [], []
    for kb in keys.key_blocks[1:]:
        if kb.name.startswith(PREFIX):
            continue
        names.append(kb.name)
        deltas.append(local_co(kb) - local_co(kb.relative_key) if kb.relative_key != kb else local_co(kb) - basis)
    return names, np.stack(deltas)


def local_co(key_block: bpy.types.ShapeKey) -> np.ndarray:
    co = np.empty(len(key_block.data) * 3, dtype=np.float32)
    key_block.data.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


@contextmanager
def _without_our_animation(obj: bpy.types.Object) -> Iterator[None]:
    """Mute our shape keys and cache modifier while the rest pose is read: a second run must start
    from the user's face, not from the frame of the previous animation the scene shows."""
    keys = obj.data.shape_keys
    muted = [kb for kb in (keys.key_blocks if keys else []) if kb.name.startswith(PREFIX) and not kb.mute]
    hidden = [m for m in obj.modifiers if m.name.startswith(PREFIX) and m.show_viewport]
    for kb in muted:
        kb.mute = True
    for m in hidden:
        m.show_viewport = False
    try:
        yield
    finally:
        for kb in muted:
            kb.mute = False
        for m in hidden:
            m.show_viewport = True


def build_request(context: bpy.types.Context, obj: bpy.types.Object, *, audio_path: str, text: str,
                  fps: float, apply_as: str, voice: str = "") -> dict[str, Any]:
    """The job request for ``obj`` (see :mod:`.job`): its evaluated mesh in world space x the
    scene's unit scale, n-gons triangulated (the object's own faces are not touched)."""
    scene = context.scene
    with _without_our_animation(obj):
        dg = context.evaluated_depsgraph_get()
        rest, tris = evaluated_mesh(obj, dg)
        matrix = np.array(obj.evaluated_get(dg).matrix_world, dtype=np.float64)
    unit = scene_unit_scale(scene)
    to_world_m = np.diag([unit, unit, unit, 1.0]) @ matrix
    world = rest @ to_world_m[:3, :3].T + to_world_m[:3, 3]
    out_dir, _ = output_dir(obj)
    req: dict[str, Any] = {
        "vertices": world, "faces": tris, "to_local": np.linalg.inv(to_world_m),
        "base_local": local_vertices(obj.data), "rest_local": rest,
        "fps": float(fps) if fps and fps > 0 else float(scene.render.fps) / float(scene.render.fps_base),
        "audio_path": bpy.path.abspath(audio_path) if audio_path else "", "text": text or "",
        "voice": voice or "", "apply_as": apply_as, "out_dir": str(out_dir),
        "name": safe_name(obj.name),
    }
    if apply_as == "RIG":
        names, deltas = rig_shape_keys(obj)
        req["rig_names"] = np.asarray(names, dtype=np.str_)
        req["rig_deltas"] = deltas
    return req


def _remove_ours(obj: bpy.types.Object) -> None:
    """Remove shape keys and modifiers from an earlier scantalk run (never the user's)."""
    for m in [m for m in obj.modifiers if m.name.startswith(PREFIX)]:
        obj.modifiers.remove(m)
    keys = obj.data.shape_keys
    if keys is not None:
        for kb in [kb for kb in keys.key_blocks[1:] if kb.name.startswith(PREFIX)]:
            obj.shape_key_remove(kb)


def _fcurve(id_data: bpy.types.ID, data_path: str) -> bpy.types.FCurve:
    """An F-curve for ``data_path`` on ``id_data``'s action (created when missing)."""
    ad = id_data.animation_data or id_data.animation_data_create()
    if ad.action is None:
        ad.action = bpy.data.actions.new(f"{PREFIX}_{id_data.name}")
    act = ad.action
    if hasattr(act, "fcurve_ensure_for_datablock"):  # Blender 4.4+: layered actions
        return act.fcurve_ensure_for_datablock(id_data, data_path)
    fc = act.fcurves.find(data_path)
    return fc if fc is not None else act.fcurves.new(data_path)


def key_values(id_data: bpy.types.ID, data_path: str, values: np.ndarray, first_frame: int = 1) -> None:
    """Keyframe ``data_path`` with one value per frame from ``first_frame`` (bulk, linear)."""
    fc = _fcurve(id_data, data_path)
    fc.keyframe_points.clear()
    n = int(values.shape[0])
    fc.keyframe_points.add(n)
    co = np.empty((n, 2), dtype=np.float32)
    co[:, 0] = np.arange(first_frame, first_frame + n)
    co[:, 1] = values
    fc.keyframe_points.foreach_set("co", co.ravel())
    linear = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value
    fc.keyframe_points.foreach_set("interpolation", [linear] * n)
    fc.update()


def _ensure_basis(obj: bpy.types.Object) -> None:
    if obj.data.shape_keys is None:
        obj.shape_key_add(name="Basis", from_mix=False)


def _new_key(obj: bpy.types.Object, name: str, co: np.ndarray) -> bpy.types.ShapeKey:
    kb = obj.shape_key_add(name=name, from_mix=False)
    kb.data.foreach_set("co", np.asarray(co, dtype=np.float32).ravel())
    kb.slider_min, kb.slider_max = 0.0, 1.0
    return kb


def apply_result(context: bpy.types.Context, obj: bpy.types.Object, result: dict[str, Any],
                 apply_as: str) -> dict[str, Any]:
    """Apply a finished job to ``obj`` and the scene; a summary for the report.

    On failure everything scantalk added is removed again (the user's data is never touched)
    and the error is re-raised.
    """
    try:
        return _apply(context, obj, result, apply_as)
    except Exception:
        _remove_ours(obj)
        raise


def _apply(context: bpy.types.Context, obj: bpy.types.Object, result: dict[str, Any],
           apply_as: str) -> dict[str, Any]:
    scene = context.scene
    verts = np.asarray(result["vertices"])
    frames = int(verts.shape[0])
    fps = float(np.asarray(result["fps"]))
    _, relative = output_dir(obj)
    _remove_ours(obj)
    summary: dict[str, Any] = {"frames": frames, "fps": fps, "apply_as": apply_as}
    if apply_as == "MESH_CACHE":
        mod = obj.modifiers.new(f"{PREFIX}_cache", "MESH_CACHE")
        mod.cache_format = "PC2"
        path = str(np.asarray(result["pc2_file"]))
        mod.filepath = bpy.path.relpath(path) if relative else path
        mod.frame_start = 1.0  # scene frame 1 plays the first sample
        mod.forward_axis, mod.up_axis = "POS_Y", "POS_Z"  # the cache is in local axes: no conversion
        obj.modifiers.move(len(obj.modifiers) - 1, 0)  # first: the user's modifiers act on it
        summary["pc2"] = path
    elif apply_as == "SHAPE_KEYS":
        _ensure_basis(obj)
        base = np.asarray(result["pca_base"])
        targets = np.asarray(result["pca_targets"])
        weights = np.asarray(result["pca_weights"])
        keys = obj.data.shape_keys
        # the PCA base differs from the rest pose: one key moves the rest pose onto it
        offset = _new_key(obj, f"{PREFIX}_offset", base)
        key_values(keys, f'key_blocks["{offset.name}"].value', np.ones(frames))
        for k in range(targets.shape[0]):
            kb = _new_key(obj, f"{PREFIX}_pca_{k:03d}", local_co(keys.key_blocks[0]) + targets[k])
            key_values(keys, f'key_blocks["{kb.name}"].value', weights[:, k])
        summary["shape_keys"] = int(targets.shape[0]) + 1
    else:
        names, _ = rig_shape_keys(obj)
        weights = np.asarray(result["rig_weights"])
        keys = obj.data.shape_keys
        for k, name in enumerate(names):
            key_values(keys, f'key_blocks["{name}"].value', weights[:, k])
        summary["rig_keys"] = len(names)
    _add_audio(scene, str(np.asarray(result["audio_file"])), relative)
    scene.render.fps = max(1, int(round(fps)))
    scene.render.fps_base = scene.render.fps / fps
    scene.frame_start, scene.frame_end = 1, frames
    return summary


def _add_audio(scene: bpy.types.Scene, path: str, relative: bool) -> None:
    """The speech as a sound strip at frame 1 (an earlier scantalk strip is replaced)."""
    se = scene.sequence_editor or scene.sequence_editor_create()
    strips = getattr(se, "strips", None) or se.sequences
    for s in [s for s in strips if s.name.startswith(PREFIX)]:
        strips.remove(s)
    fp = bpy.path.relpath(path) if relative and os.path.isabs(path) else path
    strips.new_sound(f"{PREFIX}_speech", fp, 1, 1)
