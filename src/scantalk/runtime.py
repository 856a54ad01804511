"""One decision for every thread pool: torch intra-op threads, BLAS threads and worker processes.

Why: on a machine whose cores are shared, torch's and OpenBLAS's pools spin-wait for threads the
scheduler has given to someone else, so 2 threads can be many times SLOWER than 1 (measured: a
17.5k-vertex decoder took 31.8 s with 1 thread and 441.9 s with 2 while other work shared the two
cores). The rule (:func:`decide_threads`):

* usable cores = the CPUs this process may run on (``os.sched_getaffinity``), capped by the cgroup
  CPU quota (``cpu.max`` in cgroup v2, ``cpu.cfs_quota_us / cpu.cfs_period_us`` in v1);
* free cores = usable cores minus the 1-minute load average (the runnable work of everyone else),
  rounded to the nearest integer;
* threads = free cores, at least 1 and at most the usable cores; worker processes = free cores
  divided by the threads of each (at least 1);
* frame workers = the usable cores (automatic) or the threads asked for: the Python threads that
  decode independent chunks of frames, each with ONE intra-op thread. They do not share an OpenMP
  pool, so nothing spin-waits at a barrier: beside a CPU-bound process two of them take the same
  time as one (measured on the decoder: 2.05-2.98 s serial, 2.08-2.41 s with 2 workers), and on
  free cores they scale where torch's intra-op threads do not (row tiles of a few thousand rows are
  too small to split: 2.3 s with 1 intra-op thread, 2.25 s with 2; 1.44-1.93 s with 2 frame workers).

``--threads N`` / ``SCANTALK_THREADS=N`` override it (then N is used as given, capped at the usable
cores). :func:`apply_threads` sets torch (intra-op N, inter-op 1), every loaded BLAS/OpenMP pool
(threadpoolctl) and the ``*_NUM_THREADS`` variables that child processes inherit.

No heavy imports: torch and threadpoolctl are imported when the plan is applied.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from scantalk.errors import ConfigError

__all__ = ["ThreadPlan", "apply_threads", "available_cores", "cgroup_cpu_limit", "current_plan", "decide_threads",
           "frame_spans", "load_average"]

log = logging.getLogger(__name__)

#: Environment variable that overrides the automatic choice (like ``--threads``).
THREADS_ENV = "SCANTALK_THREADS"
#: Variables read by BLAS / OpenMP libraries when they load (set for child processes).
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
               "NUMEXPR_NUM_THREADS")


@dataclass(frozen=True)
class ThreadPlan:
    """How many threads and worker processes a job uses, and why.

    Attributes:
        threads: torch intra-op and BLAS threads.
        workers: worker processes a caller that fans out may start (each with ``threads`` threads).
        frame_workers: Python threads that decode independent chunks of frames (one intra-op thread each).
        cores: usable cores (affinity and cgroup quota).
        load: the 1-minute load average when the decision was made.
        source: ``"auto"``, ``"--threads"`` or ``"SCANTALK_THREADS"``.
    """

    threads: int
    workers: int
    cores: int
    load: float
    source: str
    frame_workers: int = 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def cgroup_cpu_limit(root: Path = Path("/sys/fs/cgroup")) -> float | None:
    """The cgroup CPU quota in cores (e.g. 1.5), or None when there is none or it cannot be read."""
    try:
        text = (root / "cpu.max").read_text().split()
        if text and text[0] != "max":
            return int(text[0]) / int(text[1])
        return None
    except (OSError, ValueError, IndexError):
        pass
    try:  # cgroup v1
        quota = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        return quota / period if quota > 0 and period > 0 else None
    except (OSError, ValueError):
        return None


def available_cores() -> int:
    """CPUs this process may use: its affinity mask, capped by the cgroup quota (rounded up), >= 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 1
    quota = cgroup_cpu_limit()
    if quota is not None:
        cores = min(cores, max(1, math.ceil(quota - 1e-9)))
    return max(1, cores)


def load_average() -> float:
    """The 1-minute load average (0.0 where the platform has none)."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return 0.0


def _parse_threads(value: Any, source: str) -> int:
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{source} must be a whole number of threads (0 = automatic), got {value!r}") from None
    if n < 0:
        raise ConfigError(f"{source} must be >= 0 (0 = automatic), got {n}")
    return n


def decide_threads(requested: int | None = None, *, cores: int | None = None, load: float | None = None) -> ThreadPlan:
    """The thread plan for this process (see the module docstring for the rule).

    Args:
        requested: threads asked for (``--threads``); None or 0 = ``$SCANTALK_THREADS`` or automatic.
        cores, load: override the measured usable cores and load average (for tests).
    """
    n_cores = available_cores() if cores is None else max(1, int(cores))
    now = load_average() if load is None else float(load)
    source = "--threads"
    n = _parse_threads(requested, "--threads") if requested is not None else 0
    if n == 0 and os.environ.get(THREADS_ENV, "").strip():
        n, source = _parse_threads(os.environ[THREADS_ENV], THREADS_ENV), THREADS_ENV
    if n > 0:
        threads = min(n, n_cores)
        if n > n_cores:
            log.warning("%s %d is more than the %d usable cores: using %d", source, n, n_cores, threads)
        free = threads
        frame_workers = threads
    else:
        source = "auto"
        free = int(math.floor(n_cores - now + 0.5))
        threads = min(max(free, 1), n_cores)
        frame_workers = n_cores
    workers = max(1, max(free, 1) // threads)
    return ThreadPlan(threads=threads, workers=workers, cores=n_cores, load=round(now, 2), source=source,
                      frame_workers=frame_workers)


_current: ThreadPlan | None = None


def current_plan() -> ThreadPlan:
    """The plan last applied by :func:`apply_threads` in this process (a one-thread plan before any)."""
    return _current if _current is not None else ThreadPlan(threads=1, workers=1, cores=1, load=0.0, source="default")


def apply_threads(plan: ThreadPlan | int | None = None, *, torch_too: bool = True) -> ThreadPlan:
    """Decide (unless a plan is given) and apply: torch, loaded BLAS/OpenMP pools, child-process variables.

    Args:
        plan: a :class:`ThreadPlan`, a requested thread count (0/None = automatic).
        torch_too: also set torch's pools (importing torch); False for the torch-free numpy engine,
            which leaves torch alone unless it is already imported.
    """
    if not isinstance(plan, ThreadPlan):
        plan = decide_threads(plan)
    for var in THREAD_VARS:
        os.environ[var] = str(plan.threads)
    from threadpoolctl import threadpool_limits

    if torch_too or "torch" in sys.modules:
        import torch

        torch.set_num_threads(plan.threads)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # only settable before the first parallel work; harmless afterwards
            pass
    threadpool_limits(limits=plan.threads)
    global _current
    _current = plan
    log.debug("threads: %s", plan)
    return plan


def frame_spans(total: int, chunk: int, workers: int = 1) -> list[tuple[int, int]]:
    """Frame ranges [s, e) covering ``total`` frames in chunks of at most ``chunk``; with several
    workers, equal chunks in as many rounds as ``chunk`` needs (45 frames on 2 workers: 4 x 12, not
    16 + 16 + 13, where one worker would sit idle in the second round)."""
    if workers > 1:
        rounds = -(-total // (chunk * workers))
        chunk = -(-total // (rounds * workers))
    return [(s, min(total, s + chunk)) for s in range(0, total, chunk)]
