"""USD export (``.usd`` / ``.usdc`` binary crate, ``.usda`` text) with ``usd-core``.

The stage holds ``/Root`` (an Xform, the default prim) with ``/Root/<name>``, a ``UsdGeom.Mesh``
whose ``points`` (and ``extent``) are time-sampled once per frame at time codes 0..T-1, with
static ``faceVertexCounts`` / ``faceVertexIndices`` and ``subdivisionScheme = none`` (a
scanned face must not be smoothed as a subdivision surface). Stage metadata:
``timeCodesPerSecond = framesPerSecond = fps``, ``startTimeCode = 0``, ``endTimeCode = T - 1``,
``upAxis = Y`` and ``metersPerUnit`` (1.0 by default: scantalk works in metres; pass 0.001 for
an animation in millimetres). A point cloud (no faces) becomes a ``UsdGeom.Points`` prim.

Audio: ``/Root/Audio`` is a ``UsdMedia.SpatialAudio`` prim referencing the audio file
(``filePath``, relative when possible), ``auralMode = nonSpatial``, ``playbackMode =
onceFromStart`` (from time code 0, the fallback ``startTime``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scantalk.animation import Animation
from scantalk.errors import ExportError
from scantalk.export._common import (
    ExportResult,
    atomic_file,
    check_destination,
    relative_reference,
    write_wav,
)

USD_SUFFIXES = (".usd", ".usda", ".usdc")


def write_usd(
    path: str | os.PathLike[str],
    anim: Animation,
    *,
    overwrite: bool = False,
    meters_per_unit: float = 1.0,
    name: str = "Face",
) -> ExportResult:
    """Write a USD stage with a time-sampled mesh.

    Args:
        path: ``.usd``, ``.usdc`` or ``.usda`` file.
        anim: the animation (vertices (T, V, 3) in the caller's units, faces, fps, audio).
        overwrite: replace existing outputs.
        meters_per_unit: the stage's metersPerUnit (1.0 = the vertices are in metres).
        name: name of the mesh prim (a valid USD identifier).
    """
    from pxr import Sdf, Usd, UsdGeom, UsdMedia, Vt

    dest = Path(path)
    if dest.suffix.lower() not in USD_SUFFIXES:
        raise ExportError(f"{dest}: a USD file must end with one of {', '.join(USD_SUFFIXES)}")
    anim = anim.validated(dest)
    if not (np.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise ExportError(f"{dest}: meters_per_unit must be > 0, got {meters_per_unit!r}")
    if not Sdf.Path.IsValidIdentifier(name):
        raise ExportError(f"{dest}: {name!r} is not a valid USD prim name")
    check_destination(dest, overwrite)

    audio_ref: str | None = None
    sidecar: Path | None = None
    if anim.audio_path:
        audio_ref = relative_reference(anim.audio_path, dest)
    elif anim.audio is not None:
        sidecar = dest.with_suffix(".wav")
        audio_ref = sidecar.name

    t_count = anim.num_frames
    lo = anim.vertices.min(axis=1)  # (T, 3) extents, vectorised
    hi = anim.vertices.max(axis=1)
    files = [dest]
    if sidecar is not None:
        with atomic_file(sidecar, overwrite=overwrite) as tmp_wav:
            write_wav(tmp_wav, anim)
        files.append(sidecar)
    with atomic_file(dest, overwrite=overwrite) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        if stage is None:
            raise ExportError(f"{dest}: usd-core could not create a stage")
        try:
            stage.SetMetadata("comment", "scantalk speech-driven face animation")
            UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
            UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
            stage.SetTimeCodesPerSecond(anim.fps)
            stage.SetFramesPerSecond(anim.fps)
            stage.SetStartTimeCode(0)
            stage.SetEndTimeCode(t_count - 1)
            root = UsdGeom.Xform.Define(stage, "/Root")
            stage.SetDefaultPrim(root.GetPrim())
            prim_path = f"/Root/{name}"
            if anim.faces is not None:
                geom = UsdGeom.Mesh.Define(stage, prim_path)
                geom.CreateFaceVertexCountsAttr(
                    Vt.IntArray.FromNumpy(np.full(anim.faces.shape[0], 3, dtype=np.int32)))
                geom.CreateFaceVertexIndicesAttr(
                    Vt.IntArray.FromNumpy(anim.faces.reshape(-1).astype(np.int32)))
                geom.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
                geom.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
                geom.CreateDoubleSidedAttr(True)
            else:
                geom = UsdGeom.Points.Define(stage, prim_path)
            points = geom.CreatePointsAttr()
            extent = geom.CreateExtentAttr()
            for t in range(t_count):  # one bulk array per time sample (the USD API is per time)
                code = Usd.TimeCode(float(t))
                points.Set(Vt.Vec3fArray.FromNumpy(anim.vertices[t]), code)
                extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([lo[t], hi[t]])), code)
            if audio_ref is not None:
                sa = UsdMedia.SpatialAudio.Define(stage, "/Root/Audio")
                sa.CreateFilePathAttr(Sdf.AssetPath(audio_ref))
                sa.CreateAuralModeAttr(UsdMedia.Tokens.nonSpatial)
                # onceFromStart with the fallback startTime 0: plays from the first frame to the
                # end of the file (authoring timecode-valued start/end times would force a
                # crate-format upgrade warning in .usdc files)
                sa.CreatePlaybackModeAttr(UsdMedia.Tokens.onceFromStart)
                sa.CreateMediaOffsetAttr(0.0)
            stage.GetRootLayer().Save()
        except ExportError:
            raise
        except Exception as exc:  # noqa: BLE001 - pxr raises Tf.ErrorException
            raise ExportError(f"{dest}: usd-core failed to write the stage ({exc})") from exc
        finally:
            del stage
    notes = ["audio referenced by a UsdMedia.SpatialAudio prim"] if audio_ref else []
    return ExportResult(dest, "usd", files, notes=notes,
                        info={"meters_per_unit": float(meters_per_unit), "frames": t_count})


def read_usd(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Read the first mesh / points prim of a USD stage.

    Returns:
        (vertices (T, V, 3) float32 at time codes start..end, faces (F, 3) int64 or None, fps).

    Raises:
        ExportError: the file cannot be opened or holds no time-sampled mesh or points.
    """
    from pxr import Usd, UsdGeom

    p = Path(path)
    if not p.is_file():
        raise ExportError(f"{p}: no such file")
    stage = Usd.Stage.Open(str(p))
    if stage is None:
        raise ExportError(f"{p}: usd-core cannot open it")
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh) or prim.IsA(UsdGeom.Points):
            geom = UsdGeom.PointBased(prim)
            attr = geom.GetPointsAttr()
            times = attr.GetTimeSamples() or [Usd.TimeCode.Default()]
            verts = np.stack([np.asarray(attr.Get(t), dtype=np.float32) for t in times])
            faces = None
            if prim.IsA(UsdGeom.Mesh):
                mesh = UsdGeom.Mesh(prim)
                counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
                idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
                if counts.size and not np.all(counts == 3):
                    raise ExportError(f"{p}: only triangle meshes are supported")
                faces = idx.reshape(-1, 3)
            return verts, faces, float(stage.GetTimeCodesPerSecond())
    raise ExportError(f"{p}: no UsdGeom.Mesh or UsdGeom.Points prim")
