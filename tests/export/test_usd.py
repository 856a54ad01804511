"""USD stages read back with usd-core (pxr.Usd), independently of our writer."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdMedia

from scantalk.errors import ExportError
from scantalk.export import write_animation
from scantalk.export.usd import read_usd
from tests.support.animations import make_animation, talking_sphere


@pytest.mark.parametrize("ext", [".usd", ".usda", ".usdc"])
def test_time_sampled_points_round_trip(tmp_path, ext):
    v, f = talking_sphere(12)
    wav = tmp_path / "speech.wav"
    wav.write_bytes(b"RIFF")
    write_animation(tmp_path / f"anim{ext}", make_animation(v, f, 24, audio_path=wav))
    stage = Usd.Stage.Open(str(tmp_path / f"anim{ext}"))
    assert stage.GetTimeCodesPerSecond() == 24 and stage.GetFramesPerSecond() == 24
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == 11
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Face"))
    assert mesh and stage.GetDefaultPrim().GetPath() == "/Root"
    points = mesh.GetPointsAttr()
    assert points.GetTimeSamples() == [float(t) for t in range(12)]
    for t in (0, 5, 11):
        np.testing.assert_array_equal(np.asarray(points.Get(Usd.TimeCode(t))), v[t])
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), f)
    assert set(np.asarray(mesh.GetFaceVertexCountsAttr().Get()).tolist()) == {3}
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    ext_t3 = np.asarray(mesh.GetExtentAttr().Get(Usd.TimeCode(3)))
    np.testing.assert_allclose(ext_t3, [v[3].min(0), v[3].max(0)])
    audio = UsdMedia.SpatialAudio(stage.GetPrimAtPath("/Root/Audio"))
    assert audio and audio.GetFilePathAttr().Get().path == "speech.wav"
    assert audio.GetAuralModeAttr().Get() == UsdMedia.Tokens.nonSpatial
    assert audio.GetPlaybackModeAttr().Get() == UsdMedia.Tokens.onceFromStart
    assert audio.GetStartTimeAttr().Get() == 0
    # between samples USD interpolates linearly
    mid = np.asarray(points.Get(Usd.TimeCode(2.5)))
    np.testing.assert_allclose(mid, (v[2] + v[3]) / 2, atol=1e-6)


def test_usda_is_text_and_usdc_is_crate(tmp_path):
    v, f = talking_sphere(3)
    write_animation(tmp_path / "a.usda", make_animation(v, f, 30))
    write_animation(tmp_path / "a.usdc", make_animation(v, f, 30))
    assert (tmp_path / "a.usda").read_bytes().startswith(b"#usda 1.0")
    assert (tmp_path / "a.usdc").read_bytes().startswith(b"PXR-USDC")


def test_meters_per_unit_and_reader(tmp_path):
    v, f = talking_sphere(4)
    write_animation(tmp_path / "mm.usd", make_animation(v * 1000, f, 30), meters_per_unit=0.001)
    stage = Usd.Stage.Open(str(tmp_path / "mm.usd"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.001)
    verts, faces, fps = read_usd(tmp_path / "mm.usd")
    np.testing.assert_allclose(verts, v * 1000, rtol=1e-6)
    np.testing.assert_array_equal(faces, f)
    assert fps == 30


def test_point_cloud_usd(tmp_path):
    v, _ = talking_sphere(3)
    write_animation(tmp_path / "p.usda", make_animation(v, None, 30))
    stage = Usd.Stage.Open(str(tmp_path / "p.usda"))
    assert stage.GetPrimAtPath("/Root/Face").IsA(UsdGeom.Points)
    verts, faces, _ = read_usd(tmp_path / "p.usda")
    assert faces is None and verts.shape == v.shape


def test_bad_usd_options(tmp_path):
    v, f = talking_sphere(2)
    with pytest.raises(ExportError, match="meters_per_unit"):
        write_animation(tmp_path / "a.usd", make_animation(v, f, 30), meters_per_unit=0)
    with pytest.raises(ExportError, match="prim name"):
        write_animation(tmp_path / "a.usd", make_animation(v, f, 30), name="bad name")
    assert list(tmp_path.iterdir()) == []
