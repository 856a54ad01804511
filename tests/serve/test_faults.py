"""Faults against a real uvicorn on 127.0.0.1 (tiny model): the server answers and keeps serving."""

from __future__ import annotations

import pytest

from tests.serve.conftest import UPLOAD_LIMIT_MB

pytestmark = pytest.mark.slow


def test_kill_9_a_worker_mid_job(tiny_server, bench, inputs):
    out = bench.kill_worker_mid_job(tiny_server, inputs["head"], inputs["long"])
    assert out["job_state"] == "failed"
    assert "SIGKILL" in out["job_error"] and "replaced" in out["job_error"]
    assert out["next_job_state"] == "done"
    assert out["replaced"] >= 1
    assert tiny_server.health()["ok"]


def test_client_disconnect_mid_upload(tiny_server, bench, inputs):
    out = bench.disconnect_mid_upload(tiny_server, inputs["small"])
    assert out["healthy"]
    assert out["job_folders_after"] == out["job_folders_before"]
    r = bench.submit(tiny_server, inputs["small"], audio=inputs["tone"])
    assert r.status_code == 202 and bench.wait_job(tiny_server, r.json()["id"])["state"] == "done"


def test_truncated_and_corrupt_uploads_of_each_format(tiny_server, bench, inputs, tmp_path):
    answers = bench.corrupt_uploads(tiny_server, bench.corrupt_variants(tmp_path, inputs["small"]))
    assert {name.rsplit(".", 1)[1] for name in answers} == {"obj", "ply", "off", "stl", "glb"}
    for name, a in answers.items():
        assert a["status"] == 422, (name, a)
        assert a["error"].startswith(name) and "\n" not in a["error"] and "Traceback" not in a["error"], a


def test_2gb_upload_is_refused_before_any_body(tiny_server, bench):
    out = bench.huge_upload(tiny_server)
    assert out["status"] == 413 and "limit of" in out["body"]


def test_chunked_oversize_body_is_cut_at_the_limit(tiny_server, bench):
    limit = UPLOAD_LIMIT_MB * 1024 * 1024
    out = bench.chunked_oversize(tiny_server, limit)
    assert out["status"] == 413
    assert out["sent_bytes"] < 4 * limit  # the server stopped the body; it did not read it all
    assert tiny_server.health()["ok"]


def test_1000_random_bad_requests_are_all_4xx(tiny_server, bench, inputs):
    out = bench.random_bad_requests(tiny_server, inputs["small"], 1000)
    assert out["all_4xx"], out
    assert out["tracebacks"] == 0 and out["without_json_error"] == 0
    assert out["healthy_after"]
    assert tiny_server.job_folders() == 0 or tiny_server.health()["jobs"]["queued"] == 0
