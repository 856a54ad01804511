"""The figures of ``docs/synthetic.md``, rendered from procedural heads only (no third-party meshes).

``python -m scantalk.data.synthetic.gallery docs/images`` writes:

- ``synthetic_poses.png``: one head in the rest pose and at each articulation parameter
  (jaw open, lips closed, rounded, spread, f/v tuck), front and side;
- ``synthetic_sequence.png``: frames of one espeak-ng sentence at the centres of its phones,
  front and side, with the phone list in the caption (printed);
- ``synthetic_topologies.png``: the same identity in the five triangulations, plus a decimated copy.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from scantalk.data.synthetic.articulation import (
    num_frames_for_duration,
    phones_to_tracks,
)
from scantalk.data.synthetic.head import TRIANGULATIONS, procedural_head
from scantalk.data.synthetic.phonemes import espeak_to_visemes
from scantalk.data.synthetic.render import contact_sheet, render, write_png
from scantalk.data.synthetic.rig import FaceRig
from scantalk.data.synthetic.transfer import decimate
from scantalk.data.tts import Voice, synthesize


def _views(rig: FaceRig, verts: np.ndarray, faces: np.ndarray, size: int) -> tuple[list, list]:
    c = rig.mouth.centre + np.array([0.0, 0.012, -0.025])
    front = [render(v, faces, view="front", size=size, center=c, extent=0.055) for v in verts]
    side = [render(v, faces, view="side", size=size, center=c, extent=0.055) for v in verts]
    return front, side


def poses(out: Path, size: int = 150) -> None:
    head = procedural_head(seed=0, resolution=6000, triangulation="grid-alt")
    rig = FaceRig.build(head)
    tracks = np.array([[0, 0, 0, 0, 0], [1, 0, 0, 0, 0], [0.2, 1, 0, 0, 0], [0.25, 0, 1, 0, 0],
                       [0.25, 0, 0, 1, 0], [0.1, 0, 0, 0, 1]], float)
    front, side = _views(rig, rig.animate(tracks), head.faces, size)
    write_png(out / "synthetic_poses.png", contact_sheet([front, side]))


def sequence(out: Path, text: str = "Bob fixed a warm blue map.", size: int = 120) -> list[str]:
    head = procedural_head(seed=4, resolution=5000, triangulation="random")
    rig = FaceRig.build(head)
    utt = synthesize(text, Voice("en-us", rate=150))
    fps = 30.0
    phones = [(p.symbol, p.start, p.end) for p in utt.phones]
    tracks = phones_to_tracks(phones, num_frames_for_duration(utt.duration, fps), fps)
    verts = rig.animate(tracks)
    visible = {"PP", "FF", "AA", "AE", "AO", "OW", "UW", "WW", "IY", "IH"}
    shown = [(p.symbol, int(round(0.5 * (p.start + p.end) * fps))) for p in utt.phones
             if espeak_to_visemes(p.symbol)[0][0] in visible and p.end - p.start > 0.03][:10]
    front, side = _views(rig, verts[[k for _, k in shown]], head.faces, size)
    write_png(out / "synthetic_sequence.png", contact_sheet([front, side]))
    return [s for s, _ in shown]


def topologies(out: Path, size: int = 170) -> None:
    row_f, row_w = [], []
    for tri in TRIANGULATIONS:
        m = procedural_head(seed=7, resolution=700, triangulation=tri)
        c = np.array([0.0, -0.02, 0.0])
        row_f.append(render(m.vertices, m.faces, view="front", size=size, center=c, extent=0.1))
        row_w.append(_wire(m, size, c))
    m = procedural_head(seed=7, resolution=1400, triangulation="grid")
    d, _ = decimate(m, cell=0.0075, jitter=0.5, seed=1)
    c = np.array([0.0, -0.02, 0.0])
    row_f.append(render(d.vertices, d.faces, view="front", size=size, center=c, extent=0.1))
    row_w.append(_wire(d, size, c))
    write_png(out / "synthetic_topologies.png", contact_sheet([row_f, row_w]))


def _wire(m, size: int, c: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """A front view with the triangle edges drawn in dark grey (edges sampled as points)."""
    img = render(m.vertices, m.faces, view="front", size=size, center=c, extent=0.1)
    v = m.vertices - c
    e = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
    front = (v[e[:, 0], 2] > -0.0) & (v[e[:, 1], 2] > -0.0)
    e = e[front]
    t = np.linspace(0, 1, 8)[None, :, None]
    pts = v[e[:, 0]][:, None] * (1 - t) + v[e[:, 1]][:, None] * t
    px = np.clip(((pts[..., 0] / 0.1) * 0.5 + 0.5) * (size - 1), 0, size - 1).astype(int).ravel()
    py = np.clip((0.5 - (pts[..., 1] / 0.1) * 0.5) * (size - 1), 0, size - 1).astype(int).ravel()
    img = img.copy()
    img[py, px] = (70, 60, 55)
    return img


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0] if args else "docs/images")
    out.mkdir(parents=True, exist_ok=True)
    poses(out)
    topologies(out)
    shown = sequence(out)
    print("synthetic_sequence.png phones:", " ".join(shown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
