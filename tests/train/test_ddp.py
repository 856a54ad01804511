"""DDP on CPU: 2 processes with gloo through torchrun see disjoint data and end with identical weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.datasets import make_generic_dataset
from tests.support.models import tiny_train_config

REPO = Path(__file__).resolve().parents[2]


def _write_config(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data))


@pytest.mark.slow
def test_two_gloo_processes_shard_the_data_and_agree_on_the_weights(tmp_path: Path) -> None:
    root = tmp_path / "tiny"
    info = make_generic_dataset(root, train_per_subject=4)  # 8 train sequences: 4 per rank per epoch
    cfg = tiny_train_config(root, info, epochs=2, val_every=1, save_every_steps=3)
    cfg_path = tmp_path / "ddp.json"
    _write_config(cfg_path, cfg)
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "scantalk.cli.train", str(cfg_path), "--out", str(out), "--no-progress", "--device", "cpu"]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    ranks = [json.loads((out / "ranks" / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    for epoch in range(2):
        a, b = (set(r["sequences_per_epoch"][epoch]) for r in ranks)
        assert len(a) == 4 and len(b) == 4, (a, b)
        assert not a & b, f"epoch {epoch}: both ranks trained on {a & b}"
        assert len(a | b) == 8
    assert ranks[0]["sequences_per_epoch"][0] != ranks[0]["sequences_per_epoch"][1], "reshuffled every epoch"
    assert ranks[0]["state_dict_sha256"] == ranks[1]["state_dict_sha256"], "the ranks ended with different weights"
    assert ranks[0]["step"] == ranks[1]["step"] == 8
    # only rank 0 wrote the checkpoints and the log; the checkpoint holds the common weights
    state = json.loads((out / "checkpoints" / "last" / "trainer_state.json").read_text())
    assert state["world_size"] == 2 and state["step"] == 8
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["best_checkpoint"]
