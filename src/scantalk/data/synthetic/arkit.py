"""A second, artist-made rig: the 52 ARKit blendshapes driven by the same articulation tracks.

``ArkitRig.load(directory)`` reads ``Neutral.obj`` and the 52 ARKit shapes (``jawOpen.obj``,
``mouthClose.obj``, ...; e.g. ``../shared/data/meshes/arkit/blendshapes``) and keeps the deltas
(shape - neutral). :meth:`ArkitRig.weights` maps (T, 5) tracks (``articulation.PARAMS``) to (T, 52)
blendshape weights in [0, 1]; :meth:`ArkitRig.animate` returns neutral + sum_k w_k delta_k.

Mapping (the ARKit conventions: ``mouthClose`` closes the lips *against* an open jaw, so it is
scaled by ``jawOpen``):
jawOpen = jaw * s_jaw (s_jaw chosen so that jaw = 1 moves the chin by ``chin_travel`` metres);
mouthClose = close * jawOpen; mouthPress{L,R} = 0.35 close; mouthFunnel = 0.35 round;
mouthPucker = 0.5 round; mouthStretch{L,R} = 0.35 spread; mouthSmile{L,R} = 0.3 spread;
mouthRollLower = 0.75 tuck; mouthUpperUp{L,R} = 0.25 tuck + 0.15 jaw (1 - close);
mouthLowerDown{L,R} = 0.35 jaw (1 - close); mouthShrugUpper = 0.2 tuck.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scantalk.constants import ARKIT_NAMES
from scantalk.errors import DataError, MeshError
from scantalk.geometry.io import read_mesh
from scantalk.geometry.mesh import Mesh


@dataclass
class ArkitRig:
    """Neutral mesh + blendshape deltas. ``deltas`` (K, V, 3) float64 for ``names`` (K <= 52)."""

    neutral: Mesh
    names: tuple[str, ...]
    deltas: np.ndarray
    jaw_scale: float = 1.0

    @staticmethod
    def load(directory: str | Path, *, chin_travel: float = 0.013) -> "ArkitRig":
        """Read ``Neutral.obj`` and every ``<name>.obj`` of :data:`ARKIT_NAMES` present in ``directory``.

        Raises:
            DataError: no ``Neutral.obj``, no ``jawOpen.obj``, or a shape whose vertex count differs.
        """

        d = Path(directory)
        neutral_path = d / "Neutral.obj"
        if not neutral_path.is_file():
            raise DataError(f"{neutral_path}: ARKit rig needs a Neutral.obj")
        neutral = read_mesh(neutral_path)
        names, deltas = [], []
        for name in ARKIT_NAMES:
            p = d / f"{name}.obj"
            if not p.is_file():
                continue
            shape = read_mesh(p)
            if shape.num_vertices != neutral.num_vertices:
                raise DataError(f"{p}: {shape.num_vertices} vertices, Neutral.obj has {neutral.num_vertices}")
            names.append(name)
            deltas.append(shape.vertices - neutral.vertices)
        if "jawOpen" not in names:
            raise DataError(f"{d}: ARKit rig needs jawOpen.obj")
        delta = np.stack(deltas)
        jaw = delta[names.index("jawOpen")]
        travel = float(np.linalg.norm(jaw, axis=1).max())
        scale = min(1.0, chin_travel / travel) if travel > 0 else 1.0
        return ArkitRig(neutral, tuple(names), delta, scale)

    @staticmethod
    def procedural(mesh: Mesh) -> "ArkitRig":
        """An ARKit-named rig built on any face mesh (VOCA frame, metres) from the procedural
        mouth rig (:class:`~scantalk.data.synthetic.rig.FaceRig`), no third-party data:
        jawOpen (jaw = 1), mouthClose (closure against the open jaw), mouthPucker (rounding x 2),
        mouthStretchLeft / Right (spreading on each side, x > 0 is the subject's left) and
        mouthRollLower (the f/v tuck)."""
        from scantalk.data.synthetic.rig import FaceRig

        rig = FaceRig.build(mesh)
        unit = np.array([[1, 0, 0, 0, 0], [1, 1, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 1, 0],
                         [0, 0, 0, 0, 1]], dtype=np.float64)
        jaw, jaw_close, rnd, spread, tuck = rig.displacements(unit).astype(np.float64)
        side = 1.0 / (1.0 + np.exp(-(mesh.vertices[:, 0] - rig.mouth.centre[0]) / (0.15 * rig.mouth.half_width)))
        shapes = {"jawOpen": jaw, "mouthClose": jaw_close - jaw, "mouthPucker": 2.0 * rnd,
                  "mouthStretchLeft": spread * side[:, None] / 0.35,
                  "mouthStretchRight": spread * (1.0 - side)[:, None] / 0.35,
                  "mouthRollLower": tuck / 0.75}
        names = tuple(n for n in ARKIT_NAMES if n in shapes)
        return ArkitRig(mesh, names, np.stack([shapes[n] for n in names]), 1.0)

    def weights(self, tracks: np.ndarray) -> np.ndarray:
        """(T, 5) articulation tracks -> (T, K) blendshape weights in [0, 1], in ``self.names`` order."""
        tr = np.asarray(tracks, dtype=np.float64)
        if tr.ndim != 2 or tr.shape[1] != 5:
            raise MeshError(f"ARKit rig: tracks must be (T, 5), got {tr.shape}")
        jaw, close, rnd, spread, tuck = (np.clip(tr[:, i], 0.0, 1.0) for i in range(5))
        jaw_w = jaw * self.jaw_scale
        table = {
            "jawOpen": jaw_w,
            "mouthClose": close * jaw_w,
            "mouthPressLeft": 0.35 * close, "mouthPressRight": 0.35 * close,
            "mouthFunnel": 0.35 * rnd, "mouthPucker": 0.5 * rnd,
            "mouthStretchLeft": 0.35 * spread, "mouthStretchRight": 0.35 * spread,
            "mouthSmileLeft": 0.3 * spread, "mouthSmileRight": 0.3 * spread,
            "mouthRollLower": 0.75 * tuck,
            "mouthShrugUpper": 0.2 * tuck,
            "mouthUpperUpLeft": 0.25 * tuck + 0.15 * jaw * (1 - close),
            "mouthUpperUpRight": 0.25 * tuck + 0.15 * jaw * (1 - close),
            "mouthLowerDownLeft": 0.35 * jaw * (1 - close), "mouthLowerDownRight": 0.35 * jaw * (1 - close),
        }
        out = np.zeros((tr.shape[0], len(self.names)))
        for k, name in enumerate(self.names):
            if name in table:
                out[:, k] = table[name]
        return np.clip(out, 0.0, 1.0)

    def animate(self, tracks: np.ndarray) -> np.ndarray:
        """(T, 5) tracks -> (T, V, 3) float32 vertex positions (metres)."""
        w = self.weights(tracks)
        disp = np.einsum("tk,kvc->tvc", w, self.deltas)
        return (self.neutral.vertices[None] + disp).astype(np.float32)
