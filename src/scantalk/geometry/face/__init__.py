"""Finding the face on any mesh: units, pose, nose, mouth and lips, face-likeness.

One home for the face heuristics that ``inspect``, the animation pipeline's alignment, the
region finder (evaluation masks) and the procedural rig share:

* :mod:`.units`: one units rule from the size, and snapping a fitted scale to a unit;
* :mod:`.pose`: rotation, scale and position from geometry alone (symmetry plane, profile,
  ICP against the reference face), with a confidence; the landmark fit;
* :mod:`.features`: nose tip, face-likeness, the mouth (opening loop, landmarks or the lip
  contact line), in the model frame;
* :mod:`.cut`: a closed mouth cut open along its lip contact line, for the model's input only;
* :mod:`.reference`: the reference face (our own procedural head), :mod:`.surface`: sampling.

Boundary loops have one meaning everywhere: :func:`scantalk.geometry.topology.boundary_loops`.
"""

from __future__ import annotations

from scantalk.geometry.face.pose import (
           CONFIDENCE_THRESHOLD,
           PoseFit,
           estimate_pose,
           fit_landmarks,
)
from scantalk.geometry.face.units import UNIT_SCALE, UnitsGuess, guess_units, snap_scale

__all__ = [
           "CONFIDENCE_THRESHOLD",
           "UNIT_SCALE",
           "PoseFit",
           "UnitsGuess",
           "estimate_pose",
           "fit_landmarks",
           "guess_units",
           "snap_scale",
]
