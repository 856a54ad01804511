"""Write ``src/scantalk/assets/reference_face.npz``: the reference face of the pose fit.

It is sampled from our own procedural head (``scantalk.data.synthetic.head.reference_face_arrays``),
so it ships with the package; ``tests/geometry/test_face_reference.py`` checks the file is current.

    python scripts/make_reference_face.py
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from scantalk.atomic import atomic_write_bytes
from scantalk.data.synthetic.head import reference_face_arrays

OUT = Path(__file__).resolve().parents[1] / "src" / "scantalk" / "assets" / "reference_face.npz"


def main() -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **reference_face_arrays())
    atomic_write_bytes(OUT, buf.getvalue())
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.0f} KB)")


if __name__ == "__main__":
    main()
