"""The API in-process (TestClient): jobs, the CLI's messages, path safety, token, body limit, view."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from scantalk.animation import Animation
from scantalk.cli import main as cli_main
from scantalk.serve import ServeSettings, create_app


@pytest.fixture(scope="module")
def client(inputs, tmp_path_factory):
    settings = ServeSettings(workers=1, model=str(inputs["tiny"]),
                             data_dir=tmp_path_factory.mktemp("app"), max_vertices=2000)
    app = create_app(settings)
    with TestClient(app) as c:
        assert app.state.service.pool.wait_ready(120)
        c.settings = settings
        yield c


def _wait(c: TestClient, job_id: str) -> dict:
    for _ in range(600):
        job = c.get(f"/api/jobs/{job_id}").json()
        if job["state"] in ("done", "failed"):
            return job
        time.sleep(0.1)
    raise AssertionError("job did not finish")


def test_job_runs_and_results_download(client, inputs):
    r = client.post("/api/jobs", files={"mesh": ("face.ply", inputs["small"].read_bytes()),
                                        "audio": ("tone.wav", inputs["tone"].read_bytes())},
                    data={"formats": "npz,glb,pc2", "fps": "25"})
    assert r.status_code == 202, r.text
    job = _wait(client, r.json()["id"])
    assert job["state"] == "done", job["error"]
    assert set(job["formats"]) >= {"npz", "glb", "pc2"}
    assert job["report"]["output"]["frames"] == 25 and job["report"]["output"]["fps"] == 25
    assert "alignment" in job["report"] and "repair" in job["report"]
    npz = client.get(f"/api/jobs/{job['id']}/result.npz")
    assert npz.status_code == 200
    path = Path(client.settings.data_dir) / "check.npz"
    path.write_bytes(npz.content)
    with np.load(path, allow_pickle=False) as data:
        assert data["vertices"].shape == (25, 811, 3)
    assert client.get(f"/api/jobs/{job['id']}/audio.wav").content[:4] == b"RIFF"
    usd = client.get(f"/api/jobs/{job['id']}/result.usd")  # exported on first download
    assert usd.status_code == 200 and len(usd.content) > 1000
    assert "usd" in client.get(f"/api/jobs/{job['id']}").json()["formats"]
    assert client.delete(f"/api/jobs/{job['id']}").json()["deleted"]
    assert client.get(f"/api/jobs/{job['id']}").status_code == 404


def test_bad_mesh_gives_the_cli_message(client, inputs, tmp_path, capsys):
    bad = tmp_path / "face.obj"
    bad.write_text("v 1 2\nf 1 2 3\n")
    assert cli_main(["animate", str(bad), str(inputs["tone"]), "-o", str(tmp_path / "o.npz"), "-q"]) == 1
    cli_message = capsys.readouterr().err.strip().split("error: ", 1)[1].replace(str(bad), "face.obj")
    r = client.post("/api/jobs", files={"mesh": ("face.obj", bad.read_bytes()),
                                        "audio": ("tone.wav", inputs["tone"].read_bytes())})
    assert r.status_code == 422
    assert r.json()["error"] == cli_message
    assert str(client.settings.data_dir) not in r.text  # no server path in messages


def test_bad_audio_and_options_are_4xx_one_line(client, inputs):
    mesh = ("face.ply", inputs["small"].read_bytes())
    cases = [
        ({"audio": ("speech.wav", b"RIFF0000WAVEjunk")}, {}, "speech.wav"),
        ({}, {"text": "hi", "fps": "-3"}, "fps must be a positive number"),
        ({}, {"text": "hi", "up": "+q"}, "unknown axis '+q'"),
        ({}, {"text": "hi", "up": "+y", "forward": "-y"}, "must not be parallel"),
        ({}, {"text": "hi", "formats": "npz,exe"}, "unknown result format 'exe'"),
        ({}, {}, "give an audio file or text"),
        ({"audio": ("a.wav", inputs["tone"].read_bytes())}, {"text": "hi"}, "not both"),
        ({}, {"text": "hi", "units": "furlong"}, "units must be one of"),
    ]
    for files, data, needle in cases:
        r = client.post("/api/jobs", files={"mesh": mesh, **files}, data=data)
        assert 400 <= r.status_code < 500, (needle, r.status_code)
        body = r.json()
        assert needle in body["error"] and "\n" not in body["error"], body


def test_vertex_limit_and_unknown_extension(client, inputs):
    r = client.post("/api/jobs", files={"mesh": ("big.ply", inputs["head"].read_bytes())}, data={"text": "hi"})
    assert r.status_code == 422 and "above --max-vertices 2000" in r.json()["error"]
    r = client.post("/api/jobs", files={"mesh": ("face.exe", b"MZ")}, data={"text": "hi"})
    assert r.status_code == 422 and "unknown mesh file extension '.exe'" in r.json()["error"]


def test_client_file_names_never_reach_the_file_system(client, inputs):
    root = Path(client.settings.data_dir)
    before = set(root.rglob("*"))
    r = client.post("/api/jobs", files={"mesh": ("../../../evil.ply", inputs["small"].read_bytes())},
                    data={"text": "Hi.", "formats": "npz"})
    assert r.status_code == 202
    job = _wait(client, r.json()["id"])
    assert job["state"] == "done", job["error"]
    assert job["inspect"]["mesh"] == "evil.ply"
    created = {p.name for p in set(root.rglob("*")) - before}
    assert "evil.ply" not in created and not (root.parent / "evil.ply").exists()
    for bad_id in ("..%2F..%2Fetc", "0" * 31 + "g", "A" * 32):
        assert client.get(f"/api/jobs/{bad_id}").status_code == 404


def test_inspect_reports_repair_units_alignment(client, inputs):
    r = client.post("/api/inspect", files={"mesh": ("face.ply", inputs["small"].read_bytes())})
    assert r.status_code == 200
    body = r.json()
    assert body["report"]["vertices"] == 811 and body["report"]["units"]["guess"] == "m"
    assert "repair" in body["report"] and "transform" in body["alignment"]
    assert "face.ply" in body["text"]


def test_token_required_on_every_request(tmp_path):
    app = create_app(ServeSettings(workers=0, token="s3cret", data_dir=tmp_path))
    with TestClient(app) as c:
        assert c.get("/api/health").status_code == 401
        assert c.get("/").status_code == 401
        assert c.get("/static/studio.js").status_code == 401
        assert c.get("/api/health", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.get("/api/health", headers={"Authorization": "Bearer wrong"}).status_code == 401
        page = c.get("/?token=s3cret")
        assert page.status_code == 200 and "scantalk_token" in page.headers["set-cookie"]
        assert c.get("/static/studio.js").status_code == 200  # the cookie the page got


def test_body_limit_refuses_early(tmp_path):
    app = create_app(ServeSettings(workers=0, max_upload_bytes=1024, data_dir=tmp_path))
    with TestClient(app) as c:
        r = c.post("/api/jobs", files={"mesh": ("m.ply", b"x" * 5000)}, data={"text": "hi"})
        assert r.status_code == 413 and "limit of" in r.json()["error"]
        r = c.post("/api/jobs", headers={"Content-Length": str(2 * 1024 ** 3)}, content=b"")
        assert r.status_code == 413


def test_openapi_schema_lists_the_routes(tmp_path):
    with TestClient(create_app(ServeSettings(workers=0, data_dir=tmp_path))) as c:
        paths = c.get("/openapi.json").json()["paths"]
        assert {"/api/jobs", "/api/jobs/{job_id}", "/api/jobs/{job_id}/events",
                "/api/jobs/{job_id}/result.{fmt}"} <= set(paths)
        assert c.get("/docs").status_code == 200
        assert "three-0.187.0.bundle.min.js" in c.get("/").text
        assert c.get("/static/vendor/three/LICENSE").status_code == 200


def test_view_serves_a_saved_animation(tmp_path, inputs):
    from scantalk.cli.view import prepare_view
    from scantalk.export import write_animation
    from scantalk.geometry.io import read_mesh
    from scantalk.serve.app import add_finished_job

    mesh = read_mesh(inputs["small"])
    verts = np.repeat(mesh.vertices[None].astype(np.float32), 10, axis=0)
    verts[5:, :, 1] += 0.001
    write_animation(tmp_path / "anim.npz", Animation(verts, mesh.faces, 30.0, audio_path=str(inputs["tone"])))
    folder = tmp_path / "view"
    folder.mkdir()
    files = prepare_view(tmp_path / "anim.npz", None, folder)
    assert set(files) == {"npz", "glb", "wav"}
    app = create_app(ServeSettings(workers=0, data_dir=tmp_path / "srv", ttl_s=1e9))
    with TestClient(app) as c:
        job_id = add_finished_job(app, folder, files, {})
        job = c.get(f"/api/jobs/{job_id}").json()
        assert job["state"] == "done" and job["audio"]
        assert c.get(job["results"]["glb"]).content[:4] == b"glTF"
        r = c.get(f"/api/jobs/{job_id}/result.mp4")  # no workers in view mode: a clear refusal
        assert r.status_code == 503 and "no workers" in r.json()["error"]


def test_serve_cli_warns_when_not_on_loopback(monkeypatch, capsys, tmp_path):
    import uvicorn

    seen = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, host, port, **kw: seen.update(host=host, port=port))
    assert cli_main(["serve", "--host", "0.0.0.0", "--port", "8123", "--data-dir", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "warning: binding 0.0.0.0" in err and "no token" in err
    assert seen == {"host": "0.0.0.0", "port": 8123}
    assert cli_main(["serve", "--data-dir", str(tmp_path)]) == 0
    assert "warning" not in capsys.readouterr().err and seen["host"] == "127.0.0.1"
    assert cli_main(["serve", "--workers", "0", "--data-dir", str(tmp_path)]) == 1


def test_view_command_serves_a_glb_with_its_audio(tmp_path, inputs, bench):
    import json
    import subprocess
    import sys

    import requests

    from scantalk.export import write_animation
    from scantalk.geometry.io import read_mesh

    mesh = read_mesh(inputs["small"])
    verts = np.repeat(mesh.vertices[None].astype(np.float32), 12, axis=0)
    verts[6:, :, 1] += 0.002
    write_animation(tmp_path / "anim.glb", Animation(verts, mesh.faces, 30.0, audio_path=str(inputs["tone"])))
    port = bench.free_port()
    proc = subprocess.Popen([sys.executable, "-m", "scantalk", "view", str(tmp_path / "anim.glb"), "--no-browser",
                             "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        url = json.loads(proc.stdout.readline())["url"]
        assert url.startswith(f"http://localhost:{port}/?job=")
        job_id = url.rsplit("=", 1)[1]
        base = f"http://127.0.0.1:{port}"
        for _ in range(100):
            try:
                job = requests.get(f"{base}/api/jobs/{job_id}", timeout=2).json()
                break
            except requests.ConnectionError:
                time.sleep(0.1)
        assert job["state"] == "done" and job["audio"]
        assert requests.get(base + job["audio"], timeout=5).content[:4] == b"RIFF"
        assert requests.get(base + job["results"]["glb"], timeout=5).content[:4] == b"glTF"
        assert "studio.js" in requests.get(base + "/", timeout=5).text
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_audio_length_limit(tmp_path, inputs):
    with TestClient(create_app(ServeSettings(workers=0, max_audio_s=0.5, data_dir=tmp_path))) as c:
        r = c.post("/api/jobs", files={"mesh": ("face.ply", inputs["small"].read_bytes()),
                                       "audio": ("tone.wav", inputs["tone"].read_bytes())})
        assert r.status_code == 422
        assert r.json()["error"] == ("tone.wav: 1.0 s of speech is above the server's limit of 0.5 s "
                                     "(--max-audio-seconds)")
        r = c.post("/api/jobs", files={"mesh": ("face.ply", inputs["small"].read_bytes())},
                   data={"text": "x" * 5000})
        assert r.status_code == 422 and "above the server's limit of 2000" in r.json()["error"]
        assert not any((tmp_path / "jobs").iterdir())  # refused jobs leave no folder
