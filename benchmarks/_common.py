"""Helpers shared by the benchmarks: pinned BLAS threads, timing, peak RSS of a fresh subprocess.

Import this module (or call :func:`pin_threads_env`) BEFORE numpy in a worker process: BLAS
libraries read their thread count when they are loaded.

* :func:`thread_env` -> environment variables that pin OpenBLAS/MKL/OpenMP/numexpr to N threads.
* :func:`run_worker` runs ``python script.py ARGS`` in a fresh subprocess with those variables,
  returns the JSON object its last stdout line holds, plus its peak RSS in MiB, measured by the
  kernel for that child alone (``os.wait4`` -> ``ru_maxrss``; Linux reports KiB).
* :func:`best_of` times a callable (``time.perf_counter``), returning best and all runs.
* :func:`rss_mb` / :func:`peak_rss_mb`: current and peak RSS of this process (``/proc``, rusage).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

__all__ = [
    "THREAD_VARS",
    "thread_env",
    "pin_threads_env",
    "run_worker",
    "best_of",
    "rss_mb",
    "peak_rss_mb",
    "format_table",
    "add_report_args",
    "shared_mesh_report",
    "WorkerError",
]

THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "SCANTALK_BLAS_THREADS",
)


class WorkerError(RuntimeError):
    """A benchmark worker exited with an error or printed no JSON result."""


def thread_env(threads: int = 1, base: dict[str, str] | None = None) -> dict[str, str]:
    """A copy of ``base`` (default ``os.environ``) with every BLAS/OpenMP pool pinned to ``threads``."""
    env = dict(os.environ if base is None else base)
    for var in THREAD_VARS:
        env[var] = str(int(threads))
    return env


def pin_threads_env(threads: int = 1) -> None:
    """Pin this process's BLAS/OpenMP pools (effective only if numpy is not imported yet)."""
    for var in THREAD_VARS:
        os.environ[var] = str(int(threads))


def rss_mb() -> float:
    """Current resident set size of this process in MiB (``/proc/self/status`` VmRSS)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far in MiB (``ru_maxrss``, KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def best_of(fn: Callable[[], Any], repeats: int = 3) -> tuple[float, list[float], Any]:
    """Run ``fn`` ``repeats`` times; returns (best seconds, all seconds, last result)."""
    times: list[float] = []
    result: Any = None
    for _ in range(max(1, int(repeats))):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return min(times), times, result


def run_worker(
    script: str | Path,
    args: Sequence[str],
    *,
    threads: int = 1,
    timeout_s: float | None = None,
    env: dict[str, str] | None = None,
) -> tuple[dict[str, Any], float]:
    """Run ``python script *args`` in a fresh process with pinned threads.

    Returns ``(result, peak_rss_mb)``: ``result`` is the JSON object on the last non-empty
    stdout line; ``peak_rss_mb`` is the child's own peak RSS (``os.wait4``). stderr passes
    through. Raises :class:`WorkerError` on a non-zero exit, a timeout or a missing result.
    """
    cmd = [sys.executable, str(script), *map(str, args)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, env=thread_env(threads, env), text=True)
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    chunks: list[str] = []
    assert proc.stdout is not None
    try:
        if deadline is None:
            chunks.append(proc.stdout.read())
        else:
            import selectors

            sel = selectors.DefaultSelector()
            sel.register(proc.stdout, selectors.EVENT_READ)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    proc.kill()
                    os.wait4(proc.pid, 0)
                    proc.returncode = -9
                    raise WorkerError(f"{' '.join(cmd)}: timed out after {timeout_s:.0f} s")
                if sel.select(timeout=min(left, 1.0)):
                    line = proc.stdout.readline()
                    if not line:
                        break
                    chunks.append(line)
    finally:
        proc.stdout.close()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    peak = usage.ru_maxrss / 1024.0
    if proc.returncode != 0:
        raise WorkerError(f"{' '.join(cmd)}: exit code {proc.returncode}")
    lines = [ln for ln in "".join(chunks).splitlines() if ln.strip()]
    if not lines:
        raise WorkerError(f"{' '.join(cmd)}: printed no result")
    try:
        return json.loads(lines[-1]), peak
    except json.JSONDecodeError as exc:
        raise WorkerError(f"{' '.join(cmd)}: last line is not JSON: {lines[-1][:200]!r}") from exc


def format_table(rows: list[dict[str, Any]], columns: list[tuple[str, str, str]]) -> str:
    """A plain-text table; ``columns`` = [(key, header, format spec)]; None prints as '-'."""
    head = [h for _, h, _ in columns]
    body = []
    for row in rows:
        cells = []
        for key, _, spec in columns:
            val = row.get(key)
            cells.append("-" if val is None else (format(val, spec) if spec else str(val)))
        body.append(cells)
    widths = [max(len(head[i]), *(len(r[i]) for r in body)) if body else len(head[i]) for i in range(len(head))]
    fmt = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    lines = [fmt(head), fmt(["-" * w for w in widths])]
    lines += [fmt(r) for r in body]
    return "\n".join(lines)


def update_readme(name: str, text: str, readme: Path | None = None) -> Path:
    """Replace what lies between ``<!-- NAME:start -->`` and ``<!-- NAME:end -->`` in the README with ``text``.

    The README's benchmark tables are this output (generated from the committed JSON), never typed by hand.
    """
    path = readme or Path(__file__).resolve().parents[1] / "README.md"
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    doc = path.read_text(encoding="utf-8")
    if start not in doc or end not in doc:
        raise SystemExit(f"{path}: no {start} ... {end} markers")
    a = doc.index(start) + len(start)
    b = doc.index(end)
    path.write_text(doc[:a] + "\n" + text.strip() + "\n" + doc[b:], encoding="utf-8")
    return path


def save_json(path: Path, doc: dict) -> None:
    """Write a benchmark result (the file the README tables are generated from), folders created, atomically."""
    from scantalk.atomic import atomic_write_text

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")


def print_report(saved: Path, render: Callable[[dict], str], marker: str, *, update: bool) -> int:
    """``--report``: print ``render(json of saved)``; with ``update`` also write it between the README markers."""
    text = render(json.loads(Path(saved).read_text()))
    print(text)
    if update:
        update_readme(marker, text)
    return 0


def add_report_args(ap: Any, default_json: Path) -> None:
    """``--json`` (where a measured run goes), ``--from-json`` (print an earlier run), ``--update-readme``."""
    ap.add_argument("--json", type=Path, default=default_json)
    ap.add_argument("--from-json", type=Path, default=None, help="print / write the table of an earlier run")
    ap.add_argument("--update-readme", action="store_true", help="write the table between the README's markers")


def shared_mesh_report(args: Any, *, measure: Callable[[], dict], render: Callable[[dict], str], marker: str,
                       note: str, needs: Path) -> int:
    """The ``main`` of a benchmark over the meshes in ``../shared``: the run of ``--from-json``, or a new
    one measured into ``--json`` (skipped with a message when ``needs`` is missing); prints
    ``render(run)`` and, with ``--update-readme``, writes ``note`` and it between the README's markers."""
    if args.from_json:
        doc = json.loads(Path(args.from_json).read_text())
    else:
        if not Path(needs).is_dir():
            print(f"skipped: {needs} not found (set SCANTALK_SHARED)")
            return 0
        doc = measure()
        save_json(args.json, doc)
    text = render(doc)
    print(text)
    if args.update_readme:
        update_readme(marker, f"{note}\n\n{text}")
    return 0
