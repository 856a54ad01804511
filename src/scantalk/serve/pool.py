"""A pool of worker processes that keep the model loaded, fed from a bounded queue.

Each worker has its own pipe; a manager thread waits on every pipe and every process sentinel.
A worker that dies (``kill -9``, out of memory, a crash in a native library) fails the task it
was running with a message and is replaced by a fresh process; the server keeps serving.
"""

from __future__ import annotations

import collections
import logging
import multiprocessing as mp
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

from scantalk.serve.worker import worker_main

log = logging.getLogger(__name__)

#: Consecutive start-up deaths after which the pool stops replacing workers.
MAX_START_FAILURES = 3

#: Called as ``on_event(kind, task_id, *args)`` from the manager thread; kinds: ``started``
#: (pid), ``progress`` (fraction, stage), ``done`` (payload), ``failed`` (message).
EventHandler = Callable[..., None]


class QueueFull(Exception):
    """The job queue is at its bounded length (the API answers 429)."""


@dataclass
class _Worker:
    process: Any
    conn: Connection
    ready: bool = False
    pid: int | None = None
    task: dict[str, Any] | None = None
    started: float = field(default_factory=time.time)


def _exit_reason(exitcode: int | None) -> str:
    if exitcode is None:
        return "exited"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exited with status {exitcode}"


class WorkerPool:
    """``size`` worker processes running :func:`~scantalk.serve.worker.worker_main`.

    Args:
        size: number of processes (0: no workers, e.g. for ``scantalk view``).
        model: checkpoint for the workers (None: the embedded default model).
        threads: torch threads per worker.
        queue_size: tasks that may wait; :meth:`submit` raises :class:`QueueFull` beyond it.
        on_event: see :data:`EventHandler`.
    """

    def __init__(self, size: int, *, model: str | None, threads: int, queue_size: int,
                 on_event: EventHandler) -> None:
        self._ctx = mp.get_context("spawn")
        self._model = model
        self._threads = threads
        self.queue_size = int(queue_size)
        self._on_event = on_event
        self._lock = threading.RLock()
        self._pending: collections.deque[dict[str, Any]] = collections.deque()
        self._workers: list[_Worker] = []
        self._closed = False
        self._start_failures = 0
        self.replaced = 0
        self.broken: str | None = None
        for _ in range(max(0, int(size))):
            self._workers.append(self._spawn())
        self._thread = threading.Thread(target=self._manage, name="scantalk-pool", daemon=True)
        if self._workers:
            self._thread.start()

    # ------------------------------------------------------------------ public
    def submit(self, task: dict[str, Any], *, urgent: bool = False) -> None:
        """Queue a task (``task_id``, ``kind``, ...); ``urgent`` tasks skip the line and the bound."""
        with self._lock:
            if self.broken:
                raise RuntimeError(self.broken)
            if not self._workers:
                raise RuntimeError("this server has no workers")
            if not urgent and len(self._pending) >= self.queue_size:
                raise QueueFull(f"the job queue is full ({self.queue_size} waiting); try again later")
            if urgent:
                self._pending.appendleft(task)
            else:
                self._pending.append(task)
            self._dispatch()

    def cancel(self, task_id: str) -> bool:
        """Drop a task that has not started; True if it was waiting."""
        with self._lock:
            for task in list(self._pending):
                if task["task_id"] == task_id:
                    self._pending.remove(task)
                    return True
        return False

    def status(self) -> dict[str, Any]:
        with self._lock:
            return {
                "workers": [{"pid": w.pid, "ready": w.ready,
                             "task": w.task["task_id"] if w.task else None} for w in self._workers],
                "queued": len(self._pending),
                "queue_size": self.queue_size,
                "replaced": self.replaced,
                "broken": self.broken,
            }

    def wait_ready(self, timeout: float) -> bool:
        """Block until every worker has loaded the model (True) or ``timeout`` seconds pass."""
        end = time.time() + timeout
        while time.time() < end:
            with self._lock:
                if self._workers and all(w.ready for w in self._workers):
                    return True
                if self.broken:
                    return False
            time.sleep(0.1)
        return False

    def close(self) -> None:
        """Stop every worker (running tasks are abandoned)."""
        with self._lock:
            self._closed = True
            workers = list(self._workers)
        for w in workers:
            try:
                w.conn.send(None)
            except (OSError, ValueError):
                pass
        for w in workers:
            w.process.join(timeout=2.0)
            if w.process.is_alive():
                w.process.kill()
                w.process.join(timeout=2.0)
            w.conn.close()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    # ------------------------------------------------------------------ internals
    def _spawn(self) -> _Worker:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=worker_main, args=(child, self._model, self._threads),
                                 name="scantalk-worker", daemon=True)
        proc.start()
        child.close()
        return _Worker(process=proc, conn=parent, pid=proc.pid)

    def _dispatch(self) -> None:
        with self._lock:
            for w in self._workers:
                if not self._pending:
                    return
                if w.ready and w.task is None and w.process.is_alive():
                    task = self._pending.popleft()
                    w.task = task
                    try:
                        w.conn.send(task)
                    except (OSError, ValueError):
                        continue  # the manager sees the death and fails the task
                    self._on_event("started", task["task_id"], w.pid)

    def _manage(self) -> None:
        while True:
            with self._lock:
                if self._closed:
                    return
                workers = list(self._workers)
            handles: list[Any] = [w.conn for w in workers] + [w.process.sentinel for w in workers]
            try:
                ready = wait(handles, timeout=0.5)
            except OSError:
                ready = []
            for w in workers:
                if w.conn in ready and self._receive(w):
                    continue
                if not w.process.is_alive():
                    self._replace(w)
            self._dispatch()

    def _receive(self, w: _Worker) -> bool:
        """Handle every message waiting on ``w``'s pipe; True if the pipe is still usable."""
        try:
            while w.conn.poll():
                msg = w.conn.recv()
                self._handle(w, msg)
        except (EOFError, OSError, ValueError, TypeError, AttributeError) as exc:
            # A worker killed while writing leaves a broken or truncated message.
            log.debug("worker %s pipe closed: %s", w.pid, exc)
            return False
        return True

    def _handle(self, w: _Worker, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "ready":
            with self._lock:
                w.ready = True
                w.pid = int(msg[1])
                self._start_failures = 0
            log.info("worker %s ready (model loaded)", w.pid)
            return
        task_id = msg[1]
        if kind in ("done", "failed"):
            with self._lock:
                if w.task is not None and w.task["task_id"] == task_id:
                    w.task = None
        self._on_event(kind, task_id, *msg[2:])

    def _replace(self, w: _Worker) -> None:
        self._receive(w)  # a message sent just before exiting
        reason = _exit_reason(w.process.exitcode)
        with self._lock:
            if self._closed or w not in self._workers:
                return
            task = w.task
            w.task = None
            idx = self._workers.index(w)
            if not w.ready:
                self._start_failures += 1
            w.conn.close()
            if self._start_failures >= MAX_START_FAILURES:
                self.broken = (f"the worker processes cannot start ({reason} {self._start_failures} "
                               "times); see the server log")
                self._workers.pop(idx)
                pending = list(self._pending)
                self._pending.clear()
            else:
                self._workers[idx] = self._spawn()
                self.replaced += 1
                pending = []
        log.warning("worker %s %s%s", w.pid, reason, f" while running {task['task_id']}" if task else "")
        if task is not None:
            self._on_event("failed", task["task_id"],
                           f"the worker process running this job stopped ({reason}); the server replaced it "
                           "and keeps serving; submit the job again")
        for t in pending:
            self._on_event("failed", t["task_id"], self.broken)
