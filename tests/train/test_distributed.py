"""DDP helpers (fast unit tests); the 2-process gloo run is in test_ddp.py."""

from __future__ import annotations

import pytest
import torch

from scantalk.errors import ConfigError
from scantalk.train.distributed import (
    DistInfo,
    all_reduce_mean,
    init_distributed,
    shard_indices,
    unwrap_model,
    wrap_model,
)


@pytest.mark.parametrize("n, world", [(10, 2), (7, 2), (9, 4), (3, 3), (1, 2)])
def test_shards_are_disjoint_equal_sized_and_cover_everything(n: int, world: int) -> None:
    shards = [shard_indices(n, DistInfo(r, world), epoch=3, seed=11) for r in range(world)]
    per = -(-n // world)
    assert all(len(s) == per for s in shards), "every rank must run the same number of steps"
    flat = [i for s in shards for i in s]
    assert set(flat) == set(range(n))
    if n % world == 0:
        assert len(set(flat)) == n, "no sequence may be seen by two ranks"


def test_shuffle_depends_on_epoch_and_seed_but_not_on_rank_count_semantics() -> None:
    one = DistInfo()
    a = shard_indices(20, one, epoch=0, seed=1)
    assert sorted(a) == list(range(20))
    assert a != shard_indices(20, one, epoch=1, seed=1)
    assert a != shard_indices(20, one, epoch=0, seed=2)
    assert a == shard_indices(20, one, epoch=0, seed=1)
    assert shard_indices(5, one, epoch=0, seed=1, shuffle=False) == [0, 1, 2, 3, 4]


def test_single_process_without_torchrun_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    info = init_distributed(torch.device("cpu"))
    assert info == DistInfo(0, 1, 0, "") and info.is_main and not info.distributed
    m = torch.nn.Linear(2, 2)
    assert wrap_model(m, info, torch.device("cpu"), find_unused_parameters=True) is m
    assert unwrap_model(m) is m
    assert all_reduce_mean({"a": 1.5}, info, torch.device("cpu")) == {"a": 1.5}


def test_bad_rank_env_is_a_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "5")
    with pytest.raises(ConfigError, match="RANK"):
        init_distributed(torch.device("cpu"))
    monkeypatch.setenv("RANK", "x")
    with pytest.raises(ConfigError, match="RANK"):
        init_distributed(torch.device("cpu"))
