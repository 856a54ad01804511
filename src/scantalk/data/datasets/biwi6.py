"""ScanTalk's BIWI_6 layout: ``vertices/<subj>_<seq>.npy``, ``wav/<subj>_<seq>.wav``, ``templates/<subj>.obj``."""

from __future__ import annotations

from pathlib import Path

from scantalk.data.datasets.base import Check
from scantalk.data.datasets.folder import (
    FolderDataset,
    TemplateFolder,
    split_first_underscore,
)


class Biwi6(FolderDataset):
    """ScanTalk's BIWI_6 layout: ``vertices/<subj>_<seq>.npy``, ``wav/<subj>_<seq>.wav``, ``templates/<subj>.obj``.

    25 fps, 3895 vertices (metres, VOCA frame). As the published loader does, wav files whose 4th character is
    ``e`` (``F1_e01.wav``: emotional takes) are left out (listed in ``excluded``) unless ``include_emotional``.
    """

    format = "biwi6"
    stored_fps = 25.0
    expected_vertices = 3895

    def __init__(
        self,
        root: str | Path,
        *,
        fps: float = 25.0,
        check: Check = "quick",
        strict: bool = False,
        include_emotional: bool = False,
        name: str = "biwi6",
    ):
        super().__init__(root, name=name, fps=fps, check=check, strict=strict,
                         required=(self.vertex_dir, self.wav_dir, "templates"))
        self.neutral_source = TemplateFolder(self.root, ".obj", self.expected_vertices, self.format)
        stems = []
        for wav in sorted((self.root / self.wav_dir).glob("*.wav")):
            if len(wav.name) > 3 and wav.name[3] == "e" and not include_emotional:
                self.excluded.append((wav.stem, "emotional take (4th character 'e'), left out as in ScanTalk"))
                continue
            stems.append(wav.stem)
        self._index_folder(stems)

    def _parse(self, stem: str) -> tuple[str, str]:
        return split_first_underscore(stem, "subject")
