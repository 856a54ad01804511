"""Reading and writing Blender mesh data as numpy arrays (bulk ``foreach_get`` / ``foreach_set``).

Blender is z-up with the front view looking along +y, so a face that looks at the viewer faces
-y; :data:`BLENDER_UP` / :data:`BLENDER_FORWARD` are the axes handed to the pipeline.
"""

from __future__ import annotations

import bpy
import numpy as np

#: the up axis and the facing direction of a face in Blender's front view
BLENDER_UP = "+z"
BLENDER_FORWARD = "-y"


def local_vertices(mesh: bpy.types.Mesh) -> np.ndarray:
    """(V, 3) float64 vertex positions of a mesh datablock, in its object's local space."""
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def triangles(mesh: bpy.types.Mesh) -> np.ndarray:
    """(F, 3) int64 triangles of a mesh (n-gons triangulated by Blender; the mesh is unchanged)."""
    mesh.calc_loop_triangles()
    tri = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("vertices", tri)
    return tri.reshape(-1, 3).astype(np.int64)


def to_world(local: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """(..., 3) local positions -> world positions under a 4x4 ``matrix``."""
    return local @ matrix[:3, :3].T + matrix[:3, 3]


def evaluated_mesh(obj: bpy.types.Object, depsgraph: bpy.types.Depsgraph | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The object's evaluated mesh (modifiers, shape keys, current frame): local (V, 3) float64
    vertices and (F, 3) int64 triangles."""
    dg = depsgraph if depsgraph is not None else bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    mesh = ev.to_mesh()
    try:
        return local_vertices(mesh), triangles(mesh)
    finally:
        ev.to_mesh_clear()


def evaluated_world_vertices(obj: bpy.types.Object, frame: int | None = None) -> np.ndarray:
    """(V, 3) float64 world-space vertices of the evaluated object, at ``frame`` if given."""
    scene = bpy.context.scene
    if frame is not None:
        scene.frame_set(int(frame))
    dg = bpy.context.evaluated_depsgraph_get()
    local, _ = evaluated_mesh(obj, dg)
    return to_world(local, np.array(obj.evaluated_get(dg).matrix_world, dtype=np.float64))


def scene_unit_scale(scene: bpy.types.Scene) -> float:
    """Metres per Blender unit: ``unit_settings.scale_length`` (1.0 unless the scene changed it)."""
    s = float(scene.unit_settings.scale_length)
    return s if s > 0 else 1.0
