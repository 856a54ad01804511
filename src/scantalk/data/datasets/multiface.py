"""ScanTalk's Multiface layout: ``vertices/<date>_<seq>.npy``, ``wav/``, ``templates/<date>.ply``."""

from __future__ import annotations

from pathlib import Path

from scantalk.data.datasets.base import Check
from scantalk.data.datasets.folder import (
    FolderDataset,
    TemplateFolder,
    split_first_underscore,
)


class Multiface(FolderDataset):
    """ScanTalk's Multiface layout: ``vertices/<date>_<seq>.npy``, ``wav/``, ``templates/<date>.ply``; 30 fps, 5471 vertices."""

    format = "multiface"
    stored_fps = 30.0
    expected_vertices = 5471

    def __init__(
        self,
        root: str | Path,
        *,
        fps: float = 30.0,
        check: Check = "quick",
        strict: bool = False,
        name: str = "multiface",
    ):
        super().__init__(root, name=name, fps=fps, check=check, strict=strict,
                         required=(self.vertex_dir, self.wav_dir, "templates"))
        self.neutral_source = TemplateFolder(self.root, ".ply", self.expected_vertices, self.format)
        self._index_folder(sorted(p.stem for p in (self.root / self.vertex_dir).glob("*.npy")))

    def _parse(self, stem: str) -> tuple[str, str]:
        return split_first_underscore(stem, "date")
