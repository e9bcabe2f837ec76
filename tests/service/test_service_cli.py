"""``iik serve`` as users run it: start-up logging, skipped files, several workers, and one-line errors."""
from __future__ import annotations

import socket

import time

import httpx
import pytest


def assert_one_line_error(process, *words: str) -> None:
    assert process.returncode != 0
    lines = process.stderr.strip().splitlines()
    assert len(lines) == 1, process.stderr
    assert lines[0].startswith("iik serve: ") and "Traceback" not in process.stderr
    for word in words:
        assert word in lines[0], lines[0]


def test_start_up_logs_models_and_skipped_files(local_server):
    log = local_server.log()
    for model_id in ("cmu/right_leg", "cmu/left_arm", "deepmimic/right_leg"):
        assert f"loaded model {model_id}:" in log
    broken = local_server.models_dir / "cmu" / "broken.iikm"
    assert f"skipped model file {broken}: checksum mismatch" in log
    assert "Bad Name.iikm: cmu/Bad Name is not a valid model id" in log
    assert "listening on http://127.0.0.1:" in log


def test_skipped_files_are_not_listed(local_server, http):
    listed = [m["id"] for m in http.get("/v1/models").json()["models"]]
    assert "cmu/broken" not in listed and not any("Bad" in m for m in listed)
    assert http.get("/v1/models/cmu/broken").status_code == 404


def test_no_access_log_by_default(local_server, http):
    http.get("/healthz")
    http.post("/v1/models/cmu/right_leg/solve", json={"target": [1.5, -14.0, 2.0]})
    assert '"POST /v1/models' not in local_server.log() and '"GET /healthz' not in local_server.log()


def test_access_log_can_be_turned_on(launch, test_models_dir):
    server = launch(test_models_dir, env={"IIK_ACCESS_LOG": "true"})
    httpx.post(server.url + "/v1/models/cmu/right_leg/solve", json={"target": [1.5, -14.0, 2.0]})
    assert '"POST /v1/models/cmu/right_leg/solve HTTP/1.1" 200' in server.log()


def test_several_workers_serve(launch, test_models_dir):
    server = launch(test_models_dir, "--workers", "2")
    # /healthz answers once the first worker is up; wait (bounded) for both workers.
    deadline = time.monotonic() + 180
    while server.log().count("model(s) ready from") < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    with httpx.Client(base_url=server.url) as client:
        for _ in range(20):  # new connections are spread over the workers
            answer = client.post("/v1/models/cmu/left_arm/solve", json={"target": [0.0, -7.0, 0.5]},
                                 headers={"connection": "close"})
            assert answer.status_code == 200
    log = server.log()
    assert log.count("model(s) ready from") == 2  # each worker; the parent loads none
    assert "5 model file(s) under" in log  # what the parent checks: the three models and the two bad files


def test_settings_come_from_the_environment(launch, test_models_dir):
    server = launch(test_models_dir, env={"IIK_BATCH_LIMIT": "5", "IIK_CORS_ORIGINS": "https://game.example"})
    answer = httpx.post(server.url + "/v1/models/cmu/right_leg/solve/batch", json={"targets": [[1, -14, 2]] * 6})
    assert answer.status_code == 413 and "limit of 5" in answer.json()["error"]["message"]
    preflight = httpx.options(server.url + "/v1/models/cmu/right_leg/solve", headers={
        "Origin": "https://game.example", "Access-Control-Request-Method": "POST"})
    assert preflight.headers.get("access-control-allow-origin") == "https://game.example"


def test_no_cors_headers_without_origins(http):
    answer = http.get("/healthz", headers={"Origin": "https://game.example"})
    assert "access-control-allow-origin" not in answer.headers


def test_missing_models_dir_is_one_line(run_iik, tmp_path):
    process = run_iik("serve", "--models-dir", str(tmp_path / "nowhere"), "--port", "0")
    assert_one_line_error(process, "nowhere", "does not exist")


def test_port_in_use_is_one_line(run_iik, test_models_dir):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        process = run_iik("serve", "--models-dir", str(test_models_dir), "--port", str(port))
    assert_one_line_error(process, f"127.0.0.1:{port}", "in use")


@pytest.mark.parametrize("env, words", [
    ({"IIK_PORT": "eighty"}, "IIK_PORT"),
    ({"IIK_LOG_LEVEL": "loud"}, "IIK_LOG_LEVEL"),
    ({"IIK_BATCH_LIMIT": "0"}, "IIK_BATCH_LIMIT"),
])
def test_bad_settings_are_one_line(run_iik, test_models_dir, env, words):
    process = run_iik("serve", "--models-dir", str(test_models_dir), env=env)
    assert_one_line_error(process, words)


def test_bad_option_value_is_one_line(run_iik, test_models_dir):
    process = run_iik("serve", "--models-dir", str(test_models_dir), "--port", "70000")
    assert_one_line_error(process, "--port", "65535")


def test_unreachable_host_is_one_line(run_iik, test_models_dir):
    process = run_iik("serve", "--models-dir", str(test_models_dir), "--host", "203.0.113.7", "--port", "0")
    assert_one_line_error(process, "cannot listen on 203.0.113.7")


def test_an_empty_models_directory_is_named_with_the_option(launch, tmp_path):
    empty = tmp_path / "empty-models"
    empty.mkdir()
    server = launch(empty)
    assert httpx.get(server.url + "/v1/models").json() == {"models": []}
    line = next(line for line in server.log().splitlines() if "no model could be loaded" in line)
    assert str(empty) in line and "--models-dir" in line
