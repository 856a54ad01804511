"""Measure the blendshape solve, render a frame in Blender, and write the README's "In Blender" section.

    python scripts/blender_readme.py            # needs bpy (the `blender` extra), espeak-ng, ../shared
    python scripts/blender_readme.py --render-only | --readme-only

1. ARKit solve (``../shared/data/meshes/arkit/blendshapes``: Neutral + 52 ARKit shapes): the
   default model animates the neutral from espeak-ng speech; the 52 weights are solved per frame
   (:func:`scantalk.export.blendshapes.solve_blendshapes`), re-synthesised, and compared on the
   mouth region (lip region derived on the mesh) with the motion's RMS; baselines: the static
   neutral and the best jawOpen-only fit; and the solver's own error on motion that is in the span
   (the ARKit rig itself driven by the true articulation of the same sentence). Weights per phone
   class (open vowels, p/b/m, rounded).
2. A frame of the procedural head animated by the add-on (installed from its zip, text input,
   shape keys), rendered by Cycles on the CPU -> ``docs/images/blender_frame.png``.
3. ``docs/blender_results.json`` and the README section between the ``blender`` markers, both from
   the numbers measured here.
"""

from __future__ import annotations

import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANTALK_SHARED", ROOT.parent / "shared"))
RESULTS = ROOT / "docs" / "blender_results.json"
IMAGE = ROOT / "docs" / "images" / "blender_frame.png"
SENTENCE = "Put the big map back on the table, please. Who knew you would go too?"
FPS = 30.0
OPEN, BILABIAL, ROUNDED = {"AA", "AE", "AH", "AO"}, {"PP"}, {"UW", "OW", "WW", "UH"}
_USER = tempfile.mkdtemp(prefix="scantalk-blender-user-")
for var, sub in (("BLENDER_USER_SCRIPTS", "scripts"), ("BLENDER_USER_CONFIG", "config"),
                 ("BLENDER_USER_EXTENSIONS", "extensions")):
    os.environ.setdefault(var, os.path.join(_USER, sub))


def frame_visemes(phones: list[tuple[str, float, float]], num_frames: int, fps: float) -> np.ndarray:
    from scantalk.data.synthetic.articulation import segments_from_phones

    t = np.arange(num_frames) / fps
    out = np.full(num_frames, "sil", dtype=object)
    for s in segments_from_phones(phones):
        out[(t >= s.start) & (t < s.end)] = s.viseme
    return out


def measure_arkit() -> dict:
    from scantalk.data.synthetic.arkit import ArkitRig
    from scantalk.data.synthetic.articulation import phones_to_tracks
    from scantalk.data.tts import synthesize
    from scantalk.export.blendshapes import (
        BlendshapeRig,
        mouth_vertex_weights,
        region_error,
        solve_blendshapes,
    )
    from scantalk.geometry.regions import lip_and_upper_regions
    from scantalk.pipeline import animate

    ark = ArkitRig.load(SHARED / "data" / "meshes" / "arkit" / "blendshapes")
    rig = BlendshapeRig(ark.names, ark.neutral.vertices, ark.deltas, ark.neutral.faces, "arkit")
    utt = synthesize(SENTENCE)
    anim = animate(ark.neutral, (utt.audio, utt.sample_rate), fps=FPS)
    verts = anim.vertices
    lip, _ = lip_and_upper_regions(ark.neutral)
    mouth_w = mouth_vertex_weights(rig.neutral, rig.faces)
    t0 = time.perf_counter()
    sol = solve_blendshapes(verts, rig, FPS, vertex_weights=mouth_w)
    solve_s = time.perf_counter() - t0
    uniform = solve_blendshapes(verts, rig, FPS)
    k = len(rig.names)
    jaw_only = BlendshapeRig(("jawOpen",), rig.neutral, rig.deltas[[rig.names.index("jawOpen")]])
    jaw_sol = solve_blendshapes(verts, jaw_only, FPS, vertex_weights=mouth_w)
    static = np.repeat(rig.neutral[None], verts.shape[0], 0)
    # the floor: unbounded least squares on the lip region alone (negative weights allowed)
    b = rig.deltas[:, lip].reshape(k, -1).T
    x = (verts - rig.neutral[None])[:, lip].reshape(len(verts), -1).T
    coef = np.linalg.lstsq(b, x, rcond=None)[0]
    unbounded = rig.neutral[None].repeat(len(verts), 0).astype(np.float64)
    unbounded[:, lip] += (b @ coef).T.reshape(len(verts), len(lip), 3)
    # the solver on motion that IS in the span: the ARKit rig itself driven by the true articulation
    # of the same utterance (the synthetic data's ARKit mapping), solved with the same settings
    tracks = phones_to_tracks([(p.symbol, p.start, p.end) for p in utt.phones], verts.shape[0], FPS)
    in_span = ark.animate(tracks)
    span_sol = solve_blendshapes(in_span, rig, FPS, vertex_weights=mouth_w)
    errors = {
        "in_span_reference": region_error(rig.synthesize(span_sol.weights), in_span, rig.neutral, lip),
        "solve_mouth_weighted": region_error(rig.synthesize(sol.weights), verts, rig.neutral, lip),
        "solve_uniform": region_error(rig.synthesize(uniform.weights), verts, rig.neutral, lip),
        "unbounded_floor": region_error(unbounded, verts, rig.neutral, lip),
        "jaw_only": region_error(jaw_only.synthesize(jaw_sol.weights), verts, rig.neutral, lip),
        "static": region_error(static, verts, rig.neutral, lip),
    }
    vis = frame_visemes([(p.symbol, p.start, p.end) for p in utt.phones], verts.shape[0], FPS)
    w = {n: sol.weights[:, rig.names.index(n)].astype(np.float64) for n in ("jawOpen", "mouthClose", "mouthPucker")}
    closure = np.clip(w["mouthClose"] / np.maximum(w["jawOpen"], 1e-3), 0, 1)
    classes = {}
    for label, cls in (("open vowels", OPEN), ("p/b/m", BILABIAL), ("rounded vowels", ROUNDED), ("all", None)):
        m = np.ones(len(vis), bool) if cls is None else np.isin(vis, list(cls))
        classes[label] = {"frames": int(m.sum()), "jawOpen": float(w["jawOpen"][m].mean()),
                          "mouthClose": float(w["mouthClose"][m].mean()),
                          "closure": float(closure[m].mean()), "mouthPucker": float(w["mouthPucker"][m].mean())}
    return {"sentence": SENTENCE, "frames": int(verts.shape[0]), "fps": FPS, "vertices": int(verts.shape[1]),
            "lip_vertices": len(lip), "shapes": len(rig.names), "solve_s": solve_s,
            "solver": sol.info, "mouth_region": errors, "target_relative": 0.10,
            "met": errors["solve_mouth_weighted"]["relative"] <= 0.10, "classes": classes}


def render_frame() -> dict:
    import bpy

    from scantalk.cli.blender_addon import ADDON_MODULE, write_addon_zip
    from scantalk.data.synthetic.head import procedural_head

    tmp = Path(tempfile.mkdtemp(prefix="scantalk-render-"))
    zip_path = write_addon_zip(tmp / "scantalk_blender.zip")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_install(filepath=str(zip_path), overwrite=True)
    bpy.ops.preferences.addon_enable(module=ADDON_MODULE)
    head = procedural_head(resolution=5000)
    v = head.vertices @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]).T  # Blender: z up, looking -y
    me = bpy.data.meshes.new("face")
    me.from_pydata(v.tolist(), [], head.faces.tolist())
    me.polygons.foreach_set("use_smooth", [True] * len(me.polygons))
    obj = bpy.data.objects.new("face", me)
    scene = bpy.context.scene
    scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    t0 = time.perf_counter()
    assert bpy.ops.scantalk.animate(text=SENTENCE, fps=FPS, apply_as="SHAPE_KEYS") == {"FINISHED"}
    animate_s = time.perf_counter() - t0
    from scantalk.integrations.blender.meshdata import evaluated_world_vertices

    rest = evaluated_world_vertices(obj, 0)
    opening = [float(np.linalg.norm(evaluated_world_vertices(obj, f) - rest, axis=1).max())
               for f in range(1, scene.frame_end + 1, 2)]
    frame = 1 + 2 * int(np.argmax(opening))
    scene.frame_set(frame)
    mat = bpy.data.materials.new("skin")
    mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.55, 0.45, 1.0)
    mat.node_tree.nodes["Principled BSDF"].inputs["Roughness"].default_value = 0.6
    me.materials.append(mat)
    lo, hi = v.min(0), v.max(0)
    centre = 0.5 * (lo + hi)
    cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    cam.data.lens = 50
    cam.location = (centre[0] + 0.1, centre[1] - 0.5, centre[2] - 0.01)
    cam.rotation_euler = (np.pi / 2, 0.0, np.arctan2(0.1, 0.5))
    scene.collection.objects.link(cam)
    scene.camera = cam
    for name, loc, energy in (("key", (0.4, -0.6, 0.5), 12.0), ("fill", (-0.5, -0.4, 0.1), 4.0)):
        light = bpy.data.objects.new(name, bpy.data.lights.new(name, "AREA"))
        light.data.energy, light.data.size = energy, 0.5
        light.location = tuple(centre + np.array(loc))
        direction = centre - np.array(light.location)
        light.rotation_euler = direction_to_euler(direction)
        scene.collection.objects.link(light)
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.05, 0.06, 0.08, 1.0)
    scene.world = world
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 24
    scene.cycles.use_denoising = True
    scene.render.resolution_x = scene.render.resolution_y = 360
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = str(IMAGE)
    IMAGE.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    render_s = time.perf_counter() - t0
    keys = len(me.shape_keys.key_blocks) - 1
    return {"blender": bpy.app.version_string, "frame": frame, "frames": int(scene.frame_end),
            "shape_keys": keys, "animate_s": animate_s, "render_s": render_s, "engine": "CYCLES (CPU)",
            "samples": 24, "resolution": 360, "vertices": len(me.vertices)}


def direction_to_euler(direction: np.ndarray) -> tuple[float, float, float]:
    from mathutils import Vector

    return tuple(Vector(direction.tolist()).to_track_quat("-Z", "Y").to_euler())


def readme_section(r: dict) -> str:
    a, b = r["arkit"], r["render"]
    e = a["mouth_region"]
    rows = "\n".join(
        f"| {name} | {e[key]['rms_error'] * 1000:.3f} | {100 * e[key]['relative']:.1f} % |"
        for name, key in ((("the ARKit rig driven by the true articulation (in the span: the solver's own error)",
                            "in_span_reference"),) if "in_span_reference" in e else ()) + ((f"{a['shapes']} ARKit shapes, mouth-weighted (the CLI's default)", "solve_mouth_weighted"),
                          (f"{a['shapes']} ARKit shapes, uniform weights", "solve_uniform"),
                          ("unbounded weights, lip region only (the span's floor)", "unbounded_floor"),
                          ("jawOpen only (baseline)", "jaw_only"),
                          ("static neutral (baseline)", "static")))
    span_note = ""
    if "in_span_reference" in e:
        ref = e["in_span_reference"]
        span_note = (f" On motion that is in the span (the first row: the ARKit rig itself, driven by the true "
                     f"articulation of the same sentence, {ref['motion_rms'] * 1000:.3f} mm RMS) the same solve leaves "
                     f"{100 * ref['relative']:.1f} % ({'within' if ref['relative'] <= a['target_relative'] else 'above'} "
                     "the target): what is missed is the model's motion, not the solver.")
    cls = "\n".join(
        f"| {label} | {c['frames']} | {c['jawOpen']:.3f} | {c['closure']:.3f} | {c['mouthPucker']:.3f} |"
        for label, c in a["classes"].items())
    met = "met" if a["met"] else "missed"
    c_open, c_bil, c_rnd = (a["classes"][k] for k in ("open vowels", "p/b/m", "rounded vowels"))
    op_open, op_bil = (c["jawOpen"] - c["mouthClose"] for c in (c_open, c_bil))
    puckers = [c["mouthPucker"] for c in (c_open, c_bil, c_rnd)]
    pucker_verdict = "highest" if c_rnd["mouthPucker"] >= max(puckers) and max(puckers) > 0 else "NOT highest"
    pucker_note = ": the default model barely rounds the lips on this mesh" if max(puckers) < 0.05 else ""
    return f"""## In Blender

![a frame rendered by Blender's Cycles (CPU) of the procedural head animated by the add-on](docs/images/blender_frame.png)

Supported: **Blender 4.5 LTS** (tested headless with `bpy` {b['blender']} from PyPI, Python 3.11). The
add-on declares 4.2 LTS as its minimum and falls back to the pre-4.4 APIs (legacy actions, `sequences`), but
is tested on 4.5 only. `pip install -e ".[blender]"` installs `bpy` for the tests and scripting (bpy 4.5
pins numpy < 2; CI installs it beside numpy 2 with `--no-deps`, see `.ci/run`).

```bash
scantalk blender-addon scantalk_blender.zip   # then Blender: Preferences > Add-ons > Install from Disk
```

3D view sidebar (N) > **scantalk**, or from Python:
`bpy.ops.scantalk.animate(audio_path="speech.wav", text="", fps=0, apply_as="SHAPE_KEYS")` on the active
mesh object. It takes the evaluated mesh in world space (scene unit scale applied; n-gons triangulated for
the model, your faces kept), runs scantalk in Blender's Python when it is importable there, otherwise in
your own install (add-on preferences: its Python, or `scantalk` on PATH), with a progress bar (Esc
cancels), then applies the result in the object's own vertex order and transform:

| `apply_as` | result |
|---|---|
| `SHAPE_KEYS` | a PCA basis of shape keys (`scantalk_pca_*`, the glTF writer's compression) with keyframed values |
| `MESH_CACHE` | a Mesh Cache modifier playing a PC2 file written next to the .blend (`//scantalk/`) |
| `RIG` | keyframes on your own shape keys (e.g. ARKit's 52) from the blendshape solve below |

The speech goes into the sequencer at frame 1, the scene fps and frame range follow the animation.
It refuses, with a message in Blender and the object untouched: no active mesh, edit mode, linked
library data, modifiers that change the vertex count, a failing run. Your own shape keys are kept
(ours are added on top, named `scantalk_*`, and replaced on a re-run). The frame above: the add-on on the
procedural head ({b['vertices']:,} vertices, {b['shape_keys']} shape keys, frame {b['frame']} of {b['frames']}),
rendered by {b['engine']}, {b['samples']} samples, {b['resolution']} px, in {b['render_s']:.0f} s.

Every export format is opened with **Blender's own importers** in the tests
(`tests/integrations/blender/test_blender_exports.py`): PC2 and MDD through the Mesh Cache modifier (MDD in
seconds, at two scene frame rates), glTF/GLB (`import_scene.gltf`), USD (`wm.usd_import`), OBJ and PLY
sequences (`wm.obj_import`, `wm.ply_import`); evaluated vertices at several frames match the npz to 1e-6 m
(float32) or, for glTF, within the PCA error bound; frame counts and fps are checked, and a GLB exported back
out of Blender re-reads with `read_gltf_animation`. (This found that Blender's glTF importer clamps
negative morph weights, so our PCA weights now lie in [0, 1].)

### Driving your rig (blendshape solve)

```bash
scantalk animate rig.glb speech.wav -o weights.csv --solve-blendshapes   # .json for non-ARKit names
```

`scantalk.export.blendshapes.solve_blendshapes` finds per-frame weights in [0, 1] (bounded least squares
over all frames at once, with a temporal smoothness term) that reproduce the animation with the rig's
shapes; ARKit-named rigs are written in the Live Link Face CSV layout (`Timecode`, `BlendShapeCount`, the 52
ARKit names), others as JSON. The mouth region (found on the rig's neutral) is fitted first (weight 1, the
rest 0.1). Measured on the ARKit mesh and its blendshapes (`../shared`; {a['shapes']} of the 52, no tongueOut): the default
model animates the neutral ({a['frames']} frames of espeak-ng speech), the weights are solved
({a['solve_s']:.1f} s) and re-synthesised; errors on the mouth region ({a['lip_vertices']} vertices), in mm and
relative to the motion's RMS there ({e['static']['motion_rms'] * 1000:.3f} mm); target <= 10 %: **{met}**
({100 * e['solve_mouth_weighted']['relative']:.1f} %). Even unbounded weights leave
{100 * e['unbounded_floor']['relative']:.1f} %: the model's lip motion on this mesh is only partly in the span of
ARKit's shapes, and the bounded fit loses the rest to weights that would have to leave [0, 1].{span_note}

| fit | RMS error mm | relative |
|---|---:|---:|
{rows}

Mean solved weights per phone class (closure = mouthClose / jawOpen, the fraction of the jaw opening the
lips close):

| frames | n | jawOpen | closure | mouthPucker |
|---|---:|---:|---:|---:|
{cls}

jawOpen is {c_open['jawOpen'] / max(c_bil['jawOpen'], 1e-9):.1f}x higher on open vowels than on p/b/m and
{c_open['jawOpen'] / max(c_rnd['jawOpen'], 1e-9):.1f}x higher than on rounded vowels. The lips' opening in ARKit's
convention (jawOpen - mouthClose) is {op_bil:.3f} on p/b/m against {op_open:.3f} on open vowels
({"smaller" if op_bil < op_open else "NOT smaller"}); mouthPucker is {pucker_verdict} on rounded vowels
({c_rnd['mouthPucker']:.3f} against {c_open['mouthPucker']:.3f} on open vowels{pucker_note}).

Generated by `python scripts/blender_readme.py` from `docs/blender_results.json` (load average
{r['load_average'][0]:.1f} while it ran).
"""


def update_readme(section: str) -> None:
    readme = ROOT / "README.md"
    text = readme.read_text()
    begin, end = "<!-- blender:begin -->", "<!-- blender:end -->"
    block = f"{begin}\n{section}{end}"
    if begin in text:
        text = re.sub(re.escape(begin) + ".*?" + re.escape(end), lambda _: block, text, flags=re.DOTALL)
    else:
        text = text.replace("## Benchmarks", f"{block}\n\n## Benchmarks", 1)
    readme.write_text(text)


def main() -> int:
    if "--readme-only" in sys.argv:
        results = json.loads(RESULTS.read_text())
    elif "--render-only" in sys.argv:  # keep the measured ARKit numbers, render again
        results = json.loads(RESULTS.read_text())
        results["render"] = render_frame()
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    else:
        results = {"arkit": measure_arkit(), "render": render_frame(), "load_average": list(os.getloadavg())}
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {RESULTS} and {IMAGE}")
    update_readme(readme_section(results))
    print("updated README.md (In Blender)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
