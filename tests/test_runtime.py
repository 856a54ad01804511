"""scantalk.runtime: one thread decision from the usable cores and the load."""

from __future__ import annotations

import pytest

from scantalk import runtime
from scantalk.errors import ConfigError


@pytest.mark.parametrize(("cores", "load", "threads"), [
    (2, 0.0, 2), (2, 0.4, 2), (2, 0.6, 1), (2, 1.0, 1), (2, 7.5, 1), (8, 2.2, 6), (1, 0.0, 1), (4, 3.6, 1),
])
def test_automatic_threads_leave_the_loaded_cores_alone(monkeypatch, cores, load, threads):
    monkeypatch.delenv(runtime.THREADS_ENV, raising=False)
    plan = runtime.decide_threads(cores=cores, load=load)
    assert plan.threads == threads and plan.source == "auto"
    assert 1 <= plan.workers <= cores


def test_override_and_environment(monkeypatch):
    monkeypatch.setenv(runtime.THREADS_ENV, "1")
    assert runtime.decide_threads(cores=2, load=0.0).threads == 1
    assert runtime.decide_threads(cores=2, load=0.0).source == runtime.THREADS_ENV
    assert runtime.decide_threads(2, cores=2, load=5.0).threads == 2  # --threads wins over load and env
    assert runtime.decide_threads(16, cores=2, load=0.0).threads == 2  # capped at the usable cores
    monkeypatch.setenv(runtime.THREADS_ENV, "many")
    with pytest.raises(ConfigError, match="SCANTALK_THREADS must be a whole number"):
        runtime.decide_threads(cores=2, load=0.0)
    with pytest.raises(ConfigError, match="--threads must be >= 0"):
        runtime.decide_threads(-1)


def test_cgroup_quota(tmp_path):
    (tmp_path / "cpu.max").write_text("150000 100000\n")
    assert runtime.cgroup_cpu_limit(tmp_path) == 1.5
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert runtime.cgroup_cpu_limit(tmp_path) is None
    assert runtime.cgroup_cpu_limit(tmp_path / "missing") is None
    assert runtime.available_cores() >= 1


def test_apply_sets_torch_and_blas(monkeypatch):
    import torch
    from threadpoolctl import threadpool_info

    old = torch.get_num_threads()
    try:
        plan = runtime.apply_threads(1)
        assert plan.threads == 1 and torch.get_num_threads() == 1
        assert all(p["num_threads"] == 1 for p in threadpool_info())
    finally:
        torch.set_num_threads(old)


def test_frame_workers_use_the_cores_and_follow_an_explicit_request(monkeypatch):
    """Frame workers (independent Python threads, no shared OpenMP pool) use every usable core even
    when the load keeps the intra-op threads at 1; ``--threads N`` sets both."""
    monkeypatch.delenv(runtime.THREADS_ENV, raising=False)
    busy = runtime.decide_threads(cores=2, load=1.0)
    assert (busy.threads, busy.frame_workers) == (1, 2)
    assert runtime.decide_threads(cores=4, load=0.0).frame_workers == 4
    assert runtime.decide_threads(1, cores=2, load=0.0).frame_workers == 1
    assert runtime.decide_threads(2, cores=2, load=9.0).frame_workers == 2
    plan = runtime.apply_threads(runtime.decide_threads(1, cores=2, load=0.0))
    assert runtime.current_plan() == plan
