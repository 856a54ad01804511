"""Training / evaluation sequences read lazily from the published dataset layouts.

Every dataset yields :class:`Sequence` records (audio 16 kHz mono float32, neutral mesh, ground-truth
vertices (T, V, 3) float32 in metres at the dataset's fps, subject, dataset name, topology key). The
layouts are read exactly as published (``docs/reference.md``, "Data"):

=====================  ==========================================================================================
:class:`VocasetOfficial`  ``data_verts.npy`` (N, 5023, 3) memory-mapped, 60 fps; ``raw_audio_fixed.pkl``
                          ``[subject][sentence] -> {'audio', 'sample_rate'}``; ``templates.pkl`` subject ->
                          (5023, 3); ``subj_seq_to_idx.pkl`` ``[subject][sentence][frame] -> row``; faces from
                          a FLAME mesh file (``FLAME_sample.ply``). Every 2nd frame is used (30 fps).
:class:`VocasetFaceFormer` ``vertices_npy/<subject>_<sentence>.npy`` (T, 15069) 60 fps -> every 2nd frame;
                          ``wav/<same>.wav``; ``templates.pkl``; faces from a FLAME mesh file.
:class:`Biwi6`            ``vertices/<subj>_<seq>.npy``, ``wav/<subj>_<seq>.wav``, ``templates/<subj>.obj``;
                          25 fps; wav files whose 4th character is ``e`` (emotional takes) are skipped.
:class:`Multiface`        ``vertices/<date>_<seq>.npy``, ``wav/``, ``templates/<date>.ply``; 30 fps.
:class:`GenericDataset`   the scantalk generic layout (``docs/interfaces.md``): ``dataset.json``,
                          ``meshes/``, ``sequences/<seq>/meta.json`` + ``vertices.npy`` + audio.
=====================  ==========================================================================================

Datasets are lazy: construction indexes the files and checks what is cheap to check (files present, array
shapes from the ``.npy`` headers, vertex counts against the template, audio headers, audio duration against
``frames / fps``); a sequence that fails is left out and reported in ``dataset.skipped`` as ``(name, reason)``
(``strict=True`` raises :class:`~scantalk.errors.DataError` instead). ``check="full"`` (or
:meth:`SequenceDataset.validate`) also reads every frame and decodes every audio clip, so that nothing can
fail later mid-epoch (NaN frames, corrupt audio). Without it, :meth:`SequenceDataset.__getitem__` raises
``DataError`` naming the file for such a sequence and :meth:`SequenceDataset.try_get` records a skip and
returns ``None``.

``Sequence.topology`` is a key of the NEUTRAL MESH (``"<dataset>/<subject>"`` for the published datasets,
``"<name>/<neutral file>"`` for the generic layout): sequences that share it share their surface operators.
:meth:`SequenceDataset.neutrals` returns each key's (template, faces) without loading any sequence.

One module per layout: :mod:`~scantalk.data.datasets.vocaset` (official + FaceFormer),
:mod:`~scantalk.data.datasets.biwi6`, :mod:`~scantalk.data.datasets.multiface`,
:mod:`~scantalk.data.datasets.generic`; the folder layouts share :mod:`~scantalk.data.datasets.folder`
(vertex + wav folders) by composition with a neutral-mesh source; :mod:`~scantalk.data.datasets.base`
holds the record and the lazy index, :mod:`~scantalk.data.datasets.pool` the mixed pool and
:mod:`~scantalk.data.datasets.opening` the layout registry.
"""

from __future__ import annotations

from scantalk.data.datasets.base import Check, Sequence, SequenceDataset, SequenceInfo
from scantalk.data.datasets.biwi6 import Biwi6
from scantalk.data.datasets.generic import GenericDataset
from scantalk.data.datasets.multiface import Multiface
from scantalk.data.datasets.opening import DATASET_FORMATS, detect_format, open_dataset
from scantalk.data.datasets.pool import MixedPool
from scantalk.data.datasets.vocaset import VocasetFaceFormer, VocasetOfficial

__all__ = [
    "Check",
    "Sequence",
    "SequenceInfo",
    "SequenceDataset",
    "VocasetOfficial",
    "VocasetFaceFormer",
    "Biwi6",
    "Multiface",
    "GenericDataset",
    "MixedPool",
    "open_dataset",
    "detect_format",
    "DATASET_FORMATS",
]
