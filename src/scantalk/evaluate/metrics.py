"""LVE, MVE and FDD exactly as the field's code computes them (``../shared/parity/README.md`` §5).

Per sequence the prediction and the ground truth are first truncated to their common length; frames are
then pooled over all sequences:

* **LVE** (lip vertex error) = mean over pooled frames of ``max_{v in lips} ||gt_v - pred_v||^2``: the
  SQUARED Euclidean distance, no square root. Units: data units squared (m^2).
* **MVE** (mean vertex error) = mean over pooled frames and all vertices of ``||gt_v - pred_v||`` (with the
  square root, as ScanTalk's script; the paper's text says a per-frame max). Units: data units (m).
* **FDD** (upper-face dynamics deviation), per sequence:
  ``mean_{v in upper}(std_t ||gt_v(t) - tmpl_v||^2) - mean_{v in upper}(std_t ||pred_v(t) - tmpl_v||^2)``
  (population std, ddof 0), signed, averaged over sequences; ``abs_fdd`` averages the absolute values.
  Units: m^2.

Everything is computed in float64 (inputs of any float dtype are cast), vectorised over frames and vertices.

Millimetre variants reported beside them (``unit_scale`` = metres per data unit, 1 for metres):

=================  ===============================  ============================================================
key                formula (data in metres)         meaning
=================  ===============================  ============================================================
``mve_mm``         ``mve * 1e3``                    mean vertex error in mm
``lve_mm2``        ``lve * 1e6``                    LVE in mm^2 (it is a squared distance)
``lve_rms_mm``     ``sqrt(lve) * 1e3``              root of LVE: an RMS-of-max lip error in mm
``fdd_mm2``        ``fdd * 1e6``                    FDD in mm^2 (``abs_fdd_mm2`` likewise)
``lve_paper``      ``lve * 1e5``                    the number papers print under "LVE (x1e-5 mm)" (really m^2)
``fdd_paper``      ``fdd * 1e7``                    the number papers print under "FDD (x1e-7)" (m^2)
``mve_paper``      ``mve * 1e3``                    the number papers print under "MVE (x1e-3 mm)" (m)
=================  ===============================  ============================================================
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scantalk.errors import DataError

__all__ = ["compute_metrics", "sequence_errors", "METRIC_UNITS"]

#: unit of each headline metric, for reports
METRIC_UNITS = {
    "lve": "m^2", "mve": "m", "fdd": "m^2", "abs_fdd": "m^2",
    "lve_mm2": "mm^2", "lve_rms_mm": "mm", "mve_mm": "mm", "fdd_mm2": "mm^2", "abs_fdd_mm2": "mm^2",
    "lve_paper": "x1e-5 m^2", "fdd_paper": "x1e-7 m^2", "mve_paper": "x1e-3 m",
}


def _per_sequence(values: Any, count: int) -> list[np.ndarray]:
    """One index array per sequence from a shared index array / list, or a list of per-sequence arrays."""
    if isinstance(values, (list, tuple)) and values and all(np.ndim(v) >= 1 for v in values):
        if len(values) != count:
            raise DataError(f"{len(values)} per-sequence masks for {count} sequences")
        return [np.asarray(v) for v in values]
    return [np.asarray(values)] * count


def _check_index(idx: np.ndarray, num_vertices: int, what: str) -> np.ndarray:
    idx = np.asarray(idx).reshape(-1)
    if idx.dtype == bool:
        if idx.size != num_vertices:
            raise DataError(f"{what} mask: {idx.size} booleans for {num_vertices} vertices")
        idx = np.flatnonzero(idx)
    if not np.issubdtype(idx.dtype, np.integer):
        raise DataError(f"{what} indices must be integers, got {idx.dtype}")
    if idx.size == 0:
        raise DataError(f"{what} indices are empty")
    if idx.min() < 0 or idx.max() >= num_vertices:
        raise DataError(
            f"{what} indices range {idx.min()}..{idx.max()}, outside the mesh's {num_vertices} vertices "
            "(wrong mask file for this topology, or a 1-based MATLAB file read as 0-based?)"
        )
    return idx.astype(np.int64)


def sequence_errors(
    prediction: np.ndarray,
    ground_truth: np.ndarray,
    template: np.ndarray,
    lip_idx: np.ndarray,
    upper_idx: np.ndarray,
) -> dict[str, Any]:
    """The per-sequence pieces of the metrics (float64).

    Args:
        prediction: (T_p, V, 3) or (T_p, 3V) predicted positions.
        ground_truth: (T_g, V, 3) or (T_g, 3V) ground-truth positions (same units).
        template: (V, 3) neutral mesh.
        lip_idx, upper_idx: 0-based vertex indices (or (V,) boolean masks).

    Returns:
        ``frames`` (common length T), ``lve_per_frame`` (T,) squared max lip error, ``dist_sum`` (sum of the
        T*V distances), ``num_entries`` (T*V), ``fdd`` (signed, this sequence), ``mve``/``lve`` of this sequence.
    """
    tmpl = np.asarray(template, dtype=np.float64)
    if tmpl.ndim == 1:
        tmpl = tmpl.reshape(-1, 3)
    v = tmpl.shape[0]
    pred = np.asarray(prediction, dtype=np.float64).reshape(-1, v, 3)
    gt = np.asarray(ground_truth, dtype=np.float64).reshape(-1, v, 3)
    t = min(pred.shape[0], gt.shape[0])
    if t == 0:
        raise DataError("a prediction or ground truth has no frames")
    pred, gt = pred[:t], gt[:t]
    if not (np.isfinite(pred).all() and np.isfinite(gt).all()):
        raise DataError("NaN or infinite values in a prediction or ground truth")
    lips = _check_index(lip_idx, v, "lip")
    upper = _check_index(upper_idx, v, "upper-face")
    diff = gt - pred
    sq = np.einsum("tvc,tvc->tv", diff, diff)  # (T, V) squared distances
    dist = np.sqrt(sq)
    lve_frames = sq[:, lips].max(axis=1)
    mg = gt[:, upper] - tmpl[upper]
    mp = pred[:, upper] - tmpl[upper]
    motion_gt = np.einsum("tuc,tuc->tu", mg, mg)  # (T, U) ||gt - tmpl||^2
    motion_pred = np.einsum("tuc,tuc->tu", mp, mp)
    fdd = float(np.mean(np.std(motion_gt, axis=0)) - np.mean(np.std(motion_pred, axis=0)))
    return {
        "frames": int(t),
        "pred_frames": int(np.asarray(prediction).shape[0]),
        "gt_frames": int(np.asarray(ground_truth).shape[0]),
        "lve_per_frame": lve_frames,
        "dist_sum": float(dist.sum()),
        "num_entries": int(dist.size),
        "mve": float(dist.mean()),
        "lve": float(lve_frames.mean()),
        "fdd": fdd,
    }


def compute_metrics(
    predictions: list[np.ndarray] | np.ndarray,
    ground_truths: list[np.ndarray] | np.ndarray,
    templates: list[np.ndarray] | np.ndarray,
    lip_idx: np.ndarray | list[np.ndarray],
    upper_idx: np.ndarray | list[np.ndarray],
    *,
    names: list[str] | None = None,
    unit_scale: float = 1.0,
) -> dict[str, Any]:
    """LVE / MVE / FDD over a test set, as the field computes them (see the module docstring).

    Args:
        predictions: one (T_i, V, 3) array per sequence (data units, metres for the published datasets).
        ground_truths: one (T_i', V, 3) array per sequence; each pair is truncated to its common length.
        templates: one (V, 3) neutral per sequence, or a single (V, 3) shared by all.
        lip_idx, upper_idx: 0-based vertex indices (or boolean masks), shared, or one per sequence
            (mixed topologies).
        names: sequence names for ``per_sequence`` (default ``seq_000`` ...).
        unit_scale: metres per data unit, for the mm variants (1 for metres, 1e-3 for millimetres).

    Returns:
        ``lve``, ``mve``, ``fdd``, ``abs_fdd`` (data units), ``frames`` (pooled), ``sequences``, the mm and
        paper-table variants (``mve_mm``, ``lve_mm2``, ``lve_rms_mm``, ``fdd_mm2``, ``abs_fdd_mm2``,
        ``lve_paper``, ``fdd_paper``, ``mve_paper``), ``lve_per_frame`` (list, pooling order) and
        ``per_sequence`` (list of dicts: name, frames, pred_frames, gt_frames, lve, mve, fdd).

    Raises:
        DataError: mismatched list lengths, vertex counts or masks outside the mesh, NaN values, no sequences.
    """
    preds = list(predictions)
    gts = list(ground_truths)
    if len(preds) != len(gts):
        raise DataError(f"{len(preds)} predictions but {len(gts)} ground truths")
    if not preds:
        raise DataError("no sequences to evaluate")
    n = len(preds)
    if isinstance(templates, np.ndarray) and templates.ndim == 2:
        tmpls = [templates] * n
    else:
        tmpls = list(templates)
        if len(tmpls) == 1 and n > 1:
            tmpls = tmpls * n
        if len(tmpls) != n:
            raise DataError(f"{len(tmpls)} templates for {n} sequences")
    lips = _per_sequence(lip_idx, n)
    uppers = _per_sequence(upper_idx, n)
    names = list(names) if names is not None else [f"seq_{k:03d}" for k in range(n)]
    if len(names) != n:
        raise DataError(f"{len(names)} names for {n} sequences")

    per_frame: list[np.ndarray] = []
    per_seq: list[dict[str, Any]] = []
    dist_sum, entries = 0.0, 0
    for k in range(n):
        v = np.asarray(tmpls[k]).reshape(-1, 3).shape[0]
        for arr, what in ((preds[k], "prediction"), (gts[k], "ground truth")):
            a = np.asarray(arr)
            if a.size % (v * 3) != 0 or (a.ndim == 3 and a.shape[1:] != (v, 3)):
                raise DataError(f"{what} of {names[k]} has shape {a.shape}, the template has {v} vertices")
        try:
            e = sequence_errors(preds[k], gts[k], tmpls[k], lips[k], uppers[k])
        except DataError as exc:
            raise DataError(f"{names[k]}: {exc}") from exc
        per_frame.append(e["lve_per_frame"])
        dist_sum += e["dist_sum"]
        entries += e["num_entries"]
        per_seq.append({
            "name": names[k], "frames": e["frames"], "pred_frames": e["pred_frames"], "gt_frames": e["gt_frames"],
            "lve": e["lve"], "mve": e["mve"], "fdd": e["fdd"],
        })
    pooled = np.concatenate(per_frame)
    fdds = np.array([s["fdd"] for s in per_seq], dtype=np.float64)
    lve = float(pooled.mean())
    mve = dist_sum / entries
    fdd, abs_fdd = float(fdds.mean()), float(np.abs(fdds).mean())
    s1, s2 = unit_scale * 1e3, (unit_scale * 1e3) ** 2
    m1, m2 = unit_scale, unit_scale**2
    for s in per_seq:
        s.update(mve_mm=s["mve"] * s1, lve_mm2=s["lve"] * s2, fdd_mm2=s["fdd"] * s2)
    return {
        "lve": lve,
        "mve": float(mve),
        "fdd": fdd,
        "abs_fdd": abs_fdd,
        "frames": int(pooled.size),
        "sequences": n,
        "mve_mm": float(mve) * s1,
        "lve_mm2": lve * s2,
        "lve_rms_mm": float(np.sqrt(lve)) * s1,
        "fdd_mm2": fdd * s2,
        "abs_fdd_mm2": abs_fdd * s2,
        "lve_paper": lve * m2 * 1e5,
        "fdd_paper": fdd * m2 * 1e7,
        "mve_paper": float(mve) * m1 * 1e3,
        "lve_per_frame": pooled.tolist(),
        "per_sequence": per_seq,
        "units": dict(METRIC_UNITS),
    }
