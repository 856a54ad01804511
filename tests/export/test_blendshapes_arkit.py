"""The blendshape solve on the real ARKit mesh and its 52 blendshapes (../shared).

The default model animates the ARKit neutral from espeak-ng speech; the 51 shapes present (no
tongueOut) are solved and re-synthesised. Measured (scripts/blender_readme.py, README "In
Blender"): the issue's 10 % target is NOT met, because even unbounded weights leave a floor (the
model's motion is only partly in the span of ARKit's shapes, and largely needs negative weights
there); how far above 10 % depends on the default model. This test guards what the SOLVER owns:
the bounded weights stay within a small factor of the unbounded least-squares floor on the same
motion, far below the static and jawOpen-only baselines, and the phone-class behaviour.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.export.test_blendshapes import frame_visemes, viseme_means

pytestmark = [pytest.mark.shared, pytest.mark.slow]


def test_arkit_solve_follows_speech(shared_file):
    from scantalk.data.synthetic.arkit import ArkitRig
    from scantalk.data.tts import espeak_available, synthesize
    from scantalk.export.blendshapes import (
        BlendshapeRig,
        mouth_vertex_weights,
        region_error,
        solve_blendshapes,
    )
    from scantalk.geometry.regions import lip_and_upper_regions
    from scantalk.pipeline import animate

    if not espeak_available():
        pytest.skip("needs espeak-ng")
    ark = ArkitRig.load(shared_file("data/meshes/arkit/blendshapes"))
    rig = BlendshapeRig(ark.names, ark.neutral.vertices, ark.deltas, ark.neutral.faces, "arkit")
    assert rig.is_arkit and len(rig.names) >= 51
    utt = synthesize("Put the big map back on the table, please. Who knew you would go too?")
    verts = animate(ark.neutral, (utt.audio, utt.sample_rate), fps=30.0).vertices
    sol = solve_blendshapes(verts, rig, 30.0, vertex_weights=mouth_vertex_weights(rig.neutral, rig.faces))
    assert sol.info["projected_newton_converged"]
    lip, _ = lip_and_upper_regions(ark.neutral)
    err = region_error(rig.synthesize(sol.weights), verts, rig.neutral, lip)
    static = region_error(np.repeat(rig.neutral[None], len(verts), 0), verts, rig.neutral, lip)
    assert static["relative"] == pytest.approx(1.0)
    # the floor: unbounded least squares on the lip region alone (negative weights allowed)
    b = rig.deltas[:, lip].reshape(len(rig.names), -1).T
    x = (verts - rig.neutral[None])[:, lip].reshape(len(verts), -1).T
    unbounded = rig.neutral[None].repeat(len(verts), 0).astype(np.float64)
    unbounded[:, lip] += (b @ np.linalg.lstsq(b, x, rcond=None)[0]).T.reshape(len(verts), len(lip), 3)
    floor = region_error(unbounded, verts, rig.neutral, lip)["relative"]
    jaw = BlendshapeRig(("jawOpen",), rig.neutral, rig.deltas[[rig.names.index("jawOpen")]])
    jaw_err = region_error(jaw.synthesize(solve_blendshapes(verts, jaw, 30.0, vertex_weights=mouth_vertex_weights(
        rig.neutral, rig.faces)).weights), verts, rig.neutral, lip)["relative"]
    # bounds that hold for every default model so far (docs/blender_results.json has the measured values; the
    # retrained model's lip motion is less in ARKit's span, issue 11): within 3x the unbounded floor and better
    # than the jawOpen-only fit; a broken solver reaches neither
    assert floor <= err["relative"] <= 3.0 * floor
    assert err["relative"] < 0.95 * jaw_err
    m = viseme_means(sol.weights, rig.names,
                     frame_visemes([(p.symbol, p.start, p.end) for p in utt.phones], len(verts), 30.0))
    assert m["open"]["jawOpen"] > 1.5 * max(m["bilabial"]["jawOpen"], m["rounded"]["jawOpen"])
    # p/b/m: the lips part less than on open vowels (the closure ratio is ill-conditioned when jawOpen ~ 0 there)
    assert m["bilabial"]["lip_opening"] < m["open"]["lip_opening"]
    assert m["rounded"]["mouthPucker"] >= m["open"]["mouthPucker"]
