"""Units of a face mesh: one rule from its size, and the snapping of a fitted scale to a unit.

A head, face mask or bust with shoulders is 0.1-1 m across. The largest bounding-box extent
``e`` therefore means metres when ``0.1 <= e < 1``, centimetres when ``10 <= e < 100`` and
millimetres when ``100 <= e < 1000``; anything else (1-10: decimetres? inches? a model
scaled by hand) is ``"unknown"``. :func:`snap_scale` turns a scale fitted against the
reference face into the nearest unit when it is within :data:`SNAP_TOLERANCE` of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SNAP_TOLERANCE", "UNIT_SCALE", "UnitsGuess", "guess_units", "snap_scale"]

#: metres per unit
UNIT_SCALE: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: a fitted scale within this relative distance of a unit's scale is taken to be that unit
SNAP_TOLERANCE = 0.08
_RANGES = (("m", 0.1, 1.0), ("cm", 10.0, 100.0), ("mm", 100.0, 1000.0))


@dataclass(frozen=True)
class UnitsGuess:
    """``unit`` ("m", "cm", "mm" or "unknown"), ``scale_to_metres`` (None when unknown) and why."""

    unit: str
    scale_to_metres: float | None
    largest_extent: float
    reason: str

    def to_dict(self) -> dict:
        return {"guess": self.unit, "scale_to_metres": self.scale_to_metres,
                "largest_extent": self.largest_extent, "reason": self.reason}


def guess_units(vertices_or_extent: np.ndarray | float) -> UnitsGuess:
    """Units from the largest bounding-box extent (of a (V, 3) array, or the extent itself)."""
    if np.ndim(vertices_or_extent) == 0:
        extent = float(vertices_or_extent)
    else:
        v = np.asarray(vertices_or_extent, dtype=np.float64).reshape(-1, 3)
        v = v[np.isfinite(v).all(axis=1)]
        extent = float(np.max(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0
    if not extent > 0:
        return UnitsGuess("unknown", None, extent, "all vertices coincide")
    for unit, lo, hi in _RANGES:
        if lo <= extent < hi:
            metres = extent * UNIT_SCALE[unit]
            return UnitsGuess(unit, UNIT_SCALE[unit], extent,
                              f"largest extent {extent:.4g} {unit} = {metres:.3g} m, head- or bust-sized")
    return UnitsGuess("unknown", None, extent,
                      f"largest extent {extent:.4g} is not 0.1-1 m in m, cm or mm")


def snap_scale(scale: float) -> tuple[str, float]:
    """(unit, scale): the unit whose metres-per-unit is within :data:`SNAP_TOLERANCE` of ``scale``,
    else ``("unknown", scale)``."""
    for unit, factor in UNIT_SCALE.items():
        if abs(scale / factor - 1.0) <= SNAP_TOLERANCE:
            return unit, factor
    return "unknown", float(scale)
