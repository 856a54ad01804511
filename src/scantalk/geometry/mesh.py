"""The :class:`Mesh` record shared by every stage of scantalk."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scantalk.errors import MeshError


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh or a point cloud.

    Attributes:
        vertices: (V, 3) float64 positions, in the file's own units.
        faces: (F, 3) int64 0-based vertex indices, or ``None`` for a point cloud.
        source: the file the mesh was read from, if any (used in error messages).
    """

    vertices: np.ndarray
    faces: np.ndarray | None = None
    source: Path | None = field(default=None)

    def __post_init__(self) -> None:
        name = str(self.source) if self.source is not None else "<array>"
        v = np.ascontiguousarray(np.asarray(self.vertices, dtype=np.float64))
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"{name}: vertices must have shape (V, 3), got {v.shape}")
        object.__setattr__(self, "vertices", v)
        if self.faces is not None:
            f = np.asarray(self.faces)
            if f.size == 0:
                f = np.zeros((0, 3), dtype=np.int64)
            if f.ndim != 2 or f.shape[1] != 3:
                raise MeshError(f"{name}: faces must have shape (F, 3), got {f.shape}")
            if not np.issubdtype(f.dtype, np.integer):
                if not np.all(np.mod(f, 1) == 0):
                    raise MeshError(f"{name}: face indices must be integers")
            object.__setattr__(self, "faces", np.ascontiguousarray(f, dtype=np.int64))
        if self.source is not None and not isinstance(self.source, Path):
            object.__setattr__(self, "source", Path(self.source))

    @property
    def name(self) -> str:
        """A label for messages: the source path, or ``<array>``."""
        return str(self.source) if self.source is not None else "<array>"

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return 0 if self.faces is None else int(self.faces.shape[0])

    @property
    def is_point_cloud(self) -> bool:
        """True when the mesh has no faces."""
        return self.faces is None or self.faces.shape[0] == 0

    def with_vertices(self, vertices: np.ndarray) -> "Mesh":
        """The same connectivity with new (V, 3) positions."""
        return Mesh(vertices, self.faces, self.source)
