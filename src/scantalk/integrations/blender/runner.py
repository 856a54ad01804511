"""Running an animation job for the add-on: in Blender's Python or in the user's scantalk install.

No ``bpy`` here: a :class:`JobRunner` takes a request dict and produces the result dict of
:func:`~.job.run_job`, either in a thread of this process (``scantalk`` importable) or in a
subprocess ``PYTHON -m scantalk.integrations.blender.job``; both report progress, can be
cancelled and turn failures into one-line messages.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import Any

from . import job as job_module

INSTALL_HINT = ("scantalk is not installed where Blender can reach it: install it into Blender's "
                "Python ('<blender python> -m pip install scantalk'), or install it anywhere and set "
                "the add-on preference 'scantalk Python' to that install's python (or put `scantalk` "
                "on PATH)")


class JobError(Exception):
    """A job failed; the message is one line for Blender's report."""


def scantalk_importable() -> bool:
    """True when ``import scantalk`` would work in this Python."""
    return importlib.util.find_spec("scantalk") is not None


def external_python(configured: str = "") -> str | None:
    """The Python of the user's scantalk install: ``configured`` if it exists, else the interpreter
    on the first line of the ``scantalk`` console script on PATH, else None."""
    if configured:
        p = Path(os.path.expanduser(configured))
        return str(p) if p.is_file() else None
    script = shutil.which("scantalk")
    if script is None:
        return None
    try:
        with open(script, "rb") as fh:
            first = fh.readline().decode("utf-8", "replace").strip()
    except OSError:
        return None
    if first.startswith("#!"):
        interp = first[2:].strip().split()[0]
        if Path(interp).is_file():
            return interp
    return None


class JobRunner:
    """One job, run in a thread (in-process) or a subprocess; poll :meth:`poll` from a timer.

    Attributes:
        done, total: windows processed / planned (0 / 0 until the pipeline reports).
        result: the result dict once finished; error: a one-line message once failed.
    """

    def __init__(self, request: dict[str, Any], *, runner: str = "AUTO", python: str = "") -> None:
        self.request = request
        self.done = 0
        self.total = 0
        self.result: dict[str, Any] | None = None
        self.error: str | None = None
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self._proc: subprocess.Popen | None = None
        self._tmp: tempfile.TemporaryDirectory | None = None
        use_inproc = runner == "IN_PROCESS" or (runner == "AUTO" and scantalk_importable())
        if use_inproc and not scantalk_importable():
            raise JobError(INSTALL_HINT)
        self.python = None if use_inproc else external_python(python)
        if not use_inproc and self.python is None:
            raise JobError(INSTALL_HINT)

    @property
    def in_process(self) -> bool:
        return self.python is None

    def _progress(self, done: int, total: int) -> None:
        self.done, self.total = done, total
        if self._cancel.is_set():
            raise job_module.Cancelled()

    def _thread_main(self) -> None:
        try:
            self.result = job_module.run_job(self.request, self._progress)
        except job_module.Cancelled:
            self.error = "cancelled"
        except Exception as exc:  # noqa: BLE001 - every failure becomes one report line
            self.error = f"{type(exc).__name__}: {exc}" if not _is_scantalk_error(exc) else str(exc)

    def start(self) -> None:
        """Start the job in the background."""
        if self.in_process:
            self._thread = threading.Thread(target=self._thread_main, daemon=True)
            self._thread.start()
            return
        self._tmp = tempfile.TemporaryDirectory(prefix="scantalk-blender-")
        req = Path(self._tmp.name) / "request.npz"
        self._result_path = Path(self._tmp.name) / "result.npz"
        job_module.write_arrays(req, self.request)
        self._proc = subprocess.Popen(
            [self.python, "-m", "scantalk.integrations.blender.job", str(req), str(self._result_path)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._stderr: list[str] = []
        self._reader_done = threading.Event()
        threading.Thread(target=self._read_output, daemon=True).start()

    def _read_output(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            parts = line.split()
            if len(parts) == 3 and parts[0] == "progress":
                self.done, self.total = int(parts[1]), int(parts[2])
        self._stderr.extend(self._proc.stderr.read().splitlines() if self._proc.stderr else [])
        self._reader_done.set()

    def poll(self) -> bool:
        """True once the job has finished (then ``result`` or ``error`` is set)."""
        if self.in_process:
            assert self._thread is not None
            return not self._thread.is_alive()
        assert self._proc is not None
        if self._proc.poll() is None or not self._reader_done.is_set():
            return False
        if self.result is None and self.error is None:
            if self._proc.returncode == 0 and self._result_path.is_file():
                self.result = job_module.read_request(self._result_path)
            elif self._cancel.is_set():
                self.error = "cancelled"
            else:
                self._proc.wait()
                tail = [ln for ln in self._stderr if ln.strip()]
                msg = tail[-1] if tail else f"exit code {self._proc.returncode}"
                self.error = msg.removeprefix("scantalk: error: ")
            if self._tmp is not None:
                self._tmp.cleanup()
        return True

    def cancel(self) -> None:
        """Ask the job to stop (the thread stops after the current window; the subprocess is terminated)."""
        self._cancel.set()
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()

    def run(self) -> dict[str, Any]:
        """Run to completion in the foreground; the result dict, or :class:`JobError`."""
        self.start()
        if self.in_process:
            assert self._thread is not None
            self._thread.join()
        else:
            assert self._proc is not None
            self._proc.wait()
            self._reader_done.wait()
        self.poll()
        if self.error is not None:
            raise JobError(self.error)
        assert self.result is not None
        return self.result


def _is_scantalk_error(exc: BaseException) -> bool:
    return any(c.__name__ == "ScanTalkError" for c in type(exc).__mro__)
