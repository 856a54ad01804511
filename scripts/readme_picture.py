"""The README's first-command picture: frames of ``scantalk head face.ply`` + ``scantalk animate face.ply
--text "..."`` with the embedded default model, at the centres of visible phones (front view, full face
and mouth close-up), written to ``docs/images/first_command.png``.

    python scripts/readme_picture.py [--out docs/images/first_command.png]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path


TEXT = "Put the big map back on the table, please."


def main() -> int:
    import scantalk
    from scantalk.cli import main as cli
    from scantalk.data.synthetic.phonemes import espeak_to_visemes
    from scantalk.data.synthetic.render import contact_sheet, render, write_png
    from scantalk.data.synthetic.rig import locate_mouth
    from scantalk.data.tts import Voice, synthesize
    from scantalk.geometry.io import read_mesh

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/images/first_command.png"))
    ap.add_argument("--size", type=int, default=120)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        face_path = Path(tmp) / "face.ply"
        if cli(["head", str(face_path), "--overwrite"]) != 0:
            return 1
        face = read_mesh(face_path)
        anim = scantalk.animate(face_path, text=TEXT)
    utt = synthesize(TEXT, Voice("en-us"))
    visible = {"PP", "FF", "AA", "AE", "AO", "OW", "UW", "WW", "IY", "IH"}
    shown = [(p.symbol, int(round(0.5 * (p.start + p.end) * anim.fps))) for p in utt.phones
             if espeak_to_visemes(p.symbol)[0][0] in visible and p.end - p.start > 0.03][:8]
    frames = [min(k, anim.vertices.shape[0] - 1) for _, k in shown]
    mouth = locate_mouth(face)
    bbox = face.vertices.max(0) - face.vertices.min(0)
    full = [render(anim.vertices[k], face.faces, size=args.size, center=(face.vertices.max(0) + face.vertices.min(0)) / 2,
                   extent=0.55 * float(bbox[:2].max())) for k in frames]
    close = [render(anim.vertices[k], face.faces, size=args.size, center=mouth.centre, extent=2.2 * mouth.half_width)
             for k in frames]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_png(args.out, contact_sheet([full, close]))
    print(args.out, "phones:", " ".join(s for s, _ in shown), "frames:", frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
