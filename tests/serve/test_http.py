"""The API over real HTTP against uvicorn with the embedded default model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import requests

pytestmark = pytest.mark.slow


def test_text_job_over_http_with_events_and_downloads(real_server, bench, inputs, tmp_path):
    srv = real_server
    assert requests.get(srv.url + "/api/health", timeout=10).status_code == 401  # token required
    r = bench.submit(srv, inputs["head"], text="Put the big map back on the table.", formats="npz,glb")
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    states, progress = [], []
    with requests.get(f"{srv.url}/api/jobs/{job_id}/events", headers=srv.headers, stream=True,
                      timeout=300) as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        for line in stream.iter_lines(decode_unicode=True):
            if line and line.startswith("data: "):
                event = json.loads(line[6:])
                states.append(event["state"])
                progress.append(event["progress"])
    assert states[-1] == "done", states
    assert progress == sorted(progress) and progress[-1] == 1.0
    job = srv.get(f"/api/jobs/{job_id}").json()
    assert job["report"]["output"]["vertices"] == 5020 and job["report"]["mouth_opening"] is True
    glb = tmp_path / "anim.glb"
    glb.write_bytes(srv.get(f"/api/jobs/{job_id}/result.glb").content)
    from scantalk.export import read_gltf_animation

    verts, faces, times = read_gltf_animation(glb)
    assert verts.shape[1] == 5020 and faces.shape[0] > 0 and times.size > 30
    motion = np.abs(verts - verts[0]).max(axis=(1, 2))
    assert motion.max() > 1e-4  # the default model moves the face (metres)
    pc2 = srv.get(f"/api/jobs/{job_id}/result.pc2")  # exported on demand in the worker
    assert pc2.status_code == 200 and pc2.content[:12] == b"POINTCACHE2\0"
    assert srv.get(f"/api/jobs/{job_id}/result.npz").headers["content-disposition"].startswith("attachment")
    assert requests.delete(f"{srv.url}/api/jobs/{job_id}", headers=srv.headers, timeout=10).json()["deleted"]
    assert srv.get(f"/api/jobs/{job_id}").status_code == 404
