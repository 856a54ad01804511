"""Shared parts of the serve tests: a tiny fast model, inputs, a real uvicorn server in a subprocess."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def tiny_model(directory: Path) -> Path:
    """A small random ScanTalk with the log-mel audio encoder (fast start-up, for load/fault tests)."""
    import torch

    from scantalk.nn.audio import AudioEncoderConfig
    from scantalk.nn.checkpoint import save_checkpoint
    from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig

    if (directory / "config.json").is_file():
        return directory
    torch.manual_seed(0)
    cfg = ScanTalkConfig(latent=8, width=8, n_block=1, mlp_hidden=(8,), k_eig=16,
                         audio=AudioEncoderConfig(kind="mel", mel_dim=16), temporal="gru",
                         temporal_layers=1)
    save_checkpoint(ScanTalk(cfg), directory)
    return directory


def write_head(path: Path, resolution: int = 800) -> Path:
    from scantalk.data.synthetic.head import procedural_head
    from scantalk.geometry.io import write_mesh

    write_mesh(path, procedural_head(seed=0, resolution=resolution))
    return path


def write_tone(path: Path, seconds: float = 1.0, rate: int = 16_000) -> Path:
    import soundfile as sf

    t = np.arange(int(seconds * rate)) / rate
    sf.write(str(path), (0.3 * np.sin(2 * np.pi * 220 * t) * (1 + np.sin(2 * np.pi * 3 * t))).astype(np.float32) / 2,
             rate, subtype="PCM_16")
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """`scantalk serve` in a subprocess on 127.0.0.1 (started and stopped by the test)."""

    def __init__(self, *args: str, data_dir: Path, env: dict[str, str] | None = None,
                 ready_timeout: float = 180.0) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = data_dir / f"server-{self.port}.log"
        cmd = [sys.executable, "-m", "scantalk", "serve", "--host", "127.0.0.1", "--port", str(self.port),
               "--data-dir", str(data_dir / f"jobs-{self.port}"), *args]
        full_env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", **(env or {})}
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=full_env)
        self.wait_ready(ready_timeout)

    def health(self) -> dict:
        import requests

        return requests.get(self.url + "/api/health", timeout=5).json()

    def wait_ready(self, timeout: float) -> None:
        import requests

        end = time.time() + timeout
        while time.time() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.log_path.read_text()[-2000:]}")
            try:
                h = requests.get(self.url + "/api/health", timeout=2).json()
                workers = h["pool"]["workers"]
                if workers and all(w["ready"] for w in workers):
                    return
            except (requests.ConnectionError, requests.Timeout, KeyError, json.JSONDecodeError):
                pass
            time.sleep(0.3)
        self.stop()
        raise RuntimeError(f"server not ready after {timeout} s: {self.log_path.read_text()[-2000:]}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._log.close()

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def wait_job(url: str, job_id: str, timeout: float = 180.0, headers: dict | None = None) -> dict:
    import requests

    end = time.time() + timeout
    while time.time() < end:
        job = requests.get(f"{url}/api/jobs/{job_id}", timeout=10, headers=headers).json()
        if job["state"] in ("done", "failed", "cancelled"):
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} not finished after {timeout} s")
