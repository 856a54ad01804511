"""Score a dataset split: predictions from a folder of ``.npy`` files or from a model, masks from files or derived.

:func:`evaluate_dataset` is what ``scantalk evaluate`` runs; it returns a JSON-serialisable report with the
metrics of :func:`scantalk.evaluate.metrics.compute_metrics`, the per-sequence rows, the mask file (or
"derived") of every topology and the sequences that were skipped and why.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.data.masks import find_dataset_masks, load_regions
from scantalk.errors import DataError, ScanTalkError
from scantalk.evaluate.metrics import compute_metrics
from scantalk.evaluate.report import save_array
from scantalk.nn.checkpoint import load_model
from scantalk.nn.inference import predict_displacements

__all__ = ["evaluate_dataset", "PredictionFolder", "model_predictor", "resolve_masks"]

log = logging.getLogger(__name__)

Predictor = Callable[[Any], np.ndarray]  # Sequence -> (T, V, 3) prediction


class PredictionFolder:
    """Predictions stored as ``DIR/<sequence name>.npy`` ((T, V, 3) or (T, 3V), metres).

    ``DIR/<dataset>/<sequence name>.npy`` is also accepted (the layout ``--save-predictions`` writes for pools).
    """

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise DataError(f"{self.directory}: no such predictions folder")

    def path_for(self, seq: Any) -> Path | None:
        for cand in (self.directory / f"{seq.name}.npy", self.directory / seq.dataset / f"{seq.name}.npy"):
            if cand.is_file():
                return cand
        return None

    def __call__(self, seq: Any) -> np.ndarray:
        path = self.path_for(seq)
        if path is None:
            raise DataError(f"{self.directory / (seq.name + '.npy')}: no prediction for sequence {seq.name}")
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:
            raise DataError(f"{path}: not a readable .npy array ({exc})") from exc
        v = seq.template.shape[0]
        if arr.ndim == 2 and arr.shape[1] == 3 * v:
            arr = arr.reshape(arr.shape[0], v, 3)
        if arr.ndim != 3 or arr.shape[1:] != (v, 3):
            raise DataError(f"{path}: prediction of shape {arr.shape}, but {seq.name} has {v} vertices (T, {v}, 3)")
        if not np.isfinite(arr).all():
            raise DataError(f"{path}: the prediction contains NaN or infinite values")
        return arr


def model_predictor(checkpoint: str | Path, device: str = "cpu") -> Predictor:
    """A predictor running a trained model (``scantalk.nn.checkpoint.load_model``) on each sequence.

    The model sees the sequence's neutral mesh (metres, VOCA frame) and 16 kHz audio and predicts at the
    sequence's fps; the prediction is ``template + displacement``.
    """

    model = load_model(checkpoint)
    try:
        model = model.to(device).eval()
    except AttributeError:
        pass

    def predict(seq: Any) -> np.ndarray:
        template = np.asarray(seq.template, dtype=np.float64)
        disp, _ = predict_displacements(model, template, seq.faces, seq.audio, seq.fps, device=device)
        return (template[None].astype(np.float32) + disp).astype(np.float32)

    return predict


def resolve_masks(
    dataset: Any,
    topology: str,
    template: np.ndarray,
    faces: np.ndarray | None,
    lip_mask: str | Path | None,
    upper_mask: str | Path | None,
) -> Any:
    """Regions of one topology: the given files, else the dataset's published files in its folder, else derived."""

    if lip_mask is None or upper_mask is None:
        root = getattr(dataset, "root", None)
        fmt = getattr(dataset, "format", "")
        if root is not None and fmt:
            found_lip, found_upper = find_dataset_masks(root, fmt)
            lip_mask = lip_mask or found_lip
            upper_mask = upper_mask or found_upper
    return load_regions(template, faces, lip_mask, upper_mask)


def _connectivity_key(num_vertices: int, faces: np.ndarray | None) -> str:
    import hashlib

    digest = "none" if faces is None else hashlib.sha1(np.ascontiguousarray(faces, dtype=np.int64).tobytes()).hexdigest()
    return f"{num_vertices}:{digest}"


def _datasets_of(data: Any) -> list[Any]:
    return list(getattr(data, "datasets", [data]))


def evaluate_dataset(
    data: Any,
    predictor: Predictor,
    *,
    lip_mask: str | Path | None = None,
    upper_mask: str | Path | None = None,
    allow_missing: bool = False,
    save_predictions: str | Path | None = None,
    split: str = "",
    protocol: str = "",
    progress: Callable[[int, int, str], None] | None = None,
) -> dict[str, Any]:
    """Score every sequence of ``data`` (a SequenceDataset, a split subset or a MixedPool).

    Args:
        data: the sequences to score.
        predictor: Sequence -> (T, V, 3) prediction (e.g. :class:`PredictionFolder`, :func:`model_predictor`).
        lip_mask, upper_mask: mask files applied to every topology (validated against its vertex count);
            None = the dataset's published files in its folder, else regions derived from the neutral mesh.
        allow_missing: skip (and report) sequences whose prediction or data is missing/bad instead of raising.
        save_predictions: write each prediction to ``DIR/<name>.npy`` (float32, atomic).
        split, protocol: recorded in the report.

    Raises:
        DataError: a missing prediction (unless ``allow_missing``), nothing left to score, bad masks.
    """

    preds, gts, tmpls, lips, uppers, names, rows = [], [], [], [], [], [], []
    masks: dict[str, Any] = {}
    by_connectivity: dict[str, Any] = {}
    skipped = [{"name": n, "reason": r, "stage": "dataset"} for n, r in getattr(data, "skipped", [])]
    total = len(data)
    position = 0
    for ds in _datasets_of(data):
        for k in range(len(ds)):
            position += 1
            name = ds.names[k]
            try:
                seq = ds[k]
                pred = predictor(seq)
            except ScanTalkError as exc:
                if not allow_missing:
                    raise
                skipped.append({"name": name, "reason": str(exc), "stage": "evaluate"})
                log.warning("skipping %s: %s", name, exc)
                continue
            if seq.topology not in masks:
                # one set of regions per CONNECTIVITY (vertex count + faces): the subjects of a published
                # dataset share their topology, so they are scored with the same derived regions
                conn = _connectivity_key(seq.template.shape[0], seq.faces)
                if conn not in by_connectivity:
                    by_connectivity[conn] = resolve_masks(ds, seq.topology, seq.template.astype(np.float64),
                                                          seq.faces, lip_mask, upper_mask)
                masks[seq.topology] = by_connectivity[conn]
                if masks[seq.topology].derived:
                    log.info("%s: lip/upper-face regions derived automatically (%s)", seq.topology,
                             masks[seq.topology].details.get("method"))
            reg = masks[seq.topology]
            if save_predictions is not None:
                sub = Path(save_predictions) / seq.dataset if hasattr(data, "datasets") else Path(save_predictions)
                save_array(sub / f"{seq.name}.npy", np.asarray(pred, dtype=np.float32))
            preds.append(pred)
            gts.append(seq.vertices)
            tmpls.append(seq.template)
            lips.append(reg.lip_idx)
            uppers.append(reg.upper_idx)
            names.append(seq.name)
            rows.append({"name": seq.name, "dataset": seq.dataset, "subject": seq.subject, "topology": seq.topology,
                         "lip_mask": reg.lip_source, "upper_mask": reg.upper_source})
            if progress is not None:
                progress(position, total, seq.name)
    if not preds:
        detail = "; ".join(f"{s['name']}: {s['reason']}" for s in skipped[:3])
        raise DataError(f"nothing to evaluate: no sequence has both data and a prediction ({detail})")
    metrics = compute_metrics(preds, gts, tmpls, lips, uppers, names=names)
    for row, per in zip(rows, metrics["per_sequence"]):
        row.update(per)
    datasets = _datasets_of(data)
    return {
        "dataset": ", ".join(f"{d.name} ({getattr(d, 'format', '')}, {d.root})" for d in datasets),
        "split": split,
        "protocol": protocol,
        "metrics": {k: v for k, v in metrics.items() if k not in ("per_sequence", "lve_per_frame")},
        "masks": {key: reg.to_dict() for key, reg in masks.items()},
        "sequences": rows,
        "skipped": skipped,
        "lve_per_frame": metrics["lve_per_frame"],
    }
