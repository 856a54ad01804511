"""How long and how much memory an animation job takes: the calibrated model behind ``--max-vertices``.

CPU seconds and peak memory are linear in the mesh size V and in V x T (T frames)::

    cpu_s  = fixed + per_vertex * V + per_vertex_frame * V * T + per_window * windows
    rss_mb = base + per_vertex_mb * V + per_vertex_frame_mb * V * T

with constants measured on this project's machine by ``benchmarks/calibrate_cost.py`` and stored,
with the measurements they came from, in ``scantalk/assets/cost_model.json``. Wall time is the
CPU time divided by the cores the job gets: ``min(n, cores * n / (load + n))`` (a fair share of the
cores against the current load), with n the threads for the per-frame term (the decoder, run by
the plan's frame workers) and the intra-op threads for the rest.
"""

from __future__ import annotations

import functools
import json
import math
from typing import Any

from scantalk.assets import ASSETS
from scantalk.runtime import decide_threads

__all__ = ["cost_constants", "estimate_cost"]

#: Frames per inference window at the default 20 s window and 30 fps.
DEFAULT_WINDOW_FRAMES = 600


@functools.lru_cache(maxsize=1)
def cost_constants() -> dict[str, float]:
    """The calibrated constants (``assets/cost_model.json``)."""
    return dict(json.loads((ASSETS / "cost_model.json").read_text())["constants"])


def estimate_cost(num_vertices: int, num_frames: int, threads: int | None = None, *, load: float | None = None,
                  cores: int | None = None, window_frames: int = DEFAULT_WINDOW_FRAMES) -> dict[str, Any]:
    """Estimated wall seconds, CPU seconds and peak memory (MB) of animating V vertices for T frames.

    Args:
        num_vertices, num_frames: V (after repair) and T.
        threads: threads of the job (None = :func:`scantalk.runtime.decide_threads`' choice).
        load, cores: the load average and usable cores (None = measured now).
        window_frames: frames per inference window (the audio encoder runs once per window).
    """
    plan = decide_threads(threads, cores=cores, load=load)
    c = cost_constants()
    v, t = float(num_vertices), float(num_frames)
    windows = max(1, math.ceil(t / max(1, window_frames)))
    per_frame = c["cpu_per_vertex_frame_s"] * v * t
    rest = c["cpu_fixed_s"] + c["cpu_per_vertex_s"] * v + c["cpu_per_window_s"] * windows

    def share(n: int) -> float:
        return max(min(n, plan.cores * n / (plan.load + n)), 1e-3)

    memory = c["rss_base_mb"] + c["rss_per_vertex_mb"] * v + c["rss_per_vertex_frame_mb"] * v * t
    return {"seconds": rest / share(plan.threads) + per_frame / share(plan.frame_workers),
            "cpu_seconds": rest + per_frame, "memory_mb": memory, "threads": plan.threads,
            "frame_workers": plan.frame_workers, "load": plan.load}
