"""The pipeline side of the Blender add-on: one animation job, from a request file to a result file.

It runs wherever ``scantalk`` is importable: inside Blender (in-process) or in the user's own
scantalk install, started by the add-on as ``python -m scantalk.integrations.blender.job
REQUEST.npz RESULT.npz`` (progress lines ``progress DONE TOTAL`` on stdout, one-line errors on
stderr, exit code 1). It never imports ``bpy``: everything Blender-side is in the request.

Request (``.npz``, no pickles): ``vertices`` (V, 3) world positions x the scene's unit scale
(metres when the scene is set up in metres), ``faces`` (F, 3) triangles, ``to_local`` (4, 4)
from those coordinates to the object's local space, ``base_local`` (V, 3) the mesh's own vertex
positions and ``rest_local`` (V, 3) its evaluated positions (the animation's displacements are
added to the base), ``fps``, ``audio_path`` or ``text`` (+ ``voice``), ``apply_as``
(``MESH_CACHE``, ``SHAPE_KEYS``, ``RIG``), ``out_dir`` and ``name`` (files written there),
and for ``RIG`` ``rig_names`` / ``rig_deltas`` (K, V, 3 local) of the object's shape keys.

Result (``.npz``): ``vertices`` (T, V, 3) local positions, ``fps``, ``audio_file`` (a wav the
sequencer can play), ``report`` (JSON text); ``MESH_CACHE``: ``pc2_file``; ``SHAPE_KEYS``:
``pca_base`` (V, 3), ``pca_targets`` (K, V, 3), ``pca_weights`` (T, K) in [0, 1] (the glTF
writer's PCA compression, :func:`scantalk.export.gltf.pca_basis`); ``RIG``: ``rig_weights``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

APPLY_MODES = ("MESH_CACHE", "SHAPE_KEYS", "RIG")
#: axes of a face in Blender's front view (z up, looking at the viewer along -y)
UP, FORWARD = "+z", "-y"


class Cancelled(Exception):
    """The user cancelled the job (raised from the progress callback)."""


def _str(d: dict[str, Any], key: str) -> str:
    v = d.get(key)
    return "" if v is None else str(np.asarray(v).reshape(()).item())


def run_job(request: dict[str, Any], progress: Callable[[int, int], None] | None = None
            ) -> dict[str, Any]:
    """Animate the request's mesh and return the result arrays (see the module doc).

    Raises:
        scantalk.errors.ScanTalkError: bad input or a failed run (one-line message).
        Cancelled: when ``progress`` raises it.
    """
    from scantalk.animation import Animation
    from scantalk.errors import ConfigError
    from scantalk.export._common import write_wav
    from scantalk.geometry.mesh import Mesh
    from scantalk.pipeline import animate

    apply_as = _str(request, "apply_as") or "SHAPE_KEYS"
    if apply_as not in APPLY_MODES:
        raise ConfigError(f"apply_as must be one of {', '.join(APPLY_MODES)}, got {apply_as!r}")
    out_dir = Path(_str(request, "out_dir"))
    name = _str(request, "name") or "face"
    audio_path = _str(request, "audio_path") or None
    text = _str(request, "text") or None
    fps = float(np.asarray(request.get("fps", 30.0)))
    if fps <= 0:
        fps = 30.0
    to_local = np.asarray(request["to_local"], dtype=np.float64)
    base = np.asarray(request["base_local"], dtype=np.float64)
    rest = np.asarray(request["rest_local"], dtype=np.float64)
    mesh = Mesh(np.asarray(request["vertices"], dtype=np.float64),
                np.asarray(request["faces"], dtype=np.int64), source=Path(name))
    anim = animate(mesh, audio_path, text=text, voice=_str(request, "voice") or None,
                    fps=fps, up=UP, forward=FORWARD, progress=progress)
    world = anim.vertices.astype(np.float64)
    local = world @ to_local[:3, :3].T + to_local[:3, 3]
    verts = (base[None] + (local - rest[None])).astype(np.float32)
    out_dir.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"vertices": verts, "fps": np.float64(anim.fps)}
    if audio_path is not None:
        result["audio_file"] = str(Path(audio_path).resolve())
    else:
        wav = out_dir / f"{name}_speech.wav"
        write_wav(wav, anim)
        result["audio_file"] = str(wav)
    if apply_as == "MESH_CACHE":
        from scantalk.export.pointcache import write_pc2

        pc2 = out_dir / f"{name}.pc2"
        write_pc2(pc2, Animation.checked(verts, None, anim.fps, name=pc2), overwrite=True)
        result["pc2_file"] = str(pc2)
    elif apply_as == "SHAPE_KEYS":
        from scantalk.export.gltf import default_max_error, pca_basis

        pca = pca_basis(verts, max_error=default_max_error(verts, 3e-4))
        result.update(pca_base=pca.base, pca_targets=pca.targets, pca_weights=pca.weights)
        anim.report["pca"] = {"targets": int(pca.targets.shape[0]), "max_error": pca.max_error}
    else:
        from scantalk.export.blendshapes import (
            BlendshapeRig,
            mouth_vertex_weights,
            solve_blendshapes,
        )
        from scantalk.geometry.align import estimate_alignment

        names = tuple(str(n) for n in np.asarray(request["rig_names"]).tolist())
        rig = BlendshapeRig(names, base, np.asarray(request["rig_deltas"], np.float64), source=name)
        model_frame = estimate_alignment(mesh.vertices, mesh.faces, up=UP, forward=FORWARD)
        weights = mouth_vertex_weights(model_frame.alignment.to_model(mesh.vertices), mesh.faces)
        solve = solve_blendshapes(verts, rig, anim.fps, vertex_weights=weights)
        result["rig_weights"] = solve.weights
        anim.report["rig"] = {"shapes": len(names), "rms_error": solve.rms_error,
                              "relative_error": solve.relative_error}
    result["report"] = json.dumps(anim.report, default=str)
    return result


def read_request(path: str | Path) -> dict[str, Any]:
    """The arrays of a request or result ``.npz`` (no pickles)."""
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def write_arrays(path: str | Path, arrays: dict[str, Any]) -> None:
    """Save a request / result ``.npz`` atomically (strings as numpy string scalars)."""
    from scantalk.atomic import atomic_path

    clean = {k: (np.asarray(v, dtype=np.str_) if isinstance(v, str) else np.asarray(v))
             for k, v in arrays.items() if v is not None}
    with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **clean)


def main(argv: list[str] | None = None) -> int:
    """``python -m scantalk.integrations.blender.job REQUEST.npz RESULT.npz``."""
    from scantalk.errors import ScanTalkError

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m scantalk.integrations.blender.job REQUEST.npz RESULT.npz", file=sys.stderr)
        return 2

    def progress(done: int, total: int) -> None:
        print(f"progress {done} {total}", flush=True)

    try:
        write_arrays(args[1], run_job(read_request(args[0]), progress))
    except ScanTalkError as exc:
        print(f"scantalk: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
